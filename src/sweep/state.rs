//! The per-run state file (`runs/<id>/sweep-state.json`), written
//! atomically by `macacc sweep run`, and an entry's status derived from it
//! and the run directory's files.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

use super::manifest::Entry;
use crate::io::write_atomic;

/// The state file's name in a run directory.
pub const STATE_FILE: &str = "sweep-state.json";
/// The files `macacc train` writes that the sweep reads.
pub const MODEL_FILE: &str = "model.safetensors";
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";

/// The configuration `macacc sweep run` writes for `macacc train --config`.
pub const INPUT_FILE: &str = "input.toml";

/// How often a runner rewrites its entry's state while a child runs.
pub const HEARTBEAT: std::time::Duration = std::time::Duration::from_secs(30);

/// Why the run directory does not belong to entry `e`: the `input.toml` a
/// runner wrote when it started the run is not the entry's configuration
/// (the manifest was edited, or another sweep's run was put there). Such
/// a run is never reported done nor continued.
pub fn stale(run_dir: &Path, e: &Entry) -> Option<String> {
    let input = run_dir.join(INPUT_FILE);
    let text = std::fs::read_to_string(&input).ok()?;
    (text != e.config).then(|| {
        format!(
            "{} holds a run of another configuration than entry {} of the manifest ({} differs from the entry's config): \
             remove {} to train the entry as planned, or plan the changed settings as a new entry",
            run_dir.display(),
            e.id,
            input.display(),
            run_dir.display()
        )
    })
}

/// What the last `sweep run` of an entry recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// A child is (or was, if its runner was killed) running.
    Running,
    /// Training and every evaluation finished.
    Done,
    /// A child exited with an error.
    Failed,
    /// A child was stopped by a signal (Ctrl-C, kill, a Slurm requeue):
    /// the next run resumes it.
    Interrupted,
}

/// The state file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    pub phase: Phase,
    /// `train`, or `eval-<name>`.
    pub stage: String,
    /// `macacc train` exited 0 and wrote the model.
    pub train_done: bool,
    /// How many times a runner started this entry.
    pub attempts: u32,
    pub host: String,
    pub pid: u32,
    /// Seconds since the Unix epoch of the last update.
    pub updated: u64,
    /// The failing child's stderr tail.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Wall seconds spent in each stage (`train`, `eval-<name>`), summed
    /// over attempts (a resumed run's time adds up).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub seconds: BTreeMap<String, f64>,
}

impl RunState {
    /// A fresh state.
    pub fn new() -> Self {
        RunState {
            phase: Phase::Running,
            stage: "train".to_string(),
            train_done: false,
            attempts: 0,
            host: hostname(),
            pid: std::process::id(),
            updated: now(),
            error: None,
            seconds: BTreeMap::new(),
        }
    }

    /// Read `run_dir/sweep-state.json`: `Ok(None)` when absent, an error
    /// when unreadable or invalid.
    pub fn read(run_dir: &Path) -> anyhow::Result<Option<Self>> {
        let path = run_dir.join(STATE_FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text)
                .map(Some)
                .map_err(|e| anyhow::anyhow!("invalid state file {}: {e}", path.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(anyhow::anyhow!("cannot read {}: {e}", path.display())),
        }
    }

    /// Write it atomically, stamped with this process and time.
    pub fn write(&mut self, run_dir: &Path) -> anyhow::Result<()> {
        self.host = hostname();
        self.pid = std::process::id();
        self.updated = now();
        let json = serde_json::to_string_pretty(self)?;
        write_atomic(&run_dir.join(STATE_FILE), json.as_bytes())
    }
}

impl Default for RunState {
    fn default() -> Self {
        Self::new()
    }
}

fn now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".to_string())
}

/// An entry's status as `sweep status` reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Status {
    Done,
    /// Its runner recorded it running (stage, host, pid).
    Running(String),
    /// The error tail.
    Failed(String),
    /// Not started, or interrupted (then resumable from its checkpoint).
    Pending(String),
}

impl Status {
    pub fn word(&self) -> &'static str {
        match self {
            Status::Done => "done",
            Status::Running(_) => "running",
            Status::Failed(_) => "failed",
            Status::Pending(_) => "pending",
        }
    }
}

/// The evaluation result file of `name`.
pub fn eval_file(name: &str) -> String {
    format!("eval-{name}.json")
}

