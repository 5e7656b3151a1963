//! The one learner abstraction: every algorithm's team implements [`Team`]
//! (training) and gives a [`Policy`] (its greedy joint policy for test
//! episodes, evaluation and `simulate --policy`).
//!
//! A training step, as `train::rollout` drives it: the trainer calls
//! [`Team::act`] on the environment's current step (each agent reads its
//! input and samples its action from its own RNG; agents that exchange
//! step messages do so here), steps the environment, mixes the reward
//! vector into each agent's training reward and calls [`Team::record`].
//! After `n_step` steps (or the episode's end) it calls
//! [`Team::bootstrap`] on the next observation unless the episode ended,
//! then [`Team::update`]: returns, the A2C loss, each agent's optimizer
//! step, and whatever the algorithm adds (a consensus round, gradients
//! sent back through the messages).
//!
//! Teams see environments only through [`MultiAgentEnv`]; they know no
//! particular one.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::a2c::{AgentCheckpoint, UpdateConfig};
pub use super::v2v::ChannelSpec;
use crate::comm::channel::{ChannelError, ChannelReport};
use crate::comm::{Coding, CommGraph, CommReport, Quantizer, StepTraffic};
use crate::env::{EnvError, MultiAgentEnv};
use crate::nn::ParamLayout;
use crate::nn::RmsPropConfig;

/// Why an update failed.
#[derive(Debug, Error)]
pub enum TeamError {
    /// A batch produced a non-finite loss or gradient.
    #[error("agent {agent}: non-finite {what} in the update")]
    NonFinite { agent: usize, what: &'static str },
    /// A consensus round failed (a message did not encode, travel or
    /// decode).
    #[error(transparent)]
    Consensus(#[from] super::consensus::ConsensusError),
    /// A message could not go through the V2V channel.
    #[error("the V2V channel: {0}")]
    Channel(#[from] ChannelError),
}

/// The order of a team's per-agent work in one step, reversed every step.
///
/// Why: each agent's step reads its own weights (about 130 KB per 64-unit
/// LSTM), so a team of 8-12 reads more than a core's L2 cache per step. In
/// the same order every step, a least-recently-used cache has evicted each
/// agent's weights just before they are needed again; in the reverse
/// order, the first agents are the ones just read. Agents' steps are
/// independent of one another, so the order changes no result.
/// (Simulated 2 MB cache, FPrint with 12 vehicles: 44% fewer misses.)
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Alternate(bool);

impl Alternate {
    /// Whether this step runs backwards; the next one runs the other way.
    pub(crate) fn flip(&mut self) -> bool {
        self.0 = !self.0;
        !self.0
    }

    /// The agent indices `0..n` in this step's order.
    pub(crate) fn order(&mut self, n: usize) -> impl Iterator<Item = usize> {
        let back = self.flip();
        (0..n).map(move |k| if back { n - 1 - k } else { k })
    }
}

/// A team of learning agents (one per environment agent).
pub trait Team: Send {
    /// Number of agents.
    fn n_agents(&self) -> usize;
    /// Episode start: zero recurrent states, uniform fingerprints.
    fn begin_episode(&mut self);
    /// Before [`Team::begin_episode`]: the training episode's seed. A team
    /// whose messages travel over a lossy channel starts the episode's
    /// channels afresh from it and the run seed (docs/channel.md), so a run
    /// resumed at an episode boundary draws what it would have drawn.
    fn seed_episode(&mut self, _seed: u64) {}
    /// Batch start: the rollout records what the update needs.
    fn begin_batch(&mut self);
    /// Every agent's sampled action for the environment's current step.
    fn act(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]);
    /// The outcome of the step just taken with `actions`: each agent's
    /// (mixed, normalised) training reward, and whether the episode ended.
    fn record(&mut self, actions: &[usize], rewards: &[f64], done: bool);
    /// The observation after a batch whose episode goes on: what the
    /// bootstrap value needs (sampled next actions, values in the update).
    fn bootstrap(&mut self, env: &dyn MultiAgentEnv);
    /// The A2C update of the recorded batch (`episode_over`: no bootstrap).
    fn update(&mut self, episode_over: bool) -> Result<(), TeamError>;

    /// Every agent's parameter layout (tensor names and shapes).
    fn layouts(&self) -> Vec<&ParamLayout>;
    /// Every agent's parameters, flat in its layout.
    fn params(&self) -> Vec<&[f32]>;
    /// Every agent's RMSprop moments.
    fn moments(&self) -> Vec<&[f32]>;
    /// What a checkpoint keeps of each agent besides parameters and moments.
    fn agent_states(&self) -> Vec<AgentCheckpoint>;
    /// Restore parameters, moments and [`Team::agent_states`].
    fn restore(&mut self, params: &[Vec<f32>], moments: &[Vec<f32>], states: Vec<AgentCheckpoint>);
    /// A greedy copy of the current policies.
    fn greedy(&self) -> Box<dyn Policy>;

    /// Communication counted since construction (or [`Team::reset_comm`]).
    fn comm(&self) -> TeamComm;
    /// Forget the communication counted so far (a resumed run adds the
    /// checkpoint's counts as its base).
    fn reset_comm(&mut self);
    /// The consensus round counter, for algorithms with parameter messages.
    fn consensus_round(&self) -> Option<u64> {
        None
    }
    /// Continue the rounds where a checkpoint left them (messages carry
    /// the round).
    fn set_consensus_round(&mut self, _round: u64) {}

    /// Set the learning rates (a schedule): `lr` for every parameter but
    /// those only the critic uses, which get `critic_lr`.
    fn set_learning_rates(&mut self, lr: f64, critic_lr: f64);

    /// Record what the next [`Team::update`] does (see [`super::trace`]).
    fn arm_trace(&mut self);
    /// The record of the last armed update, once.
    fn take_trace(&mut self) -> Option<super::trace::UpdateTrace>;
}

/// What a team has sent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TeamComm {
    /// Parameter messages (consensus algorithms only).
    pub params: Option<CommReport>,
    /// Per-step messages of every algorithm.
    pub steps: StepTraffic,
    /// What each V2V channel carried, lost and delayed (empty on the
    /// perfect channel, which is not simulated).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub channels: Vec<ChannelReport>,
}

/// A greedy joint policy: every agent takes its argmax action.
pub trait Policy: Send + Sync {
    /// Episode start.
    fn reset(&mut self);
    /// Before [`Policy::reset`]: the episode's seed, from which a policy
    /// whose messages travel over a lossy channel draws that episode's
    /// channel (so an evaluation does not depend on episode order).
    fn seed_episode(&mut self, _seed: u64) {}
    /// What the policy's V2V channels carried since it was made (empty on
    /// the perfect channel).
    fn channel_reports(&self) -> Vec<ChannelReport> {
        Vec::new()
    }
    /// Every agent's action for the environment's current step.
    fn choose(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]);
    /// Load new parameters of the same shapes (one slice per agent).
    fn set_params(&mut self, params: &[&[f32]]);
    /// Agent `i`'s action probabilities of the last [`Policy::choose`]
    /// (`None` where a policy does not expose them).
    fn probs(&self, _i: usize) -> Option<&[f32]> {
        None
    }
}

