//! `macacc sweep`, `reproduce` and `report`: their flags onto the
//! library's plain option types.

use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;

use macacc::report::ReportRequest;
use macacc::sweep::kubernetes::{self, KubernetesOptions};
use macacc::sweep::reproduce::ReproduceRequest;
use macacc::sweep::slurm::{self, SlurmOptions};

#[derive(clap::Args)]
pub struct ArchiveArgs {
    /// Directories holding run directories (each searched recursively),
    /// e.g. runs/reproduce.
    #[arg(value_name = "DIR", required = true, num_args = 1..)]
    pub dirs: Vec<PathBuf>,
    /// The archive: each DIR's runs go to OUT/<DIR's name>/..., an earlier
    /// copy of a run replaced whole.
    #[arg(long, value_name = "OUT")]
    pub output: PathBuf,
}

/// `macacc sweep ...`.
#[derive(Args, Debug)]
pub struct SweepArgs {
    #[command(subcommand)]
    pub command: SweepCommand,
}

#[derive(Subcommand, Debug)]
pub enum SweepCommand {
    /// Expand a sweep file into DIR/manifest.json (one entry per run).
    Plan {
        /// The sweep file (TOML: [base], [grid], [[entry]], [[evaluation]]).
        file: PathBuf,
        /// The sweep directory (runs go to DIR/runs/<id>/).
        #[arg(long, value_name = "DIR")]
        output: PathBuf,
        /// DIR holds a planned sweep already: add this plan's new entries,
        /// keeping every planned one (its id, settings and run).
        #[arg(long)]
        extend: bool,
        /// The most runs the sweep may expand to (a guard against a grid
        /// far bigger than meant).
        #[arg(long, value_name = "N", default_value_t = macacc::sweep::spec::DEFAULT_MAX_ENTRIES)]
        max_entries: usize,
        /// Check every run's memory estimate against SIZE (the training
        /// machines' memory, e.g. 64G; suffixes K, M, G, T, powers of
        /// 1000). Without it planning checks no memory: `train` does, on
        /// the machine that trains.
        #[arg(long, value_name = "SIZE", value_parser = parse_size)]
        assume_memory: Option<u64>,
    },
    /// Done / running / failed / pending counts and one line per entry.
    Status {
        dir: PathBuf,
        /// Only the counts.
        #[arg(long, short)]
        quiet: bool,
    },
    /// Run entry I (train, or resume, or skip when done; then evaluate).
    Run {
        dir: PathBuf,
        /// The index; default SLURM_ARRAY_TASK_ID, then JOB_COMPLETION_INDEX.
        #[arg(long, value_name = "I")]
        index: Option<usize>,
        /// Entries per index: index I runs entries I*K .. I*K+K-1.
        #[arg(long, value_name = "K", default_value_t = 1)]
        block: usize,
        /// RAYON_NUM_THREADS of the children.
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// Run every unfinished entry here, N at a time (restart to resume).
    Local {
        dir: PathBuf,
        /// Entries at a time.
        #[arg(short = 'j', long = "jobs", default_value_t = 1)]
        jobs: usize,
        /// RAYON_NUM_THREADS of each child.
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// Write and submit a Slurm job array and an aggregation job.
    Slurm {
        dir: PathBuf,
        #[command(flatten)]
        opts: SlurmArgs,
    },
    /// Write a Kubernetes Indexed Job and an aggregation Job (not applied).
    Kubernetes {
        dir: PathBuf,
        #[command(flatten)]
        opts: KubernetesArgs,
    },
}

/// Job-array settings.
#[derive(Args, Debug)]
pub struct SlurmArgs {
    /// Partition (`sbatch --partition`); absent: the cluster's default.
    #[arg(long, value_name = "P")]
    pub partition: Option<String>,
    /// Time limit per task (`sbatch --time`, e.g. 2:00:00).
    #[arg(long, value_name = "T")]
    pub time: Option<String>,
    /// At most M tasks at once (the array's `%M`).
    #[arg(long, value_name = "M")]
    pub max_parallel: Option<usize>,
    /// CPUs per task; also the children's RAYON_NUM_THREADS.
    #[arg(long, value_name = "C", default_value_t = 1)]
    pub cpus_per_task: usize,
    /// Entries per array task (for short runs).
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub block: usize,
    /// Extra sbatch option for both jobs (repeatable), e.g. --extra-sbatch=--account=abc.
    #[arg(long, value_name = "ARG", allow_hyphen_values = true)]
    pub extra_sbatch: Vec<String>,
    /// Write the scripts and print the sbatch commands without submitting.
    #[arg(long)]
    pub dry_run: bool,
}

impl SlurmArgs {
    fn options(&self) -> SlurmOptions {
        SlurmOptions {
            partition: self.partition.clone(),
            time: self.time.clone(),
            max_parallel: self.max_parallel,
            cpus_per_task: self.cpus_per_task,
            block: self.block,
            extra_sbatch: self.extra_sbatch.clone(),
            dry_run: self.dry_run,
        }
    }
}

/// Indexed Job settings.
#[derive(Args, Debug)]
pub struct KubernetesArgs {
    /// Container image with `macacc` on its PATH (the same build that planned the sweep).
    #[arg(long, value_name = "IMAGE")]
    pub image: String,
    /// Job name (the aggregation Job is NAME-aggregate).
    #[arg(long, value_name = "NAME", default_value = "macacc-sweep")]
    pub name: String,
    /// Namespace of both Jobs; absent: kubectl's current one.
    #[arg(long, value_name = "NS")]
    pub namespace: Option<String>,
    /// PersistentVolumeClaim holding the planned sweep directory at its root.
    #[arg(long, value_name = "PVC", default_value = "macacc-sweep")]
    pub claim: String,
    /// Where the pods mount the claim (the sweep directory they run).
    #[arg(long, value_name = "PATH", default_value = "/sweep")]
    pub mount: String,
    /// At most M pods at once (the Job's parallelism); absent: every index.
    #[arg(long, value_name = "M")]
    pub max_parallel: Option<usize>,
    /// CPUs requested per pod; also the children's RAYON_NUM_THREADS.
    #[arg(long, value_name = "C", default_value_t = 1)]
    pub cpus_per_task: usize,
    /// Memory requested per pod (a Kubernetes quantity, e.g. 2Gi); absent: none.
    #[arg(long, value_name = "Q")]
    pub memory: Option<String>,
    /// Entries per index (for short runs).
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub block: usize,
    /// Reruns of a failed index before it counts as failed (backoffLimitPerIndex).
    #[arg(long, value_name = "R", default_value_t = 3)]
    pub retries: usize,
}

impl KubernetesArgs {
    fn options(&self) -> KubernetesOptions {
        KubernetesOptions {
            image: self.image.clone(),
            name: self.name.clone(),
            namespace: self.namespace.clone(),
            claim: self.claim.clone(),
            mount: self.mount.clone(),
            max_parallel: self.max_parallel,
            cpus_per_task: self.cpus_per_task,
            memory: self.memory.clone(),
            block: self.block,
            retries: self.retries,
        }
    }
}

#[derive(Args, Debug)]
pub struct ReproduceArgs {
    /// Seeds per setting (1, 2, ..., N); the paper used 3.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Training steps of every run (default: the paper's 1M); smaller for a quick look.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Run on this machine (the default).
    #[arg(long, conflicts_with = "slurm")]
    pub local: bool,
    /// Runs at a time with --local, one thread each.
    #[arg(short = 'j', long = "jobs", default_value_t = 2)]
    pub jobs: usize,
    /// Submit to Slurm instead (the aggregation job writes the report).
    #[arg(long)]
    pub slurm: bool,
    #[command(flatten)]
    pub slurm_opts: SlurmArgs,
    /// Write the sweep file and manifest only.
    #[arg(long)]
    pub plan_only: bool,
    /// The most runs the sweep may expand to (seeds x 32 for the paper's grid).
    #[arg(long, value_name = "N", default_value_t = macacc::sweep::spec::DEFAULT_MAX_ENTRIES)]
    pub max_entries: usize,
    /// The sweep directory.
    #[arg(long, value_name = "DIR", default_value = "runs/reproduce")]
    pub output: PathBuf,
}

/// `macacc report` flags.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Directories holding run directories (each searched recursively; a
    /// run is a directory with a config.toml), e.g. a CACC sweep and an
    /// ATSC sweep.
    #[arg(value_name = "DIR", required = true, num_args = 1..)]
    pub dirs: Vec<PathBuf>,
    /// Output directory (created; its report files are replaced).
    #[arg(long, value_name = "OUT")]
    pub output: PathBuf,
    /// Also write the report as FILE (the project's RESULTS.md), its
    /// figure and table links pointing into OUT.
    #[arg(long, value_name = "FILE")]
    pub results: Option<PathBuf>,
    /// Findings for the "Why our numbers differ from the paper's" table
    /// (the project's docs/paper-gaps.toml; the rows are chosen by the
    /// numbers, the file says why)
    #[arg(long, value_name = "FILE")]
    pub explanations: Option<PathBuf>,
}

/// `macacc sweep ...`.
pub fn sweep(a: &SweepArgs) -> Result<()> {
    match &a.command {
        SweepCommand::Plan {
            file,
            output,
            extend,
            max_entries,
            assume_memory,
        } => {
            let o = macacc::sweep::PlanOptions {
                extend: *extend,
                max_entries: *max_entries,
                assume_memory: *assume_memory,
            };
            let p = macacc::sweep::plan_with(file, output, &o)?;
            println!("{}", p.describe(output));
            Ok(())
        }
        SweepCommand::Status { dir, quiet } => macacc::sweep::status(dir, *quiet),
        SweepCommand::Run {
            dir,
            index,
            block,
            threads,
        } => macacc::sweep::run_block(dir, *index, *block, *threads),
        SweepCommand::Local { dir, jobs, threads } => {
            macacc::sweep::run_local(dir, *jobs, *threads)
        }
        SweepCommand::Slurm { dir, opts } => slurm::submit(dir, &opts.options()).map(|_| ()),
        SweepCommand::Kubernetes { dir, opts } => kubernetes::write(dir, &opts.options()),
    }
}

/// `macacc reproduce`.
pub fn reproduce(a: &ReproduceArgs) -> Result<()> {
    macacc::sweep::reproduce(&ReproduceRequest {
        seeds: a.seeds,
        steps: a.steps,
        jobs: a.jobs,
        slurm: a.slurm,
        slurm_opts: a.slurm_opts.options(),
        plan_only: a.plan_only,
        output: a.output.clone(),
        max_entries: a.max_entries,
    })
}

/// A byte count: digits with an optional K, M, G or T (powers of 1000,
/// as the memory messages count MB), e.g. `64G`.
fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (digits, mult) = match t.chars().last().map(|c| c.to_ascii_uppercase()) {
        Some('K') => (&t[..t.len() - 1], 1_000u64),
        Some('M') => (&t[..t.len() - 1], 1_000_000),
        Some('G') => (&t[..t.len() - 1], 1_000_000_000),
        Some('T') => (&t[..t.len() - 1], 1_000_000_000_000),
        _ => (t, 1),
    };
    digits
        .parse::<u64>()
        .ok()
        .filter(|&n| n > 0)
        .and_then(|n| n.checked_mul(mult))
        .ok_or_else(|| {
            format!("{s:?} is not a size: allowed a positive integer with an optional K, M, G or T (e.g. 64G)")
        })
}

/// `macacc report`.
pub fn report(a: &ReportArgs) -> Result<()> {
    macacc::report::run(&ReportRequest {
        dirs: a.dirs.clone(),
        output: a.output.clone(),
        results: a.results.clone(),
        explanations: a.explanations.clone(),
    })
}

/// `macacc archive`.
pub fn archive(a: &ArchiveArgs) -> Result<()> {
    let dirs: Vec<&std::path::Path> = a.dirs.iter().map(PathBuf::as_path).collect();
    let done = macacc::report::archive::archive(&dirs, &a.output)?;
    for s in &done.skipped {
        eprintln!("note: not archived: {s}");
    }
    println!(
        "archived {} run(s) into {} ({:.1} MB); {} left out",
        done.runs.len(),
        a.output.display(),
        done.bytes as f64 / 1e6,
        done.skipped.len()
    );
    Ok(())
}
