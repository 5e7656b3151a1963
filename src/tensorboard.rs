//! A small TensorBoard event-file writer: scalar summaries that
//! TensorBoard (and anything reading its `tfevents` files) shows live.
//!
//! The file is a sequence of TFRecords: a little-endian u64 data length,
//! the masked CRC32C of those 8 bytes, the data, and the masked CRC32C of
//! the data. Each record's data is an `Event` protocol buffer; the first
//! one carries `file_version = "brain.Event:2"`, the others a `Summary`
//! of one `simple_value` scalar. The few protobuf fields are encoded here
//! by hand (field numbers from tensorflow/core/util/event.proto and
//! tensorflow/core/framework/summary.proto):
//!
//! - Event: `wall_time` double = 1, `step` int64 = 2, `file_version`
//!   string = 3, `summary` Summary = 5;
//! - Summary: repeated `value` Value = 1;
//! - Summary.Value: `tag` string = 1, `simple_value` float = 2.
//!
//! Use from training: open one writer per run directory, beside
//! `train.csv` (`EventWriter::create(run_dir)`), write a scalar per
//! training-curve row (`scalar("test/reward", step, reward)`, and e.g.
//! `train/reward`, `test/collided`), and `flush()` after each row or batch
//! so that TensorBoard (`tensorboard --logdir runs/`) sees it live. A
//! resumed run opens a new file; TensorBoard merges a directory's files.
//!
//! The file is appended to as training goes (it is a log that TensorBoard
//! tails), so it is not written atomically; `flush` makes what was written
//! so far visible.

use anyhow::{Context, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli), the checksum of TFRecords.
const CRC32C: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// CRC-32C of `bytes`.
pub fn crc32c(bytes: &[u8]) -> u32 {
    CRC32C.checksum(bytes)
}

/// The TFRecord "masked" CRC: rotated right by 15 bits plus a constant,
/// so that a CRC of data that itself holds CRCs stays well distributed.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord around `data`.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8 & 0x7f) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (wire type 2).
fn bytes_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, (u64::from(field) << 3) | 2);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// The `Event` header fields: wall_time (fixed64 double) and step (varint;
/// int64 encodes negatives as their two's complement).
fn event_head(wall_time: f64, step: i64) -> Vec<u8> {
    let mut out = Vec::with_capacity(32);
    out.push((1 << 3) | 1);
    out.extend_from_slice(&wall_time.to_le_bytes());
    if step != 0 {
        out.push(2 << 3);
        varint(&mut out, step as u64);
    }
    out
}

/// An `Event` holding the file version string.
pub fn version_event(wall_time: f64) -> Vec<u8> {
    let mut out = event_head(wall_time, 0);
    bytes_field(&mut out, 3, b"brain.Event:2");
    out
}

/// An `Event` holding one scalar summary.
pub fn scalar_event(wall_time: f64, step: i64, tag: &str, value: f32) -> Vec<u8> {
    let mut v = Vec::with_capacity(tag.len() + 8);
    bytes_field(&mut v, 1, tag.as_bytes());
    v.push((2 << 3) | 5);
    v.extend_from_slice(&value.to_le_bytes());
    let mut summary = Vec::with_capacity(v.len() + 2);
    bytes_field(&mut summary, 1, &v);
    let mut out = event_head(wall_time, step);
    bytes_field(&mut out, 5, &summary);
    out
}

