//! `macacc sweep kubernetes`: the manifest's indices as a Kubernetes Indexed
//! Job (`DIR/kubernetes/job.yaml`, each pod `macacc sweep run` on the
//! sweep directory mounted from a volume claim, index from
//! JOB_COMPLETION_INDEX) and an aggregation Job to apply after it
//! (`DIR/kubernetes/aggregate.yaml`: status, then the report into the
//! volume). Nothing is submitted: Kubernetes has no job dependencies, and
//! the claim must first hold the planned directory.
//!
//! The Job is the Slurm array's equivalent: a failed pod reruns its index
//! up to `--retries` times (`backoffLimitPerIndex`, Kubernetes >= 1.29), a
//! pod evicted or preempted (condition `DisruptionTarget`) reruns without
//! counting, as `--requeue` does; a rerun index resumes from its
//! checkpoints.

use anyhow::{Context, Result, bail};
use std::path::Path;

use super::manifest::Manifest;
use crate::io::write_atomic;

/// Indexed Job settings.
#[derive(Debug, Clone)]
pub struct KubernetesOptions {
    /// Container image with `macacc` on its PATH (the same build that planned the sweep).
    pub image: String,
    /// Job name (the aggregation Job is NAME-aggregate).
    pub name: String,
    /// Namespace of both Jobs; absent: kubectl's current one.
    pub namespace: Option<String>,
    /// PersistentVolumeClaim holding the planned sweep directory at its root.
    pub claim: String,
    /// Where the pods mount the claim (the sweep directory they run).
    pub mount: String,
    /// At most M pods at once (the Job's parallelism); absent: every index.
    pub max_parallel: Option<usize>,
    /// CPUs requested per pod; also the children's RAYON_NUM_THREADS.
    pub cpus_per_task: usize,
    /// Memory requested per pod (a Kubernetes quantity, e.g. 2Gi); absent: none.
    pub memory: Option<String>,
    /// Entries per index (for short runs).
    pub block: usize,
    /// Reruns of a failed index before it counts as failed (backoffLimitPerIndex).
    pub retries: usize,
}

/// Longest job name: the aggregation Job appends `-aggregate` and a Job's
/// name must stay a 63-character label.
const MAX_NAME: usize = 50;

/// A string as a YAML scalar: JSON's double-quoted form, which YAML reads
/// with the same escapes.
fn q(s: &str) -> String {
    serde_json::Value::from(s).to_string()
}

/// A flow sequence of quoted strings.
fn list(items: &[String]) -> String {
    let v: Vec<String> = items.iter().map(|s| q(s)).collect();
    format!("[{}]", v.join(", "))
}

fn is_label(s: &str, max: usize) -> bool {
    let b = s.as_bytes();
    !b.is_empty()
        && b.len() <= max
        && b.iter()
            .all(|&c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'-')
        && b[0] != b'-'
        && b[b.len() - 1] != b'-'
}

fn is_subdomain(s: &str) -> bool {
    s.len() <= 253 && s.split('.').all(|part| is_label(part, 63))
}

fn is_quantity(s: &str) -> bool {
    let digits = s.trim_end_matches(|c: char| c.is_ascii_alphabetic());
    let suffix = &s[digits.len()..];
    !digits.is_empty()
        && digits
            .parse::<f64>()
            .is_ok_and(|v| v.is_finite() && v > 0.0)
        && digits.chars().all(|c| c.is_ascii_digit() || c == '.')
        && [
            "", "k", "M", "G", "T", "P", "E", "Ki", "Mi", "Gi", "Ti", "Pi", "Ei",
        ]
        .contains(&suffix)
}

impl KubernetesOptions {
    /// Every field in a form the API server accepts, or what is wrong.
    pub fn check(&self) -> Result<()> {
        if !is_label(&self.name, MAX_NAME) {
            bail!(
                "--name {:?}: allowed lowercase letters, digits and '-', starting and ending \
                 with a letter or digit, at most {MAX_NAME} characters",
                self.name
            );
        }
        if let Some(ns) = &self.namespace
            && !is_label(ns, 63)
        {
            bail!(
                "--namespace {ns:?}: allowed a DNS label (lowercase letters, digits, '-'; at most 63)"
            );
        }
        if !is_subdomain(&self.claim) {
            bail!(
                "--claim {:?}: allowed a DNS subdomain (lowercase letters, digits, '-' and '.')",
                self.claim
            );
        }
        if self.image.is_empty() || self.image.chars().any(char::is_whitespace) {
            bail!(
                "--image {:?}: allowed a non-empty image reference without whitespace",
                self.image
            );
        }
        if !self.mount.starts_with('/') || self.mount.contains(':') || self.mount.len() < 2 {
            bail!(
                "--mount {:?}: allowed an absolute path other than / without ':'",
                self.mount
            );
        }
        if self.block == 0 || self.cpus_per_task == 0 || self.max_parallel == Some(0) {
            bail!("--block, --cpus-per-task and --max-parallel must be >= 1");
        }
        if let Some(m) = &self.memory
            && !is_quantity(m)
        {
            bail!("--memory {m:?}: allowed a positive quantity such as 512Mi, 2Gi or 4G");
        }
        Ok(())
    }

