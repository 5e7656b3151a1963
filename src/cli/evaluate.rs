//! `macacc evaluate`: the flags onto an [`EvalRequest`], the table printed.

use anyhow::{Result, bail};
use clap::Args;
use std::path::PathBuf;

use macacc::eval::request::{self as eval, Actions, EvalRequest, Report};
use macacc::request::Spelling;
use macacc::run::RunDir;

/// The report's file in the run directory when `--output` is not given.
pub const DEFAULT_FILE: &str = "eval.json";

#[derive(Args)]
pub struct EvaluateArgs {
    /// Run directory (written by `macacc train`).
    #[arg(long, value_name = "DIR")]
    pub run: PathBuf,
    /// Number of episodes (platoon: seeds 2000, 2010, ..., default 50;
    /// atsc: seeds 10000, 20000, ..., default 10).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// ATSC: greedy actions instead of sampled ones (the reference samples).
    #[arg(long)]
    pub greedy: bool,
    /// Explicit comma-separated seeds (overrides --episodes).
    #[arg(long, value_delimiter = ',', value_name = "S1,S2,...")]
    pub seeds: Option<Vec<u64>>,
    /// Initial-condition factor range, e.g. 2.5,3.5 (unseen catchup).
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "LO,HI",
        allow_negative_numbers = true
    )]
    pub init_range: Option<Vec<f64>>,
    /// Write per-episode results and the summary as JSON (default: DIR/eval.json).
    #[arg(long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Evaluate over this V2V channel instead of the run's own: a TOML file
    /// with a `[channel]` table (docs/channel.md).
    #[arg(long, value_name = "FILE", conflicts_with = "channel_toml")]
    pub channel: Option<PathBuf>,
    /// The same as --channel, the `[channel]` table's keys given inline as
    /// TOML (e.g. 'loss = { model = "independent", p = 0.3 }').
    #[arg(long, value_name = "TOML")]
    pub channel_toml: Option<String>,
}

/// A `[channel]` table from a file's text: the table itself, or its keys
/// at the top level.
pub fn parse_channel(text: &str, what: &str) -> Result<macacc::comm::channel::ChannelConfig> {
    use anyhow::Context;
    let value: toml::Table =
        toml::from_str(text).with_context(|| format!("{what} is not valid TOML"))?;
    let table = match value.get("channel") {
        Some(toml::Value::Table(t)) if value.len() == 1 => t.clone(),
        _ => value,
    };
    let cfg: macacc::comm::channel::ChannelConfig = table.try_into().with_context(|| {
        format!("{what}: not a [channel] table (docs/channel.md lists its keys)")
    })?;
    cfg.validate()?;
    Ok(cfg)
}

impl EvaluateArgs {
    fn request(&self) -> Result<EvalRequest> {
        let init_range = match self.init_range.as_deref() {
            None => None,
            Some(&[lo, hi]) => Some([lo, hi]),
            Some(r) => bail!("--init-range takes two numbers LO,HI, got {}", r.len()),
        };
        Ok(EvalRequest {
            episodes: self.episodes,
            seeds: self.seeds.clone(),
            actions: self.greedy.then_some(Actions::Greedy),
            init_range,
            output: Some(
                self.output
                    .clone()
                    .unwrap_or_else(|| self.run.join(DEFAULT_FILE)),
            ),
            spelling: Spelling::Flag,
            channel: match (&self.channel, &self.channel_toml) {
                (Some(p), _) => {
                    let text = macacc::io::read_bounded(p, 1 << 20).map_err(|e| {
                        anyhow::anyhow!("--channel {}: cannot read it: {e}", p.display())
                    })?;
                    let text = String::from_utf8(text).map_err(|_| {
                        anyhow::anyhow!("--channel {}: not UTF-8 text", p.display())
                    })?;
                    Some(parse_channel(&text, &format!("--channel {}", p.display()))?)
                }
                (None, Some(t)) => Some(parse_channel(t, "--channel-toml")?),
                (None, None) => None,
            },
        })
    }
}

pub fn run(a: &EvaluateArgs) -> Result<()> {
    let req = a.request()?;
    let run = RunDir::open(&a.run)?;
    let ev = eval::run(&run, &req)?;
    if let Some(s) = ev.overlapping_training_seed {
        eprintln!("warning: evaluation seed {s} was also a training seed of this run");
    }
    let cfg = &run.config;
    match &ev.report {
        Report::Platoon(r) => {
            let s = &r.summary;
            let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
            println!(
                "{:<10} {:<9} {:>10} {:>12} {:>13} {:>11}",
                "algorithm", "scenario", "reward", "avg_headway", "avg_velocity", "collisions"
            );
            println!(
                "{:<10} {:<9} {:>10.2} {:>12} {:>13} {:>11}",
                cfg.train.algorithm.name(),
                cfg.env.scenario.to_string(),
                s.reward,
                fmt(s.avg_headway),
                fmt(s.avg_velocity),
                format!("{}/{}", s.collisions, s.episodes)
            );
            // docs/measures.md, over the collision-free episodes.
            let m = &s.measures;
            println!(
                "{:<14} {:>12} {:>12} {:>13} {:>13} {:>11} {:>10}",
                "string_stable",
                "max_ratio_l2",
                "min_headway",
                "min_ttc_s",
                "below_h_c_s",
                "rms_accel",
                "rms_jerk"
            );
            println!(
                "{:<14} {:>12} {:>12} {:>13} {:>13} {:>11} {:>10}",
                format!("{}/{}", m.string_stable, m.episodes),
                fmt(m.max_string_l2),
                fmt(m.min_headway),
                fmt(m.min_ttc_s),
                fmt(m.below_safe_headway_s),
                fmt(m.rms_accel),
                fmt(m.rms_jerk)
            );
        }
        Report::Grid(r) => {
            let s = &r.summary;
            println!(
                "{:<10} {:>8} {:>10} {:>10} {:>11} {:>14} {:>9}",
                "algorithm",
                "actions",
                "reward",
                "avg_queue",
                "avg_wait_s",
                "trip_delay_s",
                "arrived"
            );
            println!(
                "{:<10} {:>8} {:>10.2} {:>10.3} {:>11.2} {:>14.2} {:>9.1}",
                cfg.train.algorithm.name(),
                if s.sampled { "sampled" } else { "greedy" },
                s.reward,
                s.avg_queue,
                s.avg_wait_s,
                s.avg_trip_delay_s,
                s.arrived
            );
        }
    }
    if let Some(out) = &req.output {
        eprintln!("wrote the evaluation to {}", out.display());
    }
    Ok(())
}
