//! [`TrainingEnv`]: the traffic grid as training uses it: SUMO is closed
//! at the end of every episode (not left running until the next reset),
//! and the time spent in the environment is counted, so that `macacc bench
//! --env atsc` can give the learner's share of an episode.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use super::AtscEnv;
use crate::env::{EnvError, MultiAgentEnv};

/// An [`AtscEnv`] that ends its SUMO when an episode ends and counts the
/// nanoseconds spent in `reset` and `step` (SUMO and TraCI).
pub struct TrainingEnv {
    env: AtscEnv,
    nanos: Arc<AtomicU64>,
    /// The joint actions of the current episode, when asked for
    /// ([`TrainingEnv::action_log`]).
    log: Option<Arc<Mutex<Vec<Vec<usize>>>>>,
}

impl TrainingEnv {
    /// Wrap `env`.
    pub fn new(env: AtscEnv) -> Self {
        Self {
            env,
            nanos: Arc::new(AtomicU64::new(0)),
            log: None,
        }
    }

    /// Record every joint action of the current episode (cleared at each
    /// reset) into the returned log, readable while a trainer owns the
    /// environment: what [`super::replay_programs`] turns into plain
    /// SUMO's signal programs.
    pub fn action_log(&mut self) -> Arc<Mutex<Vec<Vec<usize>>>> {
        Arc::clone(self.log.get_or_insert_with(Default::default))
    }

    /// The counter of nanoseconds spent in the environment (shared, so it
    /// can be read while a trainer owns the environment).
    pub fn env_nanos(&self) -> Arc<AtomicU64> {
        Arc::clone(&self.nanos)
    }

    fn count(&self, since: Instant) {
        let ns = u64::try_from(since.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.nanos.fetch_add(ns, Ordering::Relaxed);
    }
}

impl MultiAgentEnv for TrainingEnv {
    fn n_agents(&self) -> usize {
        self.env.n_agents()
    }
    fn n_actions(&self, i: usize) -> usize {
        self.env.n_actions(i)
    }
    fn obs_dim(&self, i: usize) -> usize {
        self.env.obs_dim(i)
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        self.env.neighbors(i)
    }
    fn distance(&self, i: usize, j: usize) -> usize {
        self.env.distance(i, j)
    }
    fn episode_steps(&self) -> usize {
        self.env.episode_steps()
    }
    fn t(&self) -> usize {
        self.env.t()
    }
    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let start = Instant::now();
        let r = self.env.reset(seed);
        self.count(start);
        if let Some(log) = &self.log {
            log.lock().unwrap_or_else(|e| e.into_inner()).clear();
        }
        r
    }
    fn set_train_mode(&mut self, train: bool) {
        self.env.set_train_mode(train)
    }
    fn step(&mut self, actions: &[usize], rewards: &mut [f64]) -> Result<bool, EnvError> {
        let start = Instant::now();
        let done = self.env.step(actions, rewards)?;
        if let Some(log) = &self.log {
            log.lock()
                .unwrap_or_else(|e| e.into_inner())
                .push(actions.to_vec());
        }
        if done {
            // The observation after the last step stays readable.
            self.env.finish_episode()?;
        }
        self.count(start);
        Ok(done)
    }
    fn observe(&self, i: usize, out: &mut [f64]) {
        self.env.observe(i, out)
    }
}