    fn metadata(&self, name: &str, component: &str) -> String {
        let mut s = format!("metadata:\n  name: {}\n", q(name));
        if let Some(ns) = &self.namespace {
            s += &format!("  namespace: {}\n", q(ns));
        }
        s + &labels("  ", component)
    }

    fn resources(&self, indent: &str) -> String {
        let mut s = format!(
            "{indent}resources:\n{indent}  requests:\n{indent}    cpu: {}\n",
            q(&self.cpus_per_task.to_string())
        );
        if let Some(m) = &self.memory {
            s += &format!("{indent}    memory: {}\n", q(m));
        }
        s
    }

    fn volume(&self) -> String {
        format!(
            "      volumes:\n      - name: sweep\n        persistentVolumeClaim:\n          claimName: {}\n",
            q(&self.claim)
        )
    }

    fn mount_lines(&self, indent: &str) -> String {
        format!(
            "{indent}volumeMounts:\n{indent}- name: sweep\n{indent}  mountPath: {}\n",
            q(&self.mount)
        )
    }
}

fn labels(indent: &str, component: &str) -> String {
    format!(
        "{indent}labels:\n{indent}  app.kubernetes.io/name: macacc\n{indent}  app.kubernetes.io/component: {component}\n"
    )
}

/// The Indexed Job over `tasks` indices.
pub fn job_yaml(o: &KubernetesOptions, tasks: usize, entries: usize) -> String {
    let parallelism = o.max_parallel.unwrap_or(tasks).min(tasks).max(1);
    let command = [
        "macacc".to_string(),
        "sweep".into(),
        "run".into(),
        o.mount.clone(),
        "--block".into(),
        o.block.to_string(),
        "--threads".into(),
        o.cpus_per_task.to_string(),
    ];
    let mut s = format!(
        "# macacc sweep: one pod per index, {tasks} index(es) over {entries} entries \
         (written by `macacc sweep kubernetes`).\n\
         # The claim must hold the planned sweep directory at its root. Apply\n\
         # aggregate.yaml when this Job has ended.\n\
         apiVersion: batch/v1\nkind: Job\n"
    );
    s += &o.metadata(&o.name, "sweep");
    s += "spec:\n";
    s += "  completionMode: Indexed\n";
    s += &format!("  completions: {tasks}\n  parallelism: {parallelism}\n");
    s += &format!("  backoffLimitPerIndex: {}\n", o.retries);
    s += "  podFailurePolicy:\n    rules:\n    - action: Ignore\n      onPodConditions:\n      - type: DisruptionTarget\n        status: \"True\"\n";
    s += "  template:\n    metadata:\n";
    s += &labels("      ", "sweep");
    s += "    spec:\n      restartPolicy: Never\n      containers:\n";
    s += &format!("      - name: run\n        image: {}\n", q(&o.image));
    s += &format!("        command: {}\n", list(&command));
    s += &o.resources("        ");
    s += &o.mount_lines("        ");
    s += &o.volume();
    s
}

/// The aggregation Job: `sweep status`, then `macacc report` into the
/// volume's `report/`.
pub fn aggregate_yaml(o: &KubernetesOptions) -> String {
    let dir = o.mount.clone();
    let status = [
        "macacc".to_string(),
        "sweep".into(),
        "status".into(),
        dir.clone(),
    ];
    let report = [
        "macacc".to_string(),
        "report".into(),
        dir.clone(),
        "--output".into(),
        format!("{}/report", dir.trim_end_matches('/')),
    ];
    let mut s = String::from(
        "# macacc sweep: the status and the report of the sweep, after its Job\n\
         # (written by `macacc sweep kubernetes`).\n\
         apiVersion: batch/v1\nkind: Job\n",
    );
    s += &o.metadata(&format!("{}-aggregate", o.name), "aggregate");
    s += "spec:\n  backoffLimit: 1\n  template:\n    metadata:\n";
    s += &labels("      ", "aggregate");
    s += "    spec:\n      restartPolicy: Never\n";
    for (section, name, cmd) in [
        ("initContainers", "status", &status[..]),
        ("containers", "report", &report[..]),
    ] {
        s += &format!(
            "      {section}:\n      - name: {name}\n        image: {}\n",
            q(&o.image)
        );
        s += &format!("        command: {}\n", list(cmd));
        s += &o.resources("        ");
        s += &o.mount_lines("        ");
    }
    s += &o.volume();
    s
}

