//! Sweeps that cannot mislead (issue 26): entries are what their ids say,
//! plans are bounded and validated before anything is written, a run that
//! cannot be resumed is restarted, values written into batch scripts are
//! validated, and `sweep status` tells a live runner from a dead one.

mod common;

use common::{bin, small_sweep};
use macacc::sweep::manifest::Manifest;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{SystemTime, UNIX_EPOCH};

fn ok(out: Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "failed: {}{err}",
        String::from_utf8_lossy(&out.stdout)
    );
    format!("{}{err}", String::from_utf8_lossy(&out.stdout))
}

/// The stderr of a command that must fail (never by a panic).
fn refused(out: Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "accepted: {err}");
    assert!(!err.contains("panicked"), "{err}");
    err
}

fn plan_cmd(text: &str, dir: &Path, extra: &[&str]) -> Output {
    let file = dir.with_extension("toml");
    std::fs::write(&file, text).unwrap();
    bin()
        .args(["sweep", "plan"])
        .arg(&file)
        .arg("--output")
        .arg(dir)
        .args(extra)
        .output()
        .unwrap()
}

fn run_dir(dir: &Path, m: &Manifest, i: usize) -> PathBuf {
    Manifest::run_dir(dir, &m.entries[i])
}

fn status(dir: &Path) -> String {
    let o = bin().args(["sweep", "status"]).arg(dir).output().unwrap();
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// One 3-vehicle entry of `steps` steps, one short evaluation.
fn one_entry(steps: u64) -> String {
    format!(
        "[base]\n\"train.steps\" = {steps}\n\"train.checkpoint_every\" = 300\n\"env.vehicles\" = 3\n\"train.algorithm\" = \"ia2c\"\n\n[[evaluation]]\nname = \"test\"\nepisodes = 2\n"
    )
}

#[test]
fn an_edited_manifest_entry_is_refused_never_done() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    ok(plan_cmd(&one_entry(600), &d, &[]));
    let m = Manifest::read(&d).unwrap();
    assert!(m.entries[0].config_hash.is_some());
    ok(bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(&d)
        .output()
        .unwrap());
    assert!(status(&d).contains("1 done"), "{}", status(&d));
    let manifest = d.join("manifest.json");
    let original = std::fs::read_to_string(&manifest).unwrap();

    // The entry's settings edited by hand, its id kept.
    let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
    let cfg = v["entries"][0]["config"].as_str().unwrap().to_string();
    let edited = cfg.replace("steps = 600", "steps = 1200");
    assert_ne!(cfg, edited);
    v["entries"][0]["config"] = serde_json::Value::String(edited.clone());
    std::fs::write(&manifest, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    let s = status(&d);
    assert!(s.contains("edited after planning"), "{s}");
    assert!(!s.contains("1 done"), "{s}");
    let e = refused(
        bin()
            .args(["sweep", "run", "--index", "0"])
            .arg(&d)
            .output()
            .unwrap(),
    );
    assert!(e.contains("edited after planning"), "{e}");

    // Edited with its hash forged too: the run directory was made from the
    // other configuration, so the entry is failed, not done, and not run.
    let mut entry: macacc::sweep::manifest::Entry =
        serde_json::from_value(v["entries"][0].clone()).unwrap();
    entry.config_hash = Some(entry.content_hash());
    v["entries"][0] = serde_json::to_value(&entry).unwrap();
    std::fs::write(&manifest, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    let s = status(&d);
    assert!(s.contains("0 done") && s.contains("1 failed"), "{s}");
    assert!(s.contains("another configuration"), "{s}");
    let e = refused(
        bin()
            .args(["sweep", "run", "--index", "0"])
            .arg(&d)
            .output()
            .unwrap(),
    );
    assert!(e.contains("another configuration"), "{e}");
}

#[test]
fn planning_into_a_planned_sweep_refuses_unless_extending_and_says_what_it_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    let base = small_sweep(600, 600);
    ok(plan_cmd(&base, &d, &[]));
    let before = std::fs::read(d.join("manifest.json")).unwrap();
    let old = Manifest::read(&d).unwrap();
    assert_eq!(old.entries.len(), 4);

    // The same plan again: accepted, nothing rewritten.
    let out = ok(plan_cmd(&base, &d, &[]));
    assert!(out.contains("nothing changed"), "{out}");
    assert_eq!(std::fs::read(d.join("manifest.json")).unwrap(), before);

    // A third seed: refused without --extend, the manifest untouched.
    let more = base.replace("\"train.seed\" = [1, 2]", "\"train.seed\" = [1, 2, 3]");
    assert_ne!(more, base);
    let e = refused(plan_cmd(&more, &d, &[]));
    assert!(e.contains("--extend") && e.contains("2 new"), "{e}");
    assert_eq!(std::fs::read(d.join("manifest.json")).unwrap(), before);

    // With --extend: the old entries first, same ids, then the new ones.
    let out = ok(plan_cmd(&more, &d, &["--extend"]));
    assert!(
        out.contains("kept the 4 existing entries") && out.contains("added 2"),
        "{out}"
    );
    let m = Manifest::read(&d).unwrap();
    assert_eq!(m.entries.len(), 6);
    assert_eq!(&m.entries[..4], &old.entries[..]);
    assert!(m.entries[4..].iter().all(|e| e.id.contains("seed3")));

    // A plan that leaves entries out: --extend keeps them and says so.
    let fewer = base.replace("\"train.seed\" = [1, 2]", "\"train.seed\" = [1]");
    let out = ok(plan_cmd(&fewer, &d, &["--extend"]));
    assert!(out.contains("does not list"), "{out}");
    assert_eq!(Manifest::read(&d).unwrap().entries.len(), 6);
}

#[test]
fn extending_a_finished_sweep_with_an_evaluation_makes_only_that_evaluation() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    let base = small_sweep(600, 600);
    ok(plan_cmd(&base, &d, &[]));
    ok(bin()
        .args(["sweep", "local", "-j", "2"])
        .arg(&d)
        .output()
        .unwrap());
    let old = Manifest::read(&d).unwrap();
    let models: Vec<Vec<u8>> = old
        .entries
        .iter()
        .map(|e| std::fs::read(Manifest::run_dir(&d, e).join("model.safetensors")).unwrap())
        .collect();
    let first = Manifest::run_dir(&d, &old.entries[0]);
    let eval_before = std::fs::read(first.join("eval-reference.json")).unwrap();

    // One more evaluation for every entry, and a changed one (refused as a
    // change: the old settings stay).
    let more = format!("{base}\n[[evaluation]]\nname = \"more\"\nseeds = [2000, 2010]\n");
    let out = ok(plan_cmd(&more, &d, &["--extend"]));
    assert!(
        out.contains("added 4 evaluations to 4 kept entries") && out.contains("added 0"),
        "{out}"
    );
    let m = Manifest::read(&d).unwrap();
    assert_eq!(m.entries.len(), 4);
    for (a, b) in old.entries.iter().zip(&m.entries) {
        assert_eq!((&a.id, &a.config), (&b.id, &b.config));
        assert_eq!(b.evaluations.len(), a.evaluations.len() + 1);
        assert_eq!(&b.evaluations[..a.evaluations.len()], &a.evaluations[..]);
    }
    let changed = more.replace("episodes = 3", "episodes = 4");
    let out = ok(plan_cmd(&changed, &d, &["--extend"]));
    assert!(
        out.contains("kept the planned settings of 4 entries"),
        "{out}"
    );
    assert_eq!(Manifest::read(&d).unwrap(), m);

    // The next run evaluates only: no training, the models and the earlier
    // evaluations untouched, the new one made from the trained model.
    let run = bin()
        .args(["sweep", "local", "-j", "2"])
        .arg(&d)
        .output()
        .unwrap();
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    ok(run);
    assert!(!log.contains(": train"), "{log}");
    assert_eq!(log.matches("evaluate more").count(), 4, "{log}");
    for (e, model) in m.entries.iter().zip(&models) {
        let r = Manifest::run_dir(&d, e);
        assert_eq!(&std::fs::read(r.join("model.safetensors")).unwrap(), model);
        assert!(r.join("eval-more.json").is_file());
    }
    assert_eq!(
        std::fs::read(first.join("eval-reference.json")).unwrap(),
        eval_before
    );
    // Its numbers are the trained model's on those seeds, as `evaluate` gives them.
    let direct = tmp.path().join("direct.json");
    ok(bin()
        .args(["evaluate", "--run"])
        .arg(&first)
        .args(["--seeds", "2000,2010", "--output"])
        .arg(&direct)
        .output()
        .unwrap());
    let summary = |p: &Path| {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
        v["summary"].clone()
    };
    assert_eq!(summary(&first.join("eval-more.json")), summary(&direct));
}

