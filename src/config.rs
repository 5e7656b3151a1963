//! The configuration: one TOML file holding every environment and training
//! hyperparameter of docs/model.md sections 1-5, with docs/model.md's values as defaults.
//!
//! Unknown keys and wrong types are rejected by the parser (the message names
//! the key); [`Config::validate`] rejects out-of-range values, naming the key
//! and the allowed range.

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

use crate::algo::{Algorithm, RewardFamily};
use crate::check::{RangeError, at_least_one, non_negative, positive, range_err, unit_interval};
use crate::comm::channel::ChannelConfig;
use crate::env::atsc::AtscConfig;
use crate::env::cacc::{CaccConfig, Scenario};

/// Which environment a run trains in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Environment {
    /// The platoon (docs/model.md sections 1-8).
    #[default]
    Cacc,
    /// The 5x5 traffic-signal grid in SUMO (docs/model.md section 9).
    Atsc,
}

impl std::fmt::Display for Environment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Environment::Cacc => "cacc",
            Environment::Atsc => "atsc",
        })
    }
}

/// A configuration error: which key, what was wrong, what is allowed.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    /// `message` is the parser's own text, line breaks kept: it points at
    /// the offending line and column with a caret.
    #[error("invalid config {origin}:\n{message}")]
    Parse { origin: String, message: String },
    #[error(transparent)]
    Range(#[from] RangeError),
    #[error(
        "the run would need about {} MB of memory and {} MB are available: reduce env.vehicles, train.n_fc, train.n_lstm or env.n_step (or train it on a machine with more memory)",
        need / 1_000_000,
        have / 1_000_000
    )]
    Memory { need: u64, have: u64 },
}

/// The memory this machine has available now (`MemAvailable`), if known.
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The environment of the run (absent in files of earlier versions:
    /// the platoon).
    pub environment: Environment,
    /// The platoon (docs/model.md section 1); the TOML table keeps its historical
    /// name `[env]`, so run directories of earlier versions still load.
    pub env: CaccConfig,
    pub train: TrainConfig,
    pub consensus: ConsensusConfig,
    /// The traffic-signal grid (docs/model.md section 9); written only for
    /// `environment = "atsc"`, so platoon files keep their form.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub atsc: Option<AtscConfig>,
    /// Switches that make the learner behave as the reference code does
    /// where it departs from the paper (`docs/model.md`, "Departures");
    /// written only when one is on.
    #[serde(skip_serializing_if = "ReferenceSwitches::all_off")]
    pub reference: ReferenceSwitches,
    /// The V2V channel the messages travel through (docs/channel.md);
    /// the default, perfect, is not written, so files keep their form.
    #[serde(skip_serializing_if = "ChannelConfig::is_default")]
    pub channel: ChannelConfig,
}

/// The reference code's behaviour where it departs from the paper, each off
/// by default (the paper's behaviour).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceSwitches {
    /// One gradient-norm clip over every agent's gradient (the reference's
    /// `clip_grad_norm_` over all parameters) instead of one per agent.
    pub global_clip: bool,
    /// ConseNet's neighbourhood mean computed agent after agent in place,
    /// so later agents read their predecessors' new blocks (MACACC's
    /// active reference path is simultaneous: no change there).
    pub sequential_consensus: bool,
    /// The reference's rollout: a shared trunk's value from a second
    /// recurrent step on the same observation, and the bootstrap's steps
    /// kept, so the recurrent state steps twice on each batch's last
    /// observation (the update re-runs the batch from the single-stepped
    /// state).
    pub rollout_value: bool,
    /// The reference's quantizer: the upper level drawn with the
    /// complement of eq. 10's probability, with fixed per-tensor ranges
    /// (`consensus.ranges`, default the reference's catchup values).
    pub quantizer: bool,
}

impl ReferenceSwitches {
    /// Every switch on.
    pub const ALL: ReferenceSwitches = ReferenceSwitches {
        global_clip: true,
        sequential_consensus: true,
        rollout_value: true,
        quantizer: true,
    };

    /// Whether every switch is off (the paper's behaviour).
    pub fn all_off(&self) -> bool {
        *self == Self::default()
    }
}

/// The reference code's fixed quantizer ranges of the critic's recurrent
/// layer (weight_ih, weight_hh, bias_ih, bias_hh), its catchup values.
pub const REFERENCE_RANGES: [f64; 4] = [0.5, 0.42, 0.3, 0.3];

