//! Update traces: what one batch update of a team did, recorded so that
//! another implementation (the reference PyTorch trainer) can redo it from
//! the same state and batch and compare (`docs/trace.md` has the file
//! format, `train::trace` writes it).
//!
//! A team records only when the trainer arms it for the next update
//! ([`super::team::Team::arm_trace`]); otherwise nothing here is touched
//! and an update costs what it always did.

use super::a2c::LossStats;

/// One agent's part of a traced update.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AgentTrace {
    /// Parameters and RMSprop square averages before the update, and the
    /// optimizer's step count.
    pub before: Vec<f32>,
    pub opt_before: Vec<f32>,
    pub opt_steps: u64,
    /// The loss gradient before clipping, its L2 norm, and the factor the
    /// gradient was multiplied by (1 when not clipped).
    pub grad: Vec<f32>,
    pub grad_norm: f64,
    pub clip_scale: f64,
    /// After the optimizer step, and after the consensus round.
    pub stepped: Vec<f32>,
    pub after: Vec<f32>,
    pub loss: LossStats<f32>,
    /// The batch as the network consumed it: inputs `[B, n_in]`,
    /// neighbours' actions `[B, n_nbr]`, own actions, post-step dones,
    /// training rewards, stored values, returns, advantages.
    pub n_in: usize,
    pub obs: Vec<f32>,
    pub n_nbr: usize,
    pub nbr_actions: Vec<usize>,
    pub actions: Vec<usize>,
    pub dones: Vec<bool>,
    pub rewards: Vec<f32>,
    pub values: Vec<f32>,
    pub returns: Vec<f32>,
    pub advantages: Vec<f32>,
    /// The bootstrap value (`None` when the episode ended).
    pub bootstrap: Option<f32>,
    /// Recurrent state at the batch start, `h` then `c`: the (actor or
    /// shared) trunk's, and a separate critic trunk's (empty otherwise).
    pub state: Vec<f32>,
    pub state_c: Vec<f32>,
    /// The acting (rollout) states at the batch start, as `state` and
    /// `state_c`: different from them only with the reference's rollout.
    pub state_fw: Vec<f32>,
    pub state_fw_c: Vec<f32>,
    /// Message-passing teams: the agent's fingerprint at each step
    /// `[B, n_a]` (empty otherwise).
    pub fingerprints: Vec<f32>,
    /// The consensus block's range in the parameters (empty: none), what
    /// the agent sent of it this round, and the quantizer's uniform draws.
    pub block: std::ops::Range<usize>,
    pub sent: Vec<f32>,
    pub draws: Vec<f64>,
}

/// A traced update of a whole team.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateTrace {
    pub agents: Vec<AgentTrace>,
    /// L2 norm over every agent's gradient before clipping.
    pub global_grad_norm: f64,
    /// The consensus round the update ran (consensus algorithms).
    pub consensus_round: Option<u64>,
}

impl UpdateTrace {
    /// The global norm from the agents' norms.
    pub fn finish(&mut self) {
        self.global_grad_norm = self
            .agents
            .iter()
            .map(|a| a.grad_norm * a.grad_norm)
            .sum::<f64>()
            .sqrt();
    }
}

/// The draws [`crate::comm::Quantizer`] takes for `n` coordinates from an
/// RNG in the state it had before quantizing: one `u64` per coordinate,
/// mapped to `[0, 1)` as the quantizer maps it.
pub fn quantizer_draws<R: rand::Rng + ?Sized>(rng: &mut R, n: usize, out: &mut Vec<f64>) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    out.clear();
    out.extend((0..n).map(|_| (rng.next_u64() >> 11) as f64 * SCALE));
}