/// Write both manifests for the sweep in `dir`.
pub fn write(dir: &Path, o: &KubernetesOptions) -> Result<()> {
    o.check()?;
    let m = Manifest::read(dir)?;
    let tasks = m.indices(o.block);
    let kdir = dir.join("kubernetes");
    std::fs::create_dir_all(&kdir).with_context(|| format!("cannot create {}", kdir.display()))?;
    let (job, aggregate) = (kdir.join("job.yaml"), kdir.join("aggregate.yaml"));
    write_atomic(&job, job_yaml(o, tasks, m.entries.len()).as_bytes())?;
    write_atomic(&aggregate, aggregate_yaml(o).as_bytes())?;
    let ns = o
        .namespace
        .as_ref()
        .map_or(String::new(), |n| format!(" -n {n}"));
    println!(
        "wrote {} ({tasks} index(es) over {} entries) and {}",
        job.display(),
        m.entries.len(),
        aggregate.display()
    );
    println!(
        "0. the image {} must hold this macacc (and SUMO for the atsc grid): the repository's \
         Containerfile builds one (podman build -t {} -f Containerfile .), then push it",
        o.image, o.image
    );
    println!(
        "1. put {} at the root of the volume of claim {} (the pods see it at {})",
        dir.display(),
        o.claim,
        o.mount
    );
    println!("2. kubectl{ns} apply -f {}", job.display());
    println!(
        "3. when job/{} has ended (kubectl{ns} get job {}: Complete or Failed), \
         kubectl{ns} apply -f {}",
        o.name,
        o.name,
        aggregate.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> KubernetesOptions {
        KubernetesOptions {
            image: "registry.example/macacc:1.0".into(),
            name: "paper".into(),
            namespace: Some("rl".into()),
            claim: "runs.shared".into(),
            mount: "/data/it's \"here\"".into(),
            max_parallel: Some(8),
            cpus_per_task: 2,
            memory: Some("3Gi".into()),
            block: 3,
            retries: 5,
        }
    }

    #[test]
    fn the_job_runs_every_index_on_the_mounted_directory() {
        let s = job_yaml(&opts(), 4, 11);
        for want in [
            "kind: Job\n",
            "  name: \"paper\"\n  namespace: \"rl\"\n",
            "  completionMode: Indexed\n  completions: 4\n  parallelism: 4\n",
            "  backoffLimitPerIndex: 5\n",
            "      - type: DisruptionTarget\n",
            "      restartPolicy: Never\n",
            "        image: \"registry.example/macacc:1.0\"\n",
            // The mount path keeps its quote characters, escaped as in JSON.
            "        command: [\"macacc\", \"sweep\", \"run\", \"/data/it's \\\"here\\\"\", \"--block\", \"3\", \"--threads\", \"2\"]\n",
            "          requests:\n            cpu: \"2\"\n            memory: \"3Gi\"\n",
            "          mountPath: \"/data/it's \\\"here\\\"\"\n",
            "          claimName: \"runs.shared\"\n",
        ] {
            assert!(s.contains(want), "missing {want:?} in\n{s}");
        }
        // Parallelism: the limit when it is below the indices.
        let s = job_yaml(&opts(), 20, 60);
        assert!(s.contains("  completions: 20\n  parallelism: 8\n"), "{s}");
    }

    #[test]
    fn the_aggregation_job_reports_into_the_volume_after_the_status() {
        let s = aggregate_yaml(&opts());
        let init = s
            .find("      initContainers:\n      - name: status\n")
            .unwrap();
        let main = s.find("      containers:\n      - name: report\n").unwrap();
        assert!(init < main, "{s}");
        assert!(s.contains("  name: \"paper-aggregate\"\n"), "{s}");
        assert!(
            s.contains(
                "command: [\"macacc\", \"report\", \"/data/it's \\\"here\\\"\", \"--output\", \"/data/it's \\\"here\\\"/report\"]"
            ),
            "{s}"
        );
    }

    #[test]
    fn bad_options_are_refused_saying_what_is_allowed() {
        type Change = fn(&mut KubernetesOptions);
        let cases: [(Change, &str); 12] = [
            (|o| o.name = "Paper".into(), "--name"),
            (|o| o.name = "a".repeat(51), "--name"),
            (|o| o.name = "-x".into(), "--name"),
            (|o| o.namespace = Some("a_b".into()), "--namespace"),
            (|o| o.claim = "Claim".into(), "--claim"),
            (|o| o.image = "a b".into(), "--image"),
            (|o| o.mount = "sweep".into(), "--mount"),
            (|o| o.mount = "/".into(), "--mount"),
            (|o| o.block = 0, "--block"),
            (|o| o.max_parallel = Some(0), "--max-parallel"),
            (|o| o.memory = Some("2 GB".into()), "--memory"),
            (|o| o.memory = Some("0Gi".into()), "--memory"),
        ];
        for (change, flag) in cases {
            let mut o = opts();
            change(&mut o);
            let e = o.check().unwrap_err().to_string();
            assert!(
                e.contains(flag) && (e.contains("allowed") || e.contains(">= 1")),
                "{flag}: {e}"
            );
        }
        assert!(opts().check().is_ok());
        for good in ["512Mi", "2Gi", "4G", "1.5Gi", "1000"] {
            let mut o = opts();
            o.memory = Some(good.into());
            assert!(o.check().is_ok(), "{good}");
        }
    }
}
