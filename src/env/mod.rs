//! Multi-agent environments.
//!
//! [`MultiAgentEnv`] is the only thing the trainer knows about an
//! environment, so a second one (SUMO traffic signals, docs/model.md section 9) plugs
//! in without touching the algorithms. [`cacc`] is the platoon of docs/model.md
//! section 1; [`reward`] the spatially discounted training reward (docs/model.md
//! section 3) over any environment's graph distances.

pub mod atsc;
pub mod cacc;
pub mod reward;

use thiserror::Error;

/// Errors an environment reports to its caller.
#[derive(Debug, Error)]
pub enum EnvError {
    #[error("expected {expected} actions (one per agent), got {got}")]
    ActionCount { expected: usize, got: usize },
    #[error("action {action} of agent {agent} is out of range: allowed 0..={max}")]
    ActionRange {
        agent: usize,
        action: usize,
        max: usize,
    },
    #[error("the episode has ended; reset the environment before stepping")]
    EpisodeOver,
    /// The simulator behind the environment failed (e.g. SUMO exited or
    /// its TraCI link broke); the message says what and how to fix it.
    #[error("{0}")]
    Simulator(Box<dyn std::error::Error + Send + Sync>),
}

/// A cooperative multi-agent environment with one discrete action per agent
/// and a reward vector (one entry per agent).
pub trait MultiAgentEnv {
    /// Number of agents.
    fn n_agents(&self) -> usize;
    /// Number of discrete actions of agent `i` (agents may differ).
    fn n_actions(&self, i: usize) -> usize;
    /// Length of agent `i`'s own observation (agents may differ).
    fn obs_dim(&self, i: usize) -> usize;
    /// Agent `i`'s neighbours, in increasing index order.
    fn neighbors(&self, i: usize) -> &[usize];
    /// Graph distance between agents `i` and `j` (0 for `i == j`).
    fn distance(&self, i: usize, j: usize) -> usize;
    /// Maximum episode length in steps.
    fn episode_steps(&self) -> usize;
    /// Steps taken in the current episode.
    fn t(&self) -> usize;
    /// Start a new episode whose initial condition is drawn from an RNG
    /// seeded with `seed` (the same seed gives the same episode).
    fn reset(&mut self, seed: u64) -> Result<(), EnvError>;
    /// Training mode (with shaping terms) or test mode (the reported reward).
    fn set_train_mode(&mut self, train: bool);
    /// Apply one joint action; writes one reward per agent into `rewards`
    /// and returns whether the episode has ended.
    fn step(&mut self, actions: &[usize], rewards: &mut [f64]) -> Result<bool, EnvError>;
    /// Agent `i`'s own observation at the current step, into `out`
    /// (`out.len() == obs_dim(i)`).
    fn observe(&self, i: usize, out: &mut [f64]);
    /// Whether the episode has failed (a collision); false where the
    /// environment has no such notion.
    fn collided(&self) -> bool {
        false
    }
}

/// A boxed environment is an environment (trainers hold `Box<dyn
/// MultiAgentEnv + Send>`).
impl<E: MultiAgentEnv + ?Sized> MultiAgentEnv for Box<E> {
    fn n_agents(&self) -> usize {
        (**self).n_agents()
    }
    fn n_actions(&self, i: usize) -> usize {
        (**self).n_actions(i)
    }
    fn obs_dim(&self, i: usize) -> usize {
        (**self).obs_dim(i)
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        (**self).neighbors(i)
    }
    fn distance(&self, i: usize, j: usize) -> usize {
        (**self).distance(i, j)
    }
    fn episode_steps(&self) -> usize {
        (**self).episode_steps()
    }
    fn t(&self) -> usize {
        (**self).t()
    }
    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        (**self).reset(seed)
    }
    fn set_train_mode(&mut self, train: bool) {
        (**self).set_train_mode(train)
    }
    fn step(&mut self, actions: &[usize], rewards: &mut [f64]) -> Result<bool, EnvError> {
        (**self).step(actions, rewards)
    }
    fn observe(&self, i: usize, out: &mut [f64]) {
        (**self).observe(i, out)
    }
    fn collided(&self) -> bool {
        (**self).collided()
    }
}

/// Check a joint action against the environment's action space.
pub fn check_actions<E: MultiAgentEnv + ?Sized>(
    env: &E,
    actions: &[usize],
) -> Result<(), EnvError> {
    if actions.len() != env.n_agents() {
        return Err(EnvError::ActionCount {
            expected: env.n_agents(),
            got: actions.len(),
        });
    }
    match actions
        .iter()
        .enumerate()
        .find(|&(i, &a)| a >= env.n_actions(i))
    {
        Some((agent, &action)) => Err(EnvError::ActionRange {
            agent,
            action,
            max: env.n_actions(agent).saturating_sub(1),
        }),
        None => Ok(()),
    }
}