/// How the learning rate changes over training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrDecay {
    /// `train.lr` throughout (the paper's).
    #[default]
    Constant,
    /// The reference's linear option: `max(lr_min, lr * (1 - steps / train.steps))`.
    Linear,
}

/// The communication graph of the consensus algorithms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GraphKind {
    /// The platoon chain: i talks to i-1 and i+1 (the paper's).
    Chain,
    /// The chain closed into a ring.
    Ring,
    /// Everyone talks to everyone.
    Complete,
    /// The environment's own neighbour graph (the chain, on the platoon).
    Neighbours,
}

/// Critic consensus of MACACC / QMACACC(n) and ConseNet (docs/model.md section 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsensusConfig {
    /// Consensus step size eps_c of MACACC; absent = the paper's (1e-3 on
    /// catchup, 1e-4 on slowdown), which [`Config::resolved`] records.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    /// QMACACC(n): quantizer levels n; 0 sends full-precision f32.
    pub quantize: u32,
    /// A fixed quantizer range r (absent: each tensor's infinity norm).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fixed_range: Option<f64>,
    /// Fixed quantizer ranges per tensor of the consensus block
    /// (weight_ih, weight_hh, bias_ih, bias_hh); absent: `fixed_range`, or
    /// with `reference.quantizer` the reference's values.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ranges: Option<[f64; 4]>,
    /// Packing of quantized payloads on the wire.
    pub coding: crate::comm::Coding,
    /// Who talks to whom; absent = the environment's default (the chain
    /// on the platoon, the neighbour graph on ATSC).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub graph: Option<GraphKind>,
    /// Link weight w_ij of every link.
    pub weight: f64,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        Self {
            eps_c: None,
            quantize: 0,
            fixed_range: None,
            ranges: None,
            coding: crate::comm::Coding::default(),
            graph: None,
            weight: 1.0,
        }
    }
}

impl ConsensusConfig {
    /// Reject out-of-range values, naming the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Some(e) = self.eps_c {
            non_negative("consensus.eps_c", e)?;
        }
        if self.quantize > crate::comm::quant::MAX_LEVELS {
            return Err(range_err(
                "consensus.quantize",
                self.quantize,
                "an integer in 0..=65536",
            )
            .into());
        }
        if let Some(r) = self.fixed_range {
            positive("consensus.fixed_range", r)?;
        }
        if let Some(rs) = self.ranges {
            for r in rs {
                positive("consensus.ranges", r)?;
            }
        }
        Ok(positive("consensus.weight", self.weight)?)
    }
}

/// Training hyperparameters of docs/model.md sections 3-5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The learning algorithm.
    pub algorithm: Algorithm,
    /// Total training steps.
    pub steps: u64,
    /// Seed of the run (environment seeds, network init, sampling).
    pub seed: u64,
    /// Discount factor gamma.
    pub gamma: f64,
    /// RMSprop learning rate (constant), smoothing alpha and epsilon.
    pub lr: f64,
    pub rmsprop_alpha: f64,
    pub rmsprop_eps: f64,
    /// Entropy and value loss coefficients; an absent entropy coefficient
    /// is the environment's reference value (0.05 platoon, 0.01 ATSC).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub entropy_coef: Option<f64>,
    pub value_coef: f64,
    /// Gradient-norm clip.
    pub max_grad_norm: f64,
    /// Hidden sizes of the fully connected and recurrent layers.
    pub n_fc: usize,
    pub n_lstm: usize,
    /// Spatial reward discount gamma_c; absent = the algorithm's reference
    /// value for the scenario (docs/model.md section 3).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coop_gamma: Option<f64>,
    /// Reward normalisation; absent = the algorithm's reference value.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_norm: Option<f64>,
    /// Write a resumable checkpoint every this many steps (at the end of
    /// the episode that crosses it)...
    pub checkpoint_every: u64,
    /// ...or when this many seconds have passed since the last one, so a
    /// run killed early can still resume.
    pub checkpoint_seconds: f64,
    /// Learning rate of the parameters only the critic uses (MACACC's
    /// critic trunk and every critic head); absent: `lr`. The paper states
    /// 2.5e-4; the reference code uses `lr` for everything.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critic_lr: Option<f64>,
    /// Learning-rate schedule, and the linear schedule's floor.
    #[serde(skip_serializing_if = "is_constant")]
    pub lr_decay: LrDecay,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr_min: Option<f64>,
    /// Record the first this many batch updates of a run in `DIR/trace/`
    /// (`docs/trace.md`); 0: none.
    #[serde(skip_serializing_if = "is_zero")]
    pub trace_updates: u64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

