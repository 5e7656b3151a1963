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

/// How a sweep is planned.
#[derive(Debug, Clone)]
pub struct PlanOptions {
    /// Add to the sweep already planned in the directory, keeping its
    /// entries (ids, settings and runs); without it a different plan into
    /// a planned directory is refused.
    pub extend: bool,
    /// The most runs the sweep may expand to.
    pub max_entries: usize,
    /// Check every run's memory estimate against this many bytes (the
    /// training machines'); absent: no memory check, `train` makes it.
    pub assume_memory: Option<u64>,
}

impl Default for PlanOptions {
    fn default() -> Self {
        PlanOptions {
            extend: false,
            max_entries: spec::DEFAULT_MAX_ENTRIES,
            assume_memory: None,
        }
    }
}

/// What planning did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Planned {
    /// Entries in the manifest now.
    pub total: usize,
    /// Ids added by this plan.
    pub added: Vec<String>,
    /// Ids of the existing manifest kept (with `extend`).
    pub kept: Vec<String>,
    /// Kept ids the new plan does not list (with `extend`).
    pub kept_not_in_plan: Vec<String>,
    /// Kept ids the new plan lists with other settings (with `extend`): the
    /// old settings stay, as the id's runs were made with them.
    pub kept_changed: Vec<String>,
    /// Kept ids (same configuration) to which the new plan added
    /// evaluations of new names (with `extend`), with how many: the next
    /// run makes only those, on the trained model.
    pub evaluations_added: Vec<(String, usize)>,
    /// The directory already held exactly this plan: nothing was written.
    pub unchanged: bool,
}

impl Planned {
    /// One line per fact, for the command line.
    pub fn describe(&self, dir: &Path) -> String {
        let few = |ids: &[String]| {
            let mut s = ids.iter().take(8).cloned().collect::<Vec<_>>().join(", ");
            if ids.len() > 8 {
                s += &format!(", ... ({} in all)", ids.len());
            }
            s
        };
        if self.unchanged {
            return format!(
                "{} already holds this plan ({} runs): nothing changed",
                dir.display(),
                self.total
            );
        }
        let mut s = format!("planned {} runs in {}", self.total, dir.display());
        if !self.kept.is_empty() {
            s += &format!(
                "\nkept the {} existing entries with their ids and runs; added {}{}",
                self.kept.len(),
                self.added.len(),
                if self.added.is_empty() {
                    String::new()
                } else {
                    format!(": {}", few(&self.added))
                }
            );
        }
        if !self.kept_not_in_plan.is_empty() {
            s += &format!(
                "\nkept {} entries the new plan does not list: {}",
                self.kept_not_in_plan.len(),
                few(&self.kept_not_in_plan)
            );
        }
        if !self.evaluations_added.is_empty() {
            let ids: Vec<String> = self
                .evaluations_added
                .iter()
                .map(|(i, _)| i.clone())
                .collect();
            let n: usize = self.evaluations_added.iter().map(|(_, k)| k).sum();
            s += &format!(
                "\nadded {n} evaluations to {} kept entries of the same configuration (made on their trained models): {}",
                ids.len(),
                few(&ids)
            );
        }
        if !self.kept_changed.is_empty() {
            s += &format!(
                "\nkept the planned settings of {} entries the new plan lists with other settings (their runs were made with the old ones): {}",
                self.kept_changed.len(),
                few(&self.kept_changed)
            );
        }
        s
    }
}

/// Plan `file` into `dir` with the default options; the number of runs.
pub fn plan(file: &Path, dir: &Path) -> Result<usize> {
    plan_with(file, dir, &PlanOptions::default()).map(|p| p.total)
}

/// Plan `file` into `dir`.
pub fn plan_with(file: &Path, dir: &Path, o: &PlanOptions) -> Result<Planned> {
    let text = read_sweep_file(file)?;
    plan_text(&text, &file.display().to_string(), dir, o)
}

/// The sweep file's text, refusing what is not a regular file of at most
/// 16 MB (a FIFO or a device would hang or exhaust the planner).
fn read_sweep_file(file: &Path) -> Result<String> {
    const LIMIT: u64 = 16 << 20;
    let bytes = crate::io::read_bounded(file, LIMIT)
        .with_context(|| format!("cannot read sweep file {}", file.display()))?;
    String::from_utf8(bytes).with_context(|| format!("sweep file {} is not UTF-8", file.display()))
}

