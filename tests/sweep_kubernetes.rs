//! `macacc sweep kubernetes` without a cluster (none can be installed on
//! this project's machines): the written Jobs are validated strictly
//! against Kubernetes' API schemas (tests/k8s_schema_check.py, offline),
//! then the Indexed Job is carried out as its controller would, from the
//! parsed manifest alone: one process per index with JOB_COMPLETION_INDEX
//! set, at most `parallelism` at once, the claim's mount path standing for
//! the sweep directory. One pod is evicted in the middle of its training
//! (SIGTERM to the container's first process, SIGKILL to all of it after
//! the grace period) and recreated, as `DisruptionTarget` makes the Job do.
//! Then the aggregation Job's containers run in order. Every run's model,
//! curve and evaluations must equal, byte for byte, those of `sweep local`.
//!
//!
//! A second test builds the image from the project's Containerfile with
//! podman and runs the same Job in it, each pod a container of the image.
//!
//! Under CI=true the validator's Python (MACACC_PYTHON, with
//! kubernetes-validate) and, for the image, podman (MACACC_PODMAN) must be
//! present; otherwise the tests are skipped.

mod common;

use common::{assert_equals_sweep_local, bin, ok_stdout as ok, plan_sweep, small_sweep, wait_for};
use macacc::sweep::manifest::Manifest;
use serde_json::Value;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

fn plan(dir: &Path) -> Manifest {
    plan_sweep(&small_sweep(60_000, 3000), dir)
}

/// The value of `name`, set by a component script (`fix` says which), or
/// None when the test is to be skipped; under CI=true a missing one fails.
fn required(name: &str, fix: &str) -> Option<String> {
    match std::env::var(name) {
        Ok(v) => Some(v),
        Err(_) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "{name} is not set under CI=true: {fix}"
            );
            eprintln!("skipped: {name} is not set ({fix})");
            None
        }
    }
}

/// The validator's Python, or None when the test is to be skipped.
fn python() -> Option<PathBuf> {
    required(
        "MACACC_PYTHON",
        "scripts/components/10-python.sh makes the venv",
    )
    .map(PathBuf::from)
}

/// Wait until entry 0 has checkpointed and not yet finished, so that its
/// pod can be evicted in the middle of its training.
fn first_checkpoint(dir: &Path, m: &Manifest) {
    let r0 = Manifest::run_dir(dir, &m.entries[0]);
    wait_for(300, "index 0's first checkpoint", || {
        r0.join("checkpoint.safetensors").exists()
    });
    assert!(
        !r0.join("model.safetensors").exists(),
        "entry 0 finished before the eviction: lengthen its run"
    );
}

fn validate(py: &Path, files: &[PathBuf]) -> Output {
    Command::new(py)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/k8s_schema_check.py"))
        .args(files)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", py.display()))
}

fn strings(v: &Value) -> Vec<String> {
    v.as_array()
        .unwrap_or_else(|| panic!("not a list: {v}"))
        .iter()
        .map(|s| {
            s.as_str()
                .unwrap_or_else(|| panic!("not a string: {s}"))
                .to_string()
        })
        .collect()
}

/// A container of the parsed manifest as a process: `macacc` is this
/// build, the mount path is the sweep directory.
fn container(c: &Value, mount: &str, dir: &Path) -> Command {
    let command = strings(&c["command"]);
    assert_eq!(command[0], "macacc", "the image runs macacc from its PATH");
    assert_eq!(c["volumeMounts"][0]["mountPath"], mount);
    let mut cmd = bin();
    for a in &command[1..] {
        match a.strip_prefix(mount) {
            Some(rest) if rest.is_empty() || rest.starts_with('/') => {
                cmd.arg(format!("{}{rest}", dir.display()))
            }
            _ => cmd.arg(a),
        };
    }
    for e in c["env"].as_array().into_iter().flatten() {
        cmd.env(e["name"].as_str().unwrap(), e["value"].as_str().unwrap());
    }
    cmd
}

/// Signal the process group `pgid` (a pod's processes). Through libc:
/// procps-ng 4.0.2's `kill -KILL -<pgid>` signals group -9 or -1 instead.
fn signal_group(pgid: u32, sig: libc::c_int) {
    let pgid = libc::pid_t::try_from(pgid).unwrap();
    assert!(pgid > 1, "not a pod's process group: {pgid}");
    // SAFETY: kill(2) takes plain integers; a negative pid names a group.
    unsafe { libc::kill(-pgid, sig) };
}

