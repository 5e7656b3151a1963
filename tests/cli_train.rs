//! `macacc train`, `evaluate` and `simulate --policy` end to end, with
//! their bad-input paths.

use std::path::Path;
use std::process::{Command, Output};

fn macacc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(args)
        .output()
        .expect("the macacc binary runs")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "failed: {err}");
    String::from_utf8_lossy(&o.stdout).to_string()
}

fn fails(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "expected failure: {err}");
    assert!(err.contains(needle), "{needle:?} not in {err:?}");
    assert!(!err.contains("panicked"), "{err}");
}

fn train(dir: &Path, alg: &str, n: &str) {
    ok(&macacc(&[
        "train",
        "--algorithm",
        alg,
        "--vehicles",
        n,
        "--steps",
        "1200",
        "--output",
        dir.to_str().unwrap(),
    ]));
}

#[test]
fn train_evaluate_simulate() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    train(&run, "fprint", "3");
    for f in [
        "config.toml",
        "train.csv",
        "model.safetensors",
        "checkpoint.safetensors",
    ] {
        assert!(run.join(f).exists(), "{f}");
    }
    let curve = std::fs::read_to_string(run.join("train.csv")).unwrap();
    assert!(curve.starts_with("step,episode,seed,reward,"));
    let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
    // The resolved reference settings of FPrint on catchup are recorded.
    assert!(
        cfg.contains("algorithm = \"fprint\"") && cfg.contains("coop_gamma = 1.0"),
        "{cfg}"
    );

    let json = run.join("eval.json");
    let table = ok(&macacc(&[
        "evaluate",
        "--run",
        run.to_str().unwrap(),
        "--episodes",
        "3",
        "--output",
        json.to_str().unwrap(),
    ]));
    assert!(table.contains("fprint"));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for k in [
        "reward",
        "avg_headway",
        "avg_velocity",
        "collisions",
        "episodes",
    ] {
        assert!(v["summary"].get(k).is_some(), "summary.{k}");
    }
    assert_eq!(v["summary"]["episodes"], 3);
    assert_eq!(v["episodes"].as_array().unwrap().len(), 3);
    assert_eq!(v["episodes"][0]["seed"], 2000);
    // Unseen range: every init factor inside it.
    ok(&macacc(&[
        "evaluate",
        "--run",
        run.to_str().unwrap(),
        "--seeds",
        "7,8",
        "--init-range",
        "2.5,3.5",
        "--output",
        json.to_str().unwrap(),
    ]));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for e in v["episodes"].as_array().unwrap() {
        let a = e["init_factor"].as_f64().unwrap();
        assert!((2.5..3.5).contains(&a), "{a}");
    }

    let csv = tmp.path().join("policy.csv");
    ok(&macacc(&[
        "simulate",
        "--policy",
        run.to_str().unwrap(),
        "--init-factor",
        "2",
        "--output",
        csv.to_str().unwrap(),
    ]));
    let text = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines[0].ends_with(",a_1,a_2,a_3"));
    assert!(lines[1].ends_with(",,,"), "{}", lines[1]);
    let last: Vec<&str> = lines[2].rsplit(',').take(3).collect();
    assert!(last.iter().all(|a| ["0", "1", "2", "3"].contains(a)));
    assert_eq!(lines[0].split(',').count(), lines[2].split(',').count());
}

#[test]
fn bad_runs_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    train(&run, "ia2c", "2");
    let r = run.to_str().unwrap();
    fails(
        &macacc(&[
            "evaluate",
            "--run",
            tmp.path().join("nope").to_str().unwrap(),
        ]),
        "does not exist",
    );
    // Training another configuration into an existing run is refused;
    // resuming a finished run with more steps continues it.
    fails(
        &macacc(&["train", "--vehicles", "2", "--steps", "1200", "--output", r]),
        "holds a finished run of another configuration (it differs in",
    );
    ok(&macacc(&["train", "--resume", r, "--steps", "2400"]));
    fails(
        &macacc(&["train", "--resume", r, "--vehicles", "3"]),
        "only --steps",
    );
    // A config edited to another platoon or algorithm does not fit the model.
    let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
    std::fs::write(
        run.join("config.toml"),
        cfg.replace("vehicles = 2", "vehicles = 3"),
    )
    .unwrap();
    fails(
        &macacc(&["evaluate", "--run", r, "--episodes", "1"]),
        "shape",
    );
    std::fs::write(
        run.join("config.toml"),
        cfg.replace("\"ia2c\"", "\"fprint\""),
    )
    .unwrap();
    fails(
        &macacc(&["evaluate", "--run", r, "--episodes", "1"]),
        "algorithm",
    );
    std::fs::write(run.join("config.toml"), &cfg).unwrap();
    // Corrupt files.
    let model = std::fs::read(run.join("model.safetensors")).unwrap();
    std::fs::write(run.join("model.safetensors"), &model[..model.len() / 2]).unwrap();
    fails(
        &macacc(&["evaluate", "--run", r, "--episodes", "1"]),
        "model.safetensors",
    );
    std::fs::write(run.join("checkpoint.safetensors"), b"garbage").unwrap();
    fails(
        &macacc(&["train", "--resume", r, "--steps", "3600"]),
        "checkpoint",
    );
    std::fs::remove_file(run.join("checkpoint.safetensors")).unwrap();
    fails(
        &macacc(&["train", "--resume", r, "--steps", "3600"]),
        "no checkpoint",
    );
}