/// Plan the sweep text `text` into `dir`: validated entirely (every run's
/// configuration, the entry count, the memory when asked) before anything
/// is written.
pub fn plan_text(text: &str, origin: &str, dir: &Path, o: &PlanOptions) -> Result<Planned> {
    let bar = planning_bar();
    let runs = spec::expand_with(text, origin, o.max_entries, &|k, n| {
        if let Some(b) = &bar {
            b.set_length(n as u64);
            b.set_position(k as u64);
        }
    })?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if let Some(have) = o.assume_memory {
        for r in &runs {
            r.config
                .check_memory(Some(have))
                .with_context(|| format!("sweep run {}", r.id))?;
        }
    }
    let new = Manifest::new(&runs);
    if !dir.join(manifest::MANIFEST_FILE).exists() {
        new.write(dir)?;
        return Ok(Planned {
            total: new.entries.len(),
            added: new.entries.iter().map(|e| e.id.clone()).collect(),
            ..Planned::default()
        });
    }
    let old = Manifest::read(dir).with_context(|| {
        format!(
            "{} already holds a sweep whose manifest cannot be read; plan into another directory",
            dir.display()
        )
    })?;
    if old.entries == new.entries {
        return Ok(Planned {
            total: old.entries.len(),
            unchanged: true,
            ..Planned::default()
        });
    }
    let old_ids: std::collections::HashMap<&str, &manifest::Entry> =
        old.entries.iter().map(|e| (e.id.as_str(), e)).collect();
    let new_ids: std::collections::HashSet<&str> =
        new.entries.iter().map(|e| e.id.as_str()).collect();
    let added: Vec<&manifest::Entry> = new
        .entries
        .iter()
        .filter(|e| !old_ids.contains_key(e.id.as_str()))
        .collect();
    let not_in_plan: Vec<String> = old
        .entries
        .iter()
        .filter(|e| !new_ids.contains(e.id.as_str()))
        .map(|e| e.id.clone())
        .collect();
    // A kept entry of the same configuration may gain evaluations of new
    // names: they do not change what its id trained, so they are added
    // (with `extend`). Any other difference keeps the old settings.
    let mut merged_evals: Vec<(usize, Vec<spec::EvalRun>)> = Vec::new();
    let mut changed: Vec<String> = Vec::new();
    let old_pos: std::collections::HashMap<&str, usize> = old
        .entries
        .iter()
        .enumerate()
        .map(|(i, e)| (e.id.as_str(), i))
        .collect();
    for e in &new.entries {
        let Some(&i) = old_pos.get(e.id.as_str()) else {
            continue;
        };
        let o = &old.entries[i];
        if o.config == e.config && o.evaluations == e.evaluations {
            continue;
        }
        let extra: Vec<spec::EvalRun> = e
            .evaluations
            .iter()
            .filter(|v| !o.evaluations.iter().any(|w| w.name == v.name))
            .cloned()
            .collect();
        let same_shared = e
            .evaluations
            .iter()
            .filter(|v| o.evaluations.iter().any(|w| w.name == v.name))
            .all(|v| o.evaluations.iter().any(|w| w == v));
        if o.config == e.config && same_shared && !extra.is_empty() {
            merged_evals.push((i, extra));
        } else if !(o.config == e.config && same_shared) {
            changed.push(e.id.clone());
        }
    }
    if !o.extend {
        anyhow::bail!(
            "{} already holds a planned sweep of {} entries and this plan differs ({} new, {} of the planned not in it, {} with other settings): \
             planning over it would silently change what its ids mean. Give --extend to add the new entries and keep every planned one \
             (ids, settings, runs), or plan into another directory",
            dir.display(),
            old.entries.len(),
            added.len(),
            not_in_plan.len(),
            changed.len()
        );
    }
    let mut merged = old.clone();
    let mut evaluations_added = Vec::new();
    for (i, extra) in merged_evals {
        let e = &mut merged.entries[i];
        evaluations_added.push((e.id.clone(), extra.len()));
        e.evaluations.extend(extra);
        if e.config_hash.is_some() {
            e.config_hash = Some(e.content_hash());
        }
    }
    merged.entries.extend(added.iter().map(|e| (*e).clone()));
    merged.write(dir)?;
    Ok(Planned {
        total: merged.entries.len(),
        added: added.iter().map(|e| e.id.clone()).collect(),
        kept: old.entries.iter().map(|e| e.id.clone()).collect(),
        kept_not_in_plan: not_in_plan,
        kept_changed: changed,
        evaluations_added,
        unchanged: false,
    })
}

/// A progress bar for planning, on a terminal only.
fn planning_bar() -> Option<indicatif::ProgressBar> {
    std::io::stderr().is_terminal().then(|| {
        let b = indicatif::ProgressBar::new(0);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "planning {bar:40} {pos}/{len} runs  eta {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    })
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
    crate::procs::check_threads(threads, "--threads").map_err(anyhow::Error::msg)?;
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
    crate::procs::check_threads(threads, "--threads").map_err(anyhow::Error::msg)?;
    local::check_jobs(jobs)?;
    install_handler();
    local::run_local(dir, jobs, &Runner::current(threads)?)
}

/// `macacc reproduce`.
pub fn reproduce(a: &reproduce::ReproduceRequest) -> Result<()> {
    install_handler();
    reproduce::run(a)
}
