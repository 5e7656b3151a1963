//! FPrint (docs/model.md sections 2 and 4): IA2C plus the neighbours' fingerprints,
//! their action probabilities of the previous step (uniform at the episode
//! start), appended to the input after the neighbours' observations
//! ([`InputKind::WithFingerprints`]). The network's difference: a second
//! encoder `fc_p_layer` for the fingerprint part, concatenated with the
//! state encoding `fc_x_layer` before `lstm_layer` (128 -> 64). Without
//! neighbours there is no fingerprint and no `fc_p_layer` (as in the
//! reference).

use super::independent::Independent;
use super::independent::NoConsensus;
use super::inputs::InputKind;
use super::net::{EncoderDesign, NetDesign, TrunkDesign};
use super::{Describe, RewardFamily};

/// FPrint.
#[derive(Debug, Clone, Copy)]
pub struct Fprint;

impl Describe for Fprint {
    const NAME: &'static str = "fprint";
    const PAPER_NAME: &'static str = "FPrint";
    const REWARD: RewardFamily = RewardFamily::Fingerprint;
}

impl Independent for Fprint {
    type Rule = NoConsensus;

    fn input(self) -> InputKind {
        InputKind::WithFingerprints
    }

    /// The split encoder is FPrint's difference from IA2C's network.
    fn network(self, i: usize, n_nbr: usize) -> NetDesign {
        let state = format!("{i}.fc_x_layer");
        let encoder = if n_nbr > 0 {
            EncoderDesign::Split {
                state,
                fingerprints: format!("{i}.fc_p_layer"),
            }
        } else {
            EncoderDesign::Single { fc: state }
        };
        NetDesign {
            encoder,
            trunk: TrunkDesign::Shared {
                lstm: format!("{i}.lstm_layer"),
            },
            actor_head: format!("{i}.actor_head"),
            critic_head: format!("{i}.critic_head"),
        }
    }
}