#[test]
fn plans_are_bounded_and_validated_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    // 10^6 combinations: refused at once, not after minutes and gigabytes.
    let seeds: Vec<String> = (1..=1000).map(|s| s.to_string()).collect();
    let steps: Vec<String> = (1..=1000).map(|s| (s * 100).to_string()).collect();
    let huge = format!(
        "[grid]\n\"train.seed\" = [{}]\n\"train.steps\" = [{}]\n",
        seeds.join(", "),
        steps.join(", ")
    );
    let d = tmp.path().join("huge");
    let e = refused(plan_cmd(&huge, &d, &[]));
    assert!(
        e.contains("1000000 runs") && e.contains("--max-entries"),
        "{e}"
    );
    assert!(!d.exists(), "nothing may be written");
    // 10^9 (which exhausted the memory) is counted, never expanded.
    let vehicles: Vec<String> = (1..=1000).map(|s| s.to_string()).collect();
    let huger = format!("{huge}\"env.vehicles\" = [{}]\n", vehicles.join(", "));
    let e = refused(plan_cmd(&huger, &d, &[]));
    assert!(e.contains("1000000000 runs"), "{e}");
    assert!(!d.exists(), "nothing may be written");
    // The limit is an explicit choice: 4 runs over a limit of 3, then 4.
    let small = tmp.path().join("small");
    let e = refused(plan_cmd(
        &small_sweep(600, 600),
        &small,
        &["--max-entries", "3"],
    ));
    assert!(e.contains("4 runs") && e.contains("limit of 3"), "{e}");
    ok(plan_cmd(
        &small_sweep(600, 600),
        &small,
        &["--max-entries", "4"],
    ));

    // reproduce: 10^5 seeds refused at once; -j 0 refused before writing.
    let r = tmp.path().join("repro");
    let e = refused(
        bin()
            .args(["reproduce", "--plan-only", "--seeds", "100000", "--output"])
            .arg(&r)
            .output()
            .unwrap(),
    );
    assert!(e.contains("3200000 runs"), "{e}");
    assert!(!r.exists());
    let e = refused(
        bin()
            .args(["reproduce", "-j", "0", "--steps", "100", "--output"])
            .arg(&r)
            .output()
            .unwrap(),
    );
    assert!(e.contains("-j 0"), "{e}");
    assert!(!r.exists(), "reproduce -j 0 wrote {}", r.display());

    // An unseen-range evaluation on the traffic grid: refused at planning.
    let atsc = "[base]\nenvironment = \"atsc\"\n\"train.steps\" = 720\n\n[[evaluation]]\nname = \"unseen\"\ninit_range = [2.5, 3.5]\n";
    let a = tmp.path().join("atsc");
    let e = refused(plan_cmd(atsc, &a, &[]));
    assert!(e.contains("init_range") && e.contains("atsc"), "{e}");
    assert!(!a.exists());
    // Evaluation counts and SUMO seeds as `evaluate` bounds them.
    let many =
        "[base]\n\"train.steps\" = 600\n\n[[evaluation]]\nname = \"many\"\nepisodes = 2000000\n";
    let e = refused(plan_cmd(many, &a, &[]));
    assert!(e.contains("episodes = 2000000: allowed 1..=1000000"), "{e}");
    let seeds = "[base]\nenvironment = \"atsc\"\n\"train.steps\" = 720\n\n[[evaluation]]\nname = \"s\"\nseeds = [10000, 3000000000]\n";
    let e = refused(plan_cmd(seeds, &a, &[]));
    assert!(
        e.contains("seed 3000000000") && e.contains("2147483647"),
        "{e}"
    );
    assert!(!a.exists());

    // Thread counts: beyond the machine's cores refused before any work.
    let e = refused(
        bin()
            .args(["sweep", "local", "--threads", "100000"])
            .arg(&small)
            .output()
            .unwrap(),
    );
    assert!(e.contains("--threads 100000") && e.contains("cores"), "{e}");
    let e = refused(
        bin()
            .args(["sweep", "local", "-j", "100000"])
            .arg(&small)
            .output()
            .unwrap(),
    );
    assert!(e.contains("-j 100000"), "{e}");
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, "[env]\nvehicles = 3\n[train]\nsteps = 600\n").unwrap();
    let out = tmp.path().join("rayon");
    let e = refused(
        bin()
            .args(["train", "--config"])
            .arg(&cfg)
            .arg("--output")
            .arg(&out)
            .env("RAYON_NUM_THREADS", "2000")
            .output()
            .unwrap(),
    );
    assert!(e.contains("RAYON_NUM_THREADS"), "{e}");
    assert!(!out.exists());
    assert!(!small.join("runs").read_dir().unwrap().any(|_| true));
}

