//! Sweeps: planning (ids, grid expansion, bad files), `macacc sweep run`
//! (index from the environment, skipping finished runs, resuming killed
//! ones bit for bit, recording failures) and `macacc reproduce`: its plan,
//! and the whole grid at a few hundred steps through to the report.

mod common;

use common::{bin, small_sweep, wait_for};
use macacc::algo::Algorithm;
use macacc::sweep::manifest::Manifest;
use macacc::sweep::spec::{PlannedRun, expand};
use std::collections::HashSet;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn ok(out: Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "failed: {err}");
    err
}

fn plan(text: &str, dir: &Path) -> Manifest {
    let file = dir.join("sweep.toml");
    std::fs::write(&file, text).unwrap();
    ok(bin()
        .args(["sweep", "plan"])
        .arg(&file)
        .arg("--output")
        .arg(dir)
        .output()
        .unwrap());
    Manifest::read(dir).unwrap()
}

fn ids(runs: &[PlannedRun]) -> Vec<String> {
    runs.iter().map(|r| r.id.clone()).collect()
}

#[test]
fn ids_are_distinct_and_survive_adding_grid_values() {
    let a = expand(
        "[grid]\n\"train.algorithm\" = [\"macacc\", \"ia2c\"]\n\"train.seed\" = [1, 2]\n",
        "a",
    )
    .unwrap();
    let b = expand(
        "[grid]\n\"train.algorithm\" = [\"dial\", \"macacc\", \"ia2c\"]\n\"train.seed\" = [3, 1, 2]\n",
        "b",
    )
    .unwrap();
    assert_eq!((a.len(), b.len()), (4, 9));
    let bs: HashSet<String> = ids(&b).into_iter().collect();
    assert_eq!(bs.len(), 9, "ids must be distinct: {bs:?}");
    for r in &a {
        assert!(bs.contains(&r.id), "{} lost when values were added", r.id);
        let same = b.iter().find(|x| x.id == r.id).unwrap();
        assert_eq!(same.config, r.config);
    }
    // Nested tables instead of dotted keys: the same runs, the same ids.
    let c = expand(
        "[grid.train]\nseed = [1, 2]\nalgorithm = [\"macacc\", \"ia2c\"]\n",
        "c",
    )
    .unwrap();
    let cs: HashSet<String> = ids(&c).into_iter().collect();
    assert_eq!(cs, ids(&a).into_iter().collect());
    // Readable part: text values, then key+number; then 8 hex digits.
    let m1 = a
        .iter()
        .find(|r| r.config.train.algorithm == Algorithm::Macacc && r.config.train.seed == 1)
        .unwrap();
    let (slug, hash) = m1.id.rsplit_once('-').unwrap();
    assert_eq!(slug, "macacc_seed1");
    assert!(hash.len() == 8 && hash.chars().all(|c| c.is_ascii_hexdigit()));
    // A different base is a different run.
    let d = expand(
        "[base]\n\"env.vehicles\" = 3\n[grid]\n\"train.algorithm\" = [\"macacc\", \"ia2c\"]\n\"train.seed\" = [1, 2]\n",
        "d",
    )
    .unwrap();
    assert!(ids(&d).iter().all(|i| !bs.contains(i)));
}

#[test]
fn grids_entries_and_duplicates_expand_to_the_expected_runs() {
    let runs = expand(
        r#"
[base]
"env.vehicles" = 3
[[grid]]
"train.algorithm" = ["ia2c", "fprint", "macacc"]
"env.scenario" = ["catchup", "slowdown"]
"train.seed" = [1, 2]
[[grid]]
"train.algorithm" = ["macacc"]
"consensus.quantize" = [1, 2]
[[entry]]
"train.algorithm" = "ia2c"
"train.seed" = 1
"env.scenario" = "catchup"
[[entry]]
"train.algorithm" = "dial"
"env.vehicles" = 5
"#,
        "t",
    )
    .unwrap();
    // 3*2*2 + 2 + (the ia2c entry repeats a grid run) + 1.
    assert_eq!(runs.len(), 15);
    assert_eq!(ids(&runs).into_iter().collect::<HashSet<_>>().len(), 15);
    let count = |f: &dyn Fn(&PlannedRun) -> bool| runs.iter().filter(|r| f(r)).count();
    assert_eq!(count(&|r| r.config.env.vehicles == 3), 14);
    assert_eq!(
        count(&|r| r.config.train.algorithm == Algorithm::Dial && r.config.env.vehicles == 5),
        1
    );
    assert_eq!(count(&|r| r.config.consensus.quantize == 2), 1);
    assert_eq!(
        count(
            &|r| r.config.train.algorithm == Algorithm::Macacc && r.config.consensus.quantize == 0
        ),
        4
    );
    assert_eq!(count(&|r| r.config.train.seed == 2), 6);
}