fn is_constant(d: &LrDecay) -> bool {
    *d == LrDecay::Constant
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Macacc,
            steps: 1_000_000,
            seed: 12,
            gamma: 0.99,
            lr: 5e-4,
            rmsprop_alpha: 0.99,
            rmsprop_eps: 1e-5,
            entropy_coef: None,
            value_coef: 0.5,
            max_grad_norm: 40.0,
            n_fc: 64,
            n_lstm: 64,
            coop_gamma: None,
            reward_norm: None,
            checkpoint_every: 100_000,
            checkpoint_seconds: 60.0,
            critic_lr: None,
            lr_decay: LrDecay::Constant,
            lr_min: None,
            trace_updates: 0,
        }
    }
}

impl TrainConfig {
    /// Reject out-of-range values, naming the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least_one("train.steps", self.steps)?;
        unit_interval("train.gamma", self.gamma)?;
        positive("train.lr", self.lr)?;
        if let Some(lr) = self.critic_lr {
            positive("train.critic_lr", lr)?;
        }
        if let Some(lr) = self.lr_min {
            non_negative("train.lr_min", lr)?;
        }
        if !(0.0..1.0).contains(&self.rmsprop_alpha) {
            return Err(range_err(
                "train.rmsprop_alpha",
                self.rmsprop_alpha,
                "a number in [0, 1)",
            )
            .into());
        }
        positive("train.rmsprop_eps", self.rmsprop_eps)?;
        if let Some(e) = self.entropy_coef {
            non_negative("train.entropy_coef", e)?;
        }
        non_negative("train.value_coef", self.value_coef)?;
        positive("train.max_grad_norm", self.max_grad_norm)?;
        at_least_one("train.n_fc", self.n_fc as u64)?;
        at_least_one("train.n_lstm", self.n_lstm as u64)?;
        if self.n_fc > MAX_WIDTH {
            return Err(range_err("train.n_fc", self.n_fc, "an integer in 1..=4096").into());
        }
        if self.n_lstm > MAX_WIDTH {
            return Err(range_err("train.n_lstm", self.n_lstm, "an integer in 1..=4096").into());
        }
        // coop_gamma is checked by `Config::validate` (-1 is allowed on ATSC).
        if let Some(n) = self.reward_norm {
            positive("train.reward_norm", n)?;
        }
        at_least_one("train.checkpoint_every", self.checkpoint_every)?;
        positive("train.checkpoint_seconds", self.checkpoint_seconds)?;
        Ok(())
    }
}

/// The platoon's environment seed of training episode `k`: it increments
/// every episode, as the reference's does, but lives above 2^63, so it can
/// never coincide with an evaluation seed (those are below 2^63, e.g.
/// 2000, 2010, ...).
pub fn platoon_training_seed(run_seed: u64, k: u64) -> u64 {
    (1 << 63) | ((run_seed << 32).wrapping_add(k) & !(1 << 63))
}

/// The widest layer accepted (`train.n_fc`, `train.n_lstm`).
pub const MAX_WIDTH: usize = 4096;

/// The reference code's settings of one algorithm on the platoon (docs/model.md
/// sections 3 and 6): what a run uses where its configuration is silent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Spatial reward discount gamma_c.
    pub coop_gamma: f64,
    /// Reward normalisation.
    pub reward_norm: f64,
    /// MACACC's consensus step size (None: the algorithm has no eps_c).
    pub eps_c: Option<f64>,
}

impl Reference {
    /// The reference settings of `algorithm` in the run's environment.
    pub fn of_config(cfg: &Config) -> Self {
        match cfg.environment {
            Environment::Cacc => Self::of(cfg.train.algorithm, cfg.env.scenario),
            Environment::Atsc => Self::atsc(cfg.train.algorithm),
        }
    }

