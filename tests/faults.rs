//! Fault injection: run directories stay consistent and resumable whatever
//! happens to the process writing them.
//!
//! - kill -9 at seeded random moments (with every atomic write slowed by
//!   the test-only hook `MACACC_FAULT_WRITE_DELAY_MS`, so kills land inside
//!   writes often), then `--resume` until the run finishes: the model, the
//!   curve and comm.json equal an uninterrupted run's, byte for byte;
//! - a second writer on a directory in use is refused;
//! - a full disk (a small tmpfs, when the test runs as root) is an error,
//!   not a crash, and leaves no partial file under a final name;
//! - random byte flips in models and checkpoints are all detected;
//! - bad inputs are refused with a message, never a panic or exit 0.

use macacc::tensorfile::TensorFile;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_macacc"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the macacc binary runs")
}

const CONFIG: &str = "[env]\nvehicles = 3\n[train]\nalgorithm = \"macacc\"\nsteps = 9000\nseed = 9\ncheckpoint_every = 600\n";

fn files_of(dir: &Path) -> Vec<(&'static str, Vec<u8>)> {
    ["model.safetensors", "train.csv", "comm.json"]
        .into_iter()
        .map(|f| (f, std::fs::read(dir.join(f)).unwrap_or_default()))
        .collect()
}

#[test]
fn killed_at_random_moments_resumes_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let whole = tmp.path().join("whole");
    let o = run(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--output",
        whole.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = files_of(&whole);

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2026);
    let (mut kills, mut runs) = (0, 0);
    for trial in 0..3 {
        let dir = tmp.path().join(format!("killed{trial}"));
        let d = dir.to_str().unwrap();
        let start = Instant::now();
        loop {
            assert!(
                start.elapsed() < Duration::from_secs(240),
                "trial {trial} did not finish"
            );
            let resume = dir.join("checkpoint.safetensors").exists();
            let mut cmd = bin();
            if resume {
                cmd.args(["train", "--resume", d]);
            } else {
                cmd.args(["train", "--config", cfg.to_str().unwrap(), "--output", d]);
            }
            let mut child = cmd
                .env("MACACC_FAULT_WRITE_DELAY_MS", "15")
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            runs += 1;
            let wait = Duration::from_millis(rng.random_range(40..700));
            std::thread::sleep(wait);
            match child.try_wait().unwrap() {
                Some(status) => {
                    let out = child.wait_with_output().unwrap();
                    assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
                    break;
                }
                None => {
                    child.kill().unwrap();
                    child.wait().unwrap();
                    kills += 1;
                }
            }
        }
        assert_eq!(files_of(&dir), want, "trial {trial}");
        // The last open removed every temporary a kill left behind.
        let temps: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(temps.is_empty(), "{temps:?}");
    }
    eprintln!("fault injection: {kills} kills survived over {runs} runs, every result identical");
    assert!(kills >= 3, "the schedule should kill a few times ({kills})");
}

#[test]
fn a_second_writer_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, CONFIG.replace("steps = 9000", "steps = 10000000")).unwrap();
    let dir = tmp.path().join("run");
    let d = dir.to_str().unwrap();
    let mut first = bin()
        .args(["train", "--config", cfg.to_str().unwrap(), "--output", d])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !dir.join(".lock").exists() && start.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(200));
    let second = run(&["train", "--config", cfg.to_str().unwrap(), "--output", d]);
    let resume = run(&["train", "--resume", d]);
    first.kill().unwrap();
    first.wait().unwrap();
    for o in [second, resume] {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(
            err.contains("in use by another macacc process") || err.contains("already holds a run"),
            "{err}"
        );
    }
}

#[test]
fn a_full_disk_is_an_error_and_leaves_no_partial_file() {
    let tmp = tempfile::tempdir().unwrap();
    let mnt = tmp.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let mounted = Command::new("mount")
        .args([
            "-t",
            "tmpfs",
            "-o",
            "size=600k",
            "tmpfs",
            mnt.to_str().unwrap(),
        ])
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        eprintln!("skipped: cannot mount a tmpfs here (the full-disk test needs root)");
        return;
    }
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, CONFIG.replace("vehicles = 3", "vehicles = 8")).unwrap();
    let dir = mnt.join("run");
    let o = run(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--output",
        dir.to_str().unwrap(),
    ]);
    let names: Vec<String> = std::fs::read_dir(&dir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    let _ = Command::new("umount").arg(&mnt).status();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a 600 KB disk cannot hold the run");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains("No space left") || err.contains("cannot write"),
        "{err}"
    );
    assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    // Whatever is there under a final name is whole.
    for n in &names {
        if n.ends_with(".safetensors") {
            assert!(TensorFile::load(&dir.join(n)).is_ok(), "{n}");
        }
    }
}

