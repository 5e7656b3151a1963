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
//! - bad inputs are refused with a message, never a panic or exit 0;
//! - sweeps: SIGKILL to `sweep local` takes its `macacc train` children
//!   with it, and the entry resumes (issue 26);
//! - traffic-signal runs: SIGTERM leaves no `/tmp/macacc-sumo-*` behind and
//!   a corrupted cached network is rebuilt (with SUMO installed);
//! - reports: kill -9 at random moments never leaves a half-written or
//!   mixed report folder, and FIFOs or devices among a run's files cannot
//!   hang or flood it.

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

/// Whether process `pid` is gone (or a zombie nobody reaped yet).
fn gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
    }
}

fn wait_until(secs: u64, what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(
            t.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn sigkill_to_sweep_local_takes_its_training_children_with_it() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    let file = tmp.path().join("sweep.toml");
    std::fs::write(
        &file,
        "[base]\n\"env.vehicles\" = 3\n\"train.steps\" = 10000000\n\"train.checkpoint_every\" = 600\n",
    )
    .unwrap();
    let o = run(&[
        "sweep",
        "plan",
        file.to_str().unwrap(),
        "--output",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = macacc::sweep::manifest::Manifest::read(&d).unwrap();
    let run_dir = macacc::sweep::manifest::Manifest::run_dir(&d, &m.entries[0]);
    let mut local = bin()
        .args(["sweep", "local", "-j", "1", d.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The child's pid is in the run's lock file once it trains.
    let lock = run_dir.join(".lock");
    let mut train_pid = 0u32;
    wait_until(60, "the training child", || {
        train_pid = std::fs::read_to_string(&lock)
            .ok()
            .and_then(|t| t.trim().parse().ok())
            .unwrap_or(0);
        train_pid != 0 && run_dir.join("checkpoint.safetensors").exists()
    });
    assert_ne!(train_pid, local.id());
    local.kill().unwrap();
    local.wait().unwrap();
    // The kernel's parent-death signal stops it, not the end of its 10M steps.
    wait_until(30, "the orphaned `macacc train` to end", || gone(train_pid));
    let st = run(&["sweep", "status", d.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&st.stdout);
    assert!(
        text.contains("0 running") && text.contains("1 pending"),
        "{text}"
    );
    // A rerun resumes it instead of finding the run "in use".
    let mut again = bin()
        .args(["sweep", "local", "-j", "1", d.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Its second attempt trains: a new child holds the run's lock.
    wait_until(60, "the resumed run", || {
        let pid: u32 = std::fs::read_to_string(&lock)
            .ok()
            .and_then(|t| t.trim().parse().ok())
            .unwrap_or(0);
        (pid != 0 && pid != train_pid && !gone(pid)) || again.try_wait().ok().flatten().is_some()
    });
    let alive = again.try_wait().unwrap().is_none();
    let _ = Command::new("kill")
        .args(["-TERM", &again.id().to_string()])
        .status();
    let out = again.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(alive, "the rerun ended at once: {err}");
    assert!(err.contains("resuming train"), "{err}");
    assert!(!err.contains("in use by"), "{err}");
}

fn sumo_present(test: &str) -> bool {
    let on_path = |b: &str| {
        Command::new("sh")
            .args(["-c", &format!("command -v {b}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if on_path("sumo") && on_path("netconvert") {
        return true;
    }
    assert!(
        !std::env::var("CI").is_ok_and(|v| v == "true"),
        "{test}: sumo/netconvert missing under CI=true (scripts/components/20-sumo.sh installs them)"
    );
    eprintln!("{test}: SKIPPED, sumo/netconvert not installed");
    false
}

fn sumo_dirs(tmpdir: &Path) -> Vec<String> {
    std::fs::read_dir(tmpdir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("macacc-sumo-"))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn sigterm_to_a_traffic_signal_run_removes_its_sumo_temporaries() {
    if !sumo_present("sigterm_to_a_traffic_signal_run_removes_its_sumo_temporaries") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // A private TMPDIR: the run's temporaries are the only ones there.
    let tmpdir = tmp.path().join("tmp");
    std::fs::create_dir_all(&tmpdir).unwrap();
    let cfg = tmp.path().join("atsc.toml");
    std::fs::write(
        &cfg,
        "environment = \"atsc\"\n[atsc]\nepisode_steps = 24\nn_step = 12\n[train]\nalgorithm = \"ia2c\"\nsteps = 100000\ncheckpoint_every = 24\nn_fc = 16\nn_lstm = 16\n",
    )
    .unwrap();
    let out = tmp.path().join("run");
    let mut child = bin()
        .args([
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ])
        .env("TMPDIR", &tmpdir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_until(180, "an episode's SUMO directory", || {
        !sumo_dirs(&tmpdir).is_empty()
    });
    let term = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let status = child.wait().unwrap();
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(
        status.signal(),
        Some(15),
        "dies of SIGTERM, as a sweep expects"
    );
    assert!(sumo_dirs(&tmpdir).is_empty(), "{:?}", sumo_dirs(&tmpdir));
    // Its SUMO went with it.
    let ps = Command::new("ps").args(["-eo", "args"]).output().unwrap();
    let here = tmpdir.display().to_string();
    let procs = String::from_utf8_lossy(&ps.stdout);
    assert!(
        !procs
            .lines()
            .any(|l| l.starts_with("sumo") && l.contains(&here)),
        "{procs}"
    );
}

#[test]
fn a_corrupted_cached_network_is_rebuilt() {
    if !sumo_present("a_corrupted_cached_network_is_rebuilt") {
        return;
    }
    use macacc::env::atsc::network::{NetworkSettings, build};
    let tmp = tempfile::tempdir().unwrap();
    let settings = NetworkSettings {
        peak_flow1: 1100.0,
        peak_flow2: 925.0,
        end_s: 3600,
    };
    let first = build(tmp.path(), &settings, "netconvert").unwrap();
    assert!(first.built);
    let net = first.dir.join("exp.net.xml");
    let whole = std::fs::read(&net).unwrap();
    assert!(!build(tmp.path(), &settings, "netconvert").unwrap().built);
    // Truncated (a full disk, a crash of another writer): rebuilt.
    std::fs::write(&net, &whole[..whole.len() / 2]).unwrap();
    let again = build(tmp.path(), &settings, "netconvert").unwrap();
    assert!(again.built, "a truncated network was used as it was");
    // Whole again (netconvert stamps the time in its header, so not
    // byte-equal to the first build).
    let rebuilt = std::fs::read_to_string(&net).unwrap();
    assert!(rebuilt.trim_end().ends_with("</net>"));
    assert!(
        rebuilt.len() > whole.len() * 9 / 10,
        "{} of {}",
        rebuilt.len(),
        whole.len()
    );
    // One byte changed in another input file: rebuilt as well.
    let add = first.dir.join("exp.add.xml");
    let mut bytes = std::fs::read(&add).unwrap();
    bytes[10] ^= 1;
    std::fs::write(&add, &bytes).unwrap();
    assert!(build(tmp.path(), &settings, "netconvert").unwrap().built);
}

#[test]
fn a_report_killed_at_random_moments_leaves_the_earlier_report_whole() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    for seed in 1..=3u64 {
        let d = runs.join(format!("r{seed}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(
            d.join("config.toml"),
            format!("[env]\nscenario = \"catchup\"\nvehicles = 3\n[train]\nalgorithm = \"ia2c\"\nseed = {seed}\n"),
        )
        .unwrap();
        std::fs::write(
            d.join("train.csv"),
            format!("step,reward\n300,-{seed}0\n600,-{seed}\n"),
        )
        .unwrap();
    }
    let out = tmp.path().join("out");
    let o = run(&[
        "report",
        runs.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = std::fs::read(out.join("report.md")).unwrap();
    let listing = |d: &Path| {
        let mut v: Vec<String> = Vec::new();
        for sub in ["", "tables", "figures"] {
            for e in std::fs::read_dir(d.join(sub)).unwrap().flatten() {
                v.push(format!("{sub}/{}", e.file_name().to_string_lossy()));
            }
        }
        v.sort();
        v
    };
    let files = listing(&out);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(26);
    let mut kills = 0;
    for _ in 0..8 {
        let mut child = bin()
            .args([
                "report",
                runs.to_str().unwrap(),
                "--output",
                out.to_str().unwrap(),
            ])
            .env("MACACC_FAULT_WRITE_DELAY_MS", "20")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(rng.random_range(20..900)));
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap();
            kills += 1;
        }
        child.wait().unwrap();
        // Either the earlier report or the new one, whole: never a mix.
        assert_eq!(std::fs::read(out.join("report.md")).unwrap(), want);
        assert_eq!(listing(&out), files);
    }
    assert!(kills >= 3, "the schedule should kill a few times ({kills})");
    // The next report clears the staging folders of the killed ones.
    let o = run(&[
        "report",
        runs.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let staged: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(".out.new-"))
        .collect();
    assert!(staged.is_empty(), "{staged:?}");
}

#[test]
fn special_files_in_a_run_cannot_hang_or_flood_the_report() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("runs/r1");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(
        d.join("config.toml"),
        "[env]\nscenario = \"catchup\"\nvehicles = 3\n[train]\nalgorithm = \"ia2c\"\nseed = 1\n",
    )
    .unwrap();
    std::os::unix::fs::symlink("/dev/zero", d.join("comm.json")).unwrap();
    std::os::unix::fs::symlink("/dev/urandom", d.join("train.csv")).unwrap();
    let fifo = std::ffi::CString::new(d.join("eval-test.json").to_str().unwrap()).unwrap();
    // SAFETY: mkfifo on a valid C string.
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o644) }, 0);
    let fifo = std::ffi::CString::new(d.join("timing.json").to_str().unwrap()).unwrap();
    // SAFETY: as above.
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o644) }, 0);
    let out = tmp.path().join("out");
    let t0 = Instant::now();
    let mut child = bin()
        .args([
            "report",
            tmp.path().join("runs").to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            panic!("the report hung on a FIFO or device");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    for want in ["comm.json", "train.csv", "eval-test.json", "timing.json"] {
        assert!(
            err.lines()
                .any(|l| l.contains(want) && l.contains("not a regular file")),
            "{want}: {err}"
        );
    }
}

#[test]
fn a_killed_sumo_is_reported_with_its_log_tail_not_a_path_to_a_deleted_log() {
    if !sumo_present("a_killed_sumo_is_reported_with_its_log_tail_not_a_path_to_a_deleted_log") {
        return;
    }
    use macacc::env::atsc::network::{NetworkSettings, build};
    use macacc::env::atsc::process::{Sumo, SumoOptions};
    let tmp = tempfile::tempdir().unwrap();
    let settings = NetworkSettings {
        peak_flow1: 1100.0,
        peak_flow2: 925.0,
        end_s: 3600,
    };
    let net = build(&tmp.path().join("cache"), &settings, "netconvert").unwrap();
    let episode = tmp.path().join("episode");
    std::fs::create_dir_all(&episode).unwrap();
    let sumo = Sumo::start(&SumoOptions {
        binary: "sumo".into(),
        sumocfg: net.sumocfg(),
        seed: 1,
        time_to_teleport: 300,
        end_s: 3600,
        tripinfo: None,
        additional: Vec::new(),
        log: episode.join("sumo.log"),
        connect_timeout: Duration::from_secs(30),
        read_timeout: Duration::from_secs(10),
        port_attempts: 3,
    })
    .unwrap();
    let pid = sumo.pid().unwrap();
    // SAFETY: kill(2) of the SUMO this test started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    wait_until(10, "SUMO to die", || gone(pid));
    let e = sumo.close().unwrap_err();
    // The environment removes the episode's directory with the log in it.
    std::fs::remove_dir_all(&episode).unwrap();
    let msg = e.to_string();
    assert!(
        msg.contains("removed with the episode's temporary directory"),
        "{msg}"
    );
    assert!(msg.contains("ended with:\n"), "{msg}");
    let tail = msg.split("ended with:\n").nth(1).unwrap_or("");
    assert!(!tail.trim().is_empty(), "the tail is in the message: {msg}");
}
