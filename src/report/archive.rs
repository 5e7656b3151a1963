//! Run archives: the files a report reads of each finished run (its
//! configuration, curve, evaluations, byte counts and timing), without the
//! checkpoints and models, in a folder small enough to commit. Run
//! directories are scratch (here they do not outlive a working session);
//! an archive lets `macacc report` remake every table from runs made in
//! different sessions, and lets a reader check the numbers of RESULTS.md
//! against the files they came from. Of `train.csv` it keeps the columns
//! the report reads (`step`, `reward`).
//!
//! Each archived run holds [`MARKER`], listing every file with its size and
//! CRC-32; the report checks them on read and skips a run whose files were
//! changed or cut. A run's example episode (the report's trajectory
//! figure) needs its model, which is not archived: the archive keeps the
//! greedy actions of that episode instead ([`example_actions_name`]); the
//! platoon is deterministic given its seed and actions, so the replay is
//! the same episode, bit for bit.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

use super::files::{
    CONFIG_LIMIT, FORMAT, FileSum, MARKER, Marker, example_actions_name, is_report_input, limit_of,
};

/// What [`archive`] did.
#[derive(Debug, Default)]
pub struct Archived {
    /// Archived runs, by destination.
    pub runs: Vec<PathBuf>,
    /// Bytes written (markers included).
    pub bytes: u64,
    /// Runs left out, and why.
    pub skipped: Vec<String>,
}

/// Whether a sweep's state says the entry is still running or failed
/// (a run with no state file was made by hand: it is taken as it is).
fn unfinished(dir: &Path) -> Option<String> {
    let p = dir.join("sweep-state.json");
    if !p.exists() {
        return None;
    }
    let state = crate::io::read_bounded(&p, CONFIG_LIMIT)
        .map_err(anyhow::Error::from)
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).map_err(Into::into));
    match state {
        Ok(v) => match v.get("phase").and_then(|p| p.as_str()) {
            Some("done") => None,
            Some(p) => Some(format!("its sweep entry is {p:?}, not done")),
            None => Some("its sweep-state.json has no phase".into()),
        },
        Err(e) => Some(format!("its sweep-state.json is unreadable ({e:#})")),
    }
}

/// Copy the report inputs of every finished run under each of `roots`
/// into `out/<root name>/<path of the run under its root>`, each run
/// replaced whole (an earlier copy of it is swapped out in one step). A
/// run is finished when it has an evaluation and, in a sweep, its entry is
/// done; others are listed in [`Archived::skipped`].
pub fn archive(roots: &[&Path], out: &Path) -> Result<Archived> {
    let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    for r in roots {
        if !r.is_dir() {
            bail!(
                "{} is not a directory (give the directory holding the run directories)",
                r.display()
            );
        }
        if canon(out).starts_with(canon(r)) {
            bail!(
                "--output {} lies inside {}, which is archived: give a folder outside it",
                out.display(),
                r.display()
            );
        }
    }
    let mut done = Archived::default();
    for root in roots {
        let root_name = canon(root)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "runs".into());
        let mut dirs = Vec::new();
        super::load::find_run_dirs(root, &mut dirs)?;
        for d in dirs {
            let rel = d.strip_prefix(root).unwrap_or(&d).to_path_buf();
            let name = d.display().to_string();
            if d.join(MARKER).exists() {
                done.skipped.push(format!(
                    "{name}: already an archived run (archive the runs themselves)"
                ));
                continue;
            }
            if let Some(why) = unfinished(&d) {
                done.skipped.push(format!("{name}: {why}"));
                continue;
            }
            let dest = out.join(&root_name).join(&rel);
            match archive_run(&d, &dest) {
                Ok(Some(bytes)) => {
                    done.bytes += bytes;
                    done.runs.push(dest);
                }
                Ok(None) => done.skipped.push(format!("{name}: no evaluation yet")),
                Err(e) => done.skipped.push(format!("{name}: {e:#}")),
            }
        }
    }
    Ok(done)
}

