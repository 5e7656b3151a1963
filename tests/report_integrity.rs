//! Reports that cannot mislead (issue 26): each run counted once, bounded
//! reads that neither hang nor flood, every skipped file and row noted,
//! configurations validated as `train` validates them, and an output folder
//! the report owns (no file of an earlier report left in it).

use std::os::unix::fs::symlink;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_macacc"))
}

/// `macacc report ARGS`, killed if it takes longer than `secs` (a hang is
/// a failure, not a stuck test).
fn report(args: &[&Path], out: &Path, secs: u64) -> Output {
    report_with(args, out, secs, &[])
}

/// [`report`] with environment variables (the test-only fault hooks).
fn report_with(args: &[&Path], out: &Path, secs: u64, envs: &[(&str, &str)]) -> Output {
    let mut c = bin();
    c.envs(envs.iter().copied());
    c.arg("report");
    for a in args {
        c.arg(a);
    }
    let mut child = c
        .arg("--output")
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(secs) {
            child.kill().unwrap();
            panic!("macacc report did not finish within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn ok(o: Output) -> String {
    assert!(o.status.success(), "{}", text(&o));
    text(&o)
}

/// How many runs the report says it read.
fn runs_of(out: &str) -> usize {
    let at = out.find("report of ").expect("a summary line");
    out[at + 10..]
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// A hand-made run: config, a 4-row curve, a test evaluation.
fn write_run(d: &Path, seed: u64, vehicles: usize) {
    std::fs::create_dir_all(d).unwrap();
    std::fs::write(
        d.join("config.toml"),
        format!(
            "[env]\nscenario = \"catchup\"\nvehicles = {vehicles}\n\n[train]\nalgorithm = \"ia2c\"\nsteps = 1200\nseed = {seed}\n"
        ),
    )
    .unwrap();
    let mut csv = String::from("step,episode,seed,reward\n");
    for k in 1..=4u64 {
        csv += &format!(
            "{},{k},7,{}\n",
            300 * k,
            -400.0 + 50.0 * k as f64 + seed as f64
        );
    }
    std::fs::write(d.join("train.csv"), csv).unwrap();
    std::fs::write(
        d.join("eval-test.json"),
        format!(
            r#"{{"summary": {{"reward": {}, "episodes": 1, "collisions": 0}}, "episodes": []}}"#,
            -100.0 - seed as f64
        ),
    )
    .unwrap();
}

fn skipped(out: &Path) -> String {
    std::fs::read_to_string(out.join("skipped.md")).unwrap()
}

#[test]
fn each_run_is_counted_once_by_path_and_by_content() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    write_run(&runs.join("a"), 1, 3);
    write_run(&runs.join("b"), 2, 3);
    let out = tmp.path().join("out");
    assert_eq!(runs_of(&ok(report(&[&runs], &out, 120))), 2);
    // The same directory twice, a directory inside another, a link to it.
    let link = tmp.path().join("link");
    symlink(&runs, &link).unwrap();
    let sub = runs.join("a");
    let o = ok(report(&[&runs, &runs, &sub, &link], &out, 120));
    assert_eq!(runs_of(&o), 2, "{o}");
    assert!(
        skipped(&out).contains("the same directory as"),
        "{}",
        skipped(&out)
    );
    // A copy of a run under another name is the same run.
    let copy = runs.join("zz-copy-of-a");
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["config.toml", "train.csv", "eval-test.json"] {
        std::fs::copy(runs.join("a").join(f), copy.join(f)).unwrap();
    }
    let o = ok(report(&[&runs], &out, 120));
    assert_eq!(runs_of(&o), 2, "{o}");
    assert!(
        skipped(&out).contains("zz-copy-of-a: a copy of a"),
        "{}",
        skipped(&out)
    );
}

#[test]
fn reads_are_bounded_and_special_files_never_hang_the_report() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    write_run(&runs.join("fifo"), 1, 3);
    write_run(&runs.join("zero"), 2, 3);
    write_run(&runs.join("huge"), 3, 3);
    write_run(&runs.join("fifo-config"), 4, 3);
    let mk = |p: &Path| {
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo on a valid C string.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    };
    // Nobody ever writes these FIFOs: a blocking open would wait forever.
    mk(&runs.join("fifo/comm.json"));
    std::fs::remove_file(runs.join("fifo/eval-test.json")).unwrap();
    mk(&runs.join("fifo/eval-test.json"));
    std::fs::remove_file(runs.join("fifo-config/config.toml")).unwrap();
    mk(&runs.join("fifo-config/config.toml"));
    symlink("/dev/zero", runs.join("zero/comm.json")).unwrap();
    // Sparse: 100 MB of zeros costs no disk.
    let f = std::fs::File::create(runs.join("huge/comm.json")).unwrap();
    f.set_len(100 << 20).unwrap();
    let out = tmp.path().join("out");
    let o = ok(report(&[&runs], &out, 120));
    assert_eq!(runs_of(&o), 3, "{o}");
    let s = skipped(&out);
    assert!(
        s.contains("fifo: comm.json unreadable") && s.contains("FIFO"),
        "{s}"
    );
    assert!(s.contains("fifo: eval-test.json unreadable"), "{s}");
    assert!(
        s.contains("zero: comm.json unreadable") && s.contains("character device"),
        "{s}"
    );
    assert!(
        s.contains("huge: comm.json unreadable") && s.contains("larger than"),
        "{s}"
    );
    // A FIFO config.toml: the directory is skipped, saying why.
    let line = s
        .lines()
        .find(|l| l.contains("fifo-config: skipped"))
        .unwrap_or_else(|| panic!("{s}"));
    assert!(line.contains("FIFO"), "{line}");
}

#[test]
fn fifos_under_every_name_read_oversized_curves_and_stalled_reads_are_noted() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let names = [
        "fifo-curve",
        "fifo-timing",
        "fifo-state",
        "huge-curve",
        "stalled",
    ];
    for (k, n) in names.iter().enumerate() {
        write_run(&runs.join(n), 10 + k as u64, 3);
    }
    let mk = |p: &Path| {
        let _ = std::fs::remove_file(p);
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo on a valid C string.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    };
    mk(&runs.join("fifo-curve/train.csv"));
    mk(&runs.join("fifo-timing/timing.json"));
    mk(&runs.join("fifo-state/sweep-state.json"));
    // One byte over the curve's 512 MiB bound, sparse (no disk).
    std::fs::File::create(runs.join("huge-curve/train.csv"))
        .unwrap()
        .set_len((512 << 20) + 1)
        .unwrap();
    // A comm.json whose read hangs (the test-only hook stands in for a
    // hung network filesystem), given up after 300 ms instead of 30 s.
    std::fs::write(runs.join("stalled/comm.json"), b"{}").unwrap();
    let out = tmp.path().join("out");
    let o = ok(report_with(
        &[&runs],
        &out,
        120,
        &[
            ("MACACC_FAULT_STALL_READ", "comm.json"),
            ("MACACC_FAULT_READ_STALL_MS", "300"),
        ],
    ));
    // Every run is still a run: only the unreadable file is left out.
    assert_eq!(runs_of(&o), names.len(), "{o}");
    let s = skipped(&out);
    let line = |start: &str| {
        s.lines()
            .find(|l| l.contains(start))
            .unwrap_or_else(|| panic!("no note {start:?} in {s}"))
            .to_string()
    };
    assert!(line("fifo-curve: train.csv unreadable").contains("FIFO"));
    assert!(line("fifo-timing: ").contains("timing.json is not a regular file (a FIFO)"));
    assert!(line("fifo-state: sweep-state.json unreadable").contains("FIFO"));
    assert!(line("huge-curve: train.csv unreadable").contains("larger than the 536870912 bytes"));
    assert!(line("stalled: comm.json unreadable").contains("stalled: no data for 0.3 s"));
}

