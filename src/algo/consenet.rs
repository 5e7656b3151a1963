//! ConseNet (docs/model.md sections 4 and 6): every agent sees its own observation
//! only (`fc_x_layers.{i}` -> `lstm_layers.{i}` -> heads, one shared
//! trunk), and after every batch update its recurrent layer becomes the
//! mean of its own (post-update) block and its neighbours', sent as
//! messages (full precision unless a quantizer is configured).

use super::consensus::{Rule, Settings};
use super::independent::Independent;
use super::inputs::InputKind;
use super::net::{ConsensusBlock, EncoderDesign, NetDesign, TrunkDesign};
use super::team::TeamSpec;
use super::{Describe, RewardFamily};

/// ConseNet.
#[derive(Debug, Clone, Copy)]
pub struct ConseNet;

/// Written `consensus` (the name run directories hold); `consenet`, the
/// paper's name, is read as well.
impl Describe for ConseNet {
    const NAME: &'static str = "consensus";
    const ALIASES: &'static [&'static str] = &["consenet"];
    const PAPER_NAME: &'static str = "ConseNet";
    const REWARD: RewardFamily = RewardFamily::Consensus;
}

/// The neighbourhood mean: `x = (x_i + sum_j x_j) / (k + 1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mean;

impl Rule for Mean {
    /// The block is sent after the local step.
    fn sends_before_update(self) -> bool {
        false
    }
    fn term(self, q: f32, _own: f32, _w: f32) -> f32 {
        q
    }
    fn scale(self, k: usize) -> f32 {
        1.0 / (k + 1) as f32
    }
    fn apply(self, x: &mut f32, sum: f32, own: f32, scale: f32) {
        *x = (own + sum) * scale;
    }
}

impl Independent for ConseNet {
    type Rule = Mean;

    fn input(self) -> InputKind {
        InputKind::Own
    }

    /// IA2C's network on the own observation, under the reference's
    /// multi-agent module prefixes.
    fn network(self, i: usize, _n_nbr: usize) -> NetDesign {
        NetDesign {
            encoder: EncoderDesign::Single {
                fc: format!("fc_x_layers.{i}"),
            },
            trunk: TrunkDesign::Shared {
                lstm: format!("lstm_layers.{i}"),
            },
            actor_head: format!("actor_heads.{i}"),
            critic_head: format!("critic_heads.{i}"),
        }
    }

    /// The mean over the shared trunk's recurrent layer.
    fn consensus(self, spec: &TeamSpec) -> Option<Settings<Mean>> {
        let c = &spec.consensus;
        Some(Settings {
            rule: Mean,
            block: ConsensusBlock::SharedLstm,
            quantizer: c.quantizer,
            ranges: c.ranges,
            coding: c.coding,
        })
    }
}
