//! `macacc report DIR --output OUT`: the paper's tables and figures from
//! run directories alone.
//!
//! Every directory under DIR holding a `config.toml` is a run
//! ([`load`]); runs are grouped by (environment, algorithm incl.
//! QMACACC(n), scenario, vehicles, eps_c), seeds being the replicates
//! ([`tables`]). The report writes `report.md`, `report.html` (self
//! contained), `tables/*.csv` and `figures/*.png` / `*.svg` ([`write`],
//! [`figures`]); the paper's values sit beside ours ([`paper`]).

pub mod archive;
pub mod channel;
pub mod figures;
pub mod files;
pub mod gaps;
pub mod load;
pub mod measures;
pub mod paper;
pub mod plots;
pub mod stats;
pub mod study;
pub mod tables;
pub mod windows;
pub mod write;

#[cfg(test)]
mod tests;

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

use crate::io::write_atomic;

/// What `macacc report` reads and writes.
#[derive(Debug, Clone)]
pub struct ReportRequest {
    /// Directories holding run directories (each searched recursively; a
    /// run is a directory with a config.toml), e.g. a CACC sweep and an
    /// ATSC sweep.
    pub dirs: Vec<PathBuf>,
    /// Output directory (created; its report files are replaced).
    pub output: PathBuf,
    /// Also write the report as FILE (the project's RESULTS.md), its
    /// figure and table links pointing into OUT.
    pub results: Option<PathBuf>,
    /// The findings behind the "Why our numbers differ" table
    /// (docs/paper-gaps.toml; [`gaps`]).
    pub explanations: Option<PathBuf>,
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    pub runs: usize,
    pub tables: usize,
    pub figures: usize,
    pub notes: Vec<String>,
}

/// Read the runs under `dir` and write the report into `out`.
pub fn write_report(dir: &Path, out: &Path) -> Result<Written> {
    write_report_from(&[dir], out, None)
}

/// The path of `target` as a link from a file in `from_dir`: relative when
/// `target` lies under it, else absolute (both canonicalised).
fn link_path(from_dir: &Path, target: &Path) -> String {
    let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let (from, to) = (canon(from_dir), canon(target));
    match to.strip_prefix(&from) {
        Ok(rel) if rel.as_os_str().is_empty() => String::new(),
        Ok(rel) => format!("{}/", rel.display()),
        Err(_) => format!("{}/", to.display()),
    }
}

/// Read the runs under every directory of `dirs` and write the report into
/// `out`; with `results`, also the Markdown as that file (links into `out`).
pub fn write_report_from(dirs: &[&Path], out: &Path, results: Option<&Path>) -> Result<Written> {
    write_report_with(dirs, out, results, None)
}

