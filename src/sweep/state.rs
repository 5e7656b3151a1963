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
        // A runner on this host whose process is gone was killed outright
        // (SIGKILL, a crash): the entry resumes on the next run.
        Phase::Running
            if st.host == hostname() && !Path::new(&format!("/proc/{}", st.pid)).exists() =>
        {
            Status::Pending(format!(
                "its runner (pid {}) ended in {} without recording it; resumes from its checkpoint",
                st.pid, st.stage
            ))
        }
        Phase::Running => Status::Running(format!("{} on {} pid {}", st.stage, st.host, st.pid)),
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
