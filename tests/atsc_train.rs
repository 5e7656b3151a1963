//! Training and evaluation on the traffic grid (docs/model.md section 9) against
//! the real `sumo`: short episodes (24 steps = 120 s). Without SUMO they
//! skip with a message, except under CI=true, where they fail.

use std::path::{Path, PathBuf};
use std::process::Command;

use macacc::algo::Algorithm;
use macacc::config::{Config, Environment};
use macacc::env::reward::SpatialReward;
use macacc::env::{EnvError, MultiAgentEnv};
use macacc::train::{EpisodeRow, Observer, RunOptions, train_run};

fn on_path(bin: &str) -> bool {
    std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join(bin).is_file()))
        .unwrap_or(false)
}

/// Whether SUMO is installed; under CI=true its absence is a failure.
fn sumo_present(test: &str) -> bool {
    if on_path("sumo") && on_path("netconvert") {
        return true;
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "{test}: sumo/netconvert missing under CI=true (scripts/components/20-sumo.sh installs them)"
        );
    }
    eprintln!("{test}: SKIPPED, sumo/netconvert not installed (apt-get install sumo)");
    false
}

/// A fresh directory whose parent is this test's network cache.
fn fresh(name: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("atsc-train");
    let d = root.join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&root).unwrap();
    d
}

/// A short ATSC configuration: episodes of 24 steps (120 s), batches of 12.
fn short(algorithm: Algorithm, episodes: u64) -> Config {
    let mut cfg = Config {
        environment: Environment::Atsc,
        ..Config::default()
    };
    let mut a = cfg.atsc_config();
    a.episode_steps = 24;
    a.n_step = 12;
    cfg.atsc = Some(a);
    cfg.train.algorithm = algorithm;
    cfg.train.steps = 24 * episodes;
    cfg.train.checkpoint_every = 24;
    cfg.train.n_fc = 16;
    cfg.train.n_lstm = 16;
    cfg.validate().unwrap();
    cfg
}