#[test]
fn evaluations_follow_their_conditions() {
    let runs = expand(
        r#"
[grid]
"env.scenario" = ["catchup", "slowdown"]
"train.algorithm" = ["macacc", "ia2c"]
[[evaluation]]
name = "reference"
[[evaluation]]
name = "unseen"
init_range = [2.5, 3.5]
when = { "env.scenario" = "catchup", "train.algorithm" = ["macacc", "fprint"] }
[[evaluation]]
name = "unseen"
init_range = [0.5, 1.5]
when = { "env.scenario" = "slowdown", "env.vehicles" = 8 }
"#,
        "t",
    )
    .unwrap();
    for r in &runs {
        let names: Vec<(&str, Option<[f64; 2]>)> = r
            .evaluations
            .iter()
            .map(|e| (e.name.as_str(), e.init_range))
            .collect();
        let catchup = r.config.env.scenario.to_string() == "catchup";
        let macacc = r.config.train.algorithm == Algorithm::Macacc;
        // env.vehicles is not set: the default (8) meets the condition.
        let want: Vec<(&str, Option<[f64; 2]>)> = match (catchup, macacc) {
            (true, true) => vec![("reference", None), ("unseen", Some([2.5, 3.5]))],
            (true, false) => vec![("reference", None)],
            (false, _) => vec![("reference", None), ("unseen", Some([0.5, 1.5]))],
        };
        assert_eq!(names, want, "{}", r.id);
    }
}

#[test]
fn bad_sweep_files_are_rejected_naming_the_key() {
    for (text, want) in [
        ("[base]\n\"env.vehicle\" = 3\n", "vehicle"),
        ("[base]\n\"env.vehicles\" = 0\n", "env.vehicles"),
        ("[grid]\n\"env.vehicles\" = [2, 0]\n", "env.vehicles"),
        ("[grid]\n\"train.seed\" = 3\n", "train.seed"),
        ("[grid]\n\"train.seed\" = []\n", "train.seed"),
        ("[grid]\n\"train.algorithm\" = [\"sarsa\"]\n", "sarsa"),
        ("[grids]\nx = [1]\n", "grids"),
        ("[[evaluation]]\nname = \"a\"\nepisode = 3\n", "episode"),
        ("[[evaluation]]\nname = \"a\"\nepisodes = 0\n", "episodes"),
        (
            "[[evaluation]]\nname = \"a\"\ninit_range = [3.0, 2.0]\n",
            "init_range",
        ),
        ("[[evaluation]]\nname = \"a/b\"\n", "a/b"),
        (
            "[[evaluation]]\nname = \"a\"\nwhen = { \"env.scenaro\" = \"catchup\" }\n",
            "env.scenaro",
        ),
        (
            "[[evaluation]]\nname = \"u\"\n[[evaluation]]\nname = \"u\"\nepisodes = 2\n",
            "`u`",
        ),
        ("[base\n", "sweep file"),
    ] {
        let e = expand(text, "test.toml").unwrap_err().to_string();
        assert!(e.contains(want), "{text:?}: {e:?} does not name {want:?}");
    }
    // Through the command: a failing exit and the key in the message.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("bad.toml");
    std::fs::write(&file, "[grid]\n\"consensus.quantize\" = [1, 70000]\n").unwrap();
    let out = bin()
        .args(["sweep", "plan"])
        .arg(&file)
        .arg("--output")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("consensus.quantize") && err.contains("allowed"),
        "{err}"
    );
    assert!(!dir.path().join("out/manifest.json").exists());
}

