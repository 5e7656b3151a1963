//! `macacc report DIR --output OUT`: the paper's tables and figures from
//! run directories alone.
//!
//! Every directory under DIR holding a `config.toml` is a run
//! ([`load`]); runs are grouped by (environment, algorithm incl.
//! QMACACC(n), scenario, vehicles, eps_c), seeds being the replicates
//! ([`tables`]). The report writes `report.md`, `report.html` (self
//! contained), `tables/*.csv` and `figures/*.png` / `*.svg` ([`write`],
//! [`figures`]); the paper's values sit beside ours ([`paper`]).

pub mod figures;
pub mod load;
pub mod measures;
pub mod paper;
pub mod plots;
pub mod stats;
pub mod study;
pub mod tables;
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
    let mut loaded = load::Loaded::default();
    for dir in dirs {
        let l = load::load_runs(dir)?;
        loaded.runs.extend(l.runs);
        loaded.notes.extend(l.notes);
    }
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
    let figs = plots::build(&data);
    let mut notes = loaded.notes.clone();
    if loaded.runs.is_empty() {
        notes.push(format!(
            "no run directory (a directory with config.toml) found under {}",
            dir.display()
        ));
    }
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

/// The `macacc report` command.
pub fn run(args: &ReportRequest) -> Result<()> {
    let dirs: Vec<&Path> = args.dirs.iter().map(PathBuf::as_path).collect();
    let w = write_report_from(&dirs, &args.output, args.results.as_deref())?;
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
