//! Training (docs/model.md sections 5 and 7) of any algorithm's team in any
//! environment: [`rollout`] runs training episodes, [`tester`] the greedy
//! test episode after each one (the paper's training curve) beside
//! training, [`curve`] is `train.csv`, [`checkpoint`] the resumable state,
//! [`rundir`] the run directory a `macacc train` writes.

pub mod checkpoint;
pub mod curve;
pub mod request;
pub mod rollout;
pub mod rundir;
mod tester;
pub mod trace;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use crate::algo::a2c::{A2cCoefs, UpdateConfig};
use crate::algo::build_team;
use crate::algo::team::{ChannelSpec, ConsensusSpec, Policy, ReferenceBehaviour, Team, TeamSpec};
use crate::comm::channel::ChannelReport;
use crate::comm::{CommGraph, CommReport, CommStats, QuantRule, Quantizer, RangeMode, StepTraffic};
use crate::config::{Config, GraphKind, LrDecay, Reference};
use crate::env::MultiAgentEnv;
use crate::env::reward::SpatialReward;
use crate::nn::RmsPropConfig;
use crate::tensorfile::TensorFile;
pub use curve::{EpisodeRow, curve_csv};
use rollout::{Rollout, TrainedEpisode};
pub use rundir::{
    CHECKPOINT_FILE, COMM_FILE, CONFIG_FILE, CURVE_FILE, EVENTS_FILE, MODEL_FILE, Observer,
    RunOptions, Stopped, atsc_cache_dir, new_trainer, train_cacc, train_run,
};
use tester::{TestPool, Tester};

/// Environment seed of training episode `k`: it increments every episode,
/// as the reference's does, but lives above 2^63, so it can never coincide
/// with an evaluation seed (those are below 2^63, e.g. 2000, 2010, ...).
/// (The platoon's scheme; [`Config::training_seed`] gives each
/// environment's.)
pub fn training_seed(run_seed: u64, k: u64) -> u64 {
    crate::config::platoon_training_seed(run_seed, k)
}

/// The team settings of a (validated, resolved) configuration in `env`.
pub fn team_spec(cfg: &Config, env: &dyn MultiAgentEnv) -> Result<TeamSpec> {
    let t = &cfg.train;
    let c = &cfg.consensus;
    let n = env.n_agents();
    let w = c.weight as f32;
    let graph = match cfg.graph() {
        GraphKind::Chain => CommGraph::of_neighbours(n, w, |i| {
            [i.checked_sub(1), (i + 1 < n).then_some(i + 1)]
                .into_iter()
                .flatten()
                .collect()
        }),
        GraphKind::Ring => CommGraph::ring(n, w),
        GraphKind::Complete => CommGraph::complete(n, w),
        GraphKind::Neighbours => CommGraph::of_neighbours(n, w, |i| env.neighbors(i).to_vec()),
    }?;
    let sw = cfg.reference;
    let quantizer = match c.quantize {
        0 => None,
        levels => {
            let range = match c.fixed_range {
                Some(r) => RangeMode::Fixed(r as f32),
                None => RangeMode::InfNorm,
            };
            let rule = if sw.quantizer {
                QuantRule::Reference
            } else {
                QuantRule::Paper
            };
            Some(Quantizer::with_range(levels, range)?.with_rule(rule))
        }
    };
    // The reference quantizer's hand-set ranges unless others are given.
    let ranges = match (c.ranges, sw.quantizer) {
        (Some(rs), _) => Some(rs),
        (None, true) => Some(crate::config::REFERENCE_RANGES),
        (None, false) => None,
    }
    .map(|rs| rs.map(|r| r as f32));
    let eps_c = c.eps_c.or(Reference::of_config(cfg).eps_c).unwrap_or(0.0);
    Ok(TeamSpec {
        n_fc: t.n_fc,
        n_lstm: t.n_lstm,
        n_step: cfg.n_step(),
        opt: RmsPropConfig {
            lr: t.lr,
            alpha: t.rmsprop_alpha,
            eps: t.rmsprop_eps,
        },
        update: UpdateConfig {
            gamma: t.gamma as f32,
            coefs: A2cCoefs {
                entropy: cfg.entropy_coef(),
                value: t.value_coef,
            },
            max_grad_norm: t.max_grad_norm as f32,
        },
        seed: t.seed,
        consensus: ConsensusSpec {
            eps_c,
            quantizer,
            ranges,
            coding: c.coding,
            graph,
        },
        critic_lr: t.critic_lr,
        reference: ReferenceBehaviour {
            global_clip: sw.global_clip,
            sequential_consensus: sw.sequential_consensus,
            rollout_value: sw.rollout_value,
        },
        channel: channel_spec(cfg)?,
    })
}