#[test]
fn the_memory_check_belongs_to_the_machine_that_trains() {
    let tmp = tempfile::tempdir().unwrap();
    // Far beyond any machine's memory, within every range check.
    let big = "[base]\n\"env.vehicles\" = 4096\n\"train.n_fc\" = 4096\n\"train.n_lstm\" = 4096\n\"train.steps\" = 600\n";
    let d = tmp.path().join("big");
    ok(plan_cmd(big, &d, &[]));
    let m = Manifest::read(&d).unwrap();
    let input = tmp.path().join("big.toml.cfg");
    std::fs::write(&input, &m.entries[0].config).unwrap();
    ok(bin()
        .args(["config", "--config"])
        .arg(&input)
        .output()
        .unwrap());
    // Planning for machines of a given size checks against that size.
    let e = refused(plan_cmd(
        big,
        &tmp.path().join("big2"),
        &["--assume-memory", "64G"],
    ));
    assert!(e.contains("MB of memory") && e.contains("64000 MB"), "{e}");
    let e = refused(plan_cmd(
        big,
        &tmp.path().join("big3"),
        &["--assume-memory", "lots"],
    ));
    assert!(e.contains("not a size"), "{e}");
    // Training here refuses before writing anything.
    let out = tmp.path().join("run");
    let e = refused(
        bin()
            .args(["train", "--config"])
            .arg(&input)
            .arg("--output")
            .arg(&out)
            .output()
            .unwrap(),
    );
    assert!(e.contains("MB of memory"), "{e}");
    assert!(!out.exists());
}