#[test]
fn manifest_is_validated_on_read() {
    let dir = tempfile::tempdir().unwrap();
    let m = plan(&small_sweep(600, 600), dir.path());
    assert_eq!(m.entries.len(), 4);
    let path = dir.path().join("manifest.json");
    let good = std::fs::read_to_string(&path).unwrap();
    let dup = good.replacen(&m.entries[1].id, &m.entries[0].id, 1);
    std::fs::write(&path, dup).unwrap();
    let e = Manifest::read(dir.path()).unwrap_err().to_string();
    assert!(e.contains("twice"), "{e}");
    let bad_cfg = good.replacen("vehicles = 3", "vehicles = 0", 1);
    assert_ne!(bad_cfg, good);
    std::fs::write(&path, bad_cfg).unwrap();
    let e = Manifest::read(dir.path()).unwrap_err().to_string();
    assert!(e.contains("env.vehicles"), "{e}");
    std::fs::write(&path, &good[..good.len() / 2]).unwrap();
    assert!(Manifest::read(dir.path()).is_err());
}

fn run_dir(dir: &Path, m: &Manifest, i: usize) -> PathBuf {
    Manifest::run_dir(dir, &m.entries[i])
}

#[test]
fn index_comes_from_slurm_or_kubernetes_and_blocks_cover_entries() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let m = plan(&small_sweep(600, 600), d);
    let model = |i: usize| run_dir(d, &m, i).join("model.safetensors").exists();
    ok(bin()
        .args(["sweep", "run"])
        .arg(d)
        .env("SLURM_ARRAY_TASK_ID", "2")
        .output()
        .unwrap());
    assert_eq!(
        (0..4).map(model).collect::<Vec<_>>(),
        [false, false, true, false]
    );
    ok(bin()
        .args(["sweep", "run"])
        .arg(d)
        .env("JOB_COMPLETION_INDEX", "0")
        .output()
        .unwrap());
    assert_eq!(
        (0..4).map(model).collect::<Vec<_>>(),
        [true, false, true, false]
    );
    // Block 1 of 2 entries: entries 2 (done, skipped) and 3.
    let err = ok(bin()
        .args(["sweep", "run", "--index", "1", "--block", "2"])
        .arg(d)
        .output()
        .unwrap());
    assert!(
        !err.contains(&format!("{}: train", m.entries[2].id)),
        "{err}"
    );
    assert!(
        err.contains(&format!("{}: train", m.entries[3].id)),
        "{err}"
    );
    assert_eq!(
        (0..4).map(model).collect::<Vec<_>>(),
        [true, false, true, true]
    );
    // Only macacc runs get the `unseen` evaluation.
    for i in [0, 2, 3] {
        let rd = run_dir(d, &m, i);
        assert!(rd.join("eval-reference.json").exists());
        let macacc = m.entries[i].config.contains("algorithm = \"macacc\"");
        assert_eq!(rd.join("eval-unseen.json").exists(), macacc, "entry {i}");
    }
    let none = bin().args(["sweep", "run"]).arg(d).output().unwrap();
    assert!(!none.status.success());
    let e = String::from_utf8_lossy(&none.stderr);
    assert!(
        e.contains("--index") && e.contains("JOB_COMPLETION_INDEX"),
        "{e}"
    );
    let out = bin()
        .args(["sweep", "run", "--index", "2", "--block", "2"])
        .arg(d)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("out of range"));
    let status = bin().args(["sweep", "status"]).arg(d).output().unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        text.contains("4 entries: 3 done, 0 running, 0 failed, 1 pending"),
        "{text}"
    );
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
}