/// The most ticks a message may stay in flight (delay + jitter + queue):
/// each sender keeps its messages that long for late arrivals.
pub const MAX_FLIGHT_STEPS: u64 = 10_000;
pub const MAX_FLIGHT_ROUNDS: u64 = 64;

/// The V2V channel of a configuration (`None`: the default, perfect
/// channel, which is not simulated).
pub fn channel_spec(cfg: &Config) -> Result<Option<ChannelSpec>> {
    let ch = &cfg.channel;
    if ch.is_default() {
        return Ok(None);
    }
    ch.validate()?;
    let queue = match ch.medium {
        crate::comm::channel::Medium::Queue => u64::from(ch.queue_ticks),
        _ => 0,
    };
    let steps = u64::from(ch.delay_steps) + u64::from(ch.jitter_steps) + queue;
    let rounds = u64::from(ch.delay_rounds) + u64::from(ch.jitter_rounds) + queue;
    if steps > MAX_FLIGHT_STEPS {
        bail!(
            "channel.delay_steps + jitter_steps (+ queue_ticks with medium = \"queue\") = {steps}: allowed at most {MAX_FLIGHT_STEPS} control steps (each vehicle keeps its messages that long)"
        );
    }
    if rounds > MAX_FLIGHT_ROUNDS {
        bail!(
            "channel.delay_rounds + jitter_rounds (+ queue_ticks with medium = \"queue\") = {rounds}: allowed at most {MAX_FLIGHT_ROUNDS} consensus rounds (each vehicle keeps its parameter messages that long)"
        );
    }
    let step_seconds = cfg.control_period();
    Ok(Some(ChannelSpec {
        cfg: ch.clone(),
        step_seconds,
        round_seconds: step_seconds * cfg.n_step() as f64,
    }))
}

/// A freshly initialised team of `cfg`'s algorithm for `env`.
pub fn new_team(cfg: &Config, env: &dyn MultiAgentEnv) -> Result<Box<dyn Team>> {
    let spec = team_spec(cfg, env)?;
    build_team(cfg.train.algorithm, env, &spec).map_err(anyhow::Error::msg)
}

/// `comm.json`: the parameter messages of the consensus algorithms (empty
/// for the others) and every algorithm's per-step messages.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CommFile {
    #[serde(flatten)]
    pub params: CommReport,
    pub step_messages: StepTraffic,
    /// All bytes sent (parameter and step messages) per agent per training
    /// environment step.
    pub total_bytes_per_agent_per_step: f64,
    /// Per V2V channel (one per message flow: states, step messages,
    /// gradients, consensus): per link packets sent, lost and late, bytes
    /// and airtime, message ages (docs/channel.md). Absent on the perfect
    /// channel.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub channels: Vec<ChannelReport>,
}

/// The trainer of every algorithm: the training environment and team, the
/// greedy tests queued behind them, the curve and the communication
/// accounting.
pub struct Trainer {
    cfg: Config,
    env: Box<dyn MultiAgentEnv + Send>,
    team: Box<dyn Team>,
    mixer: SpatialReward,
    rollout: Rollout,
    /// `None`: no test episodes; the curve is the training episodes'.
    tests: Option<TestPool>,
    /// Finished test rows waiting for an earlier episode's row.
    early: Vec<EpisodeRow>,
    step: u64,
    episode: u64,
    rows: Vec<EpisodeRow>,
    /// Communication counted before the checkpoint this run resumed from.
    comm_base: Option<CommReport>,
    step_base: Option<StepTraffic>,
    channel_base: Vec<ChannelReport>,
}