#[test]
fn a_run_with_a_model_but_no_checkpoint_restarts_and_train_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    ok(plan_cmd(&one_entry(600), &d, &[]));
    let m = Manifest::read(&d).unwrap();
    let run = run_dir(&d, &m, 0);
    ok(bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(&d)
        .output()
        .unwrap());
    let want = std::fs::read(run.join("model.safetensors")).unwrap();
    // What a full disk leaves: the model written, the checkpoint not, the
    // runner's record failed in training.
    std::fs::remove_file(run.join("checkpoint.safetensors")).unwrap();
    std::fs::remove_file(run.join("eval-test.json")).unwrap();
    let state = run.join("sweep-state.json");
    let mut st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    st["phase"] = "failed".into();
    st["stage"] = "train".into();
    st["train_done"] = false.into();
    st["error"] = "No space left on device".into();
    std::fs::write(&state, st.to_string()).unwrap();

    // `train` and `train --resume` agree: not resumable, start again.
    let r = run.to_str().unwrap();
    let fresh = refused(
        bin()
            .args(["train", "--config"])
            .arg(run.join("input.toml"))
            .args(["--output", r])
            .output()
            .unwrap(),
    );
    let resume = refused(bin().args(["train", "--resume", r]).output().unwrap());
    for e in [&fresh, &resume] {
        assert!(
            e.contains("holds a model but no checkpoint") && e.contains("cannot be resumed"),
            "{e}"
        );
        assert!(!e.contains("continue it with --resume"), "{e}");
    }
    // The sweep restarts it from scratch: the same model, bit for bit.
    let out = ok(bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(&d)
        .output()
        .unwrap());
    assert!(out.contains("restarting from scratch"), "{out}");
    assert_eq!(std::fs::read(run.join("model.safetensors")).unwrap(), want);
    assert!(run.join("eval-test.json").exists());
    assert!(status(&d).contains("1 done"), "{}", status(&d));
}

