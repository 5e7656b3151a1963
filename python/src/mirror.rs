//! [`ObsMirror`]: an environment that only holds observations, what a
//! trained team reads when the caller's environment lives in Python. Its own
//! module so that the run loader ([`crate::api`]) and the Python policy
//! ([`crate::policy`]) both use it without importing each other.
//!
//! It holds each agent's own observation (the first 5 values of its input
//! on the platoon, the first 12 on the traffic grid, whatever `inputs=` the
//! env uses) and the environment's graph.

use macacc::env::{EnvError, MultiAgentEnv};

/// An environment that only holds observations: what a greedy team reads.
pub struct ObsMirror {
    n_actions: Vec<usize>,
    obs_dims: Vec<usize>,
    /// Offset of agent i's observation in `obs`.
    offsets: Vec<usize>,
    neighbors: Vec<Vec<usize>>,
    episode_steps: usize,
    obs: Vec<f64>,
}

impl ObsMirror {
    /// A mirror of `env`'s agents and graph (observations zero).
    pub fn of<E: MultiAgentEnv + ?Sized>(env: &E) -> Self {
        let n = env.n_agents();
        let obs_dims: Vec<usize> = (0..n).map(|i| env.obs_dim(i)).collect();
        let offsets = obs_dims
            .iter()
            .scan(0, |at, &d| {
                let o = *at;
                *at += d;
                Some(o)
            })
            .collect();
        ObsMirror {
            n_actions: (0..n).map(|i| env.n_actions(i)).collect(),
            obs: vec![0.0; obs_dims.iter().sum()],
            obs_dims,
            offsets,
            neighbors: (0..n).map(|i| env.neighbors(i).to_vec()).collect(),
            episode_steps: env.episode_steps(),
        }
    }

    /// Agent `i`'s observation slot.
    pub fn obs_mut(&mut self, i: usize) -> &mut [f64] {
        let at = self.offsets[i];
        &mut self.obs[at..at + self.obs_dims[i]]
    }
}

impl MultiAgentEnv for ObsMirror {
    fn n_agents(&self) -> usize {
        self.obs_dims.len()
    }
    fn n_actions(&self, i: usize) -> usize {
        self.n_actions[i]
    }
    fn obs_dim(&self, i: usize) -> usize {
        self.obs_dims[i]
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        &self.neighbors[i]
    }
    /// Graph distances shape training rewards only; a greedy team never
    /// asks (this is the chain's, not the environment's).
    fn distance(&self, i: usize, j: usize) -> usize {
        i.abs_diff(j)
    }
    fn episode_steps(&self) -> usize {
        self.episode_steps
    }
    fn t(&self) -> usize {
        0
    }
    fn reset(&mut self, _: u64) -> Result<(), EnvError> {
        Ok(())
    }
    fn set_train_mode(&mut self, _: bool) {}
    /// A mirror is never stepped: the caller's environment is.
    fn step(&mut self, _: &[usize], _: &mut [f64]) -> Result<bool, EnvError> {
        Err(EnvError::EpisodeOver)
    }
    fn observe(&self, i: usize, out: &mut [f64]) {
        let at = self.offsets[i];
        out.copy_from_slice(&self.obs[at..at + self.obs_dims[i]]);
    }
}
