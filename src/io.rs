//! Files a user relies on are written atomically: a temporary file in the
//! same directory, flushed, then renamed over the target, so a crash or an
//! error never leaves a partial file under the final name. A run directory
//! is owned by one writer at a time ([`DirLock`]).

use anyhow::{Context, Result, bail};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The name of a temporary file of [`write_atomic`] for `name` and process `pid`.
fn temp_name(name: &str, pid: u32) -> String {
    format!(".{name}.{pid}.tmp")
}

/// Test-only fault injection: with `MACACC_FAULT_WRITE_DELAY_MS` set, every
/// atomic write sleeps that long between writing its temporary file and
/// renaming it, so a test that kills the process at random moments lands
/// inside writes often.
fn fault_delay() {
    if let Some(ms) = std::env::var("MACACC_FAULT_WRITE_DELAY_MS")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
    {
        std::thread::sleep(std::time::Duration::from_millis(ms));
    }
}

/// Write `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file path", path.display()))?;
    let tmp = dir.join(temp_name(&name.to_string_lossy(), std::process::id()));
    let result = (|| -> Result<()> {
        let mut f = std::fs::File::create(&tmp)
            .with_context(|| format!("cannot create {}", tmp.display()))?;
        f.write_all(bytes)
            .and_then(|_| f.sync_all())
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        fault_delay();
        std::fs::rename(&tmp, path)
            .with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// What [`read_bounded`] refused.
#[derive(Debug, thiserror::Error)]
pub enum BoundedReadError {
    #[error("{path} is not a regular file (a {kind}): only regular files are read")]
    NotAFile { path: String, kind: &'static str },
    #[error("{path} is larger than the {limit} bytes allowed ({size} bytes)")]
    TooLarge { path: String, size: u64, limit: u64 },
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

fn file_kind(t: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "directory"
    } else if t.is_fifo() {
        "FIFO"
    } else if t.is_char_device() {
        "character device"
    } else if t.is_block_device() {
        "block device"
    } else if t.is_socket() {
        "socket"
    } else {
        "special file"
    }
}

/// Read `path` whole if it is a regular file of at most `limit` bytes.
/// Opened non-blocking and checked again once open, so a FIFO or device
/// put in its place meanwhile cannot hang or flood the reader.
pub fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>, BoundedReadError> {
    use std::os::unix::fs::OpenOptionsExt;
    let p = || path.display().to_string();
    let io = |source| BoundedReadError::Io { path: p(), source };
    let md = std::fs::metadata(path).map_err(io)?;
    if !md.is_file() {
        return Err(BoundedReadError::NotAFile {
            path: p(),
            kind: file_kind(md.file_type()),
        });
    }
    let f = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io)?;
    let md = f.metadata().map_err(io)?;
    if !md.is_file() {
        return Err(BoundedReadError::NotAFile {
            path: p(),
            kind: file_kind(md.file_type()),
        });
    }
    if md.len() > limit {
        return Err(BoundedReadError::TooLarge {
            path: p(),
            size: md.len(),
            limit,
        });
    }
    let mut bytes = Vec::with_capacity(md.len() as usize);
    f.take(limit + 1).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > limit {
        return Err(BoundedReadError::TooLarge {
            path: p(),
            size: bytes.len() as u64,
            limit,
        });
    }
    Ok(bytes)
}

/// Remove the temporary files that writers killed mid-write left in `dir`
/// (`.NAME.PID.tmp`); call it only while holding the directory's lock.
/// Returns how many were removed.
pub fn remove_stale_temporaries(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?;
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        let is_temp = name.starts_with('.')
            && name.ends_with(".tmp")
            && name
                .trim_end_matches(".tmp")
                .rsplit('.')
                .next()
                .is_some_and(|pid| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()));
        if is_temp && std::fs::remove_file(e.path()).is_ok() {
            removed += 1;
        }
    }
    Ok(removed)
}

/// The exclusive lock of a run directory: an advisory lock (`flock`) on
/// `DIR/.lock`, which holds the owner's pid. The kernel releases it when
/// the owner exits, however it exits, so the lock of a crashed run is
/// simply taken over; a second live writer gets an error naming the owner.
#[derive(Debug)]
pub struct DirLock {
    _file: File,
    path: PathBuf,
}

impl DirLock {
    /// Take the lock of `dir` (which must exist), or fail naming the
    /// process that holds it.
    pub fn acquire(dir: &Path) -> Result<Self> {
        let path = dir.join(".lock");
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the lock file {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut owner = String::new();
                let _ = file.read_to_string(&mut owner);
                let owner = owner.trim();
                bail!(
                    "{} is in use by another macacc process{}; wait for it to finish or stop it",
                    dir.display(),
                    if owner.is_empty() {
                        String::new()
                    } else {
                        format!(" (pid {owner})")
                    }
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        // Ours now: record the owner (a crashed owner's pid is overwritten).
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| writeln!(file, "{}", std::process::id()))
            .with_context(|| format!("cannot write the lock file {}", path.display()))?;
        Ok(DirLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Append `x` to a CSV row in shortest round-trip form: Rust's `Display`/`LowerExp`
/// print the fewest digits that parse back to the same f64; exponent form
/// for very small or large magnitudes keeps rows readable.
pub fn push_f64(s: &mut String, x: f64) {
    use std::fmt::Write;
    let a = x.abs();
    let _ = if a == 0.0 || (1e-5..1e16).contains(&a) || !a.is_finite() {
        write!(s, "{x}")
    } else {
        write!(s, "{x:e}")
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_and_replaces_without_leftovers() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.csv");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_second_lock_is_refused_and_a_released_one_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let a = DirLock::acquire(dir.path()).unwrap();
        let e = DirLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("in use") && e.contains(&std::process::id().to_string()),
            "{e}"
        );
        drop(a);
        // A stale pid in the file does not block the next owner.
        std::fs::write(dir.path().join(".lock"), "999999999\n").unwrap();
        let b = DirLock::acquire(dir.path()).unwrap();
        let text = std::fs::read_to_string(b.path()).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
    }

    #[test]
    fn stale_temporaries_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        for f in [
            ".train.csv.1234.tmp",
            ".model.safetensors.7.tmp",
            "keep.tmp",
            ".x.tmp",
            "a.csv",
        ] {
            std::fs::write(dir.path().join(f), b"x").unwrap();
        }
        assert_eq!(remove_stale_temporaries(dir.path()).unwrap(), 2);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, [".x.tmp", "a.csv", "keep.tmp"]);
    }

    #[test]
    fn missing_directory_is_an_error_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("no/such/dir/out.csv");
        assert!(write_atomic(&p, b"x").is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