/// The status of an entry from its run directory.
pub fn status(run_dir: &Path, e: &Entry) -> Status {
    let st = match RunState::read(run_dir) {
        Ok(s) => s,
        Err(x) => return Status::Failed(x.to_string()),
    };
    if let Some(why) = stale(run_dir, e) {
        return Status::Failed(why);
    }
    let Some(st) = st else {
        return Status::Pending(String::new());
    };
    let complete = st.train_done
        && run_dir.join(MODEL_FILE).exists()
        && e.evaluations
            .iter()
            .all(|ev| run_dir.join(eval_file(&ev.name)).exists());
    if complete {
        return Status::Done;
    }
    match st.phase {
        Phase::Running if st.host == hostname() => {
            let holder = lock_holder(run_dir);
            if runner_alive(st.pid) {
                Status::Running(format!("{} on {} pid {}", st.stage, st.host, st.pid))
            } else if let Some(pid) = holder {
                // The runner is gone but its child still trains (a runner
                // of an older macacc, killed outright): not resumable yet.
                Status::Running(format!(
                    "{}: its runner (pid {}) is gone but pid {pid} still holds the run's lock; wait for it or stop it",
                    st.stage, st.pid
                ))
            } else {
                // Killed outright (SIGKILL, a crash): resumes on the next run.
                Status::Pending(format!(
                    "its runner (pid {}) ended in {} without recording it; resumes from its checkpoint",
                    st.pid, st.stage
                ))
            }
        }
        Phase::Running => {
            let age = now().saturating_sub(st.updated);
            if age > STALE_AFTER.as_secs() {
                Status::Pending(format!(
                    "its runner ({} pid {}) recorded {} but has written no heartbeat for {} (runners write one every {} s): \
                     probably dead; a new run resumes it from its checkpoint",
                    st.host,
                    st.pid,
                    st.stage,
                    duration_words(age),
                    HEARTBEAT.as_secs()
                ))
            } else {
                Status::Running(format!(
                    "{} on {} pid {} (heartbeat {} ago)",
                    st.stage,
                    st.host,
                    st.pid,
                    duration_words(age)
                ))
            }
        }
        Phase::Failed => Status::Failed(format!(
            "{}: {}",
            st.stage,
            st.error
                .as_deref()
                .unwrap_or("")
                .lines()
                .last()
                .unwrap_or("")
        )),
        Phase::Done => Status::Pending("trained; an evaluation is missing".to_string()),
        Phase::Interrupted => {
            let resumable = run_dir.join(CHECKPOINT_FILE).exists();
            Status::Pending(format!(
                "interrupted in {}{}",
                st.stage,
                if resumable {
                    ", resumes from its checkpoint"
                } else {
                    ""
                }
            ))
        }
    }
}

/// A runner on another host with no heartbeat for this long is taken for
/// dead (ten missed heartbeats).
pub const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(300);

fn duration_words(s: u64) -> String {
    match s {
        0..120 => format!("{s} s"),
        120..7200 => format!("{} min", s / 60),
        _ => format!("{:.1} h", s as f64 / 3600.0),
    }
}

/// Whether `pid` on this host is a sweep runner (and not a process that
/// reused the pid of a dead one): its command line names a sweep command.
fn runner_alive(pid: u32) -> bool {
    let Ok(raw) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
        return false;
    };
    raw.split(|&b| b == 0)
        .any(|a| a == b"sweep" || a == b"reproduce")
}

/// The pid holding the run directory's lock (`.lock`, flock) on this host,
/// from /proc/locks, without taking the lock (which would race a starting
/// writer).
pub fn lock_holder(run_dir: &Path) -> Option<u32> {
    use std::os::unix::fs::MetadataExt;
    let md = std::fs::metadata(run_dir.join(".lock")).ok()?;
    let want = (
        u64::from(libc::major(md.dev())),
        u64::from(libc::minor(md.dev())),
        md.ino(),
    );
    let locks = std::fs::read_to_string("/proc/locks").ok()?;
    // "1: FLOCK  ADVISORY  WRITE 1234 08:01:5678 0 EOF": device in hex,
    // inode in decimal.
    locks.lines().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        let (kind, pid, id) = (f.get(1)?, f.get(4)?, f.get(5)?);
        let mut parts = id.split(':');
        let maj = u64::from_str_radix(parts.next()?, 16).ok()?;
        let min = u64::from_str_radix(parts.next()?, 16).ok()?;
        let ino: u64 = parts.next()?.parse().ok()?;
        (*kind == "FLOCK" && (maj, min, ino) == want).then(|| pid.parse().ok())?
    })
}