fn new_run(dir: &Path) -> RunOptions {
    RunOptions {
        dir: dir.to_path_buf(),
        resume: false,
        steps: None,
    }
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Panics at episode `at` (after the checkpoint of the episode before).
struct KillAt(u64);

impl Observer for KillAt {
    fn episode(&mut self, row: &EpisodeRow, _: u64) {
        if row.episode == self.0 {
            panic!("killed at episode {}", row.episode);
        }
    }
}

#[test]
fn macacc_trains_resumes_identically_and_evaluates() {
    if !sumo_present("macacc_trains_resumes_identically_and_evaluates") {
        return;
    }
    let cfg = short(Algorithm::Macacc, 3);
    let a = fresh("macacc-full");
    let t = train_run(Some(cfg.clone()), &new_run(&a), &mut ()).unwrap();
    assert_eq!((t.step(), t.episode()), (72, 3));
    for f in [
        "config.toml",
        "train.csv",
        "model.safetensors",
        "checkpoint.safetensors",
    ] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    let toml = String::from_utf8(read(&a.join("config.toml"))).unwrap();
    for line in [
        "environment = \"atsc\"",
        "entropy_coef = 0.01",
        "coop_gamma = 0.9",
        "reward_norm = 100.0",
        "eps_c = 0.001",
        "graph = \"neighbours\"",
        "n_step = 12",
        "episode_steps = 24",
    ] {
        assert!(toml.lines().any(|l| l == line), "{line} not in\n{toml}");
    }
    // The reference's training seeds: run seed 12, then +1 per episode.
    let curve = String::from_utf8(read(&a.join("train.csv"))).unwrap();
    let rows: Vec<Vec<&str>> = curve
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 3);
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r[0], (24 * (k + 1)).to_string());
        assert_eq!(r[2], (12 + k).to_string());
        // The curve is the training episode's reward: minus halting vehicles.
        assert_eq!(r[3], r[5]);
        let v: f64 = r[3].parse().unwrap();
        assert!(v <= 0.0 && v.is_finite(), "{v}");
    }

    // Killed during episode 2 (after the checkpoint of episode 1), resumed.
    let b = fresh("macacc-killed");
    let killed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let _ = train_run(Some(cfg.clone()), &new_run(&b), &mut KillAt(2));
    }));
    assert!(killed.is_err());
    assert!(b.join("checkpoint.safetensors").is_file());
    assert!(!b.join("model.safetensors").exists());
    let resume = RunOptions {
        dir: b.clone(),
        resume: true,
        steps: None,
    };
    train_run(None, &resume, &mut ()).unwrap();
    for f in ["model.safetensors", "train.csv", "config.toml"] {
        assert!(read(&a.join(f)) == read(&b.join(f)), "{f} differs");
    }

    // Evaluation: one sampled episode on seed 10000, metrics in eval.json.
    let out = a.join("eval.json");
    let o = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["evaluate", "--run"])
        .arg(&a)
        .args(["--episodes", "1", "--output"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value = serde_json::from_slice(&read(&out)).unwrap();
    let s = &json["summary"];
    assert_eq!(s["episodes"], 1);
    assert_eq!(s["sampled"], true);
    let ep = &json["episodes"][0];
    assert_eq!(ep["seed"], 10000);
    assert_eq!(ep["steps"], 24);
    assert_eq!(ep["seconds"], 120);
    for k in ["avg_queue", "avg_wait_s", "avg_trip_delay_s", "arrived"] {
        let v = s[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {s}"));
        assert!(v >= 0.0 && v.is_finite(), "{k} = {v}");
    }
    assert!(s["reward"].as_f64().unwrap() <= 0.0);
    // Sampling is seeded by the episode seed: a second evaluation agrees.
    let o2 = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["evaluate", "--run"])
        .arg(&a)
        .args(["--episodes", "1"])
        .output()
        .unwrap();
    assert_eq!(
        String::from_utf8_lossy(&o2.stdout),
        String::from_utf8_lossy(&o.stdout)
    );
}

#[test]
fn neurcomm_trains_on_the_global_reward() {
    if !sumo_present("neurcomm_trains_on_the_global_reward") {
        return;
    }
    let d = fresh("neurcomm");
    let t = train_run(Some(short(Algorithm::Neurcomm, 1)), &new_run(&d), &mut ()).unwrap();
    assert_eq!(t.rows().len(), 1);
    let toml = String::from_utf8(read(&d.join("config.toml"))).unwrap();
    for line in [
        "environment = \"atsc\"",
        "coop_gamma = -1.0",
        "reward_norm = 2000.0",
        "entropy_coef = 0.01",
    ] {
        assert!(toml.lines().any(|l| l == line), "{line} not in\n{toml}");
    }
    assert!(d.join("model.safetensors").is_file());
    assert!(d.join("checkpoint.safetensors").is_file());
}

#[test]
fn config_prints_the_atsc_reference_settings() {
    let o = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["config", "--env", "atsc", "--algorithm", "fprint"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    for line in [
        "environment = \"atsc\"",
        "[atsc]",
        "n_step = 120",
        "episode_steps = 720",
        "entropy_coef = 0.01",
        "coop_gamma = 0.95",
        "reward_norm = 100.0",
        "graph = \"neighbours\"",
    ] {
        assert!(text.lines().any(|l| l == line), "{line} not in\n{text}");
    }
    // The platoon's file keeps its form (and gains only the key).
    let o = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .arg("config")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.starts_with("environment = \"cacc\"\n"), "{text}");
    assert!(!text.contains("[atsc]"));
    assert!(text.lines().any(|l| l == "entropy_coef = 0.05"));
    assert!(text.lines().any(|l| l == "graph = \"chain\""));
}

/// Three agents on a line (distances 0, 1, 2), for the reward's weights.
struct Line;

impl MultiAgentEnv for Line {
    fn n_agents(&self) -> usize {
        3
    }
    fn n_actions(&self, _: usize) -> usize {
        1
    }
    fn obs_dim(&self, _: usize) -> usize {
        1
    }
    fn neighbors(&self, _: usize) -> &[usize] {
        &[]
    }
    fn distance(&self, i: usize, j: usize) -> usize {
        i.abs_diff(j)
    }
    fn episode_steps(&self) -> usize {
        1
    }
    fn t(&self) -> usize {
        0
    }
    fn reset(&mut self, _: u64) -> Result<(), EnvError> {
        Ok(())
    }
    fn set_train_mode(&mut self, _: bool) {}
    fn step(&mut self, _: &[usize], _: &mut [f64]) -> Result<bool, EnvError> {
        Ok(true)
    }
    fn observe(&self, _: usize, _: &mut [f64]) {}
}

#[test]
fn negative_coop_gamma_gives_everyone_the_global_sum() {
    let r = [-1.0, -2.0, -4.0];
    let mut out = [0.0; 3];
    SpatialReward::new(&Line, -1.0, 2.0).apply(&r, &mut out);
    assert_eq!(out, [-3.5, -3.5, -3.5]);
    // gamma_c = 0.5 keeps its arithmetic: agent 1 gets -0.5 - 2 - 2.
    SpatialReward::new(&Line, 0.5, 1.0).apply(&r, &mut out);
    assert_eq!(out, [-3.0, -4.5, -5.25]);
}

/// QMACACC(1) on the grid: the consensus messages are quantized (about a
/// bit per parameter, far below 32) over the grid's 40 neighbour links,
/// and the quantized run differs from full-precision MACACC's.
#[test]
fn quantized_macacc_trains_on_the_grid() {
    if !sumo_present("quantized_macacc_trains_on_the_grid") {
        return;
    }
    let mut cfg = short(Algorithm::Macacc, 2);
    cfg.consensus.quantize = 1;
    let q = fresh("qmacacc-quantized");
    train_run(Some(cfg.clone()), &new_run(&q), &mut ()).unwrap();
    let comm: serde_json::Value = serde_json::from_slice(&read(&q.join("comm.json"))).unwrap();
    let bits = comm["bits_per_parameter"].as_f64().unwrap();
    assert!(bits > 0.0 && bits < 4.0, "bits per parameter {bits}");
    // A 5x5 grid has 2 * 5 * 4 = 40 edges, 80 directed links.
    assert_eq!(comm["per_link"].as_array().unwrap().len(), 80);
    cfg.consensus.quantize = 0;
    // Its own directory: the tests of this file run in parallel.
    let f = fresh("qmacacc-unquantized");
    train_run(Some(cfg), &new_run(&f), &mut ()).unwrap();
    let full: serde_json::Value = serde_json::from_slice(&read(&f.join("comm.json"))).unwrap();
    assert!(full["bits_per_parameter"].as_f64().unwrap() > 31.0);
    assert_ne!(
        read(&q.join("model.safetensors")),
        read(&f.join("model.safetensors"))
    );
}