#[test]
fn every_skipped_file_and_row_is_noted_and_configs_are_validated_as_train_does() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    write_run(&runs.join("good"), 1, 3);
    write_run(&runs.join("nan"), 2, 3);
    write_run(&runs.join("zero-vehicles"), 3, 0);
    write_run(&runs.join("bad-eval"), 4, 3);
    // Two non-finite rewards and a cut row.
    std::fs::write(
        runs.join("nan/train.csv"),
        "step,episode,seed,reward\n300,1,7,-10\n600,2,7,NaN\n900,3,7,inf\n1200,4,7,-5\n1500,5\n",
    )
    .unwrap();
    std::fs::write(
        runs.join("bad-eval/eval-test.json"),
        r#"{"summary": {"reward": "NaN", "episodes": 1}}"#,
    )
    .unwrap();
    let out = tmp.path().join("out");
    let o = ok(report(&[&runs], &out, 120));
    assert_eq!(runs_of(&o), 3, "{o}");
    let s = skipped(&out);
    assert!(
        s.contains("nan: train.csv has 2 row(s) with a non-finite reward (first: row 3, step 600)"),
        "{s}"
    );
    assert!(s.contains("nan: train.csv row 6 unreadable"), "{s}");
    assert!(s.contains("bad-eval: eval-test.json unreadable"), "{s}");
    assert!(
        s.contains("zero-vehicles: skipped") && s.contains("env.vehicles"),
        "{s}"
    );
    // The notes are in the report itself too.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("zero-vehicles: skipped"), "{md}");
}

#[test]
fn the_report_owns_its_output_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    write_run(&runs.join("a"), 1, 3);
    write_run(&runs.join("b"), 2, 3);
    let out = tmp.path().join("out");
    ok(report(&[&runs], &out, 120));
    // Files of an earlier report (a figure of a group gone since), and a
    // hidden file the user keeps there.
    std::fs::write(out.join("figures/old-figure.png"), b"old").unwrap();
    std::fs::write(out.join("tables/old-table.csv"), b"old").unwrap();
    std::fs::write(out.join(".gitignore"), b"report.md\n").unwrap();
    ok(report(&[&runs], &out, 120));
    assert!(!out.join("figures/old-figure.png").exists());
    assert!(!out.join("tables/old-table.csv").exists());
    assert_eq!(
        std::fs::read(out.join(".gitignore")).unwrap(),
        b"report.md\n"
    );
    assert!(out.join("report.md").is_file());
    // No staging folder is left beside it.
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // A folder that is not a report, or that holds the runs, is refused
    // and left as it was.
    let mine = tmp.path().join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("thesis.tex"), b"keep").unwrap();
    let o = report(&[&runs], &mine, 120);
    assert!(!o.status.success());
    assert!(text(&o).contains("not an earlier report"), "{}", text(&o));
    assert_eq!(std::fs::read(mine.join("thesis.tex")).unwrap(), b"keep");
    let o = report(&[&runs.join("a")], &runs, 120);
    assert!(!o.status.success());
    assert!(text(&o).contains("holds the run directory"), "{}", text(&o));
    assert!(runs.join("a/config.toml").is_file());
}