#[test]
fn values_written_into_batch_scripts_are_validated() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    ok(plan_cmd(&small_sweep(600, 600), &d, &[]));
    let slurm = |extra: &[&str]| {
        bin()
            .args(["sweep", "slurm"])
            .arg(&d)
            .arg("--dry-run")
            .args(extra)
            .output()
            .unwrap()
    };
    for bad in [
        vec!["--partition", "cpu\necho INJECTED"],
        vec!["--partition", "cpu;id"],
        vec!["--time", "1:00:00\nid"],
        vec!["--extra-sbatch=--account=abc\necho INJECTED"],
        vec!["--extra-sbatch=echo"],
        vec!["--extra-sbatch=--array=0-9"],
    ] {
        let e = refused(slurm(&bad));
        assert!(
            e.contains("allowed") || e.contains("sets --array"),
            "{bad:?}: {e}"
        );
        assert!(!d.join("slurm").exists(), "{bad:?} wrote the scripts");
    }
    ok(slurm(&[
        "--partition",
        "cpu,gpu",
        "--time",
        "1-02:00:00",
        "--extra-sbatch=--account=abc",
        "--extra-sbatch=--qos=low",
    ]));
    let s = std::fs::read_to_string(d.join("slurm/array.sbatch")).unwrap();
    assert!(s.contains("#SBATCH --partition=cpu,gpu\n"), "{s}");
    assert!(s.contains("#SBATCH --qos=low\n"), "{s}");
}

#[test]
fn sweep_status_tells_a_live_runner_from_a_dead_one() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sw");
    ok(plan_cmd(&small_sweep(600, 600), &d, &[]));
    let m = Manifest::read(&d).unwrap();
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs();
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .unwrap()
        .trim()
        .to_string();
    let write = |i: usize, host: &str, pid: u32, updated: u64| {
        let r = run_dir(&d, &m, i);
        std::fs::create_dir_all(&r).unwrap();
        std::fs::write(
            r.join("sweep-state.json"),
            format!(
                r#"{{"phase":"running","stage":"train","train_done":false,"attempts":1,"host":"{host}","pid":{pid},"updated":{updated}}}"#
            ),
        )
        .unwrap();
    };
    // Another host: a fresh heartbeat is a live runner, an hour-old one is not.
    write(0, "node-17", 4242, now);
    write(1, "node-17", 4242, now - 3600);
    // This host: a live process that is no sweep runner (the pid reused).
    write(2, &host, 1, now);
    let s = status(&d);
    let line = |i: usize| {
        s.lines()
            .find(|l| l.contains(&m.entries[i].id))
            .unwrap_or_else(|| panic!("no line for entry {i}:\n{s}"))
            .to_string()
    };
    assert!(line(0).contains("running"), "{s}");
    assert!(
        line(1).contains("pending") && line(1).contains("no heartbeat"),
        "{s}"
    );
    assert!(line(2).contains("pending"), "{s}");
    assert!(s.contains("1 running"), "{s}");
}