#[test]
fn communicating_baselines_train_evaluate_simulate() {
    let tmp = tempfile::tempdir().unwrap();
    for alg in ["neurcomm", "commnet", "dial"] {
        let run = tmp.path().join(alg);
        train(&run, alg, "3");
        let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
        // The reference's reward settings for these methods (docs/model.md section 3).
        assert!(
            cfg.contains("coop_gamma = 1.0") && cfg.contains("reward_norm = 5000.0"),
            "{cfg}"
        );
        let comm: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("comm.json")).unwrap()).unwrap();
        assert!(comm["step_messages"]["gradient_bytes"].as_u64().unwrap() > 0);
        assert!(comm["total_bytes_per_agent_per_step"].as_f64().unwrap() > 0.0);
        let table = ok(&macacc(&[
            "evaluate",
            "--run",
            run.to_str().unwrap(),
            "--episodes",
            "2",
        ]));
        assert!(table.contains(alg), "{table}");
        let csv = run.join("sim.csv");
        ok(&macacc(&[
            "simulate",
            "--policy",
            run.to_str().unwrap(),
            "--init-factor",
            "1.2",
            "--output",
            csv.to_str().unwrap(),
        ]));
        let text = std::fs::read_to_string(&csv).unwrap();
        assert!(text.lines().next().unwrap().ends_with("a_1,a_2,a_3"));
    }
}

/// The README's main command, twice in a row: the second `train` finds the
/// same finished run, says so and exits 0 (the model untouched), so the
/// `&&` reaches `evaluate`, which writes DIR/eval.json without --output.
#[test]
fn train_then_evaluate_runs_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let r = run.to_str().unwrap();
    let args = [
        "train",
        "--vehicles",
        "2",
        "--steps",
        "600",
        "--seed",
        "3",
        "--output",
        r,
    ];
    let (mut model, mut json) = (Vec::new(), String::new());
    for round in 0..2 {
        let o = macacc(&args);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "round {round}: {err}");
        if round == 0 {
            assert!(err.contains("trained macacc for 600 steps"), "{err}");
            model = std::fs::read(run.join("model.safetensors")).unwrap();
        } else {
            assert!(
                err.contains(&format!(
                    "{r} already holds this run, finished (macacc 600 steps)"
                )),
                "{err}"
            );
            assert_eq!(std::fs::read(run.join("model.safetensors")).unwrap(), model);
        }
        let o = macacc(&["evaluate", "--run", r, "--episodes", "2"]);
        let table = ok(&o);
        assert!(table.contains("macacc"), "{table}");
        let path = run.join("eval.json");
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(
            err.contains(&format!("wrote the evaluation to {}", path.display())),
            "{err}"
        );
        let text = std::fs::read_to_string(&path).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["summary"]["episodes"], 2);
        assert_eq!(v["episodes"][1]["seed"], 2010);
        // The same run evaluates to the same bytes.
        if round == 1 {
            assert_eq!(text, json);
        }
        json = text;
    }
    // More steps is another configuration: refused, with the resume that
    // trains it further.
    let o = macacc(&[
        "train",
        "--vehicles",
        "2",
        "--steps",
        "1200",
        "--seed",
        "3",
        "--output",
        r,
    ]);
    fails(
        &o,
        "differs in train.steps); choose another --output, or train this run further with --resume",
    );
    // An unfinished run (a resume to more steps that has not run) is
    // refused as before, pointing at --resume.
    let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
    std::fs::write(
        run.join("config.toml"),
        cfg.replace("\nsteps = 600\n", "\nsteps = 1200\n"),
    )
    .unwrap();
    let o = macacc(&[
        "train",
        "--vehicles",
        "2",
        "--steps",
        "1200",
        "--seed",
        "3",
        "--output",
        r,
    ]);
    fails(&o, "already holds a run; continue it with --resume");
}

/// Evaluation settings of the other environment, counts and output paths
/// are refused before any episode, naming the flag.
#[test]
fn evaluate_checks_its_request() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    train(&run, "ia2c", "2");
    let r = run.to_str().unwrap();
    fails(
        &macacc(&["evaluate", "--run", r, "--episodes", "0"]),
        "--episodes 0 is out of range: allowed 1..=1000000",
    );
    fails(
        &macacc(&["evaluate", "--run", r, "--init-range", "2,1"]),
        "--init-range 2,1 is out of range: allowed LO,HI with 0 < LO <= HI <= 1e6",
    );
    fails(
        &macacc(&["evaluate", "--run", r, "--init-range", "2"]),
        "--init-range takes two numbers LO,HI, got 1",
    );
    let missing = tmp.path().join("no/eval.json");
    fails(
        &macacc(&[
            "evaluate",
            "--run",
            r,
            "--output",
            missing.to_str().unwrap(),
        ]),
        "does not exist",
    );
    fails(
        &macacc(&[
            "evaluate",
            "--run",
            r,
            "--output",
            tmp.path().to_str().unwrap(),
        ]),
        "is a directory; give a file name",
    );
    assert!(!run.join("eval.json").exists());
}

/// ConseNet under the paper's name: the run records the historical
/// `consensus`, which every table reads as ConseNet.
#[test]
fn consenet_trains_under_the_papers_name() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    train(&run, "consenet", "2");
    let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(cfg.contains("algorithm = \"consensus\""), "{cfg}");
    // The old name trains the same configuration: the run is done.
    ok(&macacc(&[
        "train",
        "--algorithm",
        "consensus",
        "--vehicles",
        "2",
        "--steps",
        "1200",
        "--output",
        run.to_str().unwrap(),
    ]));
}