#[test]
fn a_killed_run_resumes_to_the_uninterrupted_result_and_a_finished_one_is_skipped() {
    let text = small_sweep(60_000, 3000);
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let ma = plan(&text, a.path());
    let mb = plan(&text, b.path());
    assert_eq!(ma, mb);
    // Entry 0 (macacc, seed 1), uninterrupted, in B.
    ok(bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(b.path())
        .output()
        .unwrap());
    // In A: kill the runner and its train child (the whole process group,
    // as a lost node would) after the first checkpoint.
    let ra = run_dir(a.path(), &ma, 0);
    let mut child = bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(a.path())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    wait_for(120, "the first checkpoint", || {
        ra.join("checkpoint.safetensors").exists()
    });
    let pgid = child.id().to_string();
    let killed = Command::new("kill")
        .args(["-KILL", "--", &format!("-{pgid}")])
        .status()
        .unwrap();
    assert!(killed.success());
    let _ = child.wait();
    assert!(
        !ra.join("model.safetensors").exists(),
        "the run finished before it was killed: lengthen it"
    );
    let st = bin()
        .args(["sweep", "status"])
        .arg(a.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&st.stdout);
    assert!(
        text.contains("0 running") && text.contains("ended in train without recording"),
        "{text}"
    );
    let err = ok(bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(a.path())
        .output()
        .unwrap());
    assert!(err.contains("resuming train"), "{err}");
    let rb = run_dir(b.path(), &mb, 0);
    for f in [
        "model.safetensors",
        "train.csv",
        "comm.json",
        "eval-reference.json",
        "eval-unseen.json",
    ] {
        assert!(
            read(&ra.join(f)) == read(&rb.join(f)),
            "{f} differs from the uninterrupted run's"
        );
    }
    let state: serde_json::Value =
        serde_json::from_slice(&read(&ra.join("sweep-state.json"))).unwrap();
    assert_eq!(state["attempts"], 2);
    assert_eq!(state["phase"], "done");
    // Each stage's wall time is recorded (the killed runner's first
    // attempt could not record its own).
    for stage in ["train", "eval-reference", "eval-unseen"] {
        let secs = state["seconds"][stage].as_f64().unwrap_or(-1.0);
        assert!(secs > 0.0 && secs < 600.0, "{stage}: {secs} s in {state}");
    }

    // Finished: nothing reruns. A deleted evaluation is redone alone.
    let model_time = std::fs::metadata(ra.join("model.safetensors"))
        .unwrap()
        .modified()
        .unwrap();
    let log_len = read(&ra.join("train.log")).len();
    std::fs::remove_file(ra.join("eval-unseen.json")).unwrap();
    let err = ok(bin()
        .args(["sweep", "run", "--index", "0"])
        .arg(a.path())
        .output()
        .unwrap());
    assert!(!err.contains("train"), "{err}");
    assert!(
        err.contains("evaluate unseen") && !err.contains("evaluate reference"),
        "{err}"
    );
    let after = std::fs::metadata(ra.join("model.safetensors"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(after, model_time);
    assert_eq!(read(&ra.join("train.log")).len(), log_len);
    assert!(read(&ra.join("eval-unseen.json")) == read(&rb.join("eval-unseen.json")));
}

#[test]
fn a_failing_child_marks_the_entry_failed_with_its_stderr() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let m = plan(&small_sweep(600, 600), d);
    let rd = run_dir(d, &m, 1);
    std::fs::create_dir_all(&rd).unwrap();
    // A corrupt checkpoint: `macacc train --resume` must fail reading it.
    std::fs::write(rd.join("checkpoint.safetensors"), b"not a tensor file").unwrap();
    let out = bin()
        .args(["sweep", "run", "--index", "1"])
        .arg(d)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let state: serde_json::Value =
        serde_json::from_slice(&read(&rd.join("sweep-state.json"))).unwrap();
    assert_eq!(state["phase"], "failed");
    let msg = state["error"].as_str().unwrap();
    assert!(
        msg.contains("macacc train") && msg.contains("exit status 1"),
        "{msg}"
    );
    assert!(msg.contains("checkpoint.safetensors"), "{msg}");
    let status = bin().args(["sweep", "status"]).arg(d).output().unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        text.contains(&format!("failed   {}", m.entries[1].id)),
        "{text}"
    );
    assert!(text.contains("1 failed"), "{text}");
}

#[test]
fn reproduce_plans_the_papers_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("paper");
    ok(bin()
        .args([
            "reproduce",
            "--plan-only",
            "--seeds",
            "2",
            "--steps",
            "1000",
        ])
        .arg("--output")
        .arg(&d)
        .output()
        .unwrap());
    let m = Manifest::read(&d).unwrap();
    let cfgs: Vec<macacc::config::Config> = m
        .entries
        .iter()
        .map(|e| macacc::config::Config::from_toml(&e.config, "t").unwrap())
        .collect();
    // Tables I/II: 7 algorithms x 2 scenarios x 2 seeds; QMACACC(1, 2, 4)
    // x 2 x 2; sizes 2 and 12 of MACACC, FPrint, QMACACC(1) x 2 x 2.
    assert_eq!(m.entries.len(), 28 + 12 + 24);
    assert!(cfgs.iter().all(|c| c.train.steps == 1000));
    let n = |f: &dyn Fn(&macacc::config::Config) -> bool| cfgs.iter().filter(|c| f(c)).count();
    assert_eq!(n(&|c| c.env.vehicles == 8), 40);
    assert_eq!(n(&|c| c.env.vehicles == 12), 12);
    assert_eq!(n(&|c| c.consensus.quantize == 4), 4);
    for (e, c) in m.entries.iter().zip(&cfgs) {
        let names: Vec<&str> = e.evaluations.iter().map(|v| v.name.as_str()).collect();
        let table3 = c.env.vehicles == 8
            && c.consensus.quantize <= 1
            && matches!(
                c.train.algorithm,
                Algorithm::Consensus | Algorithm::Fprint | Algorithm::Macacc
            );
        assert_eq!(names.len(), 1 + table3 as usize, "{}", e.id);
        assert_eq!(e.evaluations[0].episodes, Some(50));
        if table3 {
            let want = if c.env.scenario.to_string() == "catchup" {
                [2.5, 3.5]
            } else {
                [0.5, 1.5]
            };
            assert_eq!(e.evaluations[1].init_range, Some(want), "{}", e.id);
        }
    }
    assert_eq!(
        m.entries
            .iter()
            .filter(|e| e.evaluations.len() == 2)
            .count(),
        16
    );
}