/// Seconds since the Unix epoch.
fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// This machine's name for the file name (TensorBoard's convention), or
/// `localhost` where it cannot be read.
fn hostname() -> String {
    let name = ["/proc/sys/kernel/hostname", "/etc/hostname"]
        .iter()
        .find_map(|p| std::fs::read_to_string(p).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "localhost".into());
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Writes scalars to `events.out.tfevents.<secs>.<host>` in a directory.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Create the directory (if needed) and a new event file in it,
    /// starting with the file-version record.
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let t = now();
        let path = dir.join(format!("events.out.tfevents.{}.{}", t as u64, hostname()));
        let file = File::options()
            .write(true)
            .create_new(true)
            .open(&path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = EventWriter {
            out: BufWriter::new(file),
            path,
        };
        w.write(&version_event(t))?;
        Ok(w)
    }

    /// The event file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, event: &[u8]) -> Result<()> {
        self.out
            .write_all(&record(event))
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// Record `value` of series `tag` at training step `step`.
    pub fn scalar(&mut self, tag: &str, step: i64, value: f32) -> Result<()> {
        self.write(&scalar_event(now(), step, tag, value))
    }

    /// Hand what was written so far to the file system, where TensorBoard
    /// reads it.
    pub fn flush(&mut self) -> Result<()> {
        self.out
            .flush()
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_vectors() {
        // The standard check value, and RFC 3720 (iSCSI) appendix B.4.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
        let ascending: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&ascending), 0x46DD_794E);
    }

    #[test]
    fn masked_crc_rotates_and_offsets() {
        // 0xE3069283 rotated right 15 = 0x2507C60D; + 0xA282EAD8.
        assert_eq!(
            masked_crc32c(b"123456789"),
            0x2507_C60Du32.wrapping_add(0xA282_EAD8)
        );
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn one_scalar_record_byte_for_byte() {
        // Event{wall_time: 1.0, step: 1, summary{value{tag: "a",
        // simple_value: 2.0}}}, encoded by hand, CRCs from a bitwise
        // CRC-32C written independently.
        let data = scalar_event(1.0, 1, "a", 2.0);
        let want_data: [u8; 23] = [
            0x09, 0, 0, 0, 0, 0, 0, 0xf0, 0x3f, // wall_time 1.0
            0x10, 0x01, // step 1
            0x2a, 0x0a, // summary, 10 bytes
            0x0a, 0x08, // value, 8 bytes
            0x0a, 0x01, b'a', // tag
            0x15, 0, 0, 0, 0x40, // simple_value 2.0f
        ];
        assert_eq!(data, want_data);
        let mut want = vec![23, 0, 0, 0, 0, 0, 0, 0, 0xe7, 0xce, 0xf8, 0x1e];
        want.extend_from_slice(&want_data);
        want.extend_from_slice(&[0x6a, 0xcd, 0xef, 0xe7]);
        assert_eq!(record(&data), want);
    }

    #[test]
    fn version_record_and_file_name() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalar("x", 5, 1.5).unwrap();
        w.flush().unwrap();
        let name = w.path().file_name().unwrap().to_str().unwrap().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let bytes = std::fs::read(w.path()).unwrap();
        let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let first = &bytes[12..12 + len];
        // wall_time (9 bytes), then field 3: "brain.Event:2".
        assert_eq!(&first[9..11], &[0x1a, 13]);
        assert_eq!(&first[11..], b"brain.Event:2");
        // Two records: the version and the scalar.
        let second_len = u64::from_le_bytes(bytes[16 + len..24 + len].try_into().unwrap()) as usize;
        assert_eq!(bytes.len(), 16 + len + 16 + second_len);
    }

    #[test]
    fn negative_and_large_steps_encode_as_int64_varints() {
        let e = scalar_event(0.0, 300, "t", 0.0);
        assert_eq!(&e[9..12], &[0x10, 0xac, 0x02]);
        let e = scalar_event(0.0, -1, "t", 0.0);
        assert_eq!(
            &e[9..20],
            &[
                0x10, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01
            ]
        );
    }

    /// Read the file back with TensorBoard's own reader (the `tensorboard`
    /// package in the test venv, scripts/components/10-python.sh).
    #[test]
    fn tensorboard_reads_the_scalars_back() {
        let Some(py) = std::env::var_os("MACACC_PYTHON") else {
            if std::env::var("CI").as_deref() == Ok("true") {
                panic!("MACACC_PYTHON is not set: scripts/components/10-python.sh makes the venv");
            }
            eprintln!("skipped: MACACC_PYTHON is not set (source scripts/components/10-python.sh)");
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        let series: Vec<(i64, f32)> = (0..20)
            .map(|k| (600 * k, -1000.0 + 37.25 * k as f32))
            .collect();
        for &(s, v) in &series {
            w.scalar("test/reward", s, v).unwrap();
            w.scalar("train/reward", s, 2.0 * v).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let script = r#"
import sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
for tag in sorted(acc.Tags()["scalars"]):
    for e in acc.Scalars(tag):
        print(tag, e.step, repr(e.value))
"#;
        let out = std::process::Command::new(py)
            .arg("-c")
            .arg(script)
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        let mut want = String::new();
        for (tag, k) in [("test/reward", 1.0f32), ("train/reward", 2.0)] {
            for &(s, v) in &series {
                // f32 values come back exactly (Python prints the double
                // of the stored float).
                want.push_str(&format!("{tag} {s} {:?}\n", f64::from(k * v)));
            }
        }
        assert_eq!(text, want);
    }
}