    /// docs/model.md section 9 on the traffic grid: reward_norm 100 or 2000,
    /// coop_gamma 0.9 / 0.95 / -1 (every agent gets the global sum).
    /// MACACC: the paper gives no eps_c for ATSC; we use 1e-3 (docs/model.md section 9).
    pub fn atsc(algorithm: Algorithm) -> Self {
        use RewardFamily::*;
        let (coop_gamma, reward_norm) = match algorithm.reward_family() {
            Independent | Consensus => (0.9, 100.0),
            Fingerprint => (0.95, 100.0),
            Communicating => (-1.0, 2000.0),
        };
        Reference {
            coop_gamma,
            reward_norm,
            eps_c: algorithm.has_step_size().then_some(1e-3),
        }
    }

    /// docs/model.md section 3's table and section 6's eps_c.
    pub fn of(algorithm: Algorithm, scenario: Scenario) -> Self {
        use RewardFamily::*;
        use Scenario::*;
        let family = algorithm.reward_family();
        let coop_gamma = match (family, scenario) {
            (Independent | Fingerprint, Catchup) => 1.0,
            (Independent, Slowdown) => 0.0,
            (Fingerprint, Slowdown) => 0.9,
            (Consensus, _) => 0.0,
            (Communicating, _) => 1.0,
        };
        let reward_norm = match family {
            Communicating => 5000.0,
            Independent | Fingerprint | Consensus => 800.0,
        };
        let eps_c = algorithm.has_step_size().then_some(match scenario {
            Catchup => 1e-3,
            Slowdown => 1e-4,
        });
        Reference {
            coop_gamma,
            reward_norm,
            eps_c,
        }
    }
}

impl Config {
    /// Parse TOML text; `origin` names the source in error messages.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Read and validate a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Reject out-of-range values anywhere in the configuration (the
    /// memory check is [`Config::check_memory`], at training time).
    pub fn validate(&self) -> Result<(), ConfigError> {
        match self.environment {
            Environment::Cacc => self.env.validate()?,
            Environment::Atsc => self.validate_atsc()?,
        }
        self.train.validate()?;
        if self.train.critic_lr.is_some() && self.train.algorithm.trains_through_messages() {
            return Err(range_err(
                "train.critic_lr",
                self.train.algorithm,
                "absent for algorithms trained through their messages (neurcomm, commnet, dial): their critics share every layer",
            )
            .into());
        }
        if self.reference.rollout_value && self.train.algorithm.trains_through_messages() {
            return Err(range_err(
                "reference.rollout_value",
                self.train.algorithm,
                "false for neurcomm, commnet and dial (not implemented for teams trained through their messages)",
            )
            .into());
        }
        if let Some(g) = self.train.coop_gamma {
            let global = self.environment == Environment::Atsc && g == -1.0;
            if !global && !(0.0..=1.0).contains(&g) {
                let allowed = match self.environment {
                    Environment::Cacc => "a number in [0, 1]",
                    Environment::Atsc => {
                        "a number in [0, 1], or -1 (every agent gets the global sum)"
                    }
                };
                return Err(range_err("train.coop_gamma", g, allowed).into());
            }
        }
        self.consensus.validate()?;
        self.channel.validate()?;
        Ok(())
    }

    /// Refuse a run whose [`Config::memory_estimate`] exceeds `have_bytes`
    /// (default: this machine's available memory). Called where the run is
    /// trained, not where it is validated: a sweep planned on a laptop may
    /// be meant for bigger cluster nodes.
    pub fn check_memory(&self, have_bytes: Option<u64>) -> Result<(), ConfigError> {
        let need = self.memory_estimate();
        if let Some(have) = have_bytes.or_else(available_memory)
            && need > have
        {
            return Err(ConfigError::Memory { need, have });
        }
        Ok(())
    }

    /// The ATSC table's settings and the seeds they imply: SUMO takes a
    /// 32-bit seed, and training episode k runs on `train.seed + k`.
    fn validate_atsc(&self) -> Result<(), ConfigError> {
        let a = self.atsc_config();
        a.validate()?;
        at_least_one("atsc.n_step", a.n_step as u64)?;
        if a.n_step > a.episode_steps {
            return Err(range_err(
                "atsc.n_step",
                a.n_step,
                "an integer in 1..=atsc.episode_steps",
            )
            .into());
        }
        let episodes = self.train.steps.div_ceil(a.episode_steps as u64);
        let max = i32::MAX as u64;
        if self
            .train
            .seed
            .checked_add(episodes)
            .is_none_or(|last| last > max)
        {
            return Err(range_err(
                "train.seed",
                self.train.seed,
                "on ATSC an integer such that train.seed + episodes <= 2147483647 (SUMO's seed is a 32-bit int)",
            )
            .into());
        }
        Ok(())
    }

