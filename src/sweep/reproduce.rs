//! `macacc reproduce`: the sweep of the paper's CACC experiments (docs/model.md
//! sections 7-8), planned, run (here or on Slurm), then reported.
//!
//! - Tables I and II: the seven algorithms x catchup / slowdown, 8 vehicles;
//! - quantization: QMACACC(n), n = 1, 2, 4 (n = 0 is MACACC above);
//! - platoon size: MACACC, QMACACC(1) and FPrint (the paper's strongest
//!   baseline there) with 2 and 12 vehicles (8 is above);
//! - evaluations: `test` (the 50 reference seeds, the training range; the report's Tables I, II)
//!   for every run; `unseen` (catchup a in [2.5, 3.5], slowdown b in
//!   [0.5, 1.5]) for the runs Tables III and IV compare: ConseNet, FPrint,
//!   QMACACC(1) and MACACC at 8 vehicles.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::process::Command;

use super::exec::Runner;
use super::slurm::SlurmOptions;
use crate::algo::Algorithm;
use crate::io::write_atomic;

/// The configuration keys the paper's sweep sets (one place to follow a
/// renaming of the configuration).
const ALGORITHM: &str = "train.algorithm";
const SCENARIO: &str = "env.scenario";
const VEHICLES: &str = "env.vehicles";
const SEED: &str = "train.seed";
const STEPS: &str = "train.steps";
const QUANTIZE: &str = "consensus.quantize";

/// Tables I and II, in the paper's column order.
const ALGORITHMS: [Algorithm; 7] = [
    Algorithm::Ia2c,
    Algorithm::Fprint,
    Algorithm::Consensus,
    Algorithm::Neurcomm,
    Algorithm::Commnet,
    Algorithm::Dial,
    Algorithm::Macacc,
];

/// Runs per seed of the paper's grid: 7 algorithms x 2 scenarios, 3
/// quantization levels x 2, and 3 algorithms x 2 sizes x 2.
const RUNS_PER_SEED: u64 = 14 + 6 + 12;

/// The names of `algorithms` as a TOML list.
fn names(algorithms: &[Algorithm]) -> String {
    quoted(&algorithms.iter().map(|a| a.name()).collect::<Vec<_>>())
}

/// What `macacc reproduce` runs.
#[derive(Debug, Clone)]
pub struct ReproduceRequest {
    /// Seeds per setting (1, 2, ..., N); the paper used 3.
    pub seeds: u64,
    /// Training steps of every run (default: the paper's 1M); smaller for a quick look.
    pub steps: Option<u64>,
    /// Runs at a time on this machine, one thread each.
    pub jobs: usize,
    /// Submit to Slurm instead of running here (the aggregation job
    /// writes the report).
    pub slurm: bool,
    pub slurm_opts: SlurmOptions,
    /// Write the sweep file and manifest only.
    pub plan_only: bool,
    /// The sweep directory.
    pub output: PathBuf,
    /// The most runs the sweep may expand to.
    pub max_entries: usize,
}

fn list(xs: impl IntoIterator<Item = String>) -> String {
    format!("[{}]", xs.into_iter().collect::<Vec<_>>().join(", "))
}

fn quoted(xs: &[&str]) -> String {
    list(xs.iter().map(|s| format!("\"{s}\"")))
}

