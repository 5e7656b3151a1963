//! `macacc sweep slurm`: a Slurm job array over the manifest's indices
//! (`DIR/slurm/array.sbatch`, each task `macacc sweep run DIR`, index from
//! SLURM_ARRAY_TASK_ID) and an aggregation job after it
//! (`DIR/slurm/aggregate.sbatch`), submitted with `sbatch --parsable`.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::Command;

use super::manifest::Manifest;
use crate::io::write_atomic;

/// Job-array settings.
#[derive(Debug, Clone)]
pub struct SlurmOptions {
    /// Partition (`sbatch --partition`); absent: the cluster's default.
    pub partition: Option<String>,
    /// Time limit per task (`sbatch --time`, e.g. 2:00:00).
    pub time: Option<String>,
    /// At most M tasks at once (the array's `%M`).
    pub max_parallel: Option<usize>,
    /// CPUs per task; also the children's RAYON_NUM_THREADS.
    pub cpus_per_task: usize,
    /// Entries per array task (for short runs).
    pub block: usize,
    /// Extra sbatch option for both jobs (repeatable), e.g. --extra-sbatch=--account=abc.
    pub extra_sbatch: Vec<String>,
    /// Write the scripts and print the sbatch commands without submitting.
    pub dry_run: bool,
}

/// The submitted job ids (`DIR/slurm/jobs.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Jobs {
    pub array: String,
    pub aggregate: String,
    pub tasks: usize,
}

