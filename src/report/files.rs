//! The files of a run that the report reads: their names and size
//! limits, and the marker of an archived run ([`MARKER`]) with its check.
//! Both the report's reader ([`super::load`]) and the archiver
//! ([`super::archive`]) build on this; it depends on neither.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Size limits of the files the report reads (far above what a run
/// writes: a 1M-step curve is about 10 MB): a file beyond its limit, or not
/// a regular file (a FIFO, a device), is skipped with a note.
pub const CONFIG_LIMIT: u64 = 1 << 20;
pub const CURVE_LIMIT: u64 = 512 << 20;
pub const JSON_LIMIT: u64 = 64 << 20;

/// The file that makes a directory an archived run.
pub const MARKER: &str = "archived.json";
/// The marker's format version.
pub(super) const FORMAT: u32 = 1;

/// The actions file of a run's greedy episode from evaluation seed `seed`.
pub fn example_actions_name(seed: u64) -> String {
    format!("example-actions-{seed}.csv")
}

/// One archived file: its size and CRC-32 (hex).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileSum {
    pub bytes: u64,
    pub crc32: String,
}

impl FileSum {
    pub(super) fn of(bytes: &[u8]) -> Self {
        FileSum {
            bytes: bytes.len() as u64,
            crc32: format!("{:08x}", crc32fast::hash(bytes)),
        }
    }
}

/// An archived run's [`MARKER`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Marker {
    pub format: u32,
    /// The macacc version that archived it.
    pub archived_by: String,
    /// The run directory it was copied from, as given.
    pub source: String,
    pub files: BTreeMap<String, FileSum>,
}

/// Whether `name` is a file the report reads (and so one to archive).
pub(super) fn is_report_input(name: &str) -> bool {
    matches!(
        name,
        "config.toml"
            | "train.csv"
            | "eval.json"
            | "comm.json"
            | "timing.json"
            | "sweep-state.json"
    ) || (name.starts_with("eval-") && name.ends_with(".json"))
}

pub(super) fn limit_of(name: &str) -> u64 {
    match name {
        "config.toml" | "timing.json" | "sweep-state.json" => CONFIG_LIMIT,
        "train.csv" => CURVE_LIMIT,
        _ => JSON_LIMIT,
    }
}

/// Check an archived run's files against its marker: every listed file
/// present with its size and CRC-32, and no report input beside them that
/// the marker does not list. `Ok(false)`: `dir` is not an archived run.
pub fn verify(dir: &Path) -> Result<bool> {
    let p = dir.join(MARKER);
    if !p.exists() {
        return Ok(false);
    }
    let bytes = crate::io::read_bounded(&p, CONFIG_LIMIT).context("cannot read archived.json")?;
    let marker: Marker = serde_json::from_slice(&bytes).context("archived.json is not a marker")?;
    if marker.format != FORMAT {
        bail!(
            "archived.json has format {}, this macacc reads format {FORMAT}",
            marker.format
        );
    }
    for (name, want) in &marker.files {
        if name.contains('/') || name.starts_with('.') {
            bail!("archived.json lists {name:?}, not a file name of a run");
        }
        let got = crate::io::read_bounded(&dir.join(name), limit_of(name))
            .with_context(|| format!("archived file {name} is missing or unreadable"))?;
        let got = FileSum::of(&got);
        if &got != want {
            bail!(
                "archived file {name} changed since it was archived ({} bytes, crc32 {}; archived: {} bytes, crc32 {})",
                got.bytes,
                got.crc32,
                want.bytes,
                want.crc32
            );
        }
    }
    for e in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let n = e?.file_name().to_string_lossy().into_owned();
        if is_report_input(&n) && !marker.files.contains_key(&n) {
            bail!("{n} was added after archiving (archived.json does not list it)");
        }
    }
    Ok(true)
}
