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
    #[error(
        "reading {path} stalled: no data for {seconds} s (a slow or hung filesystem?); given up after {read} bytes"
    )]
    Stalled {
        path: String,
        seconds: f64,
        read: usize,
    },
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

/// How long [`read_bounded`] waits for the next chunk of a file.
const READ_STALL: std::time::Duration = std::time::Duration::from_secs(30);

/// Test-only fault injection: `MACACC_FAULT_STALL_READ=NAME` makes every
/// read of a file named NAME hang (as on a hung network filesystem), and
/// `MACACC_FAULT_READ_STALL_MS` shortens the wait for it.
fn stall_fault(path: &Path) -> bool {
    std::env::var_os("MACACC_FAULT_STALL_READ")
        .is_some_and(|n| path.file_name() == Some(n.as_os_str()))
}

fn read_stall() -> std::time::Duration {
    std::env::var("MACACC_FAULT_READ_STALL_MS")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .map_or(READ_STALL, std::time::Duration::from_millis)
}

/// Read `path` whole if it is a regular file of at most `limit` bytes.
///
/// The file is opened non-blocking (a FIFO opens at once instead of
/// waiting for a writer; a terminal does not become ours) and checked on
/// the open handle, so nothing swapped in under the name between a check
/// and the open can be read. Only the bytes it held when opened are read
/// (a file appended to meanwhile ends there), in a helper thread: a read
/// that gives no data for 30 s is given up (the thread is left to finish
/// or hang on its own) rather than hanging the caller.
pub fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>, BoundedReadError> {
    use std::os::unix::fs::OpenOptionsExt;
    let p = || path.display().to_string();
    let io = |source| BoundedReadError::Io { path: p(), source };
    let f = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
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
    let size = md.len() as usize;
    let stall = stall_fault(path);
    let (tx, rx) = std::sync::mpsc::channel::<std::io::Result<Vec<u8>>>();
    std::thread::spawn(move || {
        if stall {
            loop {
                std::thread::sleep(std::time::Duration::from_secs(3600));
            }
        }
        let mut f = f.take(size as u64);
        let mut left = size;
        while left > 0 {
            let mut chunk = vec![0; left.min(1 << 20)];
            match f.read(&mut chunk) {
                // Shorter than at the open: truncated meanwhile.
                Ok(0) => break,
                Ok(k) => {
                    chunk.truncate(k);
                    left -= k;
                    if tx.send(Ok(chunk)).is_err() {
                        return;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    let _ = tx.send(Err(e));
                    return;
                }
            }
        }
        // An empty chunk says the end (every chunk sent before has bytes).
        let _ = tx.send(Ok(Vec::new()));
    });
    let wait = read_stall();
    let mut bytes = Vec::with_capacity(size);
    loop {
        match rx.recv_timeout(wait) {
            Ok(Ok(chunk)) if chunk.is_empty() => return Ok(bytes),
            Ok(Ok(chunk)) => bytes.extend_from_slice(&chunk),
            Ok(Err(e)) => return Err(io(e)),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                return Err(io(std::io::Error::other(
                    "the reading thread ended before the end of the file",
                )));
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                return Err(BoundedReadError::Stalled {
                    path: p(),
                    seconds: wait.as_secs_f64(),
                    read: bytes.len(),
                });
            }
        }
    }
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

    fn mkfifo(p: &Path) {
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo on a valid C string.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    }

    #[test]
    fn bounded_reads_take_regular_files_and_refuse_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("a.json"), b"{}\n").unwrap();
        assert_eq!(read_bounded(&d.join("a.json"), 3).unwrap(), b"{}\n");
        let kind = |p: &Path| match read_bounded(p, 1 << 20) {
            Err(BoundedReadError::NotAFile { kind, .. }) => kind,
            other => panic!("{}: {other:?}", p.display()),
        };
        // Nobody writes this FIFO: a blocking open would never return.
        mkfifo(&d.join("fifo"));
        assert_eq!(kind(&d.join("fifo")), "FIFO");
        std::os::unix::fs::symlink("/dev/zero", d.join("zero")).unwrap();
        assert_eq!(kind(&d.join("zero")), "character device");
        assert_eq!(kind(d), "directory");
        // One byte over the limit, sparse (no disk), refused unread.
        let f = File::create(d.join("big")).unwrap();
        f.set_len(4097).unwrap();
        match read_bounded(&d.join("big"), 4096) {
            Err(BoundedReadError::TooLarge { size, limit, .. }) => {
                assert_eq!((size, limit), (4097, 4096))
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            read_bounded(&d.join("missing"), 10),
            Err(BoundedReadError::Io { .. })
        ));
    }

    #[test]
    fn a_fifo_swapped_in_under_the_name_is_refused_never_waited_on() {
        // Another thread keeps swapping a FIFO and a regular file under one
        // name (rename is atomic, so the name always exists); every read
        // gets the file's bytes or a refusal, and none hangs.
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().to_path_buf();
        let name = d.join("comm.json");
        std::fs::write(&name, b"regular").unwrap();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let swapper = {
            let (d, stop) = (d.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut k = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let tmp = d.join(format!("next{k}"));
                    if k.is_multiple_of(2) {
                        mkfifo(&tmp);
                    } else {
                        std::fs::write(&tmp, b"regular").unwrap();
                    }
                    std::fs::rename(&tmp, d.join("comm.json")).unwrap();
                    k += 1;
                }
                k
            })
        };
        let (mut files, mut fifos) = (0, 0);
        for _ in 0..2000 {
            match read_bounded(&name, 1 << 20) {
                Ok(b) => {
                    assert_eq!(b, b"regular");
                    files += 1;
                }
                Err(BoundedReadError::NotAFile { kind: "FIFO", .. }) => fifos += 1,
                Err(e) => panic!("{e}"),
            }
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let swaps = swapper.join().unwrap();
        assert_eq!(files + fifos, 2000);
        assert!(swaps > 0);
    }

    #[test]
    fn a_file_appended_to_is_read_as_it_was_when_opened() {
        // A writer keeps appending; each read ends (at the size the
        // file had when it was opened) and is a prefix of what was written.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("train.csv");
        let line = b"300,1,7,-400\n";
        std::fs::write(&p, line.repeat(100)).unwrap();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let writer = {
            let (p, stop) = (p.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut f = OpenOptions::new().append(true).open(&p).unwrap();
                // At most about 4 MB, far below the limit.
                for _ in 0..300_000 {
                    if stop.load(std::sync::atomic::Ordering::Relaxed) {
                        break;
                    }
                    f.write_all(line).unwrap();
                }
            })
        };
        let mut reads = Vec::new();
        for _ in 0..50 {
            reads.push(read_bounded(&p, 64 << 20).unwrap());
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        writer.join().unwrap();
        let whole = std::fs::read(&p).unwrap();
        for r in reads {
            assert!(r.len() >= 100 * line.len(), "{}", r.len());
            assert_eq!(r[..], whole[..r.len()]);
        }
    }

    #[test]
    fn missing_directory_is_an_error_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("no/such/dir/out.csv");
        assert!(write_atomic(&p, b"x").is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
