//! Long evaluations are not silent (issue 26): `macacc evaluate` of many
//! episodes, on the platoon and on the traffic grid, says after its first
//! episode how long the whole will take, then how far it is. (The timing
//! logic itself, shared by both, is driven by a fake clock in
//! `src/eval/progress.rs`.)

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// `macacc evaluate --run RUN --episodes N` with its stderr as lines.
fn evaluate(run: &Path, episodes: &str, out: &Path) -> (Child, mpsc::Receiver<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["evaluate", "--episodes", episodes, "--run"])
        .arg(run)
        .arg("--output")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (child, rx)
}

fn on_path(bin: &str) -> bool {
    std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join(bin).is_file()))
        .unwrap_or(false)
}

#[test]
fn a_long_traffic_grid_evaluation_says_an_estimate() {
    if !(on_path("sumo") && on_path("netconvert")) {
        assert!(
            std::env::var("CI").map_or(true, |v| v != "true"),
            "sumo/netconvert missing under CI=true (scripts/components/20-sumo.sh installs them)"
        );
        eprintln!("SKIPPED: sumo/netconvert not installed");
        return;
    }
    use macacc::config::{Config, Environment};
    use macacc::train::{RunOptions, train_run};
    // One short training episode (24 steps = 120 s of traffic), then 1000
    // evaluation episodes: far more than the 10 s that stay quiet.
    let mut cfg = Config {
        environment: Environment::Atsc,
        ..Config::default()
    };
    let mut a = cfg.atsc_config();
    a.episode_steps = 24;
    a.n_step = 12;
    cfg.atsc = Some(a);
    cfg.train.steps = 24;
    cfg.train.checkpoint_every = 24;
    cfg.train.n_fc = 16;
    cfg.train.n_lstm = 16;
    cfg.validate().unwrap();
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("eval-progress");
    let run = root.join("atsc");
    let _ = std::fs::remove_dir_all(&run);
    std::fs::create_dir_all(&root).unwrap();
    let opts = RunOptions {
        dir: run.clone(),
        resume: false,
        steps: None,
    };
    train_run(Some(cfg), &opts, &mut ()).unwrap();
    let out = root.join("atsc-eval.json");
    let (mut child, rx) = evaluate(&run, "1000", &out);
    // Other lines (SUMO's) may come first; the wait only keeps a silent
    // evaluation (the bug) from hanging the test.
    let mut seen = Vec::new();
    let found = loop {
        match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(l) if l.starts_with("evaluating 1000 episodes: about ") => break Some(l),
            Ok(l) => seen.push(l),
            Err(_) => break None,
        }
    };
    let _ = child.kill();
    let _ = child.wait();
    let line = found.unwrap_or_else(|| panic!("no estimate on stderr: {seen:?}"));
    assert!(
        line.contains(" each, ") && line.ends_with(" in all"),
        "{line}"
    );
    assert!(!out.exists());
}

#[test]
fn a_million_episode_evaluation_says_an_estimate_then_progress() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["train", "--vehicles", "2", "--steps", "600", "--output"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (mut child, rx) = evaluate(&run, "1000000", &tmp.path().join("eval.json"));
    // The lines as they come; the generous wait only keeps a silent
    // evaluation from hanging the test (its absence of lines is the bug).
    let mut lines = Vec::new();
    let mut next = || {
        let l = rx.recv_timeout(Duration::from_secs(300));
        if let Ok(l) = &l {
            lines.push(l.clone());
        }
        l
    };
    let first = next();
    let second = next();
    let _ = child.kill();
    let _ = child.wait();
    let first = first.unwrap_or_else(|_| panic!("no estimate on stderr: {lines:?}"));
    let second = second.unwrap_or_else(|_| panic!("no progress on stderr: {lines:?}"));
    // "evaluating 1000000 episodes: about 420 µs each, 7 min in all"
    let est = first
        .strip_prefix("evaluating 1000000 episodes: about ")
        .and_then(|r| r.strip_suffix(" in all"))
        .unwrap_or_else(|| panic!("{first}"));
    let (each, all) = est
        .split_once(" each, ")
        .unwrap_or_else(|| panic!("{first}"));
    let number = |s: &str| {
        s.split_whitespace()
            .next()
            .and_then(|x| x.parse::<f64>().ok())
            .unwrap_or_else(|| panic!("{first}"))
    };
    assert!(number(each) > 0.0 && number(all) > 0.0, "{first}");
    // "evaluated K of 1000000 episodes; about ... left", K past the first.
    let done = second
        .strip_prefix("evaluated ")
        .and_then(|r| r.strip_suffix(" left"))
        .and_then(|r| r.split_once(" of 1000000 episodes; about "))
        .unwrap_or_else(|| panic!("{second}"))
        .0;
    let done: u64 = done.parse().unwrap();
    assert!((2..1_000_000).contains(&done), "{second}");
    // Killed mid-way: no report was written.
    assert!(!tmp.path().join("eval.json").exists());
}
