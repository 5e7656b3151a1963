//! `macacc train`: the flags onto a [`Request`], with a progress display.

use anyhow::Result;
use clap::Args;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use super::args::{AlgoArgs, EnvArgs, full_config};
use macacc::config::{Config, Environment};
use macacc::request::Spelling;
use macacc::train::request::{Outcome, Request};
use macacc::train::{self, EpisodeRow, Observer};

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    #[command(flatten)]
    pub algo: AlgoArgs,
    /// Run directory to create (one holding this finished run is left as it is).
    #[arg(long, value_name = "DIR", default_value = "runs/latest")]
    pub output: PathBuf,
    /// Continue the run in DIR from its last checkpoint (with its own
    /// configuration; only --steps may change).
    #[arg(long, value_name = "DIR", conflicts_with = "output")]
    pub resume: Option<PathBuf>,
    /// Record the first K batch updates in DIR/trace/ (docs/trace.md), to
    /// redo them in another implementation; the run itself is unchanged.
    #[arg(long, value_name = "K")]
    pub trace_updates: Option<u64>,
}

impl TrainArgs {
    /// The request these flags make.
    fn request(&self) -> Result<Request> {
        let Some(dir) = &self.resume else {
            let mut cfg = full_config(&self.env, &self.algo)?;
            if let Some(k) = self.trace_updates {
                cfg.train.trace_updates = k;
            }
            return Request::new_run(cfg, self.output.clone());
        };
        let given: Vec<&str> = [
            ("--config", self.env.config.is_some()),
            ("--scenario", self.env.scenario.is_some()),
            ("--vehicles", self.env.vehicles.is_some()),
            ("--algorithm", self.algo.algorithm.is_some()),
            ("--seed", self.algo.seed.is_some()),
            ("--quantize", self.algo.quantize.is_some()),
            ("--env", self.algo.environment.is_some()),
            ("--trace-updates", self.trace_updates.is_some()),
        ]
        .into_iter()
        .filter_map(|(flag, on)| on.then_some(flag))
        .collect();
        Ok(Request::resume(
            dir.clone(),
            self.algo.steps,
            &given,
            Spelling::Flag,
        )?)
    }
}

/// Progress of a training run: a bar on a terminal, log lines otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    /// ATSC: steps and simulated seconds of one episode (the bar then
    /// shows episodes and simulated time).
    atsc: Option<(u64, u64)>,
    start: Instant,
    next_log: u64,
    log_every: u64,
}

impl Progress {
    fn new(total: u64, atsc: Option<(u64, u64)>) -> Self {
        let template = if atsc.is_some() {
            "{bar:40} {msg}  eta {eta}"
        } else {
            "{bar:40} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}"
        };
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = indicatif::ProgressBar::new(total);
            b.set_style(
                indicatif::ProgressStyle::with_template(template)
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            b
        });
        let log_every = (total / 20).max(1);
        Progress {
            bar,
            atsc,
            start: Instant::now(),
            next_log: log_every,
            log_every,
        }
    }
}

impl Observer for Progress {
    fn episode(&mut self, row: &EpisodeRow, total: u64) {
        let msg = match self.atsc {
            Some((steps, secs)) => format!(
                "episode {}/{}  simulated {:.1} h  train reward {:.2}",
                row.episode,
                total.div_ceil(steps.max(1)),
                (row.episode * secs) as f64 / 3600.0,
                row.reward
            ),
            None => format!("test reward {:.2}", row.reward),
        };
        if let Some(b) = &self.bar {
            b.set_length(total);
            b.set_position(row.step.min(total));
            b.set_message(msg);
        } else if row.step >= self.next_log || row.step >= total {
            let secs = self.start.elapsed().as_secs_f64();
            if self.atsc.is_some() {
                eprintln!("step {}/{} {msg} ({secs:.0} s)", row.step, total);
            } else {
                eprintln!(
                    "step {}/{} episode {} {msg} ({secs:.0} s)",
                    row.step, total, row.episode
                );
            }
            self.next_log = row.step + self.log_every;
        }
    }
}

pub fn run(a: &TrainArgs) -> Result<()> {
    let start = Instant::now();
    let req = a.request()?;
    // The environment of a resumed run is its config.toml's.
    let (total, run_cfg) = match &req {
        Request::New { config, .. } => (config.train.steps, Some(config.clone())),
        Request::Resume { dir, steps } => (
            steps.unwrap_or(0),
            Config::load(&dir.join(train::CONFIG_FILE)).ok(),
        ),
    };
    let atsc = run_cfg
        .filter(|c| c.environment == Environment::Atsc)
        .map(|c| {
            let a = c.atsc_config();
            (a.episode_steps as u64, a.episode_s())
        });
    let mut progress = Progress::new(total, atsc);
    let outcome = req.run(Spelling::Flag, &mut progress);
    if let Some(b) = &progress.bar {
        b.finish_and_clear();
    }
    let dir = req.dir().display();
    let t = match outcome? {
        Outcome::AlreadyDone(f) => {
            eprintln!(
                "{dir} already holds this run, finished ({} {} steps): nothing to train; evaluate it with `macacc evaluate --run {dir}`",
                f.config.train.algorithm, f.steps
            );
            return Ok(());
        }
        Outcome::Trained(t) => t,
    };
    let secs = start.elapsed().as_secs_f64();
    let last = t.rows().last().map_or(f64::NAN, |r| r.reward);
    let kind = match t.config().environment {
        Environment::Cacc => "test",
        Environment::Atsc => "training",
    };
    eprintln!(
        "trained {} for {} steps ({} episodes) in {:.1} s; last {kind} reward {:.2}; run in {dir}",
        t.config().train.algorithm,
        t.step(),
        t.episode(),
        secs,
        last,
    );
    Ok(())
}
