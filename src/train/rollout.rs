//! One training episode (docs/model.md section 5) of any team in any environment:
//! rollouts of `n_step` steps, each followed by the team's update.

use anyhow::{Context, Result};

use crate::algo::team::Team;
use crate::env::MultiAgentEnv;
use crate::env::reward::SpatialReward;
use crate::train::trace::{TraceState, TracedUpdate};

/// What one training episode produced.
#[derive(Debug, Clone, Copy)]
pub struct TrainedEpisode {
    pub seed: u64,
    pub steps: u64,
    /// Mean per-step global (training-mode) reward.
    pub mean_reward: f64,
    pub collided: bool,
}

/// Where a training episode stands in the run.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeAt {
    /// The environment's initial condition.
    pub seed: u64,
    /// Training steps and episodes done before it.
    pub step0: u64,
    pub episode: u64,
}

/// The rollout's buffers (sized once, reused every episode), and what is
/// left to trace.
#[derive(Debug, Clone)]
pub struct Rollout {
    actions: Vec<usize>,
    rewards: Vec<f64>,
    mixed: Vec<f64>,
    pub trace: TraceState,
}

impl Rollout {
    /// Buffers for `n` agents.
    pub fn new(n: usize) -> Self {
        Rollout {
            actions: vec![0; n],
            rewards: vec![0.0; n],
            mixed: vec![0.0; n],
            trace: TraceState::default(),
        }
    }

    /// One training episode from the environment's initial condition
    /// `seed`; `step0` is the global step count before it (for messages).
    /// The data flow of a step: the team acts on the current observation,
    /// the environment steps, the reward vector is mixed into each agent's
    /// training reward (docs/model.md section 3) and recorded; after each batch the
    /// team bootstraps from the next observation (unless the episode
    /// ended) and updates.
    pub fn train_episode(
        &mut self,
        env: &mut dyn MultiAgentEnv,
        team: &mut dyn Team,
        mixer: &SpatialReward,
        n_step: usize,
        at: EpisodeAt,
    ) -> Result<TrainedEpisode> {
        let EpisodeAt {
            seed,
            step0,
            episode,
        } = at;
        let trace = &mut self.trace;
        env.set_train_mode(true);
        env.reset(seed)
            .with_context(|| format!("cannot start the training episode of seed {seed}"))?;
        team.seed_episode(seed);
        team.begin_episode();
        let (mut total, mut steps) = (0.0, 0u64);
        let mut first_batch = true;
        loop {
            // Traced batches: the team records from the batch's first step.
            let traced = trace.left > 0;
            let mut env_rewards = Vec::new();
            if traced {
                team.arm_trace();
            }
            team.begin_batch();
            let mut done = false;
            for _ in 0..n_step {
                team.act(env, &mut self.actions);
                done = env.step(&self.actions, &mut self.rewards)?;
                if traced {
                    env_rewards.extend_from_slice(&self.rewards);
                }
                total += self.rewards.iter().sum::<f64>();
                steps += 1;
                mixer.apply(&self.rewards, &mut self.mixed);
                team.record(&self.actions, &self.mixed, done);
                if done {
                    break;
                }
            }
            if !done {
                team.bootstrap(env);
            }
            team.update(done)
                .with_context(|| format!("training stopped at step {}", step0 + steps))?;
            if traced {
                if let Some(t) = team.take_trace() {
                    trace.done.push(TracedUpdate {
                        index: trace.next,
                        step: step0 + steps,
                        episode,
                        batch_starts_episode: first_batch,
                        episode_over: done,
                        env_rewards,
                        trace: t,
                    });
                }
                trace.left -= 1;
            }
            trace.next += 1;
            first_batch = false;
            if done {
                break;
            }
        }
        Ok(TrainedEpisode {
            seed,
            steps,
            mean_reward: total / steps as f64,
            collided: env.collided(),
        })
    }
}
