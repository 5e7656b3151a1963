//! Sweeps: many independent runs from one sweep file, on this machine or
//! a Slurm / Kubernetes job array.
//!
//! [`spec`] parses the sweep file and expands it into runs with stable ids;
//! [`manifest`] is the planned sweep (`DIR/manifest.json`); [`exec`] runs
//! one entry (`macacc sweep run`: train, resume or skip, then evaluate) as
//! child processes of this binary; [`state`] is the per-run state file and
//! the status derived from it; [`local`] and [`slurm`] run the whole
//! manifest; [`kubernetes`] writes it as an Indexed Job; [`reproduce`] is
//! the paper's sweep.

pub mod exec;
pub mod kubernetes;
pub mod local;
pub mod manifest;
pub mod reproduce;
pub mod slurm;
pub mod spec;
pub mod state;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

use exec::{CANCEL, Outcome, Runner};
use manifest::Manifest;
use state::Status;

/// `macacc sweep ...`.
#[derive(Args, Debug)]
pub struct SweepArgs {
    #[command(subcommand)]
    pub command: SweepCommand,
}

#[derive(Subcommand, Debug)]
pub enum SweepCommand {
    /// Expand a sweep file into DIR/manifest.json (one entry per run).
    Plan {
        /// The sweep file (TOML: [base], [grid], [[entry]], [[evaluation]]).
        file: PathBuf,
        /// The sweep directory (runs go to DIR/runs/<id>/).
        #[arg(long, value_name = "DIR")]
        output: PathBuf,
    },
    /// Done / running / failed / pending counts and one line per entry.
    Status {
        dir: PathBuf,
        /// Only the counts.
        #[arg(long, short)]
        quiet: bool,
    },
    /// Run entry I (train, or resume, or skip when done; then evaluate).
    Run {
        dir: PathBuf,
        /// The index; default SLURM_ARRAY_TASK_ID, then JOB_COMPLETION_INDEX.
        #[arg(long, value_name = "I")]
        index: Option<usize>,
        /// Entries per index: index I runs entries I*K .. I*K+K-1.
        #[arg(long, value_name = "K", default_value_t = 1)]
        block: usize,
        /// RAYON_NUM_THREADS of the children.
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// Run every unfinished entry here, N at a time (restart to resume).
    Local {
        dir: PathBuf,
        /// Entries at a time.
        #[arg(short = 'j', long = "jobs", default_value_t = 1)]
        jobs: usize,
        /// RAYON_NUM_THREADS of each child.
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// Write and submit a Slurm job array and an aggregation job.
    Slurm {
        dir: PathBuf,
        #[command(flatten)]
        opts: slurm::SlurmOptions,
    },
    /// Write a Kubernetes Indexed Job and an aggregation Job (not applied).
    Kubernetes {
        dir: PathBuf,
        #[command(flatten)]
        opts: kubernetes::KubernetesOptions,
    },
}

/// Stop children on Ctrl-C / SIGTERM (once per process).
fn install_handler() {
    // An error means a handler is already installed (a second call).
    let _ = ctrlc::set_handler(|| CANCEL.store(true, Ordering::SeqCst));
}

/// Plan `file` into `dir`; the number of runs.
pub fn plan(file: &Path, dir: &Path) -> Result<usize> {
    let text = std::fs::read_to_string(file)
        .with_context(|| format!("cannot read sweep file {}", file.display()))?;
    let runs = spec::expand(&text, &file.display().to_string())?;
    let m = Manifest::new(&runs);
    m.write(dir)?;
    Ok(m.entries.len())
}

fn cmd_status(dir: &Path, quiet: bool) -> Result<()> {
    let m = Manifest::read(dir)?;
    let statuses: Vec<Status> = m
        .entries
        .iter()
        .map(|e| state::status(&Manifest::run_dir(dir, e), e))
        .collect();
    let count = |w: &str| statuses.iter().filter(|s| s.word() == w).count();
    let n = m.entries.len();
    if !quiet {
        for (i, (e, s)) in m.entries.iter().zip(&statuses).enumerate() {
            let detail = match s {
                Status::Done => String::new(),
                Status::Running(d) | Status::Failed(d) | Status::Pending(d) => d.clone(),
            };
            println!("{i:>5} {:<8} {} {detail}", s.word(), e.id);
        }
    }
    println!(
        "{n} entries: {} done, {} running, {} failed, {} pending",
        count("done"),
        count("running"),
        count("failed"),
        count("pending")
    );
    if std::io::stderr().is_terminal() {
        let b = indicatif::ProgressBar::new(n as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} done  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_position(count("done") as u64);
        b.abandon_with_message(format!(
            "{} running, {} failed",
            count("running"),
            count("failed")
        ));
    }
    Ok(())
}

fn cmd_run(dir: &Path, index: Option<usize>, block: usize, threads: usize) -> Result<()> {
    let m = Manifest::read(dir)?;
    let i = exec::task_index(index, |k| std::env::var(k).ok())?;
    let range = m.block(i, block).map_err(anyhow::Error::msg)?;
    let runner = Runner::current(threads)?;
    let mut failed = Vec::new();
    for k in range {
        let e = &m.entries[k];
        match exec::run_entry(dir, e, &runner, &|s| eprintln!("{s}"))? {
            Outcome::Done => {}
            Outcome::Failed(msg) => {
                eprintln!("{}: FAILED\n{msg}", e.id);
                failed.push(e.id.clone());
            }
            Outcome::Interrupted => {
                anyhow::bail!("{}: interrupted; run it again to resume", e.id)
            }
        }
    }
    if !failed.is_empty() {
        anyhow::bail!("failed: {}", failed.join(", "));
    }
    Ok(())
}

/// `macacc sweep ...`.
pub fn run(a: &SweepArgs) -> Result<()> {
    match &a.command {
        SweepCommand::Plan { file, output } => {
            let n = plan(file, output)?;
            println!("planned {n} runs in {}", output.display());
            Ok(())
        }
        SweepCommand::Status { dir, quiet } => cmd_status(dir, *quiet),
        SweepCommand::Run {
            dir,
            index,
            block,
            threads,
        } => {
            install_handler();
            cmd_run(dir, *index, *block, *threads)
        }
        SweepCommand::Local { dir, jobs, threads } => {
            install_handler();
            local::run_local(dir, *jobs, &Runner::current(*threads)?)
        }
        SweepCommand::Slurm { dir, opts } => slurm::submit(dir, opts).map(|_| ()),
        SweepCommand::Kubernetes { dir, opts } => kubernetes::write(dir, opts),
    }
}

/// `macacc reproduce`.
pub fn reproduce(a: &reproduce::ReproduceArgs) -> Result<()> {
    install_handler();
    reproduce::run(a)
}