impl Trainer {
    /// A fresh run in `env` with the greedy test episode after every
    /// training episode (docs/model.md section 7), run on copies of `env`. `cfg`
    /// must be validated and [`Config::resolved`].
    pub fn new<E: MultiAgentEnv + Clone + Send + 'static>(cfg: Config, env: E) -> Result<Self> {
        let testers = rayon::current_num_threads().max(1);
        let mut t = Self::without_tests(cfg, Box::new(env.clone()))?;
        let pool = (0..testers)
            .map(|_| Tester::new(Box::new(env.clone()), t.team.greedy()))
            .collect();
        t.tests = Some(TestPool::new(pool));
        Ok(t)
    }

    /// A fresh run without test episodes: the curve is the training
    /// episodes' own reward (the reference's ATSC curve, docs/model.md section 9).
    pub fn without_tests(cfg: Config, env: Box<dyn MultiAgentEnv + Send>) -> Result<Self> {
        let t = &cfg.train;
        let r = Reference::of_config(&cfg);
        let mixer = SpatialReward::new(
            &*env,
            t.coop_gamma.unwrap_or(r.coop_gamma),
            t.reward_norm.unwrap_or(r.reward_norm),
        );
        let team = new_team(&cfg, &*env)?;
        let mut rollout = Rollout::new(env.n_agents());
        rollout.trace = trace::TraceState::first(cfg.train.trace_updates);
        Ok(Trainer {
            rollout,
            env,
            team,
            mixer,
            tests: None,
            early: Vec::new(),
            step: 0,
            episode: 0,
            rows: Vec::new(),
            comm_base: None,
            step_base: None,
            channel_base: Vec::new(),
            cfg,
        })
    }

    /// The parameter-message accounting so far (consensus algorithms only).
    pub fn comm_report(&self) -> Option<CommReport> {
        let now = self.team.comm().params?;
        Some(match &self.comm_base {
            Some(base) => base.merged(&now),
            None => now,
        })
    }

    /// The per-step message accounting so far.
    pub fn step_traffic(&self) -> StepTraffic {
        let now = self.team.comm().steps;
        match &self.step_base {
            Some(base) => base.merged(&now, self.team.n_agents()),
            None => now,
        }
    }

    /// What every V2V channel counted so far (empty on the perfect one).
    pub fn channel_reports(&self) -> Vec<ChannelReport> {
        let now = self.team.comm().channels;
        if self.channel_base.len() != now.len() {
            return now;
        }
        self.channel_base
            .iter()
            .zip(&now)
            .map(|(b, n)| b.merged(n))
            .collect()
    }

    /// Everything `comm.json` reports.
    pub fn comm_file(&self) -> CommFile {
        let params = self
            .comm_report()
            .unwrap_or_else(|| CommStats::new().report());
        let step_messages = self.step_traffic();
        let d = (self.team.n_agents() as u64 * step_messages.env_steps) as f64;
        let bytes = params.total_bytes + step_messages.forward_bytes + step_messages.gradient_bytes;
        CommFile {
            total_bytes_per_agent_per_step: if d > 0.0 { bytes as f64 / d } else { 0.0 },
            params,
            step_messages,
            channels: self.channel_reports(),
        }
    }

    /// Training steps done.
    pub fn step(&self) -> u64 {
        self.step
    }
    /// Episodes done.
    pub fn episode(&self) -> u64 {
        self.episode
    }
    /// The training curve so far.
    pub fn rows(&self) -> &[EpisodeRow] {
        &self.rows
    }
    /// The run's configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }
    /// The team.
    pub fn team(&self) -> &dyn Team {
        &*self.team
    }
    /// Whether the configured number of steps is done.
    pub fn finished(&self) -> bool {
        self.step >= self.cfg.train.steps
    }

    /// Train one episode, queue its greedy test, and return the curve rows
    /// completed since the last call, in episode order (tests run on
    /// whichever thread is free; see `train/tester.rs`).
    pub fn advance(&mut self) -> Result<Vec<EpisodeRow>> {
        if self.cfg.train.lr_decay == LrDecay::Linear {
            // The reference's linear schedule, updated every episode.
            let t = &self.cfg.train;
            let left = 1.0 - self.step as f64 / t.steps as f64;
            let floor = t.lr_min.unwrap_or(0.0);
            let lr = (t.lr * left).max(floor);
            let clr = (t.critic_lr.unwrap_or(t.lr) * left).max(floor);
            self.team.set_learning_rates(lr, clr);
        }
        let seed = self.cfg.training_seed(self.episode);
        let step0 = self.step;
        let n_step = self.cfg.n_step();
        let episode = self.episode;
        let (env, team, mixer, rollout) = (
            &mut *self.env,
            &mut *self.team,
            &self.mixer,
            &mut self.rollout,
        );
        let at = rollout::EpisodeAt {
            seed,
            step0,
            episode,
        };
        // On a pool thread, so that the rollout's parallel loops start
        // from a worker rather than from outside the pool.
        let trained: TrainedEpisode =
            rayon::scope(|_| rollout.train_episode(env, team, mixer, n_step, at))?;
        self.step += trained.steps;
        self.episode += 1;
        let done = match &self.tests {
            Some(pool) => pool.submit(trained, self.step, self.episode, &self.team.params())?,
            None => vec![EpisodeRow {
                step: self.step,
                episode: self.episode,
                seed,
                reward: trained.mean_reward,
                test_collided: trained.collided,
                train_reward: trained.mean_reward,
                train_collided: trained.collided,
            }],
        };
        Ok(self.collect(done))
    }

    /// Append finished rows to the curve in episode order; returns those
    /// appended.
    fn collect(&mut self, done: Vec<EpisodeRow>) -> Vec<EpisodeRow> {
        self.early.extend(done);
        self.early.sort_by_key(|r| r.episode);
        let mut out = Vec::new();
        while let Some(r) = self.early.first()
            && r.episode == (self.rows.len() + out.len()) as u64 + 1
        {
            out.push(self.early.remove(0));
        }
        self.rows.extend_from_slice(&out);
        out
    }

    /// Run the queued greedy tests and return their rows (episode order).
    pub fn flush(&mut self) -> Result<Vec<EpisodeRow>> {
        let done = match &self.tests {
            Some(pool) => pool.finish()?,
            None => Vec::new(),
        };
        let out = self.collect(done);
        debug_assert!(self.early.is_empty());
        Ok(out)
    }

    /// One training episode and its test episode, in order.
    pub fn run_episode(&mut self) -> Result<EpisodeRow> {
        self.flush()?;
        self.advance()?;
        self.flush()?.pop().context("no episode was trained")
    }

    /// The traced updates not yet written, and every agent's neighbours
    /// (for their headers).
    pub fn take_traces(&mut self) -> (Vec<trace::TracedUpdate>, Vec<Vec<usize>>) {
        let n = self.env.n_agents();
        let nbrs = (0..n).map(|i| self.env.neighbors(i).to_vec()).collect();
        (std::mem::take(&mut self.rollout.trace.done), nbrs)
    }

    /// Stop tracing (a resumed run: its update count is not known).
    pub fn stop_tracing(&mut self) {
        self.rollout.trace = trace::TraceState::default();
    }

    /// Every agent's parameters.
    pub fn params(&self) -> Vec<&[f32]> {
        self.team.params()
    }

    /// A greedy copy of the current policies (for evaluation).
    pub fn greedy(&self) -> Box<dyn Policy> {
        self.team.greedy()
    }

    /// The complete training state as a checkpoint file (the pending test
    /// runs first, so the curve is complete).
    pub fn checkpoint(&mut self) -> Result<TensorFile> {
        self.flush()?;
        let progress = checkpoint::Progress {
            algorithm: self.cfg.train.algorithm.name().into(),
            step: self.step,
            episode: self.episode,
            config_toml: self.cfg.to_toml(),
            rows: self.rows.clone(),
            comm: crate::algo::team::TeamComm {
                params: self.comm_report(),
                steps: self.step_traffic(),
                channels: self.channel_reports(),
            },
            round: self.team.consensus_round(),
        };
        checkpoint::write(&*self.team, &progress)
    }

    /// Continue from a checkpoint written by [`Trainer::checkpoint`] of a
    /// run with the same configuration (apart from `train.steps`).
    pub fn restore(&mut self, f: &TensorFile) -> Result<()> {
        let r = checkpoint::restore(f, self.cfg.train.algorithm.name(), &mut *self.team)?;
        if self.team.consensus_round().is_some() && r.comm_params.is_none() {
            bail!("the checkpoint lacks the consensus accounting");
        }
        self.step = r.step;
        self.episode = r.episode;
        self.rows = r.rows;
        self.early.clear();
        self.comm_base = r.comm_params;
        self.step_base = r.comm_steps;
        self.channel_base = r.comm_channels;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
