//! IA2C (docs/model.md sections 2 and 4): the base A2C agent as an independent
//! learner. Its input is its own observation followed by each neighbour's;
//! one shared trunk `fc_layer -> lstm_layer` feeds `actor_head` and
//! `critic_head`. Nothing else: no fingerprints, no consensus.

use super::independent::Independent;
use super::independent::NoConsensus;
use super::inputs::InputKind;
use super::net::{EncoderDesign, NetDesign, TrunkDesign};
use super::{Describe, RewardFamily};

/// IA2C.
#[derive(Debug, Clone, Copy)]
pub struct Ia2c;

impl Describe for Ia2c {
    const NAME: &'static str = "ia2c";
    const PAPER_NAME: &'static str = "IA2C";
    const REWARD: RewardFamily = RewardFamily::Independent;
}

impl Independent for Ia2c {
    type Rule = NoConsensus;

    fn input(self) -> InputKind {
        InputKind::WithNeighbours
    }

    /// One encoder over the whole input, one trunk for both heads:
    /// `{i}.fc_layer`, `{i}.lstm_layer`, `{i}.actor_head`, `{i}.critic_head`.
    fn network(self, i: usize, _n_nbr: usize) -> NetDesign {
        NetDesign {
            encoder: EncoderDesign::Single {
                fc: format!("{i}.fc_layer"),
            },
            trunk: TrunkDesign::Shared {
                lstm: format!("{i}.lstm_layer"),
            },
            actor_head: format!("{i}.actor_head"),
            critic_head: format!("{i}.critic_head"),
        }
    }
}
