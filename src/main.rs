//! The `macacc` command line.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use std::path::{Path, PathBuf};

use macacc::config::Config;
use macacc::env::cacc::{CaccEnv, Scenario};
use macacc::io::write_atomic;
use macacc::simulate;

#[derive(Parser)]
#[command(
    name = "macacc",
    version,
    about = "Decentralised multi-agent RL for cooperative adaptive cruise control"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the platoon on a given action sequence and write its trajectory as CSV.
    Simulate(SimulateArgs),
    /// Print the full default configuration as TOML.
    Config(ConfigArgs),
}

/// Environment settings shared by the commands; flags override `--config`.
#[derive(Args)]
struct EnvArgs {
    /// TOML configuration file (see `macacc config`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Traffic scenario.
    #[arg(long, value_parser = parse_scenario)]
    scenario: Option<Scenario>,
    /// Number of vehicles (agents), >= 1.
    #[arg(long, value_name = "N")]
    vehicles: Option<usize>,
}

#[derive(Args)]
struct SimulateArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Initial-condition factor: catchup a (leader headway h* a) or slowdown
    /// b (all speeds v* b); finite and > 0.
    #[arg(long, value_name = "F", allow_negative_numbers = true)]
    init_factor: f64,
    /// Actions file: one line per step, N comma-separated integers in 0..=3.
    #[arg(long, value_name = "FILE")]
    actions: PathBuf,
    /// Output CSV (written atomically).
    #[arg(long, value_name = "OUT.csv")]
    output: PathBuf,
}

#[derive(Args)]
struct ConfigArgs {
    #[command(flatten)]
    env: EnvArgs,
}

fn parse_scenario(s: &str) -> Result<Scenario, String> {
    s.parse()
}

impl EnvArgs {
    /// The configuration file (or defaults) with the flags applied, validated.
    fn resolve(&self) -> Result<Config> {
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
        cfg.validate()?;
        Ok(cfg)
    }
}

fn read_text(path: &Path, what: &str) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {what} {}", path.display()))
}

fn cmd_simulate(a: &SimulateArgs) -> Result<()> {
    let cfg = a.env.resolve()?;
    if !(a.init_factor.is_finite() && a.init_factor > 0.0) {
        bail!(
            "--init-factor {} is out of range: allowed a finite number > 0",
            a.init_factor
        );
    }
    let text = read_text(&a.actions, "actions file")?;
    let actions = simulate::parse_actions(&text, cfg.env.vehicles)
        .with_context(|| format!("in {}", a.actions.display()))?;
    let mut env = CaccEnv::new(&cfg.env);
    env.reset_with_factor(a.init_factor);
    let traj = simulate::run_actions(&mut env, &actions)?;
    write_atomic(&a.output, traj.to_csv().as_bytes())?;
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(a) => cmd_simulate(a),
        Command::Config(a) => a.env.resolve().map(|c| print!("{}", c.to_toml())),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