/// A policy whose actions are sampled from the wrapped greedy policy's
/// probabilities (the reference's ATSC evaluation), with its own RNG
/// seeded per episode. The wrapped policy's inner state (recurrent
/// state, fingerprints, messages) evolves as it does greedily, which is
/// also how it evolves in the reference's sampled evaluation: no
/// algorithm's state depends on the executed action (fingerprints are
/// probabilities, messages hidden states, and DIAL's own-action input is
/// `argmax p`, docs/model.md section 4), so only the chosen actions differ.
pub struct SampledPolicy {
    inner: Box<dyn Policy>,
    rng: rand_xoshiro::Xoshiro256PlusPlus,
}

impl SampledPolicy {
    /// Sample from `inner`'s probabilities.
    pub fn new(inner: Box<dyn Policy>) -> Self {
        use rand::SeedableRng;
        Self {
            inner,
            rng: rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0),
        }
    }

    /// The wrapped policy (for greedy episodes).
    pub fn inner_mut(&mut self) -> &mut dyn Policy {
        &mut *self.inner
    }

    /// Seed the sampling RNG (call with the episode seed before it).
    pub fn seed(&mut self, seed: u64) {
        use rand::SeedableRng;
        self.rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    }
}

impl Policy for SampledPolicy {
    fn reset(&mut self) {
        self.inner.reset();
    }
    fn seed_episode(&mut self, seed: u64) {
        self.inner.seed_episode(seed);
    }
    fn choose(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]) {
        use rand::RngExt;
        self.inner.choose(env, actions);
        for (i, a) in actions.iter_mut().enumerate() {
            if let Some(p) = self.inner.probs(i) {
                let u: f64 = self.rng.random();
                *a = crate::nn::categorical::sample(p, u);
            }
        }
    }
    fn set_params(&mut self, params: &[&[f32]]) {
        self.inner.set_params(params);
    }
    fn probs(&self, i: usize) -> Option<&[f32]> {
        self.inner.probs(i)
    }
}