/// A running pod of the Job: its index, its container's process (in a
/// process group of its own, as a container's processes share a fate),
/// and where its output goes.
struct Pod {
    index: usize,
    attempt: usize,
    child: Child,
    log: PathBuf,
}

impl Pod {
    fn start(
        spec: &Value,
        mount: &str,
        dir: &Path,
        logs: &Path,
        index: usize,
        attempt: usize,
    ) -> Pod {
        let log = logs.join(format!("pod-{index}-{attempt}.log"));
        let out = std::fs::File::create(&log).unwrap();
        let child = container(&spec["template"]["spec"]["containers"][0], mount, dir)
            .env("JOB_COMPLETION_INDEX", index.to_string())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .process_group(0)
            .spawn()
            .unwrap();
        Pod {
            index,
            attempt,
            child,
            log,
        }
    }

    /// Eviction: SIGTERM to the first process, SIGKILL to the whole group
    /// after the grace period (Kubernetes' default, 30 s).
    fn evict(&mut self) -> bool {
        let pid = self.child.id();
        // SAFETY: kill(2) on the pod's first process, which we have not reaped.
        let term = unsafe { libc::kill(libc::pid_t::try_from(pid).unwrap(), libc::SIGTERM) };
        assert_eq!(term, 0, "cannot signal pod {}", self.index);
        let t = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            if t.elapsed() > Duration::from_secs(30) {
                signal_group(pid, libc::SIGKILL);
                break self.child.wait().unwrap();
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        // Whatever survived the first process goes with the container.
        signal_group(pid, libc::SIGKILL);
        status.success()
    }
}

impl Drop for Pod {
    fn drop(&mut self) {
        signal_group(self.child.id(), libc::SIGKILL);
        let _ = self.child.wait();
    }
}

#[test]
fn an_indexed_job_with_an_evicted_pod_equals_sweep_local() {
    let Some(py) = python() else { return };
    let start = Instant::now();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m = plan(a.path());
    assert_eq!(plan(b.path()), m);
    let mount = "/sweep";

    let out = ok(
        "sweep kubernetes",
        bin()
            .args([
                "sweep",
                "kubernetes",
                "--image",
                "registry.example/macacc:test",
            ])
            .args(["--claim", "macacc-runs", "--mount", mount, "--block", "2"])
            .args(["--max-parallel", "2", "--retries", "2", "--memory", "1Gi"])
            .arg(a.path())
            .output(),
    );
    assert!(out.contains("kubectl apply -f"), "{out}");
    let kdir = a.path().join("kubernetes");
    let files = [kdir.join("job.yaml"), kdir.join("aggregate.yaml")];

    // The validator is live: misspelt fields and a wrong type fail. (The
    // schemas hold types and field names, not the API server's value
    // checks: enum values such as completionMode are asserted below.)
    let job_text = std::fs::read_to_string(&files[0]).unwrap();
    for (good, bad) in [
        ("backoffLimitPerIndex", "backoffLimitPerIdx"),
        ("claimName:", "claim:"),
        ("parallelism: 2", "parallelism: \"two\""),
    ] {
        assert!(job_text.contains(good), "{good} missing:\n{job_text}");
        let broken = kdir.join("broken.yaml");
        std::fs::write(&broken, job_text.replace(good, bad)).unwrap();
        let v = validate(&py, &[broken]);
        // Exit status 3: a schema violation, not a crash.
        assert_eq!(
            v.status.code(),
            Some(3),
            "the validator did not reject {bad:?} as a schema violation: {}{}",
            String::from_utf8_lossy(&v.stdout),
            String::from_utf8_lossy(&v.stderr)
        );
    }
    let v = validate(&py, &files);
    assert!(
        v.status.success(),
        "the manifests fail Kubernetes' schemas: {}{}",
        String::from_utf8_lossy(&v.stderr),
        String::from_utf8_lossy(&v.stdout)
    );
    let parsed: Value = serde_json::from_slice(&v.stdout).unwrap();
    let docs = parsed["documents"].as_array().unwrap();
    assert_eq!(docs.len(), 2, "{parsed}");
    let (job, agg) = (&docs[0], &docs[1]);

    // The Job as its controller reads it.
    assert_eq!(job["kind"], "Job");
    let spec = &job["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    // 4 entries, 2 per index.
    let completions = spec["completions"].as_u64().unwrap() as usize;
    assert_eq!(completions, 2);
    let parallelism = spec["parallelism"].as_u64().unwrap() as usize;
    assert_eq!(parallelism, 2);
    assert_eq!(spec["backoffLimitPerIndex"], 2);
    let rules = &spec["podFailurePolicy"]["rules"];
    assert_eq!(rules[0]["action"], "Ignore");
    assert_eq!(rules[0]["onPodConditions"][0]["type"], "DisruptionTarget");
    let pod = &spec["template"]["spec"];
    assert_eq!(pod["restartPolicy"], "Never");
    assert_eq!(
        pod["volumes"][0]["persistentVolumeClaim"]["claimName"],
        "macacc-runs"
    );
    assert_eq!(
        pod["containers"][0]["resources"]["requests"]["memory"],
        "1Gi"
    );

    let logs = tempfile::tempdir().unwrap();
    let mut pods: Vec<Pod> = (0..parallelism.min(completions))
        .map(|i| Pod::start(spec, mount, a.path(), logs.path(), i, 0))
        .collect();
    let mut next = pods.len();
    // Evict index 0 once its first run has checkpointed.
    first_checkpoint(a.path(), &m);
    let at = pods.iter().position(|p| p.index == 0).unwrap();
    let mut evicted = pods.remove(at);
    assert!(!evicted.evict(), "an evicted pod must not report success");
    drop(evicted);
    // DisruptionTarget: the index reruns without counting a failure.
    pods.push(Pod::start(spec, mount, a.path(), logs.path(), 0, 1));

    // Run the rest as the controller does, at most `parallelism` at once.
    let mut finished = 0;
    let t = Instant::now();
    while finished < completions {
        assert!(
            t.elapsed() < Duration::from_secs(600),
            "the Job did not finish"
        );
        let mut i = 0;
        while i < pods.len() {
            if let Some(s) = pods[i].child.try_wait().unwrap() {
                let p = pods.remove(i);
                let log = std::fs::read_to_string(&p.log).unwrap();
                assert!(
                    s.success(),
                    "pod {} (attempt {}) failed:\n{log}",
                    p.index,
                    p.attempt
                );
                if p.index == 0 {
                    assert_eq!(p.attempt, 1);
                    assert!(
                        log.contains("resuming train"),
                        "index 0 did not resume:\n{log}"
                    );
                }
                finished += 1;
                if next < completions {
                    pods.push(Pod::start(spec, mount, a.path(), logs.path(), next, 0));
                    next += 1;
                }
            } else {
                i += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }

    // The aggregation Job: init containers, then the containers, in order.
    let apod = &agg["spec"]["template"]["spec"];
    let mut outputs = Vec::new();
    for section in ["initContainers", "containers"] {
        for c in apod[section].as_array().unwrap() {
            outputs.push(ok(
                &format!("aggregation container {}", c["name"]),
                container(c, mount, a.path()).output(),
            ));
        }
    }
    assert!(
        outputs[0].contains("4 entries: 4 done, 0 running, 0 failed, 0 pending"),
        "{outputs:?}"
    );
    assert!(a.path().join("report/report.md").exists());
    let job_secs = start.elapsed().as_secs_f64();

    assert_equals_sweep_local(a.path(), b.path(), &m, "Job and local runs");
    eprintln!(
        "indexed job with an eviction: {job_secs:.1} s; whole test {:.1} s",
        start.elapsed().as_secs_f64()
    );
}

/// The container tool (`MACACC_PODMAN`, set with the stand-in base images
/// by scripts/components/50-container.sh), or None when the test is to be
/// skipped.
fn podman() -> Option<String> {
    required(
        "MACACC_PODMAN",
        "scripts/components/50-container.sh installs podman",
    )
}

fn env(name: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| panic!("{name} is not set (50-container.sh sets it)"))
}

/// A pod of the Job as a container of the image: the claim is the sweep
/// directory mounted at the manifest's path, the index is in the
/// environment, and the command and arguments are the manifest's.
struct ContainerPod {
    podman: String,
    index: usize,
    attempt: usize,
    name: String,
    child: Child,
    log: PathBuf,
}

impl ContainerPod {
    #[allow(clippy::too_many_arguments)]
    fn start(
        podman: &str,
        image: &str,
        c: &Value,
        dir: &Path,
        logs: &Path,
        index: Option<usize>,
        attempt: usize,
    ) -> ContainerPod {
        let mount = c["volumeMounts"][0]["mountPath"].as_str().unwrap();
        let tag = index.map_or("aggregate".to_string(), |i| i.to_string());
        let name = format!("macacc-test-{}-{tag}-{attempt}", std::process::id());
        let log = logs.join(format!("{name}.log"));
        let out = std::fs::File::create(&log).unwrap();
        let mut cmd = Command::new(podman);
        cmd.args(["run", "--rm", "--network", "none", "--name", &name])
            .arg("-v")
            .arg(format!("{}:{mount}", dir.display()));
        if let Some(i) = index {
            cmd.args(["-e", &format!("JOB_COMPLETION_INDEX={i}")]);
        }
        for e in c["env"].as_array().into_iter().flatten() {
            cmd.args([
                "-e",
                &format!(
                    "{}={}",
                    e["name"].as_str().unwrap(),
                    e["value"].as_str().unwrap()
                ),
            ]);
        }
        let child = cmd
            .arg(image)
            .args(strings(&c["command"]))
            .args(c.get("args").map(strings).unwrap_or_default())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot run {podman}: {e}"));
        ContainerPod {
            podman: podman.to_string(),
            index: index.unwrap_or(usize::MAX),
            attempt,
            name,
            child,
            log,
        }
    }

    /// The pod's exit status and output.
    fn finish(mut self) -> (bool, String) {
        let s = self.child.wait().unwrap();
        (s.success(), std::fs::read_to_string(&self.log).unwrap())
    }
}

impl Drop for ContainerPod {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = Command::new(&self.podman)
                .args(["rm", "-f", &self.name])
                .output();
            let _ = self.child.wait();
        }
    }
}

/// The image built from the project's Containerfile runs the Job: every
/// pod a container of it (the Job's command, the claim mounted, the index
/// in the environment), one evicted as the kubelet does it (`podman stop`:
/// SIGTERM to the container's first process, SIGKILL after 30 s) and
/// rerun, then the aggregation Job's containers. The results must be the
/// bytes `sweep local` writes on the host.
#[test]
fn the_job_runs_in_the_image_built_from_the_containerfile() {
    let (Some(py), Some(podman)) = (python(), podman()) else {
        return;
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let image = "localhost/macacc:test";
    let t = Instant::now();
    let mut build = Command::new(&podman);
    build.args(["build", "--network", "host", "-t", image]);
    build.arg("-f").arg(root.join("Containerfile"));
    build.args([
        "--build-arg",
        &format!("RUST_IMAGE={}", env("MACACC_RUST_IMAGE")),
    ]);
    build.args([
        "--build-arg",
        &format!("BASE_IMAGE={}", env("MACACC_BASE_IMAGE")),
    ]);
    for m in env("MACACC_RUST_MOUNTS").split_whitespace() {
        build.args(["-v", m]);
    }
    ok("podman build", build.arg(root).output());
    // What a rebuild left untagged goes: the previous image and the first
    // stages (the compiled dependencies stay in the build cache).
    ok(
        "podman image prune",
        Command::new(&podman)
            .args(["image", "prune", "-f", "--filter", "label=io.macacc.stage"])
            .output(),
    );
    eprintln!("image built in {:.1} s", t.elapsed().as_secs_f64());
    let run = |args: &[&str]| {
        ok(
            "podman run",
            Command::new(&podman)
                .args(["run", "--rm", "--network", "none", image])
                .args(args)
                .output(),
        )
    };
    let sumo = run(&["sumo", "--version"]);
    assert!(
        sumo.contains("SUMO sumo Version 1.15"),
        "the image has no SUMO 1.15:\n{sumo}"
    );
    let version = run(&["macacc", "--version"]);
    assert_eq!(
        version,
        ok("macacc --version", bin().arg("--version").output())
    );
    // The traffic-signal grid in the image: three 5 s steps of SUMO through
    // macacc's TraCI client give the host's trajectory, byte for byte.
    let grid = tempfile::tempdir().unwrap();
    let g = grid.path();
    std::fs::write(
        g.join("actions.txt"),
        format!("{}\n", ["0"; 25].join(",")).repeat(3),
    )
    .unwrap();
    let simulate = ["simulate", "--env", "atsc", "--seed", "7", "--actions"];
    ok(
        "podman run macacc simulate",
        Command::new(&podman)
            .args(["run", "--rm", "--network", "none", "-v"])
            .arg(format!("{}:/grid", g.display()))
            .args([image, "macacc"])
            .args(simulate)
            .args(["/grid/actions.txt", "--output", "/grid/image.csv"])
            .output(),
    );
    ok(
        "macacc simulate",
        bin()
            .args(simulate)
            .arg(g.join("actions.txt"))
            .arg("--output")
            .arg(g.join("host.csv"))
            .output(),
    );
    let (image_csv, host_csv) = (
        std::fs::read(g.join("image.csv")).unwrap(),
        std::fs::read(g.join("host.csv")).unwrap(),
    );
    assert_eq!(String::from_utf8_lossy(&host_csv).lines().count(), 5);
    assert!(image_csv == host_csv, "the grid differs in the image");

    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m = plan(a.path());
    assert_eq!(plan(b.path()), m);
    ok(
        "sweep kubernetes",
        bin()
            .args(["sweep", "kubernetes", "--image", image])
            .args([
                "--claim",
                "macacc-runs",
                "--block",
                "2",
                "--max-parallel",
                "2",
            ])
            .arg(a.path())
            .output(),
    );
    let kdir = a.path().join("kubernetes");
    let v = validate(&py, &[kdir.join("job.yaml"), kdir.join("aggregate.yaml")]);
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    let parsed: Value = serde_json::from_slice(&v.stdout).unwrap();
    let (job, agg) = (&parsed["documents"][0], &parsed["documents"][1]);
    let spec = &job["spec"];
    let pod = &spec["template"]["spec"]["containers"][0];
    assert_eq!(pod["image"], image);
    assert_eq!(spec["completions"], 2);
    assert_eq!(spec["parallelism"], 2);

    let logs = tempfile::tempdir().unwrap();
    let start = |i: usize, attempt: usize| {
        ContainerPod::start(&podman, image, pod, a.path(), logs.path(), Some(i), attempt)
    };
    let (first, second) = (start(0, 0), start(1, 0));
    first_checkpoint(a.path(), &m);
    let stop = Command::new(&podman)
        .args(["stop", "--time", "30", &first.name])
        .output()
        .unwrap();
    assert!(
        stop.status.success(),
        "{}",
        String::from_utf8_lossy(&stop.stderr)
    );
    let (success, log) = first.finish();
    assert!(!success, "an evicted pod must not report success:\n{log}");
    assert!(
        log.contains("interrupted"),
        "the container's macacc did not stop on SIGTERM:\n{log}"
    );
    let rerun = start(0, 1);
    for p in [second, rerun] {
        let (index, attempt) = (p.index, p.attempt);
        let (success, log) = p.finish();
        assert!(success, "pod {index} (attempt {attempt}) failed:\n{log}");
        if index == 0 {
            assert!(
                log.contains("resuming train"),
                "index 0 did not resume:\n{log}"
            );
        }
    }

    let apod = &agg["spec"]["template"]["spec"];
    for section in ["initContainers", "containers"] {
        for c in apod[section].as_array().unwrap() {
            assert_eq!(c["image"], image);
            let p = ContainerPod::start(&podman, image, c, a.path(), logs.path(), None, 0);
            let (success, log) = p.finish();
            assert!(
                success,
                "aggregation container {} failed:\n{log}",
                c["name"]
            );
        }
    }
    assert!(a.path().join("report/report.md").exists());
    assert_equals_sweep_local(a.path(), b.path(), &m, "runs in the image and on the host");
    eprintln!(
        "image built and Job run in {:.1} s",
        t.elapsed().as_secs_f64()
    );
}
