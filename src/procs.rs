//! The processes and temporary directories macacc creates die with it.
//!
//! - [`tie_to_parent`]: a child started through it gets `PR_SET_PDEATHSIG`
//!   (Linux): when its parent dies, even by SIGKILL, the kernel sends it
//!   SIGTERM; optionally in its own process group, so that stopping it
//!   ([`terminate_group`]) stops what it started (SUMO) too.
//! - [`install_cleanup_on_signal`]: SIGTERM / SIGINT / SIGHUP remove the
//!   registered temporary directories ([`TempRegistration`]) and kill the
//!   registered helper processes, then the process dies of SIGTERM as it
//!   would have without the handler (so its parent still sees a signal).

use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Directories to remove and helper pids to kill on a terminating signal.
static REGISTRY: Mutex<(Vec<PathBuf>, Vec<u32>)> = Mutex::new((Vec::new(), Vec::new()));

/// Start `cmd`'s child with a parent-death signal (SIGTERM), and in a new
/// process group of its own when `own_group`.
pub fn tie_to_parent(cmd: &mut Command, own_group: bool) {
    // SAFETY: getpid is async-signal-safe; the closure below only calls
    // async-signal-safe functions (setpgid, prctl, getppid, raise).
    let parent = unsafe { libc::getpid() };
    // SAFETY: see above; runs in the forked child before exec.
    unsafe {
        cmd.pre_exec(move || {
            if own_group && libc::setpgid(0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            #[cfg(target_os = "linux")]
            {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent died between fork and prctl: no signal will come.
                if libc::getppid() != parent {
                    libc::raise(libc::SIGTERM);
                }
            }
            let _ = parent;
            Ok(())
        });
    }
}

/// SIGTERM to the process group `pgid`, then SIGKILL after `grace` if any
/// member is left; `alive` says whether the group's leader still runs.
pub fn terminate_group(pgid: u32, grace: Duration, mut alive: impl FnMut() -> bool) {
    let Ok(id) = i32::try_from(pgid) else { return };
    // SAFETY: kill(2) on a negative pid signals that process group.
    unsafe { libc::kill(-id, libc::SIGTERM) };
    let t0 = Instant::now();
    while alive() && t0.elapsed() < grace {
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: as above; members that ignored SIGTERM (or the leader's
    // helpers) are killed.
    unsafe { libc::kill(-id, libc::SIGKILL) };
}

/// Remove `dir` on a terminating signal while the value lives.
pub struct TempRegistration(PathBuf);

impl TempRegistration {
    pub fn new(dir: PathBuf) -> Self {
        if let Ok(mut r) = REGISTRY.lock() {
            r.0.push(dir.clone());
        }
        TempRegistration(dir)
    }
}

impl Drop for TempRegistration {
    fn drop(&mut self) {
        if let Ok(mut r) = REGISTRY.lock()
            && let Some(i) = r.0.iter().position(|p| *p == self.0)
        {
            r.0.swap_remove(i);
        }
    }
}

/// Kill helper process `pid` (SUMO) on a terminating signal; undo with
/// [`unregister_pid`] once it is reaped.
pub fn register_pid(pid: u32) {
    if let Ok(mut r) = REGISTRY.lock() {
        r.1.push(pid);
    }
}

pub fn unregister_pid(pid: u32) {
    if let Ok(mut r) = REGISTRY.lock() {
        r.1.retain(|&p| p != pid);
    }
}

/// Kill the registered helpers and remove the registered directories.
pub fn cleanup_now() {
    let (dirs, pids) = match REGISTRY.lock() {
        Ok(r) => (r.0.clone(), r.1.clone()),
        Err(_) => return,
    };
    for pid in pids {
        if let Ok(p) = i32::try_from(pid) {
            // SAFETY: kill(2) of a child this process started.
            unsafe { libc::kill(p, libc::SIGKILL) };
        }
    }
    for d in dirs {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// On SIGTERM / SIGINT / SIGHUP: [`cleanup_now`], then die of SIGTERM.
/// Installed by the commands that may start SUMO (train, evaluate); an
/// error means a handler is installed already.
pub fn install_cleanup_on_signal() {
    let _ = ctrlc::set_handler(|| {
        cleanup_now();
        // SAFETY: restore the default action and die of the signal, so a
        // parent (a sweep runner) sees "killed by a signal": resumable.
        unsafe {
            libc::signal(libc::SIGTERM, libc::SIG_DFL);
            libc::raise(libc::SIGTERM);
        }
        std::process::exit(143);
    });
}

/// The cores this process may use (its CPU affinity / cgroup quota).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}

/// Refuse a thread count of 0 or beyond this machine's cores (`what` names
/// the setting): more threads than cores only slows a run down, and a
/// typo such as 100000 would start that many threads.
pub fn check_threads(n: usize, what: &str) -> Result<(), String> {
    let c = cores();
    if n == 0 || n > c {
        return Err(format!(
            "{what} {n}: allowed 1..={c} (this machine has {c} cores)"
        ));
    }
    Ok(())
}

/// Refuse a `RAYON_NUM_THREADS` that is not a number or is far beyond the
/// cores (rayon would start every one of those threads).
pub fn check_rayon_env(value: Option<&str>) -> Result<(), String> {
    let Some(v) = value else { return Ok(()) };
    let c = cores();
    let max = 4 * c;
    match v.trim().parse::<usize>() {
        // 0 is rayon's "one per core".
        Ok(n) if n <= max => Ok(()),
        _ => Err(format!(
            "RAYON_NUM_THREADS={v:?}: allowed 0 (one per core) to {max} (4 x this machine's {c} cores); unset it to use every core"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleanup_removes_registered_directories_only_while_registered() {
        let base = tempfile::tempdir().unwrap();
        let kept = base.path().join("kept");
        let gone = base.path().join("gone");
        std::fs::create_dir_all(&kept).unwrap();
        std::fs::create_dir_all(&gone).unwrap();
        {
            let _k = TempRegistration::new(kept.clone());
        }
        let _g = TempRegistration::new(gone.clone());
        cleanup_now();
        assert!(kept.exists(), "an unregistered directory stays");
        assert!(!gone.exists(), "a registered directory is removed");
    }

    #[test]
    fn thread_counts_are_bounded_by_the_cores() {
        let c = cores();
        assert!(check_threads(1, "--threads").is_ok());
        assert!(check_threads(c, "--threads").is_ok());
        let e = check_threads(c + 1, "--threads").unwrap_err();
        assert!(e.contains(&format!("allowed 1..={c}")), "{e}");
        assert!(check_threads(0, "--threads").is_err());
        assert!(check_rayon_env(None).is_ok());
        assert!(check_rayon_env(Some("0")).is_ok());
        assert!(check_rayon_env(Some(&(4 * c).to_string())).is_ok());
        assert!(check_rayon_env(Some(&(4 * c + 1).to_string())).is_err());
        assert!(check_rayon_env(Some("many")).is_err());
    }
}