#[test]
fn every_byte_flip_in_models_and_checkpoints_is_detected() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, CONFIG.replace("steps = 9000", "steps = 1200")).unwrap();
    let dir = tmp.path().join("run");
    let o = run(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--output",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    let (mut flips, mut detected) = (0, 0);
    for name in ["model.safetensors", "checkpoint.safetensors"] {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        let good = TensorFile::from_bytes(&bytes).unwrap();
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize + 8;
        for k in 0..400 {
            // Half in the header, half in the data.
            let pos = if k % 2 == 0 {
                rng.random_range(0..header)
            } else {
                rng.random_range(header..bytes.len())
            };
            let mut b = bytes.clone();
            b[pos] ^= rng.random_range(1..=255u8);
            match TensorFile::from_bytes(&b) {
                Err(_) => detected += 1,
                // A flip inside the header's padding changes nothing.
                Ok(f) if f == good => continue,
                Ok(_) => panic!("{name}: the flip at byte {pos} was not detected"),
            }
            flips += 1;
        }
    }
    eprintln!("byte flips: {detected} of {flips} that changed the content were detected");
    assert_eq!(detected, flips);
    // The command refuses a damaged model by name.
    let model = dir.join("model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 0x40;
    std::fs::write(&model, &bytes).unwrap();
    let o = run(&[
        "evaluate",
        "--run",
        dir.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("corrupt"));
}

#[test]
fn bad_inputs_are_refused_with_a_message() {
    let tmp = tempfile::tempdir().unwrap();
    let t = |p: &str| tmp.path().join(p).to_str().unwrap().to_string();
    let cfg = t("c.toml");
    std::fs::write(&cfg, CONFIG.replace("steps = 9000", "steps = 1200")).unwrap();
    let o = run(&["train", "--config", &cfg, "--output", &t("run")]);
    assert!(o.status.success());
    let actions = t("a.txt");
    std::fs::write(&actions, "0,1,2\n").unwrap();
    let f = t("file");
    std::fs::write(&f, "x").unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "train".into(),
                "--resume".into(),
                t("run"),
                "--steps".into(),
                "0".into(),
            ],
            "not more than",
        ),
        (
            vec![
                "train".into(),
                "--resume".into(),
                t("run"),
                "--steps".into(),
                "600".into(),
            ],
            "not more than",
        ),
        (
            vec![
                "train".into(),
                "--resume".into(),
                t("run"),
                "--quantize".into(),
                "3".into(),
            ],
            "--quantize",
        ),
        (
            vec![
                "train".into(),
                "--vehicles".into(),
                "100000".into(),
                "--output".into(),
                t("x1"),
            ],
            "env.vehicles",
        ),
        (
            vec!["evaluate".into(), "--run".into(), f.clone()],
            "is a file",
        ),
        (
            vec![
                "evaluate".into(),
                "--run".into(),
                t("run"),
                "--episodes".into(),
                "1000000000000".into(),
            ],
            "out of range",
        ),
        (
            vec![
                "evaluate".into(),
                "--run".into(),
                t("run"),
                "--init-range".into(),
                "1e307,1e308".into(),
            ],
            "out of range",
        ),
        (
            vec![
                "evaluate".into(),
                "--run".into(),
                t("run"),
                "--output".into(),
                t("no/such/dir/e.json"),
            ],
            "does not exist",
        ),
        (
            vec![
                "simulate".into(),
                "--vehicles".into(),
                "3".into(),
                "--init-factor".into(),
                "1e308".into(),
                "--actions".into(),
                actions.clone(),
                "--output".into(),
                t("o.csv"),
            ],
            "out of range",
        ),
        (
            vec!["config".into(), "--config".into(), t("missing.toml")],
            "cannot read",
        ),
    ];
    let mut refused = 0;
    for (args, needle) in &cases {
        let o = bin().args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {needle:?} not in {err}");
        // The OS error is not repeated.
        assert!(err.matches("os error").count() <= 1, "{err}");
        refused += 1;
    }
    // An edited config.toml blocks the resume, naming the key.
    let run_cfg = tmp.path().join("run/config.toml");
    let text = std::fs::read_to_string(&run_cfg).unwrap();
    std::fs::write(&run_cfg, text.replace("vehicles = 3", "vehicles = 4")).unwrap();
    let o = run(&["train", "--resume", &t("run"), "--steps", "2400"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("env.vehicles"));
    refused += 1;
    eprintln!(
        "bad inputs: {refused} of {} refused with a message",
        cases.len() + 1
    );
}