/// [`write_report_from`] with the findings of an explanations file
/// ([`gaps::Explanations`]) in its "Why our numbers differ" table.
pub fn write_report_with(
    dirs: &[&Path],
    out: &Path,
    results: Option<&Path>,
    explanations: Option<&gaps::Explanations>,
) -> Result<Written> {
    check_output(dirs, out)?;
    let loaded = load::load_all(dirs)?;
    let dir = dirs
        .iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join("`, `");
    let dir = Path::new(&dir);
    let data = tables::Data::new(&loaded.runs);
    // The paper's tables, then the study's (built on them).
    let mut tabs = tables::build(&data);
    tabs.extend(study::tables(&data));
    tabs.extend(windows::tables(&data));
    let (gap_tables, gap_notes) = gaps::tables(&data, explanations);
    tabs.extend(gap_tables);
    tabs.extend(channel::tables(&data));
    let mut figs = plots::build(&data);
    figs.extend(study::figures(&data));
    figs.extend(channel::figures(&data));
    let mut notes = loaded.notes.clone();
    notes.extend(data.notes.iter().cloned());
    notes.extend(gap_notes);
    if loaded.runs.is_empty() {
        notes.push(format!(
            "no run directory (a directory with config.toml) found under {}",
            dir.display()
        ));
    }
    // Written into a fresh folder beside `out`, swapped in at the end: no
    // file of an earlier report survives, and a failed report leaves the
    // earlier one whole.
    let staging = Staging::new(out)?;
    let final_out = out;
    let out = staging.path();
    for sub in ["tables", "figures"] {
        std::fs::create_dir_all(out.join(sub))
            .with_context(|| format!("cannot create {}", out.join(sub).display()))?;
    }
    for t in &tabs {
        write_atomic(
            &out.join("tables").join(format!("{}.csv", t.id)),
            &write::csv(t)?,
        )?;
    }
    let mut rendered = Vec::with_capacity(figs.len());
    for f in figs {
        let svg = figures::svg(&f).with_context(|| format!("figure {}", f.id))?;
        let png = figures::png(&f).with_context(|| format!("figure {}", f.id))?;
        write_atomic(
            &out.join("figures").join(format!("{}.svg", f.id)),
            svg.as_bytes(),
        )?;
        write_atomic(&out.join("figures").join(format!("{}.png", f.id)), &png)?;
        rendered.push((f, svg));
    }
    let mut doc = write::Doc {
        source: dir.display().to_string(),
        runs: loaded.runs.len(),
        groups: data.groups.len(),
        notes: &notes,
        tables: &tabs,
        figures: &rendered,
        link_prefix: String::new(),
    };
    write_atomic(&out.join("report.md"), write::markdown(&doc).as_bytes())?;
    write_atomic(&out.join("report.html"), write::html(&doc).as_bytes())?;
    write_atomic(&out.join(SKIPPED_FILE), skipped_markdown(&notes).as_bytes())?;
    staging.commit()?;
    let out = final_out;
    if let Some(file) = results {
        let parent = match file.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        doc.link_prefix = link_path(parent, out);
        write_atomic(file, write::results_markdown(&doc).as_bytes())?;
    }
    Ok(Written {
        runs: loaded.runs.len(),
        tables: tabs.len(),
        figures: rendered.len(),
        notes,
    })
}

/// The report's list of every file, row and run it left out and why.
pub const SKIPPED_FILE: &str = "skipped.md";

/// The files a report writes at the top of its folder; a folder holding
/// one of them (or nothing) is a report's, which `macacc report` may replace.
const REPORT_MARKERS: [&str; 3] = ["report.md", "report.html", SKIPPED_FILE];

fn skipped_markdown(notes: &[String]) -> String {
    let mut s = String::from(
        "# Skipped by `macacc report`

Every run directory, file or row the report left out, and why.

",
    );
    if notes.is_empty() {
        s.push_str("Nothing was skipped.\n");
    }
    for n in notes {
        s.push_str(&format!("- {}\n", n.replace('\n', " ")));
    }
    s
}

/// Refuse an output folder the report does not own: one that holds an
/// input directory (the swap would move the runs away), or a non-empty
/// folder that is not an earlier report.
fn check_output(dirs: &[&Path], out: &Path) -> Result<()> {
    let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let o = canon(out);
    for d in dirs {
        if canon(d).starts_with(&o) {
            anyhow::bail!(
                "--output {} holds the run directory {} it reports on: give an output folder outside it (e.g. {}/report)",
                out.display(),
                d.display(),
                d.display()
            );
        }
    }
    if out.exists() {
        if !out.is_dir() {
            anyhow::bail!("--output {} is a file, not a folder", out.display());
        }
        let mut entries = std::fs::read_dir(out)
            .with_context(|| format!("cannot list {}", out.display()))?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| !n.starts_with('.'));
        let names: Vec<String> = entries.by_ref().collect();
        if !names.is_empty() && !names.iter().any(|n| REPORT_MARKERS.contains(&n.as_str())) {
            anyhow::bail!(
                "--output {} is a folder that is not an earlier report (it has no report.md or report.html): \
                 the report replaces its output folder whole, so give a new or empty folder",
                out.display()
            );
        }
    }
    Ok(())
}

