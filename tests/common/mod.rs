//! Helpers shared by the sweep tests (each test file is its own crate and
//! uses a part of them).
#![allow(dead_code)]

use macacc::sweep::manifest::Manifest;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// This build's binary, without an array index inherited from the caller.
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_macacc"));
    c.env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("JOB_COMPLETION_INDEX");
    c
}

/// The stdout of a command that must succeed.
pub fn ok_stdout(what: &str, out: std::io::Result<Output>) -> String {
    let out = out.unwrap_or_else(|e| panic!("cannot run {what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Wait until `f` holds, at most `secs` seconds.
pub fn wait_for(secs: u64, what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(
            t.elapsed() < Duration::from_secs(secs),
            "timed out after {secs} s waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A sweep of 2 algorithms x 2 seeds on a 3-vehicle platoon.
pub fn small_sweep(steps: u64, every: u64) -> String {
    format!(
        r#"
[base]
"train.steps" = {steps}
"train.checkpoint_every" = {every}
"env.vehicles" = 3

[grid]
"train.algorithm" = ["macacc", "ia2c"]
"train.seed" = [1, 2]

[[evaluation]]
name = "reference"
episodes = 3

[[evaluation]]
name = "unseen"
episodes = 2
init_range = [2.5, 3.5]
when = {{ "train.algorithm" = "macacc" }}
"#
    )
}

/// `macacc sweep plan` of `text` into `dir`.
pub fn plan_sweep(text: &str, dir: &Path) -> Manifest {
    let file = dir.join("sweep.toml");
    std::fs::write(&file, text).unwrap();
    ok_stdout(
        "sweep plan",
        bin()
            .args(["sweep", "plan"])
            .arg(&file)
            .arg("--output")
            .arg(dir)
            .output(),
    );
    Manifest::read(dir).unwrap()
}

/// Runs the sweep planned in `b` with `sweep local -j 2`; then every run's
/// model, curve and evaluations must be the same bytes as in `a`.
pub fn assert_equals_sweep_local(a: &Path, b: &Path, m: &Manifest, what: &str) {
    ok_stdout(
        "sweep local",
        bin().args(["sweep", "local", "-j", "2"]).arg(b).output(),
    );
    for e in &m.entries {
        let (ra, rb) = (Manifest::run_dir(a, e), Manifest::run_dir(b, e));
        let mut files = vec!["model.safetensors".to_string(), "train.csv".to_string()];
        files.extend(
            e.evaluations
                .iter()
                .map(|v| format!("eval-{}.json", v.name)),
        );
        for f in files {
            let (x, y) = (std::fs::read(ra.join(&f)), std::fs::read(rb.join(&f)));
            let (x, y) = (
                x.unwrap_or_else(|err| panic!("{}/{f}: {err}", ra.display())),
                y.unwrap_or_else(|err| panic!("{}/{f}: {err}", rb.display())),
            );
            assert!(x == y, "{}/{f}: {what} differ", e.id);
        }
    }
}
