//! `macacc archive`: a report made from an archive (no checkpoints, no
//! models) is the report of the live runs, byte for byte, example episodes
//! included; an archived file that changed is refused; a run given both
//! live and archived counts once; unfinished runs are not archived.

mod common;

use common::{bin, ok_stdout, plan_sweep, small_sweep};
use std::path::Path;

/// `macacc COMMAND DIR... --output OUT`, which must succeed; its stdout.
fn dirs_to_output(command: &str, dirs: &[&Path], out: &Path) -> String {
    let mut c = bin();
    c.arg(command);
    for d in dirs {
        c.arg(d);
    }
    ok_stdout(command, c.arg("--output").arg(out).output())
}

fn report(dirs: &[&Path], out: &Path) -> String {
    dirs_to_output("report", dirs, out)
}

fn archive(dirs: &[&Path], out: &Path) -> String {
    dirs_to_output("archive", dirs, out)
}

/// Every file under `dir` (relative path, bytes), sorted.
fn tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut v = Vec::new();
    walk(dir, dir, &mut v);
    v.sort();
    v
}

#[test]
fn a_report_from_the_archive_equals_the_report_from_the_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("sweep");
    std::fs::create_dir_all(&runs).unwrap();
    plan_sweep(&small_sweep(600, 600), &runs);
    ok_stdout(
        "sweep local",
        bin()
            .args(["sweep", "local", "-j", "2"])
            .arg(&runs)
            .output(),
    );
    let live = tmp.path().join("live");
    report(&[&runs], &live);

    let arch = tmp.path().join("archive");
    let said = archive(&[&runs], &arch);
    assert!(said.contains("archived 4 run(s)"), "{said}");
    // Nothing heavy is archived: no checkpoint, no model, no event log.
    let files = tree(&arch);
    assert!(!files.is_empty());
    for (name, _) in &files {
        assert!(
            !name.ends_with(".safetensors") && !name.contains("tfevents"),
            "{name} archived"
        );
    }
    let actions: Vec<_> = files
        .iter()
        .filter(|(n, _)| n.ends_with("example-actions-2000.csv"))
        .collect();
    assert_eq!(actions.len(), 4, "one example episode per run");

    // The archive alone (the runs deleted) gives the same report, figures
    // included: the example episodes replay from their actions.
    let moved = tmp.path().join("gone");
    std::fs::rename(&runs, &moved).unwrap();
    let from_archive = tmp.path().join("from-archive");
    report(&[&arch], &from_archive);
    let (a, b) = (tree(&live), tree(&from_archive));
    let names = |t: &[(String, Vec<u8>)]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b));
    assert!(
        names(&a).iter().any(|n| n.starts_with("figures/episode-")),
        "the live report has example episodes: {:?}",
        names(&a)
    );
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        // The Markdown and HTML name their source folder; nothing else may differ.
        if name.starts_with("report.") || name == "skipped.md" {
            let strip = |t: &[u8]| {
                String::from_utf8_lossy(t)
                    .replace(&moved.display().to_string(), "SRC")
                    .replace(&runs.display().to_string(), "SRC")
                    .replace(&arch.display().to_string(), "SRC")
            };
            assert_eq!(strip(x), strip(y), "{name} differs");
        } else {
            assert!(
                x == y,
                "{name} differs between the live and the archived report"
            );
        }
    }

    // Both given: each run counted once, the live one.
    std::fs::rename(&moved, &runs).unwrap();
    let both = tmp.path().join("both");
    let out = report(&[&arch, &runs], &both);
    let md = std::fs::read_to_string(both.join("report.md")).unwrap();
    assert!(md.contains("from 4 run directories"), "{out}\n{md}");
    assert_eq!(md.matches("the live run is counted").count(), 4, "{md}");
    assert_eq!(
        std::fs::read(both.join("tables/table1-reward.csv")).unwrap(),
        std::fs::read(live.join("tables/table1-reward.csv")).unwrap()
    );

    // An archived evaluation edited by hand: that run is refused, with why.
    let eval = files
        .iter()
        .map(|(n, _)| n)
        .find(|n| n.ends_with("eval-reference.json"))
        .unwrap();
    let path = arch.join(eval);
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replacen("\"reward\"", "\"reward\" ", 1)).unwrap();
    let edited = tmp.path().join("edited");
    report(&[&arch], &edited);
    let skipped = std::fs::read_to_string(edited.join("skipped.md")).unwrap();
    assert!(
        skipped.contains("eval-reference.json changed since it was archived"),
        "{skipped}"
    );
    let md = std::fs::read_to_string(edited.join("report.md")).unwrap();
    assert!(md.contains("from 3 run directories"), "{md}");

    // Archiving again replaces the edited copy whole.
    archive(&[&runs], &arch);
    assert_eq!(tree(&arch), files);
}

#[test]
fn unfinished_runs_are_not_archived() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    // A run trained by hand and never evaluated.
    ok_stdout(
        "train",
        bin()
            .args(["train", "--vehicles", "3", "--steps", "300", "--output"])
            .arg(runs.join("hand"))
            .output(),
    );
    // A sweep entry whose state says it failed (its files as a done one's).
    let sweep = runs.join("sweep");
    std::fs::create_dir_all(&sweep).unwrap();
    plan_sweep(&small_sweep(300, 300), &sweep);
    ok_stdout(
        "sweep local",
        bin()
            .args(["sweep", "local", "-j", "2"])
            .arg(&sweep)
            .output(),
    );
    let state = std::fs::read_dir(sweep.join("runs"))
        .unwrap()
        .flatten()
        .map(|e| e.path().join("sweep-state.json"))
        .next()
        .unwrap();
    let text = std::fs::read_to_string(&state).unwrap();
    assert!(text.contains("\"done\""), "{text}");
    std::fs::write(&state, text.replace("\"done\"", "\"failed\"")).unwrap();

    let arch = tmp.path().join("archive");
    let out = bin()
        .arg("archive")
        .arg(&runs)
        .arg("--output")
        .arg(&arch)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains("archived 3 run(s)"), "{stdout}");
    assert!(stderr.contains("hand: no evaluation yet"), "{stderr}");
    assert!(stderr.contains("\"failed\", not done"), "{stderr}");
    assert_eq!(stderr.matches("note: not archived").count(), 2, "{stderr}");
    // An archive inside the folder it archives is refused.
    let out = bin()
        .arg("archive")
        .arg(&runs)
        .arg("--output")
        .arg(runs.join("archive"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("lies inside"));
}