#[test]
fn sweep_local_stops_its_children_on_sigterm_and_a_rerun_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let m = plan(&small_sweep(60_000, 3000), d);
    let err_path = d.join("local.err");
    let mut child = bin()
        .args(["sweep", "local", "-j", "2"])
        .arg(d)
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .unwrap();
    wait_for(120, "a first checkpoint", || {
        (0..4).any(|i| run_dir(d, &m, i).join("checkpoint.safetensors").exists())
    });
    // SIGTERM to the parent alone: it must stop its children itself.
    let term = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let status = child.wait().unwrap();
    assert!(!status.success());
    let err = std::fs::read_to_string(&err_path).unwrap();
    assert!(err.contains("interrupted"), "{err}");
    let ps = Command::new("ps").args(["-eo", "args"]).output().unwrap();
    let procs = String::from_utf8_lossy(&ps.stdout);
    let here = d.display().to_string();
    assert!(
        !procs
            .lines()
            .any(|l| l.contains(&here) && !l.contains("ps -eo")),
        "children outlived `sweep local`:\n{procs}"
    );
    let st = bin().args(["sweep", "status"]).arg(d).output().unwrap();
    let text = String::from_utf8_lossy(&st.stdout);
    assert!(
        text.contains("0 running") && text.contains("interrupted in train"),
        "{text}"
    );
    let err = ok(bin()
        .args(["sweep", "local", "-j", "2"])
        .arg(d)
        .output()
        .unwrap());
    assert!(err.contains("resuming train"), "{err}");
    let st = bin()
        .args(["sweep", "status", "--quiet"])
        .arg(d)
        .output()
        .unwrap();
    assert_eq!(
        String::from_utf8_lossy(&st.stdout).trim(),
        "4 entries: 4 done, 0 running, 0 failed, 0 pending"
    );
}

#[test]
fn sweep_slurm_dry_run_writes_the_scripts_without_submitting() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    plan(&small_sweep(600, 600), d);
    let out = bin()
        .args([
            "sweep",
            "slurm",
            "--dry-run",
            "--block",
            "3",
            "--max-parallel",
            "2",
        ])
        .args([
            "--partition",
            "p",
            "--time",
            "0:10:00",
            "--extra-sbatch",
            "--account=x",
        ])
        .arg(d)
        .output()
        .unwrap();
    ok(out.clone());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("--dependency=afterany:"), "{stdout}");
    let array = std::fs::read_to_string(d.join("slurm/array.sbatch")).unwrap();
    // 4 entries at 3 per task: tasks 0 and 1.
    for want in [
        "--array=0-1%2\n",
        "--partition=p\n",
        "--time=0:10:00\n",
        "#SBATCH --account=x\n",
        "--block 3",
    ] {
        assert!(array.contains(want), "{want:?} missing:\n{array}");
    }
    for s in ["array.sbatch", "aggregate.sbatch"] {
        let syntax = Command::new("bash")
            .arg("-n")
            .arg(d.join("slurm").join(s))
            .status()
            .unwrap();
        assert!(syntax.success(), "{s} is not valid bash");
    }
    assert!(!d.join("slurm/jobs.json").exists());
}