/// Quote for bash: single quotes, with `'` as `'\''`.
fn sh(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn abs(p: &Path) -> Result<PathBuf> {
    std::fs::canonicalize(p).with_context(|| format!("cannot find {}", p.display()))
}

/// The job-array script.
pub fn array_script(exe: &Path, dir: &Path, tasks: usize, o: &SlurmOptions) -> String {
    let d = dir.display();
    let mut s = String::from(
        "#!/bin/bash\n# macacc sweep: one array task per manifest index (written by `macacc sweep slurm`).\n",
    );
    s += "#SBATCH --job-name=macacc-sweep\n";
    let limit = o.max_parallel.map_or(String::new(), |m| format!("%{m}"));
    s += &format!("#SBATCH --array=0-{}{limit}\n", tasks.saturating_sub(1));
    s += "#SBATCH --requeue\n#SBATCH --open-mode=append\n";
    s += &format!("#SBATCH --output={d}/slurm/logs/task-%a.out\n");
    s += &format!("#SBATCH --chdir={d}\n");
    s += &format!("#SBATCH --cpus-per-task={}\n", o.cpus_per_task.max(1));
    s += &common_directives(o);
    s += "echo \"== task $SLURM_ARRAY_TASK_ID (job $SLURM_JOB_ID, restart ${SLURM_RESTART_COUNT:-0}) on $(hostname) at $(date -u +%FT%TZ)\"\n";
    s += &format!(
        "exec {} sweep run {} --block {} --threads {}\n",
        sh(&exe.display().to_string()),
        sh(&d.to_string()),
        o.block.max(1),
        o.cpus_per_task.max(1)
    );
    s
}

fn common_directives(o: &SlurmOptions) -> String {
    let mut s = String::new();
    if let Some(p) = &o.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(t) = &o.time {
        s += &format!("#SBATCH --time={t}\n");
    }
    for x in &o.extra_sbatch {
        s += &format!("#SBATCH {x}\n");
    }
    s
}

/// The aggregation script: the sweep's status, then the report (the job
/// fails when either does).
pub fn aggregate_script(exe: &Path, dir: &Path, o: &SlurmOptions) -> String {
    let d = dir.display();
    let exe = sh(&exe.display().to_string());
    let q = sh(&d.to_string());
    let mut s = String::from(
        "#!/bin/bash\n# macacc sweep: after every array task (written by `macacc sweep slurm`).\n",
    );
    s += "#SBATCH --job-name=macacc-sweep-aggregate\n";
    s += &format!("#SBATCH --output={d}/slurm/aggregate.out\n#SBATCH --chdir={d}\n");
    s += &common_directives(o);
    s += &format!("{exe} sweep status {q}\nstatus=$?\n");
    s += &format!(
        "{exe} report {q} --output {} || status=$?\nexit $status\n",
        sh(&format!("{d}/report"))
    );
    s
}

/// Refuse options that cannot be written into a batch script as meant.
/// Every value lands on an `#SBATCH` line, which sbatch reads up to the
/// line's end and bash runs as a comment: a newline would start a shell
/// line of its own, so only the characters each option needs are allowed.
pub fn validate(o: &SlurmOptions) -> Result<()> {
    if o.block == 0 || o.cpus_per_task == 0 || o.max_parallel == Some(0) {
        bail!("--block, --cpus-per-task and --max-parallel must be >= 1");
    }
    let name_chars = |c: char| c.is_ascii_alphanumeric() || "_-.,".contains(c);
    if let Some(p) = &o.partition
        && (p.is_empty() || p.len() > 200 || !p.chars().all(name_chars))
    {
        bail!(
            "--partition {p:?}: allowed one or more partition names of letters, digits, '_', '-' and '.', separated by ','"
        );
    }
    if let Some(t) = &o.time
        && (t.is_empty()
            || t.len() > 40
            || !t
                .chars()
                .all(|c| c.is_ascii_digit() || c == ':' || c == '-'))
    {
        bail!(
            "--time {t:?}: allowed a Slurm time limit of digits, ':' and '-' (minutes, MM:SS, HH:MM:SS, D-HH, D-HH:MM:SS)"
        );
    }
    for x in &o.extra_sbatch {
        let printable = x.chars().all(|c| c.is_ascii_graphic() || c == ' ');
        if !x.starts_with("--") || x.len() < 3 || x.len() > 400 || !printable {
            bail!(
                "--extra-sbatch {x:?}: allowed one sbatch long option on one line (`--name` or `--name=value`), \
                 printable ASCII without newlines or control characters"
            );
        }
        if x.starts_with("--array") || x.starts_with("--dependency") {
            bail!(
                "--extra-sbatch {x:?}: `macacc sweep slurm` sets --array and --dependency itself"
            );
        }
    }
    Ok(())
}

/// Write both scripts and submit them (unless `dry_run`).
pub fn submit(dir: &Path, o: &SlurmOptions) -> Result<Option<Jobs>> {
    validate(o)?;
    let m = Manifest::read(dir)?;
    let dir = abs(dir)?;
    let text = dir.display().to_string();
    if text
        .chars()
        .any(|c| c.is_whitespace() || c.is_control() || c == '%')
    {
        bail!(
            "the sweep directory {text:?} contains whitespace, a control character or '%', which #SBATCH lines cannot hold: use another path"
        );
    }
    let exe = std::env::current_exe().context("cannot find the macacc executable")?;
    let tasks = m.indices(o.block);
    let sdir = dir.join("slurm");
    std::fs::create_dir_all(sdir.join("logs"))
        .with_context(|| format!("cannot create {}", sdir.display()))?;
    let array = sdir.join("array.sbatch");
    let aggregate = sdir.join("aggregate.sbatch");
    write_atomic(&array, array_script(&exe, &dir, tasks, o).as_bytes())?;
    write_atomic(&aggregate, aggregate_script(&exe, &dir, o).as_bytes())?;
    if o.dry_run {
        println!("sbatch --parsable {}", array.display());
        println!(
            "sbatch --parsable --dependency=afterany:<array job id> {}",
            aggregate.display()
        );
        return Ok(None);
    }
    let array_id = sbatch(&[array.display().to_string()])?;
    let aggregate_id = sbatch(&[
        format!("--dependency=afterany:{array_id}"),
        aggregate.display().to_string(),
    ])?;
    let jobs = Jobs {
        array: array_id,
        aggregate: aggregate_id,
        tasks,
    };
    write_atomic(
        &sdir.join("jobs.json"),
        serde_json::to_string_pretty(&jobs)?.as_bytes(),
    )?;
    println!(
        "array job {}: {tasks} task(s) over {} entries (logs in {}/logs)",
        jobs.array,
        m.entries.len(),
        sdir.display()
    );
    println!(
        "aggregate job {} after it: {}/aggregate.out",
        jobs.aggregate,
        sdir.display()
    );
    Ok(Some(jobs))
}

fn sbatch(args: &[String]) -> Result<String> {
    let out = Command::new("sbatch")
        .arg("--parsable")
        .args(args)
        .output()
        .context("cannot run sbatch: is Slurm installed here? (scripts/slurm-local.sh start makes a one-node cluster)")?;
    if !out.status.success() {
        bail!(
            "sbatch {} failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    // --parsable prints "jobid" or "jobid;cluster".
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch printed {text:?}, not a job id");
    }
    Ok(id)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> SlurmOptions {
        SlurmOptions {
            partition: Some("cpu".into()),
            time: Some("1:00:00".into()),
            max_parallel: Some(3),
            cpus_per_task: 2,
            block: 2,
            extra_sbatch: vec!["--account=abc".into()],
            dry_run: true,
        }
    }

    #[test]
    fn array_script_has_the_directives() {
        let s = array_script(Path::new("/opt/it's/macacc"), Path::new("/sw"), 5, &opts());
        for want in [
            "#SBATCH --array=0-4%3\n",
            "#SBATCH --requeue\n",
            "#SBATCH --output=/sw/slurm/logs/task-%a.out\n",
            "#SBATCH --cpus-per-task=2\n",
            "#SBATCH --partition=cpu\n",
            "#SBATCH --time=1:00:00\n",
            "#SBATCH --account=abc\n",
            "exec '/opt/it'\\''s/macacc' sweep run '/sw' --block 2 --threads 2\n",
        ] {
            assert!(s.contains(want), "missing {want:?} in\n{s}");
        }
        assert!(s.starts_with("#!/bin/bash\n"));
    }

    #[test]
    fn aggregate_script_runs_status_then_report() {
        let s = aggregate_script(Path::new("/bin/m"), Path::new("/sw"), &opts());
        let st = s.find("'/bin/m' sweep status '/sw'").unwrap();
        let rep = s
            .find("'/bin/m' report '/sw' --output '/sw/report'")
            .unwrap();
        assert!(st < rep);
        assert!(s.ends_with("|| status=$?\nexit $status\n"), "{s}");
    }
}
