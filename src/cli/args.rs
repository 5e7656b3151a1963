//! Flags shared by several commands, and their parsers.

use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

use macacc::algo::Algorithm;
use macacc::comm::quant::MAX_LEVELS;
use macacc::config::{Config, Environment};
use macacc::env::cacc::Scenario;

/// `--env`: the library's [`Environment`] as a clap value (the library
/// has no command-line types).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EnvArg {
    /// The platoon (docs/model.md sections 1-8).
    Cacc,
    /// The 5x5 traffic-signal grid in SUMO (docs/model.md section 9).
    Atsc,
}

impl From<EnvArg> for Environment {
    fn from(e: EnvArg) -> Self {
        match e {
            EnvArg::Cacc => Environment::Cacc,
            EnvArg::Atsc => Environment::Atsc,
        }
    }
}

/// Settings shared by the commands; flags override `--config`.
#[derive(Args)]
pub struct EnvArgs {
    /// TOML configuration file (see `macacc config`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Traffic scenario.
    #[arg(long, value_parser = parse_scenario)]
    pub scenario: Option<Scenario>,
    /// Number of vehicles (agents), >= 1.
    #[arg(long, value_name = "N")]
    pub vehicles: Option<usize>,
}

/// Training settings shared by `train`, `bench` and `config`.
#[derive(Args)]
pub struct AlgoArgs {
    /// Environment: the platoon (cacc, the default) or the 5x5 traffic-signal grid in SUMO (atsc).
    #[arg(long = "env", value_enum)]
    pub environment: Option<EnvArg>,
    /// Learning algorithm (ConseNet: consenet, or consensus as in older runs).
    #[arg(long, value_parser = parse_algorithm)]
    pub algorithm: Option<Algorithm>,
    /// Total training steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed of the run.
    #[arg(long)]
    pub seed: Option<u64>,
    /// QMACACC(n): quantize the consensus messages to n levels (0: full precision).
    // Negative numbers reach the parser (not clap's "unexpected argument"),
    // which says what is allowed.
    #[arg(long, value_name = "N", allow_negative_numbers = true, value_parser = parse_quantize)]
    pub quantize: Option<u32>,
}

pub fn parse_scenario(s: &str) -> Result<Scenario, String> {
    s.parse()
}

pub fn parse_algorithm(s: &str) -> Result<Algorithm, String> {
    s.parse()
}

/// `--quantize`: an integer in 0..=65536 (the quantizer's levels).
pub fn parse_quantize(s: &str) -> Result<u32, String> {
    match s.trim().parse::<i128>() {
        Ok(n) if (0..=MAX_LEVELS as i128).contains(&n) => Ok(n as u32),
        _ => Err(format!("must be an integer in 0..={MAX_LEVELS}")),
    }
}

impl EnvArgs {
    /// The configuration file (or defaults) with the flags applied.
    pub fn load(&self) -> Result<Config> {
        let mut cfg = match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::default(),
        };
        if let Some(s) = self.scenario {
            cfg.env.scenario = s;
        }
        if let Some(n) = self.vehicles {
            cfg.env.vehicles = n;
        }
        Ok(cfg)
    }

    /// The configuration file (or defaults) alone.
    pub fn file(&self) -> Result<Config> {
        Ok(match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::default(),
        })
    }
}

impl AlgoArgs {
    pub fn apply(&self, cfg: &mut Config) {
        if let Some(e) = self.environment {
            cfg.environment = e.into();
        }
        if let Some(a) = self.algorithm {
            cfg.train.algorithm = a;
        }
        if let Some(s) = self.steps {
            cfg.train.steps = s;
        }
        if let Some(s) = self.seed {
            cfg.train.seed = s;
        }
        if let Some(n) = self.quantize {
            cfg.consensus.quantize = n;
        }
    }
}

/// The configuration of `--config` and every flag, validated.
pub fn full_config(env: &EnvArgs, algo: &AlgoArgs) -> Result<Config> {
    let mut cfg = env.load()?;
    algo.apply(&mut cfg);
    if cfg.environment == Environment::Atsc && (env.scenario.is_some() || env.vehicles.is_some()) {
        bail!(
            "--scenario and --vehicles are platoon settings; the traffic grid (--env atsc) has 25 intersections (set its [atsc] table with --config)"
        );
    }
    cfg.validate()?;
    Ok(cfg)
}

/// `macacc config`: print the full configuration as TOML.
pub fn print_config(env: &EnvArgs, algo: &AlgoArgs) -> Result<()> {
    let c = full_config(env, algo)?;
    // The traffic grid's reference settings (docs/model.md section 9) in full; the
    // platoon's as before, with the per-algorithm values omitted.
    let c = match c.environment {
        Environment::Atsc => c.resolved(),
        Environment::Cacc => c.with_env_defaults(),
    };
    print!("{}", c.to_toml());
    if c.train.coop_gamma.is_none() && c.train.reward_norm.is_none() {
        println!(
            "# coop_gamma = ...   (omitted: the algorithm's reference value, docs/model.md section 3)\n\
             # reward_norm = ...  (omitted: the algorithm's reference value, docs/model.md section 3)"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantize_levels() {
        assert_eq!(parse_quantize("0"), Ok(0));
        assert_eq!(parse_quantize("65536"), Ok(65536));
        for bad in ["-1", "65537", "1.5", "x", "99999999999999999999999"] {
            assert_eq!(
                parse_quantize(bad),
                Err("must be an integer in 0..=65536".to_string()),
                "{bad}"
            );
        }
    }
}