/// Write the actions of `nbrs` (in neighbour order) into `out`.
pub fn neighbour_actions(nbrs: &[usize], actions: &[usize], out: &mut [usize]) {
    for (o, &j) in out.iter_mut().zip(nbrs) {
        *o = actions[j];
    }
}

/// Seed of agent `i`'s own RNG (network init, then action sampling) in a
/// run seeded with `run_seed`.
pub fn agent_seed(run_seed: u64, i: usize) -> u64 {
    run_seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0xD1B5_4A32_D192_ED03u64.wrapping_mul(i as u64 + 1))
}

/// Result of one greedy episode in test mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    /// Mean over steps of the global (summed over agents) reward.
    pub reward: f64,
    pub steps: usize,
    pub collided: bool,
}

/// Run one greedy test-mode episode from the environment's seeded initial
/// condition `seed`, calling `on_step` after every step (for metrics).
pub fn greedy_episode<E: MultiAgentEnv>(
    env: &mut E,
    policy: &mut dyn Policy,
    seed: u64,
    mut on_step: impl FnMut(&E),
) -> Result<EpisodeOutcome, EnvError> {
    env.set_train_mode(false);
    env.reset(seed)?;
    policy.seed_episode(seed);
    policy.reset();
    on_step(env);
    let n = env.n_agents();
    let mut actions = vec![0; n];
    let mut rewards = vec![0.0; n];
    let (mut total, mut steps) = (0.0, 0);
    loop {
        policy.choose(env, &mut actions);
        let done = env.step(&actions, &mut rewards)?;
        total += rewards.iter().sum::<f64>();
        steps += 1;
        on_step(env);
        if done {
            break;
        }
    }
    Ok(EpisodeOutcome {
        reward: total / steps as f64,
        steps,
        collided: env.collided(),
    })
}

/// What a team is built from (besides its environment): sizes, the
/// optimizer and update settings, the run seed, the consensus settings.
#[derive(Debug, Clone)]
pub struct TeamSpec {
    /// Fully connected and recurrent layer widths.
    pub n_fc: usize,
    pub n_lstm: usize,
    /// Rollout (batch) length.
    pub n_step: usize,
    pub opt: RmsPropConfig,
    pub update: UpdateConfig,
    /// The run seed (each agent's RNG is seeded from it, see [`agent_seed`]).
    pub seed: u64,
    pub consensus: ConsensusSpec,
    /// Learning rate of the parameters only the critic uses (`None`: the
    /// optimizer's).
    pub critic_lr: Option<f64>,
    pub reference: ReferenceBehaviour,
    /// The V2V channel the messages travel through (`None`: the perfect
    /// channel, which is not simulated and costs nothing).
    pub channel: Option<ChannelSpec>,
}

/// Settings of the parameter-consensus algorithms.
#[derive(Debug, Clone)]
pub struct ConsensusSpec {
    /// MACACC's step size eps_c.
    pub eps_c: f64,
    /// QMACACC(n)'s quantizer (`None`: full-precision messages).
    pub quantizer: Option<Quantizer>,
    /// Fixed quantizer ranges per tensor of the block (the reference's).
    pub ranges: Option<[f32; 4]>,
    /// Packing of quantized payloads on the wire.
    pub coding: Coding,
    /// Who sends to whom, with the link weights w_ij.
    pub graph: CommGraph,
}

/// The reference code's behaviour where it departs from the paper (each
/// off by default; `docs/model.md`, "Departures").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReferenceBehaviour {
    /// One gradient-norm clip over every agent's gradient.
    pub global_clip: bool,
    /// ConseNet's mean computed agent after agent, in place.
    pub sequential_consensus: bool,
    /// Rollout values from a second recurrent step (shared trunks) and the
    /// bootstrap's recurrent steps kept.
    pub rollout_value: bool,
}
