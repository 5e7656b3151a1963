//! Running one sweep entry: `macacc train` (new, or `--resume` from a
//! checkpoint, or nothing when it finished) and then each evaluation,
//! every one as a child process of this same binary.

use anyhow::{Context, Result};
use std::io::{Read, Seek, SeekFrom};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::manifest::{Entry, Manifest};
use super::state::{CHECKPOINT_FILE, MODEL_FILE, Phase, RunState, eval_file};
use crate::io::write_atomic;

/// Set by the Ctrl-C / SIGTERM handler: runners stop their children and
/// record the entry as interrupted.
pub static CANCEL: AtomicBool = AtomicBool::new(false);

pub use super::state::{HEARTBEAT, INPUT_FILE, stale};

/// How an entry's run ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Trained and evaluated (now or before).
    Done,
    /// A child failed; its stderr tail.
    Failed(String),
    /// Stopped by a signal; rerun to resume.
    Interrupted,
}

/// How children are run.
#[derive(Debug, Clone)]
pub struct Runner {
    /// The macacc binary (this one).
    pub exe: PathBuf,
    /// RAYON_NUM_THREADS of every child.
    pub threads: usize,
}

impl Runner {
    /// Children run this same executable.
    pub fn current(threads: usize) -> Result<Self> {
        let exe = std::env::current_exe().context("cannot find the macacc executable")?;
        Ok(Runner { exe, threads })
    }
}

/// The array index of this task: `--index`, else `SLURM_ARRAY_TASK_ID`,
/// else `JOB_COMPLETION_INDEX` (Kubernetes Indexed Job), read through `var`.
pub fn task_index(flag: Option<usize>, var: impl Fn(&str) -> Option<String>) -> Result<usize> {
    if let Some(i) = flag {
        return Ok(i);
    }
    for name in ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"] {
        if let Some(v) = var(name) {
            return v
                .trim()
                .parse()
                .with_context(|| format!("{name}={v:?} is not an index: allowed an integer >= 0"));
        }
    }
    anyhow::bail!(
        "no index: give --index I, or run inside a Slurm job array (SLURM_ARRAY_TASK_ID) \
         or a Kubernetes Indexed Job (JOB_COMPLETION_INDEX)"
    )
}

/// Run entry `e` of the sweep in `dir`; `log` receives progress lines.
pub fn run_entry(dir: &Path, e: &Entry, runner: &Runner, log: &dyn Fn(String)) -> Result<Outcome> {
    let run_dir = Manifest::run_dir(dir, e);
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("cannot create {}", run_dir.display()))?;
    let mut st = RunState::read(&run_dir)?.unwrap_or_default();
    st.attempts += 1;
    st.error = None;
    let start = Instant::now();
    if let Some(why) = stale(&run_dir, e) {
        return fail(&run_dir, &mut st, why);
    }

    if !(st.train_done && run_dir.join(MODEL_FILE).exists()) {
        st.train_done = false;
        let mut args: Vec<String> = vec!["train".into()];
        if !run_dir.join(CHECKPOINT_FILE).exists() && run_dir.join(MODEL_FILE).exists() {
            // A model without a checkpoint (the disk filled, or a kill,
            // between the two writes): not resumable, so start over.
            let removed = restart_from_scratch(&run_dir)?;
            log(format!(
                "{}: no checkpoint to resume from; restarting from scratch (removed {})",
                e.id,
                removed.join(", ")
            ));
        }
        let what = if run_dir.join(CHECKPOINT_FILE).exists() {
            args.extend(["--resume".into(), run_dir.display().to_string()]);
            "resuming train"
        } else {
            let input = run_dir.join(INPUT_FILE);
            write_atomic(&input, e.config.as_bytes())?;
            args.extend([
                "--config".into(),
                input.display().to_string(),
                "--output".into(),
                run_dir.display().to_string(),
            ]);
            "train"
        };
        log(format!("{}: {what}", e.id));
        match step(&run_dir, &mut st, "train", &args, runner)? {
            Outcome::Done if run_dir.join(MODEL_FILE).exists() => {
                st.train_done = true;
                st.write(&run_dir)?;
            }
            Outcome::Done => {
                return fail(
                    &run_dir,
                    &mut st,
                    format!("macacc train exited 0 but wrote no {MODEL_FILE}"),
                );
            }
            other => return Ok(other),
        }
    }
    for ev in &e.evaluations {
        let out = run_dir.join(eval_file(&ev.name));
        if out.exists() {
            continue;
        }
        let mut args: Vec<String> = vec!["evaluate".into(), "--run".into()];
        args.push(run_dir.display().to_string());
        args.extend(ev.args());
        args.extend(["--output".into(), out.display().to_string()]);
        log(format!("{}: evaluate {}", e.id, ev.name));
        match step(
            &run_dir,
            &mut st,
            &format!("eval-{}", ev.name),
            &args,
            runner,
        )? {
            Outcome::Done => {}
            other => return Ok(other),
        }
    }
    st.phase = Phase::Done;
    st.stage = "done".into();
    st.write(&run_dir)?;
    log(format!(
        "{}: done ({:.1} s)",
        e.id,
        start.elapsed().as_secs_f64()
    ));
    Ok(Outcome::Done)
}

