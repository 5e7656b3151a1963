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
pub mod paper;
pub mod plots;
pub mod tables;
pub mod write;

#[cfg(test)]
mod tests;

use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

use crate::io::write_atomic;

/// `macacc report` flags.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Directory holding run directories (searched recursively; a run is a
    /// directory with a config.toml).
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Output directory (created; its report files are replaced).
    #[arg(long, value_name = "OUT")]
    pub output: PathBuf,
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
    let loaded = load::load_runs(dir)?;
    let data = tables::Data::new(&loaded.runs);
    let tabs = tables::build(&data);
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
    let doc = write::Doc {
        source: dir.display().to_string(),
        runs: loaded.runs.len(),
        groups: data.groups.len(),
        notes: &notes,
        tables: &tabs,
        figures: &rendered,
    };
    write_atomic(&out.join("report.md"), write::markdown(&doc).as_bytes())?;
    write_atomic(&out.join("report.html"), write::html(&doc).as_bytes())?;
    Ok(Written {
        runs: loaded.runs.len(),
        tables: tabs.len(),
        figures: rendered.len(),
        notes,
    })
}

/// The `macacc report` command.
pub fn run(args: &ReportArgs) -> Result<()> {
    let w = write_report(&args.dir, &args.output)?;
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
    Ok(())
}