    /// The ATSC settings (the table, or its defaults).
    pub fn atsc_config(&self) -> AtscConfig {
        self.atsc.clone().unwrap_or_default()
    }

    /// Steps of one episode in the configured environment.
    pub fn episode_steps(&self) -> usize {
        match self.environment {
            Environment::Cacc => self.env.episode_steps,
            Environment::Atsc => self.atsc_config().episode_steps,
        }
    }

    /// The entropy coefficient (absent: the environment's reference value).
    pub fn entropy_coef(&self) -> f64 {
        self.train.entropy_coef.unwrap_or(match self.environment {
            Environment::Cacc => 0.05,
            Environment::Atsc => 0.01,
        })
    }

    /// The consensus graph (absent: the environment's default).
    pub fn graph(&self) -> GraphKind {
        self.consensus.graph.unwrap_or(match self.environment {
            Environment::Cacc => GraphKind::Chain,
            Environment::Atsc => GraphKind::Neighbours,
        })
    }

    /// Environment seed of training episode `k` (0-based): the platoon's
    /// [`platoon_training_seed`] (above 2^63), on ATSC the
    /// reference's `train.seed + k` (SUMO's seed is a 32-bit int; the
    /// evaluation seeds 10000, 20000, ... are far from 12, 13, ...).
    pub fn training_seed(&self, k: u64) -> u64 {
        match self.environment {
            Environment::Cacc => platoon_training_seed(self.train.seed, k),
            Environment::Atsc => self.train.seed + k,
        }
    }

    /// An upper estimate of a training run's memory in bytes: per agent its
    /// parameters (with gradients, RMSprop moments, step copies and the
    /// greedy testers' snapshots) and its batch buffers (the LSTM caches
    /// of `n_step` steps), times the agents.
    pub fn memory_estimate(&self) -> u64 {
        let (t, e) = (&self.train, &self.env);
        if self.environment == Environment::Atsc {
            // 25 agents; the widest input is own + four neighbours' waves
            // and policies.
            let a = self.atsc_config();
            let (f, h) = (t.n_fc as u64, t.n_lstm as u64);
            let n_in = 5 * 12 + 4 * 5;
            let trunk = f * (n_in + 1) + 4 * h * (3 * f + h + 2) + h * 8;
            let per_agent = 4 * (2 * trunk * 16 + a.n_step as u64 * (4 * h * 12 + 3 * f * 4));
            return 25 * per_agent + 16 * (a.episode_steps as u64 + 1);
        }
        let (f, h) = (t.n_fc as u64, t.n_lstm as u64);
        // The widest input: own + two neighbours' states and fingerprints.
        let n_in = 3 * 5 + 2 * 4;
        let trunk = f * (n_in + 1) + 4 * h * (3 * f + h + 2) + h * 8;
        let params = 2 * trunk;
        let per_agent = 4 * (params * 16 + e.n_step as u64 * (4 * h * 12 + 3 * f * 4));
        e.vehicles as u64 * per_agent + 16 * (e.episode_steps as u64 + 1)
    }

    /// The length of a control step in seconds (the platoon's `env.dt`,
    /// the grid's control interval): the tick of the per-step V2V messages.
    pub fn control_period(&self) -> f64 {
        match self.environment {
            Environment::Cacc => self.env.dt,
            Environment::Atsc => f64::from(self.atsc_config().control_interval_s),
        }
    }

    /// The rollout (batch) length of the configured environment.
    pub fn n_step(&self) -> usize {
        match self.environment {
            Environment::Cacc => self.env.n_step,
            Environment::Atsc => self.atsc_config().n_step,
        }
    }

    /// The algorithm's reference settings (gamma_c and reward_norm of docs/model.md
    /// section 3, MACACC's eps_c of section 6) where the file left them
    /// out, so the run's `config.toml` records every value it used.
    pub fn resolved(self) -> Self {
        let mut s = self.with_env_defaults();
        s.fill_reference();
        s
    }

    /// The environment's defaults written out: the entropy coefficient,
    /// the consensus graph and (ATSC only) the `[atsc]` table.
    pub fn with_env_defaults(mut self) -> Self {
        self.train.entropy_coef = Some(self.entropy_coef());
        self.consensus.graph = Some(self.graph());
        self.atsc = match self.environment {
            Environment::Cacc => None,
            Environment::Atsc => Some(self.atsc_config()),
        };
        self
    }

