//! The manifest (`DIR/manifest.json`): every run of a planned sweep with
//! its id, full configuration and evaluations. Written atomically by
//! `macacc sweep plan`, validated whenever it is read. An entry's index is
//! its position; its id (and so its run directory `DIR/runs/<id>/`) does not
//! depend on the position.

use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use super::spec::{EvalRun, PlannedRun, SweepError, fnv1a, valid_name};
use crate::config::Config;
use crate::io::write_atomic;

/// The manifest's file name in a sweep directory.
pub const MANIFEST_FILE: &str = "manifest.json";
const FORMAT: &str = "macacc-sweep-manifest";
const VERSION: u32 = 1;

/// One run of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    pub id: String,
    /// The keys the grid or entry set (dotted), for display.
    pub values: BTreeMap<String, serde_json::Value>,
    /// The full configuration as TOML (the run's `input.toml`).
    pub config: String,
    pub evaluations: Vec<EvalRun>,
    /// FNV-1a of `config` and `evaluations` ([`Entry::content_hash`]),
    /// written at planning: an entry edited afterwards no longer matches
    /// it and the manifest is refused, so an id never names other settings
    /// than it was planned with. Absent in manifests planned before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config_hash: Option<String>,
}

impl Entry {
    /// The hash of what the entry runs: its configuration text and its
    /// evaluations (16 hex digits of FNV-1a).
    pub fn content_hash(&self) -> String {
        let evals = serde_json::to_string(&self.evaluations).unwrap_or_default();
        let mut bytes = Vec::with_capacity(self.config.len() + evals.len() + 1);
        bytes.extend_from_slice(self.config.as_bytes());
        bytes.push(0);
        bytes.extend_from_slice(evals.as_bytes());
        format!("{:016x}", fnv1a(&bytes))
    }
}

/// A planned sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub entries: Vec<Entry>,
}

impl Manifest {
    /// The manifest of planned runs.
    pub fn new(runs: &[PlannedRun]) -> Self {
        let entries = runs
            .iter()
            .map(|r| {
                let mut e = Entry {
                    id: r.id.clone(),
                    values: r
                        .values
                        .iter()
                        .map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or_default()))
                        .collect(),
                    config: r.config.to_toml(),
                    evaluations: r.evaluations.clone(),
                    config_hash: None,
                };
                e.config_hash = Some(e.content_hash());
                e
            })
            .collect();
        Manifest {
            format: FORMAT.to_string(),
            version: VERSION,
            entries,
        }
    }

    /// Write `dir/manifest.json` atomically (creating `dir`).
    pub fn write(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir.join("runs"))
            .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.join("runs").display()))?;
        let json = serde_json::to_string_pretty(self)?;
        write_atomic(&dir.join(MANIFEST_FILE), json.as_bytes())
    }

    /// Read and validate `dir/manifest.json`.
    pub fn read(dir: &Path) -> Result<Self, SweepError> {
        let path = dir.join(MANIFEST_FILE);
        let err = |message: String| SweepError::Manifest {
            path: path.display().to_string(),
            message,
        };
        let text = std::fs::read_to_string(&path)
            .map_err(|e| err(format!("cannot read it ({e}); plan the sweep first with `macacc sweep plan FILE --output DIR`")))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        m.validate().map_err(err)?;
        Ok(m)
    }

    fn validate(&self) -> Result<(), String> {
        if self.format != FORMAT || self.version != VERSION {
            return Err(format!(
                "format {:?} version {}: this macacc reads {FORMAT:?} version {VERSION}",
                self.format, self.version
            ));
        }
        let mut ids = HashSet::new();
        for (i, e) in self.entries.iter().enumerate() {
            if !valid_name(&e.id) {
                return Err(format!("entry {i}: id {:?} is not a valid name", e.id));
            }
            if !ids.insert(e.id.as_str()) {
                return Err(format!("entry {i}: id {} appears twice", e.id));
            }
            Config::from_toml(&e.config, &format!("of entry {i} ({})", e.id))
                .map_err(|x| x.to_string())?;
            if let Some(h) = &e.config_hash
                && *h != e.content_hash()
            {
                return Err(format!(
                    "entry {i} ({}): its config or evaluations were edited after planning (config_hash {h}, content {}); \
                     an id must name the settings it was planned with: change the sweep file and plan it again \
                     (`macacc sweep plan FILE --output DIR --extend` adds the changed runs under new ids)",
                    e.id,
                    e.content_hash()
                ));
            }
            let mut names = HashSet::new();
            for ev in &e.evaluations {
                ev.validate()
                    .map_err(|x| format!("entry {i} ({}): {x}", e.id))?;
                if !names.insert(ev.name.as_str()) {
                    return Err(format!("entry {i}: evaluation {} appears twice", ev.name));
                }
            }
        }
        Ok(())
    }

    /// The run directory of an entry.
    pub fn run_dir(dir: &Path, e: &Entry) -> PathBuf {
        dir.join("runs").join(&e.id)
    }

    /// The entry indices of array index `index` with `block` entries each.
    pub fn block(&self, index: usize, block: usize) -> Result<std::ops::Range<usize>, String> {
        if block == 0 {
            return Err("--block must be >= 1".into());
        }
        let n = self.entries.len();
        let start = index.saturating_mul(block);
        if start >= n {
            return Err(format!(
                "index {index} is out of range: the manifest has {n} entries, so indices 0..={} with --block {block}",
                n.div_ceil(block).saturating_sub(1)
            ));
        }
        Ok(start..(start + block).min(n))
    }

    /// Number of array indices at `block` entries per index.
    pub fn indices(&self, block: usize) -> usize {
        self.entries.len().div_ceil(block.max(1))
    }
}