/// A fresh folder beside the output, swapped in by [`Staging::commit`]
/// and removed if the report fails before that.
struct Staging {
    out: PathBuf,
    tmp: PathBuf,
    done: bool,
}

impl Staging {
    fn new(out: &Path) -> Result<Self> {
        let name = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "report".into());
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
        // Staging folders of killed reports (their pid gone) are removed.
        let prefix = format!(".{name}.new-");
        for e in std::fs::read_dir(&parent).into_iter().flatten().flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            let pid = n.strip_prefix(&prefix).map(|r| r.trim_end_matches(".old"));
            if let Some(pid) = pid
                && pid.bytes().all(|b| b.is_ascii_digit())
                && !Path::new(&format!("/proc/{pid}")).exists()
            {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
        let tmp = parent.join(format!(".{name}.new-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        Ok(Staging {
            out: out.to_path_buf(),
            tmp,
            done: false,
        })
    }

    fn path(&self) -> &Path {
        &self.tmp
    }

    /// Put the new report in place of the old: hidden files of the old
    /// folder (a `.gitignore`) are kept, everything else replaced.
    fn commit(mut self) -> Result<()> {
        if self.out.is_dir() {
            for e in std::fs::read_dir(&self.out)
                .with_context(|| format!("cannot list {}", self.out.display()))?
                .filter_map(|e| e.ok())
            {
                let n = e.file_name();
                if n.to_string_lossy().starts_with('.') && e.file_type().is_ok_and(|t| t.is_file())
                {
                    std::fs::copy(e.path(), self.tmp.join(&n))
                        .with_context(|| format!("cannot keep {}", e.path().display()))?;
                }
            }
            if exchange(&self.tmp, &self.out).is_ok() {
                // One atomic step: the staging path now holds the old report.
                let _ = std::fs::remove_dir_all(&self.tmp);
            } else {
                // No RENAME_EXCHANGE here (another OS, some file systems):
                // two renames, the old report moved back if the second fails.
                let old = self.tmp.with_extension("old");
                let _ = std::fs::remove_dir_all(&old);
                std::fs::rename(&self.out, &old).with_context(|| {
                    format!(
                        "cannot move the earlier report {} aside",
                        self.out.display()
                    )
                })?;
                if let Err(e) = std::fs::rename(&self.tmp, &self.out) {
                    let _ = std::fs::rename(&old, &self.out);
                    return Err(e).with_context(|| {
                        format!("cannot move the report to {}", self.out.display())
                    });
                }
                let _ = std::fs::remove_dir_all(&old);
            }
        } else {
            std::fs::rename(&self.tmp, &self.out)
                .with_context(|| format!("cannot move the report to {}", self.out.display()))?;
        }
        self.done = true;
        Ok(())
    }
}

/// Swap two paths atomically (Linux `renameat2(RENAME_EXCHANGE)`).
#[cfg(target_os = "linux")]
pub(crate) fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
    };
    let (a, b) = (c(a)?, c(b)?);
    // SAFETY: two valid NUL-terminated paths, relative to the cwd.
    let r = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
pub(crate) fn exchange(_: &Path, _: &Path) -> std::io::Result<()> {
    Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// The `macacc report` command.
pub fn run(args: &ReportRequest) -> Result<()> {
    let dirs: Vec<&Path> = args.dirs.iter().map(PathBuf::as_path).collect();
    // Checked before any run is read: a bad file stops the report at once.
    let ex = args
        .explanations
        .as_deref()
        .map(gaps::Explanations::load)
        .transpose()?;
    let w = write_report_with(&dirs, &args.output, args.results.as_deref(), ex.as_ref())?;
    for n in &w.notes {
        eprintln!("note: {n}");
    }
    println!(
        "report of {} runs: {} tables, {} figures in {} (report.md, report.html)",
        w.runs,
        w.tables,
        w.figures,
        args.output.display()
    );
    if let Some(f) = &args.results {
        println!("and {}", f.display());
    }
    Ok(())
}
