//! MACACC and QMACACC(n) (paper section IV, eq. 8 and Algorithms 1-2):
//! IA2C's inputs, but each agent has a separate actor (`fc_layer_a ->
//! lstm_layer_a -> actor_head`) and critic (`fc_layer_c -> lstm_layer_c ->
//! critic_head`), each with its own recurrent state. After every batch
//! update the critic's recurrent layer moves towards the neighbours'
//! (quantized) ones:
//!
//! `x_i^{k+1} = x_i^k + step_i + eps_c * sum_j w_ij (Q(x_j^k) - Q(x_i^k))`,
//!
//! with every `Q(x^k)` taken before the local step and sent once to all
//! neighbours. QMACACC(n) is the same with the unbiased stochastic
//! quantizer of eqs. 9-11 (`2n + 1` levels, drawn from the agent's own
//! RNG); MACACC sends full precision.

use super::consensus::{Rule, Settings};
use super::independent::Independent;
use super::inputs::InputKind;
use super::net::{ConsensusBlock, EncoderDesign, NetDesign, TrunkDesign};
use super::team::TeamSpec;
use super::{Describe, RewardFamily};

/// MACACC / QMACACC(n).
#[derive(Debug, Clone, Copy)]
pub struct Macacc;

impl Describe for Macacc {
    const NAME: &'static str = "macacc";
    const PAPER_NAME: &'static str = "MACACC";
    const REWARD: RewardFamily = RewardFamily::Consensus;
    const STEP_SIZE: bool = true;
    /// QMACACC(n) with `n > 0` quantization levels.
    fn paper_name(quantize: u32) -> String {
        if quantize > 0 {
            format!("QMACACC({quantize})")
        } else {
            Self::PAPER_NAME.into()
        }
    }
}

/// The consensus step of eq. 8 with step size `eps_c`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eq8 {
    pub eps_c: f32,
}

impl Rule for Eq8 {
    /// `Q(x_i^k)` is taken before the local step.
    fn sends_before_update(self) -> bool {
        true
    }
    /// `w_ij (Q(x_j) - Q(x_i))`.
    fn term(self, q: f32, own: f32, w: f32) -> f32 {
        w * (q - own)
    }
    fn scale(self, _k: usize) -> f32 {
        self.eps_c
    }
    /// `x += eps_c * sum` (x already holds `x^k + step_i`).
    fn apply(self, x: &mut f32, sum: f32, _own: f32, scale: f32) {
        *x += scale * sum;
    }
}

impl Independent for Macacc {
    type Rule = Eq8;

    fn input(self) -> InputKind {
        InputKind::WithNeighbours
    }

    /// The separate critic trunk is the difference from IA2C's network.
    fn network(self, i: usize, _n_nbr: usize) -> NetDesign {
        NetDesign {
            encoder: EncoderDesign::Single {
                fc: format!("{i}.fc_layer_a"),
            },
            trunk: TrunkDesign::Separate {
                actor_lstm: format!("{i}.lstm_layer_a"),
                critic_fc: format!("{i}.fc_layer_c"),
                critic_lstm: format!("{i}.lstm_layer_c"),
            },
            actor_head: format!("{i}.actor_head"),
            critic_head: format!("{i}.critic_head"),
        }
    }

    /// Eq. 8 over the critic's own recurrent layer, quantized as
    /// configured (QMACACC(n)) or at full precision (MACACC).
    fn consensus(self, spec: &TeamSpec) -> Option<Settings<Eq8>> {
        let c = &spec.consensus;
        Some(Settings {
            rule: Eq8 {
                eps_c: c.eps_c as f32,
            },
            block: ConsensusBlock::CriticLstm,
            quantizer: c.quantizer,
            ranges: c.ranges,
            coding: c.coding,
        })
    }
}