/// The label the report gives a run's algorithm (QMACACC(n) for n > 0).
fn label(c: &macacc::config::Config) -> String {
    let q = c.consensus.quantize;
    match c.train.algorithm {
        Algorithm::Ia2c => "IA2C".into(),
        Algorithm::Fprint => "FPrint".into(),
        Algorithm::Consensus => "ConseNet".into(),
        Algorithm::Neurcomm => "NeurComm".into(),
        Algorithm::Commnet => "CommNet".into(),
        Algorithm::Dial => "DIAL".into(),
        Algorithm::Macacc if q > 0 => format!("QMACACC({q})"),
        Algorithm::Macacc => "MACACC".into(),
    }
}

/// The rows of a report table, by header.
fn table(dir: &Path, name: &str) -> Vec<std::collections::HashMap<String, String>> {
    let path = dir.join("report/tables").join(format!("{name}.csv"));
    let mut r = csv::Reader::from_path(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
    let head: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records()
        .map(|rec| {
            let rec = rec.unwrap();
            head.iter()
                .cloned()
                .zip(rec.iter().map(String::from))
                .collect()
        })
        .collect()
}

/// The mean episode reward of an evaluation file, from its episodes.
fn mean_episode_reward(path: &Path) -> (f64, Vec<serde_json::Value>) {
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{path:?}: {e}")))
            .unwrap();
    let eps = j["episodes"].as_array().unwrap().clone();
    let sum: f64 = eps.iter().map(|e| e["reward"].as_f64().unwrap()).sum();
    (sum / eps.len() as f64, eps)
}

fn close(cell: &str, want: f64, what: &str) {
    let got: f64 = cell.parse().unwrap_or_else(|_| panic!("{what}: {cell:?}"));
    assert!(
        (got - want).abs() <= 0.0051,
        "{what}: table {got}, runs {want}"
    );
}

/// `macacc reproduce` end to end at a few hundred steps: it runs the whole
/// grid and every table of the report is filled from those runs (values
/// recomputed here from the runs' own evaluation episodes and comm.json),
/// beside the paper's values of docs/model.md section 8.
#[test]
fn reproduce_runs_the_grid_and_reports_every_table() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("paper");
    let err = ok(bin()
        .args([
            "reproduce",
            "--seeds",
            "1",
            "--steps",
            "240",
            "--local",
            "-j",
            "2",
        ])
        .arg("--output")
        .arg(&d)
        .output()
        .unwrap());
    assert!(err.contains("all 32 entries are done"), "{err}");
    let m = Manifest::read(&d).unwrap();
    let runs: Vec<(macacc::config::Config, PathBuf)> = m
        .entries
        .iter()
        .map(|e| {
            let c = macacc::config::Config::from_toml(&e.config, "t").unwrap();
            (c, Manifest::run_dir(&d, e))
        })
        .collect();
    let find = |scenario: &str, alg: &str, n: usize| -> &PathBuf {
        let hits: Vec<_> = runs
            .iter()
            .filter(|(c, _)| {
                c.env.scenario.to_string() == scenario && label(c) == alg && c.env.vehicles == n
            })
            .collect();
        assert_eq!(hits.len(), 1, "{scenario} {alg} N={n}");
        &hits[0].1
    };

    // Table I: every algorithm on both scenarios; the reward is the mean of
    // the 50 reference episodes (seeds 2000, 2010, ..., 2490).
    let paper: [(&str, [f64; 7]); 2] = [
        (
            "catchup",
            [-241.38, -198.93, -94.67, -301.41, -397.55, -227.68, -50.44],
        ),
        (
            "slowdown",
            [
                -2103.38, -1470.41, -1746.43, -1912.23, -2590.72, -1933.27, -492.30,
            ],
        ),
    ];
    let algs = [
        "IA2C", "FPrint", "ConseNet", "NeurComm", "CommNet", "DIAL", "MACACC",
    ];
    let t1 = table(&d, "table1-reward");
    assert_eq!(t1.len(), 14);
    for (scenario, refs) in paper {
        for (alg, want) in algs.iter().zip(refs) {
            let row = t1
                .iter()
                .find(|r| r["Scenario"] == scenario && r["Algorithm"] == *alg)
                .unwrap_or_else(|| panic!("Table I has no {scenario} {alg}"));
            let (mean, eps) = mean_episode_reward(&find(scenario, alg, 8).join("eval-test.json"));
            let seeds: Vec<u64> = eps.iter().map(|e| e["seed"].as_u64().unwrap()).collect();
            assert_eq!(seeds, (0..50).map(|k| 2000 + 10 * k).collect::<Vec<_>>());
            close(&row["Reward (mean)"], mean, &format!("{scenario} {alg}"));
            close(&row["Paper"], want, &format!("{scenario} {alg} paper"));
            assert_eq!(row["Seeds"], "1");
        }
    }

    // Table III: the four compared algorithms on the unseen ranges, whose
    // initial conditions must lie in those ranges.
    let t3 = table(&d, "table3-unseen");
    assert_eq!(t3.len(), 8);
    for (scenario, lo, hi) in [("catchup", 2.5, 3.5), ("slowdown", 0.5, 1.5)] {
        for alg in ["FPrint", "ConseNet", "MACACC", "QMACACC(1)"] {
            let row = t3
                .iter()
                .find(|r| r["Scenario"] == scenario && r["Algorithm"] == alg)
                .unwrap_or_else(|| panic!("Table III has no {scenario} {alg}"));
            let (mean, eps) = mean_episode_reward(&find(scenario, alg, 8).join("eval-unseen.json"));
            assert_eq!(eps.len(), 50);
            for e in &eps {
                let f = e["init_factor"].as_f64().unwrap();
                assert!((lo..=hi).contains(&f), "{scenario} {alg}: init factor {f}");
            }
            close(
                &row["Reward (mean)"],
                mean,
                &format!("unseen {scenario} {alg}"),
            );
        }
    }

    // Quantization: n = 0, 1, 2, 4 with the bits each run's comm.json counted.
    let tq = table(&d, "quantization");
    assert_eq!(tq.len(), 8);
    for row in &tq {
        let n: usize = row["n"].parse().unwrap();
        let alg = if n == 0 {
            "MACACC".to_string()
        } else {
            format!("QMACACC({n})")
        };
        assert_eq!(row["Algorithm"], alg);
        let comm: serde_json::Value = serde_json::from_slice(
            &std::fs::read(find(&row["Scenario"], &alg, 8).join("comm.json")).unwrap(),
        )
        .unwrap();
        let bits = comm["bits_per_parameter"].as_f64().unwrap();
        close(&row["Bits/parameter"], bits, &format!("bits of {alg}"));
        // Full precision is 32 bits plus headers; n levels need at most
        // log2(2n + 1) bits plus headers (docs/model.md section 6).
        if n == 0 {
            assert!((32.0..32.5).contains(&bits), "{bits}");
        } else {
            assert!(bits < ((2 * n + 1) as f64).log2() + 0.1, "n = {n}: {bits}");
        }
    }

    // Platoon size: 2, 8 and 12 vehicles for the three compared algorithms.
    let tp = table(&d, "platoon-size");
    for scenario in ["catchup", "slowdown"] {
        for alg in ["MACACC", "FPrint", "QMACACC(1)"] {
            let row = tp
                .iter()
                .find(|r| r["Scenario"] == scenario && r["Algorithm"] == alg)
                .unwrap_or_else(|| panic!("platoon-size has no {scenario} {alg}"));
            for n in [2, 8, 12] {
                let (mean, _) = mean_episode_reward(&find(scenario, alg, n).join("eval-test.json"));
                let cell = &row[&format!("N = {n}")];
                let value = cell.split(' ').next().unwrap();
                close(value, mean, &format!("{scenario} {alg} N={n}"));
            }
        }
    }

    // Communication: all ten settings of 8 vehicles on both scenarios.
    let tc = table(&d, "communication");
    assert_eq!(tc.len(), 20);

    // Figures and the self-contained page.
    let figures: Vec<PathBuf> = std::fs::read_dir(d.join("report/figures"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let pngs: Vec<&PathBuf> = figures
        .iter()
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    // The paper's 10, and per scenario a string-stability figure and one
    // example episode for each of the 7 algorithms and the OVM baseline.
    let expected = 10 + 2 * (1 + 7 + 1);
    assert_eq!(pngs.len(), expected, "{figures:?}");
    for p in &pngs {
        let bytes = std::fs::read(p).unwrap();
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{p:?}");
        assert!(p.with_extension("svg").exists(), "{p:?} has no SVG");
    }
    let html = std::fs::read_to_string(d.join("report/report.html")).unwrap();
    assert_eq!(html.matches("<svg").count(), expected);
    assert!(!html.contains("<script") && !html.contains("src=\"http"));
}