/// The paper's sweep as a sweep file.
pub fn paper_sweep(seeds: u64, steps: Option<u64>) -> String {
    let seeds = list((1..=seeds).map(|s| s.to_string()));
    let both = quoted(&["catchup", "slowdown"]);
    let mut t =
        String::from("# The paper's CACC experiments (written by `macacc reproduce`).\n\n[base]\n");
    t += &format!("\"{VEHICLES}\" = 8\n");
    if let Some(s) = steps {
        t += &format!("\"{STEPS}\" = {s}\n");
    }
    t += "\n# Tables I and II: every algorithm.\n[[grid]]\n";
    t += &format!("\"{ALGORITHM}\" = {}\n", names(&ALGORITHMS));
    t += &format!("\"{SCENARIO}\" = {both}\n\"{SEED}\" = {seeds}\n");
    t += "\n# Quantization table: QMACACC(n).\n[[grid]]\n";
    let macacc = names(&[Algorithm::Macacc]);
    t += &format!("\"{ALGORITHM}\" = {macacc}\n\"{QUANTIZE}\" = [1, 2, 4]\n");
    t += &format!("\"{SCENARIO}\" = {both}\n\"{SEED}\" = {seeds}\n");
    t += "\n# Platoon sizes 2 and 12 (8 is above): MACACC, FPrint, QMACACC(1).\n[[grid]]\n";
    let sizes = names(&[Algorithm::Macacc, Algorithm::Fprint]);
    t += &format!("\"{ALGORITHM}\" = {sizes}\n\"{VEHICLES}\" = [2, 12]\n");
    t += &format!("\"{SCENARIO}\" = {both}\n\"{SEED}\" = {seeds}\n");
    t += "\n[[grid]]\n";
    t += &format!("\"{ALGORITHM}\" = {macacc}\n\"{QUANTIZE}\" = [1]\n\"{VEHICLES}\" = [2, 12]\n");
    t += &format!("\"{SCENARIO}\" = {both}\n\"{SEED}\" = {seeds}\n");
    t += "\n# Table I/II and every table: the 50 reference seeds.\n[[evaluation]]\nname = \"test\"\nepisodes = 50\n";
    // One name, two ranges: the condition picks the range by scenario, so
    // every Table III run has eval-unseen.json.
    for (scenario, range) in [("catchup", "[2.5, 3.5]"), ("slowdown", "[0.5, 1.5]")] {
        t += &format!(
            "\n# Tables III and IV: unseen initial conditions ({scenario}).\n[[evaluation]]\nname = \"unseen\"\nepisodes = 50\ninit_range = {range}\n"
        );
        t += &format!(
            "when = {{ \"{SCENARIO}\" = \"{scenario}\", \"{VEHICLES}\" = 8, \"{ALGORITHM}\" = {}, \"{QUANTIZE}\" = [0, 1] }}\n",
            names(&[Algorithm::Consensus, Algorithm::Fprint, Algorithm::Macacc])
        );
    }
    t
}

/// Run `macacc report DIR --output DIR/report` (a separate process, as the
/// Slurm aggregation job runs it: sweeps do not link the report).
fn report(exe: &Path, dir: &Path) -> Result<()> {
    let out = dir.join("report");
    let status = Command::new(exe)
        .arg("report")
        .arg(dir)
        .arg("--output")
        .arg(&out)
        .status()
        .context("cannot run macacc report")?;
    if !status.success() {
        anyhow::bail!("macacc report {} failed ({status})", dir.display());
    }
    eprintln!("report in {}", out.display());
    Ok(())
}

/// `macacc reproduce`.
pub fn run(a: &ReproduceRequest) -> Result<()> {
    // Everything checked before anything is written.
    if a.seeds == 0 {
        anyhow::bail!("--seeds must be >= 1");
    }
    if !a.slurm && !a.plan_only {
        super::local::check_jobs(a.jobs)?;
    }
    if a.slurm {
        super::slurm::validate(&a.slurm_opts)?;
    }
    // 32 runs per seed: refused here, before a sweep file of 10^5 seeds
    // is even written out.
    let runs = a.seeds.saturating_mul(RUNS_PER_SEED);
    if runs > a.max_entries as u64 {
        return Err(super::spec::SweepError::TooMany {
            count: u128::from(runs),
            limit: a.max_entries,
        }
        .into());
    }
    let dir = &a.output;
    let file = dir.join("sweep.toml");
    let text = paper_sweep(a.seeds, a.steps);
    let o = super::PlanOptions {
        max_entries: a.max_entries,
        ..super::PlanOptions::default()
    };
    let planned = super::plan_text(&text, &file.display().to_string(), dir, &o).with_context(|| {
        format!(
            "macacc reproduce cannot plan into {}: give another --output for other settings (or extend the sweep with \
             `macacc sweep plan FILE --output {} --extend`)",
            dir.display(),
            dir.display()
        )
    })?;
    write_atomic(&file, text.as_bytes())?;
    eprintln!("{}", planned.describe(dir));
    if a.plan_only {
        return Ok(());
    }
    if a.slurm {
        super::slurm::submit(dir, &a.slurm_opts)?;
        eprintln!(
            "the aggregation job writes the report to {}/report",
            dir.display()
        );
        return Ok(());
    }
    let runner = Runner::current(1)?;
    super::local::run_local(dir, a.jobs, &runner)?;
    report(&runner.exe, dir)
}