/// Archive one run into `dest`; `None` when it has no evaluation.
fn archive_run(src: &Path, dest: &Path) -> Result<Option<u64>> {
    // The run must be one the report can use: read it as the report does.
    let mut notes = Vec::new();
    let run = super::load::load_run(src, &mut notes, &src.display().to_string())?;
    if run.evals.is_empty() {
        return Ok(None);
    }
    let mut names: Vec<String> = std::fs::read_dir(src)
        .with_context(|| format!("cannot list {}", src.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| is_report_input(n))
        .collect();
    names.sort();
    let mut files: Vec<(String, Vec<u8>)> = Vec::with_capacity(names.len() + 1);
    for n in names {
        let mut bytes = crate::io::read_bounded(&src.join(&n), limit_of(&n))
            .with_context(|| format!("cannot read {n}"))?;
        if n == "train.csv" {
            bytes = curve_columns(&bytes).context("cannot read train.csv")?;
        }
        files.push((n, bytes));
    }
    if run.config.environment == "cacc" {
        // The example episode, replayable without the model.
        let seed = super::plots::EXAMPLE_SEED;
        let (traj, _) = crate::simulate::policy_episode(src, seed).context(
            "cannot replay its greedy example episode (is its model.safetensors there?)",
        )?;
        let text = traj
            .actions_text()
            .context("its example episode recorded no actions")?;
        files.push((example_actions_name(seed), text.into_bytes()));
    }
    let marker = Marker {
        format: FORMAT,
        archived_by: format!("macacc {}", env!("CARGO_PKG_VERSION")),
        source: src.display().to_string(),
        files: files
            .iter()
            .map(|(n, b)| (n.clone(), FileSum::of(b)))
            .collect(),
    };
    let marker_text = serde_json::to_string_pretty(&marker)? + "\n";
    // Written beside `dest`, then swapped in: a reader never sees half a run.
    let parent = dest
        .parent()
        .context("the archive destination has no parent folder")?;
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    let leaf = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let tmp = parent.join(format!(".{leaf}.new-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let mut total = marker_text.len() as u64;
    for (n, b) in &files {
        crate::io::write_atomic(&tmp.join(n), b)?;
        total += b.len() as u64;
    }
    crate::io::write_atomic(&tmp.join(MARKER), marker_text.as_bytes())?;
    if dest.exists() {
        if super::exchange(&tmp, dest).is_ok() {
            let _ = std::fs::remove_dir_all(&tmp);
        } else {
            let old = tmp.with_extension("old");
            std::fs::rename(dest, &old)
                .with_context(|| format!("cannot move {} aside", dest.display()))?;
            std::fs::rename(&tmp, dest)
                .with_context(|| format!("cannot move the archived run to {}", dest.display()))?;
            let _ = std::fs::remove_dir_all(&old);
        }
    } else {
        std::fs::rename(&tmp, dest)
            .with_context(|| format!("cannot move the archived run to {}", dest.display()))?;
    }
    Ok(Some(total))
}

/// The columns of `train.csv` the report reads (`step`, `reward`: the test
/// reward after each training episode, and `test_collided` where the
/// file has it), each field as written; the other columns (episode
/// seeds, training rewards) are most of the file's bytes.
fn curve_columns(csv_bytes: &[u8]) -> Result<Vec<u8>> {
    let mut rd = csv::Reader::from_reader(csv_bytes);
    let header = rd.headers()?.clone();
    let find = |name: &str| header.iter().position(|h| h == name);
    let col = |name: &str| find(name).with_context(|| format!("no {name} column"));
    let mut cols = vec![col("step")?, col("reward")?];
    let mut out = String::from("step,reward");
    if let Some(c) = find("test_collided") {
        cols.push(c);
        out.push_str(",test_collided");
    }
    out.push('\n');
    for (i, row) in rd.records().enumerate() {
        let row = row.with_context(|| format!("row {}", i + 2))?;
        for (k, &c) in cols.iter().enumerate() {
            let field = row
                .get(c)
                .with_context(|| format!("row {} lacks the column {}", i + 2, k + 1))?;
            if k > 0 {
                out.push(',');
            }
            out.push_str(field);
        }
        out.push('\n');
    }
    Ok(out.into_bytes())
}
