//! The configuration: one TOML file holding every environment and training
//! hyperparameter of SPEC sections 1-5, with SPEC's values as defaults.
//!
//! Unknown keys and wrong types are rejected by the parser (the message names
//! the key); [`Config::validate`] rejects out-of-range values, naming the key
//! and the allowed range.

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

use crate::algo::Algorithm;
use crate::check::{RangeError, at_least_one, non_negative, positive, range_err, unit_interval};
use crate::env::cacc::{CaccConfig, Scenario};

/// A configuration error: which key, what was wrong, what is allowed.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error(transparent)]
    Range(#[from] RangeError),
    #[error(
        "the run would need about {} MB of memory and this machine has {} MB available: reduce env.vehicles, train.n_fc, train.n_lstm or env.n_step",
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
    /// The platoon (SPEC section 1); the TOML table keeps its historical
    /// name `[env]`, so run directories of earlier versions still load.
    pub env: CaccConfig,
    pub train: TrainConfig,
    pub consensus: ConsensusConfig,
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

/// Critic consensus of MACACC / QMACACC(n) and ConseNet (SPEC section 6).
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
    /// Packing of quantized payloads on the wire.
    pub coding: crate::comm::Coding,
    /// Who talks to whom.
    pub graph: GraphKind,
    /// Link weight w_ij of every link.
    pub weight: f64,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        Self {
            eps_c: None,
            quantize: 0,
            fixed_range: None,
            coding: crate::comm::Coding::default(),
            graph: GraphKind::Chain,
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
        Ok(positive("consensus.weight", self.weight)?)
    }
}

/// Training hyperparameters of SPEC sections 3-5.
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
    /// Entropy and value loss coefficients.
    pub entropy_coef: f64,
    pub value_coef: f64,
    /// Gradient-norm clip.
    pub max_grad_norm: f64,
    /// Hidden sizes of the fully connected and recurrent layers.
    pub n_fc: usize,
    pub n_lstm: usize,
    /// Spatial reward discount gamma_c; absent = the algorithm's reference
    /// value for the scenario (SPEC section 3).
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
            entropy_coef: 0.05,
            value_coef: 0.5,
            max_grad_norm: 40.0,
            n_fc: 64,
            n_lstm: 64,
            coop_gamma: None,
            reward_norm: None,
            checkpoint_every: 100_000,
            checkpoint_seconds: 60.0,
        }
    }
}

impl TrainConfig {
    /// Reject out-of-range values, naming the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        at_least_one("train.steps", self.steps)?;
        unit_interval("train.gamma", self.gamma)?;
        positive("train.lr", self.lr)?;
        if !(0.0..1.0).contains(&self.rmsprop_alpha) {
            return Err(range_err(
                "train.rmsprop_alpha",
                self.rmsprop_alpha,
                "a number in [0, 1)",
            )
            .into());
        }
        positive("train.rmsprop_eps", self.rmsprop_eps)?;
        non_negative("train.entropy_coef", self.entropy_coef)?;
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
        if let Some(g) = self.coop_gamma {
            unit_interval("train.coop_gamma", g)?;
        }
        if let Some(n) = self.reward_norm {
            positive("train.reward_norm", n)?;
        }
        at_least_one("train.checkpoint_every", self.checkpoint_every)?;
        positive("train.checkpoint_seconds", self.checkpoint_seconds)?;
        Ok(())
    }
}

/// The widest layer accepted (`train.n_fc`, `train.n_lstm`).
pub const MAX_WIDTH: usize = 4096;

/// The reference code's settings of one algorithm on the platoon (SPEC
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
    /// SPEC section 3's table and section 6's eps_c.
    pub fn of(algorithm: Algorithm, scenario: Scenario) -> Self {
        use Algorithm::*;
        use Scenario::*;
        let coop_gamma = match (algorithm, scenario) {
            (Ia2c, Catchup) | (Fprint, Catchup) => 1.0,
            (Ia2c, Slowdown) => 0.0,
            (Fprint, Slowdown) => 0.9,
            (Macacc | Consensus, _) => 0.0,
            (Neurcomm | Commnet | Dial, _) => 1.0,
        };
        let reward_norm = match algorithm {
            Neurcomm | Commnet | Dial => 5000.0,
            Ia2c | Fprint | Macacc | Consensus => 800.0,
        };
        let eps_c = (algorithm == Macacc).then_some(match scenario {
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
            message: e.to_string().trim_end().replace('\n', " "),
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

    /// Reject out-of-range values anywhere in the configuration, and a
    /// run that would not fit in memory (estimated before allocating).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.env.validate()?;
        self.train.validate()?;
        self.consensus.validate()?;
        let need = self.memory_estimate();
        if let Some(have) = available_memory()
            && need > have
        {
            return Err(ConfigError::Memory { need, have });
        }
        Ok(())
    }

    /// An upper estimate of a training run's memory in bytes: per agent its
    /// parameters (with gradients, RMSprop moments, step copies and the
    /// greedy testers' snapshots) and its batch buffers (the LSTM caches
    /// of `n_step` steps), times the agents.
    pub fn memory_estimate(&self) -> u64 {
        let (t, e) = (&self.train, &self.env);
        let (f, h) = (t.n_fc as u64, t.n_lstm as u64);
        // The widest input: own + two neighbours' states and fingerprints.
        let n_in = 3 * 5 + 2 * 4;
        let trunk = f * (n_in + 1) + 4 * h * (3 * f + h + 2) + h * 8;
        let params = 2 * trunk;
        let per_agent = 4 * (params * 16 + e.n_step as u64 * (4 * h * 12 + 3 * f * 4));
        e.vehicles as u64 * per_agent + 16 * (e.episode_steps as u64 + 1)
    }

    /// The rollout (batch) length of the configured environment.
    pub fn n_step(&self) -> usize {
        self.env.n_step
    }

    /// The algorithm's reference settings (gamma_c and reward_norm of SPEC
    /// section 3, MACACC's eps_c of section 6) where the file left them
    /// out, so the run's `config.toml` records every value it used.
    pub fn resolved(mut self) -> Self {
        let r = Reference::of(self.train.algorithm, self.env.scenario);
        self.train.coop_gamma.get_or_insert(r.coop_gamma);
        self.train.reward_norm.get_or_insert(r.reward_norm);
        if let Some(e) = r.eps_c {
            self.consensus.eps_c.get_or_insert(e);
        }
        self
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
        assert_eq!((c.train.entropy_coef, c.train.value_coef), (0.05, 0.5));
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