    fn fill_reference(&mut self) {
        let r = Reference::of_config(self);
        self.train.coop_gamma.get_or_insert(r.coop_gamma);
        self.train.reward_norm.get_or_insert(r.reward_norm);
        if let Some(e) = r.eps_c {
            self.consensus.eps_c.get_or_insert(e);
        }
    }

    /// The configuration as TOML text.
    pub fn to_toml(&self) -> String {
        // Serialising plain structs of numbers and strings cannot fail.
        toml::to_string(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_spec_values() {
        let c = Config::default();
        assert_eq!(c.env.dt, 0.1);
        assert_eq!(c.env.episode_steps, 600);
        assert_eq!(c.env.n_step, 60);
        assert_eq!((c.env.h_st, c.env.h_go, c.env.v_max), (5.0, 35.0, 30.0));
        assert_eq!((c.env.u_min, c.env.u_max), (-2.5, 2.5));
        assert_eq!((c.env.h_star, c.env.v_star), (20.0, 15.0));
        assert_eq!(
            (c.env.w_v, c.env.w_u, c.env.w_c, c.env.h_c),
            (1.0, 0.1, 5.0, 10.0)
        );
        assert_eq!(c.env.collision_penalty, 1000.0);
        assert_eq!(c.env.init_range, [1.5, 2.5]);
        assert_eq!((c.train.gamma, c.train.lr), (0.99, 5e-4));
        assert_eq!((c.train.rmsprop_alpha, c.train.rmsprop_eps), (0.99, 1e-5));
        assert_eq!((c.entropy_coef(), c.train.value_coef), (0.05, 0.5));
        assert_eq!(c.train.max_grad_norm, 40.0);
        assert_eq!(c.train.steps, 1_000_000);
        c.validate().unwrap();
    }

    #[test]
    fn toml_round_trip_and_partial_files() {
        let c = Config::default();
        let back = Config::from_toml(&c.to_toml(), "test").unwrap();
        assert_eq!(back, c);
        let partial = Config::from_toml("[env]\nvehicles = 3\n", "test").unwrap();
        assert_eq!(partial.env.vehicles, 3);
        assert_eq!(partial.env.dt, 0.1);
    }

    fn err(text: &str) -> String {
        Config::from_toml(text, "test").unwrap_err().to_string()
    }

    #[test]
    fn environment_key_and_atsc_reference_settings() {
        // Files of earlier versions have no key: the platoon.
        let old = Config::from_toml("[train]\nsteps = 5\n", "test").unwrap();
        assert_eq!(old.environment, Environment::Cacc);
        let r = old.clone().resolved();
        assert_eq!(r.train.entropy_coef, Some(0.05));
        assert_eq!(r.consensus.graph, Some(GraphKind::Chain));
        assert!(r.atsc.is_none() && !r.to_toml().contains("[atsc]"));
        assert_eq!(r.n_step(), 60);
        let atsc = |alg: &str| {
            let text = format!("environment = \"atsc\"\n[train]\nalgorithm = \"{alg}\"\n");
            Config::from_toml(&text, "test").unwrap().resolved()
        };
        for (alg, gamma, norm) in [
            ("ia2c", 0.9, 100.0),
            ("consensus", 0.9, 100.0),
            ("macacc", 0.9, 100.0),
            ("fprint", 0.95, 100.0),
            ("neurcomm", -1.0, 2000.0),
            ("commnet", -1.0, 2000.0),
            ("dial", -1.0, 2000.0),
        ] {
            let c = atsc(alg);
            assert_eq!(c.train.coop_gamma, Some(gamma), "{alg}");
            assert_eq!(c.train.reward_norm, Some(norm), "{alg}");
            assert_eq!(c.train.entropy_coef, Some(0.01), "{alg}");
            assert_eq!(c.consensus.graph, Some(GraphKind::Neighbours));
            assert_eq!(c.n_step(), 120);
            // The resolved file reads back to itself.
            assert_eq!(Config::from_toml(&c.to_toml(), "back").unwrap(), c);
        }
        assert_eq!(atsc("macacc").consensus.eps_c, Some(1e-3));
        assert_eq!(atsc("ia2c").consensus.eps_c, None);
        let c = atsc("macacc");
        assert_eq!((c.training_seed(0), c.training_seed(3)), (12, 15));
    }

    #[test]
    fn global_sum_only_on_atsc_and_seeds_fit_sumo() {
        let e = err("[train]\ncoop_gamma = -1.0\n");
        assert!(
            e.contains("train.coop_gamma") && e.contains("[0, 1]"),
            "{e}"
        );
        Config::from_toml("environment = \"atsc\"\n[train]\ncoop_gamma = -1.0\n", "t").unwrap();
        let e = err("environment = \"atsc\"\n[train]\ncoop_gamma = -0.5\n");
        assert!(e.contains("-1"), "{e}");
        let e = err("environment = \"atsc\"\n[train]\nseed = 2147483647\n");
        assert!(e.contains("train.seed"), "{e}");
        let e = err("environment = \"atsc\"\n[atsc]\nepisode_steps = 10\n");
        assert!(e.contains("atsc.n_step"), "{e}");
        assert!(err("environment = \"highway\"\n").contains("highway"));
    }

    #[test]
    fn consenet_is_read_under_the_papers_name_and_written_as_before() {
        let c = Config::from_toml("[train]\nalgorithm = \"consenet\"\n", "t").unwrap();
        assert_eq!(c.train.algorithm, Algorithm::Consensus);
        // Run directories keep the historical spelling, so older binaries
        // and reports still read them.
        assert!(c.to_toml().contains("algorithm = \"consensus\""));
        let old = Config::from_toml("[train]\nalgorithm = \"consensus\"\n", "t").unwrap();
        assert_eq!(old, c);
        assert_eq!("consenet".parse::<Algorithm>(), Ok(Algorithm::Consensus));
        assert_eq!("consensus".parse::<Algorithm>(), Ok(Algorithm::Consensus));
        let e = "consenet2".parse::<Algorithm>().unwrap_err();
        assert!(e.contains("consenet") && e.contains("allowed"), "{e}");
    }

    #[test]
    fn parse_errors_keep_the_parsers_lines() {
        // toml's message: a header line, the offending source line, a caret
        // under the column, then the reason. Flattened to one line, the
        // caret no longer points at anything.
        let e = err("[train]\nsteps = 5\nseed = \"x\"\n");
        let lines: Vec<&str> = e.lines().collect();
        assert!(lines.len() >= 4, "{e}");
        assert_eq!(lines[0], "invalid config test:");
        let at = lines
            .iter()
            .position(|l| l.ends_with("seed = \"x\""))
            .unwrap();
        // The caret line under it marks the value's columns.
        let (src, caret) = (lines[at], lines[at + 1]);
        assert_eq!(caret.find('^'), src.find('"'), "{e}");
        assert!(e.contains("line 3"), "{e}");
    }

    #[test]
    fn rejects_unknown_keys_and_wrong_types() {
        assert!(err("[env]\nvehicle = 3\n").contains("vehicle"));
        assert!(err("[bogus]\nx = 1\n").contains("bogus"));
        let e = err("[env]\ndt = \"fast\"\n");
        assert!(e.contains("dt") || e.contains("invalid type"), "{e}");
        assert!(err("[env]\nscenario = \"highway\"\n").contains("highway"));
    }

    #[test]
    fn rejects_out_of_range_values_naming_the_key() {
        for (text, key) in [
            ("[env]\nvehicles = 0\n", "env.vehicles"),
            ("[env]\ndt = -0.1\n", "env.dt"),
            ("[env]\nu_min = 3.0\n", "env.u_min"),
            ("[env]\ninit_range = [0.0, 1.0]\n", "env.init_range"),
            ("[env]\ninit_range = [2.0, 1.0]\n", "env.init_range"),
            ("[env]\nh_go = 4.0\n", "env.h_go"),
            ("[env]\nn_step = 0\n", "env.n_step"),
            ("[train]\ngamma = 1.5\n", "train.gamma"),
            ("[train]\nlr = 0.0\n", "train.lr"),
            ("[train]\ncoop_gamma = -1.0\n", "train.coop_gamma"),
            ("[consensus]\neps_c = -1.0\n", "consensus.eps_c"),
            ("[consensus]\nweight = 0.0\n", "consensus.weight"),
            ("[consensus]\nquantize = 70000\n", "consensus.quantize"),
        ] {
            let e = err(text);
            assert!(e.contains(key), "{text:?} -> {e}");
            assert!(e.contains("allowed"), "{e}");
        }
    }
}
