//! A sweep on a real Slurm cluster (scripts/components/30-slurm.sh starts
//! a one-node one): `macacc sweep slurm` submits the job array, one task is
//! requeued in the middle of its training, and every run's model, curve and
//! evaluations must equal, byte for byte, those of `macacc sweep local`.
//!
//! `macacc reproduce --slurm` runs the paper's grid (at a few hundred
//! steps) there too, and its aggregation job's report must hold the same
//! tables as a local reproduce.
//!
//! Under CI=true (or MACACC_SLURM=1, exported by the component script) a
//! missing cluster fails the tests; otherwise they are skipped.

mod common;

use common::{assert_equals_sweep_local, bin, ok_stdout as ok, plan_sweep, small_sweep, wait_for};
use macacc::sweep::manifest::Manifest;
use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use std::time::Instant;

/// One test at a time on the cluster's two slots (the requeue test waits
/// on its own task's timing).
static CLUSTER: Mutex<()> = Mutex::new(());

/// Whether the test may run: a controller answers, or (outside CI) skip.
fn cluster_or_skip() -> bool {
    if slurm_answers() {
        return true;
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true")
            && std::env::var("MACACC_SLURM").as_deref() != Ok("1"),
        "no Slurm controller answers `scontrol ping` under CI=true (or with MACACC_SLURM=1): scripts/components/30-slurm.sh should have started one"
    );
    eprintln!("skipped: no Slurm controller answers (scripts/slurm-local.sh start makes one)");
    false
}

/// Wait until none of `jobs` is in the queue.
fn wait_for_jobs(secs: u64, jobs: &[&str]) {
    wait_for(secs, "the jobs to finish", || {
        let out = Command::new("squeue")
            .args(["-h", "-j", &jobs.join(",")])
            .output();
        out.is_ok_and(|o| o.status.success() && o.stdout.iter().all(u8::is_ascii_whitespace))
    });
}

fn slurm_answers() -> bool {
    // `scontrol ping` fails at once when no controller is up.
    Command::new("scontrol")
        .arg("ping")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Cancels the submitted jobs if the test ends early.
struct Cancel(Vec<String>);
impl Drop for Cancel {
    fn drop(&mut self) {
        if !self.0.is_empty() {
            let _ = Command::new("scancel").args(&self.0).output();
        }
    }
}

fn plan(dir: &Path) -> Manifest {
    plan_sweep(&small_sweep(60_000, 3000), dir)
}

#[test]
fn a_slurm_sweep_with_a_requeued_task_equals_sweep_local() {
    if !cluster_or_skip() {
        return;
    }
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let start = Instant::now();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m = plan(a.path());
    assert_eq!(plan(b.path()), m);

    ok(
        "sweep slurm",
        bin()
            .args(["sweep", "slurm", "--max-parallel", "2"])
            .arg(a.path())
            .output(),
    );
    let jobs: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.path().join("slurm/jobs.json")).unwrap()).unwrap();
    let array = jobs["array"].as_str().unwrap().to_string();
    let aggregate = jobs["aggregate"].as_str().unwrap().to_string();
    assert_eq!(jobs["tasks"], 4);
    let _cancel = Cancel(vec![array.clone(), aggregate.clone()]);

    // Task 0 (macacc, seed 1): requeue it once it has checkpointed.
    let r0 = Manifest::run_dir(a.path(), &m.entries[0]);
    wait_for(300, "task 0's first checkpoint", || {
        r0.join("checkpoint.safetensors").exists()
    });
    let task = format!("{array}_0");
    ok(
        "scontrol requeue",
        Command::new("scontrol").args(["requeue", &task]).output(),
    );
    assert!(
        !r0.join("model.safetensors").exists(),
        "task 0 finished before the requeue: lengthen its run"
    );
    // Slurm holds a requeued job for about two minutes (its BeginTime is
    // set once the requeue completes, asynchronously): start it now.
    let log0_path = a.path().join("slurm/logs/task-0.out");
    wait_for(120, "the requeued task to start again", || {
        let reason = Command::new("squeue")
            .args(["-h", "-j", &task, "-o", "%r"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default();
        if reason == "BeginTime" {
            let _ = Command::new("scontrol")
                .args(["update", &format!("JobId={task}"), "StartTime=now"])
                .output();
        }
        std::fs::read_to_string(&log0_path).is_ok_and(|t| t.contains("restart 1"))
    });
    wait_for_jobs(600, &[&array, &aggregate]);

    let log0 = std::fs::read_to_string(&log0_path).unwrap();
    assert!(
        log0.contains("restart 1"),
        "task 0 was not requeued:\n{log0}"
    );
    assert!(
        log0.contains("resuming train"),
        "task 0 did not resume:\n{log0}"
    );
    let agg = std::fs::read_to_string(a.path().join("slurm/aggregate.out")).unwrap();
    assert!(
        agg.contains("4 entries: 4 done, 0 running, 0 failed, 0 pending"),
        "{agg}"
    );
    let slurm_secs = start.elapsed().as_secs_f64();

    assert_equals_sweep_local(a.path(), b.path(), &m, "Slurm and local runs");
    eprintln!(
        "slurm sweep with a requeue: {slurm_secs:.1} s; whole test {:.1} s",
        start.elapsed().as_secs_f64()
    );
}

#[test]
fn reproduce_on_slurm_reports_what_a_local_reproduce_reports() {
    if !cluster_or_skip() {
        return;
    }
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let args = ["reproduce", "--seeds", "1", "--steps", "240"];
    ok(
        "reproduce --slurm",
        bin()
            .args(args)
            .args(["--slurm", "--block", "8", "--max-parallel", "2", "--output"])
            .arg(a.path())
            .output(),
    );
    let jobs: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.path().join("slurm/jobs.json")).unwrap()).unwrap();
    assert_eq!(jobs["tasks"], 4, "32 entries at 8 per task");
    let (array, aggregate) = (
        jobs["array"].as_str().unwrap().to_string(),
        jobs["aggregate"].as_str().unwrap().to_string(),
    );
    let _cancel = Cancel(vec![array.clone(), aggregate.clone()]);
    wait_for_jobs(600, &[&array, &aggregate]);
    let agg = std::fs::read_to_string(a.path().join("slurm/aggregate.out")).unwrap();
    assert!(
        agg.contains("32 entries: 32 done, 0 running, 0 failed, 0 pending"),
        "{agg}"
    );

    ok(
        "reproduce --local",
        bin()
            .args(args)
            .args(["--local", "-j", "2", "--output"])
            .arg(b.path())
            .output(),
    );
    let names = |d: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d.join("report/tables"))
            .unwrap_or_else(|e| panic!("{}: no report tables: {e}", d.display()))
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let tables = names(a.path());
    assert_eq!(tables, names(b.path()));
    assert!(tables.len() >= 9, "{tables:?}");
    for t in &tables {
        let (x, y) = (
            std::fs::read(a.path().join("report/tables").join(t)).unwrap(),
            std::fs::read(b.path().join("report/tables").join(t)).unwrap(),
        );
        assert!(
            x == y,
            "{t} differs between the Slurm and the local reproduce"
        );
    }
}
