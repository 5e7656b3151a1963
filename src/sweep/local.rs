//! `macacc sweep local`: every unfinished entry on this machine, N at a
//! time. Ctrl-C or SIGTERM stops the children (their entries are recorded
//! as interrupted); running the command again resumes them.

use anyhow::{Result, bail};
use std::io::IsTerminal;
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::exec::{CANCEL, Outcome, Runner, run_entry};
use super::manifest::Manifest;
use super::state::{Status, status};

/// Run every entry of the sweep in `dir` that is not done, `jobs` at a time.
pub fn run_local(dir: &Path, jobs: usize, runner: &Runner) -> Result<()> {
    check_jobs(jobs)?;
    let m = Manifest::read(dir)?;
    let mut todo: Vec<usize> = (0..m.entries.len())
        .filter(|&i| status(&Manifest::run_dir(dir, &m.entries[i]), &m.entries[i]) != Status::Done)
        .collect();
    longest_first(&mut todo, &m.entries);
    let n = m.entries.len();
    if todo.is_empty() {
        eprintln!("all {n} entries are done");
        return Ok(());
    }
    eprintln!(
        "{} of {n} entries to run, {jobs} at a time ({} thread(s) each)",
        todo.len(),
        runner.threads
    );
    let bar = std::io::stderr().is_terminal().then(|| {
        let b = indicatif::ProgressBar::new(todo.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} runs  elapsed {elapsed}  eta {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });
    let log = |s: String| match &bar {
        Some(b) => b.println(s),
        None => eprintln!("{s}"),
    };
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<(String, Outcome)>> = Mutex::new(Vec::new());
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..jobs.min(todo.len()) {
            s.spawn(|| {
                loop {
                    if CANCEL.load(Ordering::SeqCst) {
                        break;
                    }
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&i) = todo.get(k) else { break };
                    let e = &m.entries[i];
                    match run_entry(dir, e, runner, &log) {
                        Ok(o) => {
                            if let Outcome::Failed(msg) = &o {
                                log(format!("{}: FAILED\n{msg}", e.id));
                            }
                            if let Ok(mut r) = results.lock() {
                                r.push((e.id.clone(), o));
                            }
                        }
                        Err(x) => {
                            log(format!("{}: {x:#}", e.id));
                            if let Ok(mut f) = first_error.lock() {
                                f.get_or_insert(x);
                            }
                        }
                    }
                    if let Some(b) = &bar {
                        b.inc(1);
                    }
                }
            });
        }
    });
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if let Some(x) = first_error.into_inner().ok().flatten() {
        return Err(x);
    }
    let results = results.into_inner().unwrap_or_default();
    let count = |want: fn(&Outcome) -> bool| results.iter().filter(|(_, o)| want(o)).count();
    let done = count(|o| *o == Outcome::Done);
    let failed = count(|o| matches!(o, Outcome::Failed(_)));
    if CANCEL.load(Ordering::SeqCst) || count(|o| *o == Outcome::Interrupted) > 0 {
        bail!(
            "interrupted: {} of {} entries unfinished; run the same command again to resume them",
            todo.len() - done,
            todo.len()
        );
    }
    if failed > 0 {
        bail!(
            "{failed} of {} entries failed; see `macacc sweep status {}` and the runs' *.log files",
            todo.len(),
            dir.display()
        );
    }
    eprintln!("all {n} entries are done");
    Ok(())
}

/// The most entries `sweep local` runs at once (each is a thread here
/// and a process tree).
pub const MAX_JOBS: usize = 1024;

/// Refuse a `-j` that cannot be meant.
pub fn check_jobs(jobs: usize) -> Result<()> {
    if jobs == 0 || jobs > MAX_JOBS {
        bail!("-j {jobs}: allowed 1..={MAX_JOBS} entries at a time");
    }
    Ok(())
}

/// Put the longest entries first (manifest order among equals): the last
/// runs to start are then the short ones, so no slot idles long while
/// another finishes a long run. The order changes no result.
fn longest_first(todo: &mut [usize], entries: &[super::manifest::Entry]) {
    let work: Vec<f64> = entries.iter().map(|e| estimated_work(&e.config)).collect();
    todo.sort_by(|&a, &b| work[b].total_cmp(&work[a]));
}

/// A run's expected cost, for ordering only: training steps times agents,
/// and twice that for quantized consensus (its messages cost about as much
/// as the learning on the platoon). 0 when the configuration does not read.
fn estimated_work(config_toml: &str) -> f64 {
    use crate::config::{Config, Environment};
    let Ok(cfg) = Config::from_toml(config_toml, "of a sweep entry") else {
        return 0.0;
    };
    let agents = match cfg.environment {
        Environment::Cacc => cfg.env.vehicles as f64,
        // The grid's 25 signals, and SUMO's time besides.
        Environment::Atsc => 25.0 * 4.0,
    };
    let quantized = if cfg.consensus.quantize > 0 { 2.0 } else { 1.0 };
    cfg.train.steps as f64 * agents * quantized
}

#[cfg(test)]
mod tests {
    use super::{estimated_work, longest_first};
    use crate::sweep::manifest::Entry;

    #[test]
    fn bigger_platoons_and_quantized_runs_are_estimated_longer() {
        let w = |s: &str| estimated_work(s);
        let base = w("[env]\nvehicles = 8\n[train]\nsteps = 1000\n");
        assert_eq!(base, 8000.0);
        assert_eq!(w("[env]\nvehicles = 12\n[train]\nsteps = 1000\n"), 12_000.0);
        assert_eq!(
            w("[env]\nvehicles = 8\n[train]\nsteps = 1000\n[consensus]\nquantize = 1\n"),
            16_000.0
        );
        assert_eq!(w("not toml ["), 0.0);
    }

    #[test]
    fn the_longest_entries_run_first_and_equals_keep_their_order() {
        let entry = |vehicles: u32, quantize: u32| Entry {
            id: format!("v{vehicles}q{quantize}"),
            values: Default::default(),
            config: format!(
                "[env]\nvehicles = {vehicles}\n[train]\nsteps = 100\n[consensus]\nquantize = {quantize}\n"
            ),
            evaluations: Vec::new(),
            config_hash: None,
        };
        let entries = [
            entry(8, 0),
            entry(2, 0),
            entry(12, 0),
            entry(8, 1),
            entry(8, 0),
        ];
        let mut todo = vec![0, 1, 2, 3, 4];
        longest_first(&mut todo, &entries);
        // 8x2 = 16 (quantized), 12, then the two 8s in manifest order, 2.
        assert_eq!(todo, [3, 2, 0, 4, 1]);
    }
}
