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
use std::io::IsTerminal;
use std::path::Path;
use std::sync::atomic::Ordering;

use exec::{CANCEL, Outcome, Runner};
use manifest::Manifest;
use state::Status;

/// Stop children on Ctrl-C / SIGTERM (once per process).
pub fn install_handler() {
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

/// `macacc sweep status`: one line per entry (unless `quiet`) and the counts.
pub fn status(dir: &Path, quiet: bool) -> Result<()> {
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

/// `macacc sweep run`: the entries of block `index` (default: the array
/// task's index from the environment), `threads` threads per child.
pub fn run_block(dir: &Path, index: Option<usize>, block: usize, threads: usize) -> Result<()> {
    install_handler();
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

/// `macacc sweep local`: every unfinished entry here, `jobs` at a time.
pub fn run_local(dir: &Path, jobs: usize, threads: usize) -> Result<()> {
    install_handler();
    local::run_local(dir, jobs, &Runner::current(threads)?)
}

/// `macacc reproduce`.
pub fn reproduce(a: &reproduce::ReproduceRequest) -> Result<()> {
    install_handler();
    reproduce::run(a)
}