/// Remove what a run without a usable checkpoint left (its training
/// outputs and evaluations), keeping the sweep's state and logs; the names
/// removed. Refused while another process holds the run's lock.
fn restart_from_scratch(run_dir: &Path) -> Result<Vec<String>> {
    let _lock = crate::io::DirLock::acquire(run_dir)?;
    let mut removed = Vec::new();
    let mut names: Vec<_> = std::fs::read_dir(run_dir)
        .with_context(|| format!("cannot list {}", run_dir.display()))?
        .filter_map(|d| d.ok())
        .collect();
    names.sort_by_key(|d| d.file_name());
    for d in names {
        let name = d.file_name().to_string_lossy().into_owned();
        let keep = name == super::state::STATE_FILE
            || name == INPUT_FILE
            || name == ".lock"
            || name.ends_with(".log");
        if keep {
            continue;
        }
        let p = d.path();
        let r = if d.file_type().is_ok_and(|t| t.is_dir()) {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        r.with_context(|| format!("cannot remove {} to restart the run", p.display()))?;
        removed.push(name);
    }
    Ok(removed)
}

fn fail(run_dir: &Path, st: &mut RunState, msg: String) -> Result<Outcome> {
    st.phase = Phase::Failed;
    st.error = Some(msg.clone());
    st.write(run_dir)?;
    Ok(Outcome::Failed(msg))
}

/// One child: record the stage, run it with its output appended to
/// `<stage>.log`, record how it ended.
fn step(
    run_dir: &Path,
    st: &mut RunState,
    stage: &str,
    args: &[String],
    runner: &Runner,
) -> Result<Outcome> {
    st.phase = Phase::Running;
    st.stage = stage.to_string();
    st.write(run_dir)?;
    let log_path = run_dir.join(format!("{stage}.log"));
    let t0 = Instant::now();
    // The state's time stamp is the runner's heartbeat: `sweep status`
    // on another host tells a live runner from a dead one by it.
    let mut beat = || {
        let _ = st.write(run_dir);
    };
    let outcome = run_child(&runner.exe, args, runner.threads, &log_path, &mut beat)?;
    *st.seconds.entry(stage.to_string()).or_default() += t0.elapsed().as_secs_f64();
    match &outcome {
        Outcome::Done => {}
        Outcome::Failed(msg) => {
            return fail(run_dir, st, format!("`macacc {}` failed:\n{msg}", args[0]));
        }
        Outcome::Interrupted => {
            st.phase = Phase::Interrupted;
            st.write(run_dir)?;
        }
    }
    Ok(outcome)
}

/// How long a stopped child may take to exit after SIGTERM before SIGKILL.
const STOP_GRACE: Duration = Duration::from_secs(20);

/// Run `exe args` with RAYON_NUM_THREADS=`threads`, stdout and stderr
/// appended to `log_path`, `heartbeat` called every [`HEARTBEAT`]. The
/// child is in its own process group and gets SIGTERM when this process
/// dies (even by SIGKILL); when [`CANCEL`] is set its group gets SIGTERM,
/// then SIGKILL after a grace period.
pub fn run_child(
    exe: &Path,
    args: &[String],
    threads: usize,
    log_path: &Path,
    heartbeat: &mut dyn FnMut(),
) -> Result<Outcome> {
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    let offset = log.seek(SeekFrom::End(0)).unwrap_or(0);
    let err_log = log
        .try_clone()
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    let mut cmd = Command::new(exe);
    cmd.args(args)
        .env("RAYON_NUM_THREADS", threads.max(1).to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err_log);
    crate::procs::tie_to_parent(&mut cmd, true);
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start {}", exe.display()))?;
    let mut last_beat = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break s;
        }
        if CANCEL.load(Ordering::SeqCst) {
            let pid = child.id();
            crate::procs::terminate_group(pid, STOP_GRACE, || matches!(child.try_wait(), Ok(None)));
            let _ = child.wait();
            return Ok(Outcome::Interrupted);
        }
        if last_beat.elapsed() >= HEARTBEAT {
            heartbeat();
            last_beat = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    if status.success() {
        return Ok(Outcome::Done);
    }
    if status.signal().is_some() {
        // Killed from outside (Ctrl-C, kill, Slurm): resumable, not failed.
        return Ok(Outcome::Interrupted);
    }
    Ok(Outcome::Failed(tail(log_path, offset, status.code())))
}

/// The last lines this child wrote to its log.
fn tail(path: &Path, offset: u64, code: Option<i32>) -> String {
    let mut text = String::new();
    if let Ok(mut f) = std::fs::File::open(path) {
        let _ = f.seek(SeekFrom::Start(offset));
        let mut bytes = Vec::new();
        let _ = f.read_to_end(&mut bytes);
        text = String::from_utf8_lossy(&bytes).into_owned();
    }
    let lines: Vec<&str> = text.lines().collect();
    let keep = &lines[lines.len().saturating_sub(12)..];
    format!(
        "exit status {}; last lines of {}:\n{}",
        code.map_or("?".to_string(), |c| c.to_string()),
        path.display(),
        keep.join("\n")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let v: Vec<(String, String)> = pairs
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect();
        move |k| v.iter().find(|(a, _)| a == k).map(|(_, b)| b.clone())
    }

    #[test]
    fn index_comes_from_the_flag_then_slurm_then_kubernetes() {
        let both = env(&[("SLURM_ARRAY_TASK_ID", "4"), ("JOB_COMPLETION_INDEX", "7")]);
        assert_eq!(task_index(Some(2), &both).unwrap(), 2);
        assert_eq!(task_index(None, &both).unwrap(), 4);
        assert_eq!(
            task_index(None, env(&[("JOB_COMPLETION_INDEX", "7")])).unwrap(),
            7
        );
        let e = task_index(None, env(&[])).unwrap_err().to_string();
        assert!(
            e.contains("--index") && e.contains("SLURM_ARRAY_TASK_ID"),
            "{e}"
        );
        let e = task_index(None, env(&[("SLURM_ARRAY_TASK_ID", "x")]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("SLURM_ARRAY_TASK_ID"), "{e}");
    }
}
