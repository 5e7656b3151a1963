//! The SUMO child process: started on a free loopback port, its output in a
//! log file, connected over TraCI with retries until a deadline, killed and
//! reaped when dropped. Also plain `sumo` without TraCI
//! ([`time_plain_sumo`]), the speed target's baseline.
//!
//! Why no orphan survives an interrupted `macacc`: the child stays in our
//! process group, so Ctrl-C (SIGINT to the terminal's foreground group)
//! reaches it as well; errors and panics drop the [`Sumo`] guard, which
//! kills and reaps it; and if macacc is killed outright, the kernel closes
//! the TraCI socket and SUMO ends on the lost connection.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use super::AtscError;
use super::config::AtscConfig;
use super::network::{self, NetworkSettings, tool_command};
use super::traci::{Client, TraciError};

/// How to start SUMO.
#[derive(Debug, Clone)]
pub struct SumoOptions {
    pub binary: String,
    pub sumocfg: PathBuf,
    pub seed: u64,
    pub time_to_teleport: i64,
    /// `--end` [s] (the configuration file says 3600, as the reference's).
    pub end_s: u64,
    /// `--tripinfo-output` file, if any.
    pub tripinfo: Option<PathBuf>,
    /// `--additional-files` in this order (replacing the configuration
    /// file's list when not empty).
    pub additional: Vec<PathBuf>,
    /// SUMO's stdout and stderr go here.
    pub log: PathBuf,
    /// Give up connecting after this long.
    pub connect_timeout: Duration,
    /// Every TraCI read waits at most this long.
    pub read_timeout: Duration,
    /// Attempts with a fresh port when the chosen one was taken meanwhile.
    pub port_attempts: usize,
}

/// A running SUMO with its TraCI connection.
pub struct Sumo {
    child: Option<Child>,
    pub client: Client,
    pub version: String,
    log: PathBuf,
}

/// The last `max` bytes of a log file (for error messages).
fn log_tail(path: &Path, max: u64) -> String {
    let Ok(mut f) = File::open(path) else {
        return String::new();
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(max)));
    let mut s = String::new();
    let mut buf = Vec::new();
    if f.read_to_end(&mut buf).is_ok() {
        s = String::from_utf8_lossy(&buf).trim().to_string();
    }
    if s.is_empty() {
        // A SUMO killed outright writes nothing: say so, not a blank.
        s = "(nothing: the log is empty; SUMO was killed or exited without a message)".to_string();
    }
    s
}

/// A port that was free a moment ago: bind port 0 on loopback, read the
/// port, release it. SUMO may still lose a race for it; [`Sumo::start`]
/// retries with another port then.
fn free_port() -> Result<u16, AtscError> {
    let l = TcpListener::bind(SocketAddr::from((Ipv4Addr::LOCALHOST, 0)))
        .map_err(|e| AtscError::Tool(format!("cannot find a free loopback port: {e}")))?;
    l.local_addr()
        .map(|a| a.port())
        .map_err(|e| AtscError::Tool(format!("cannot find a free loopback port: {e}")))
}

/// SUMO's `--additional-files` value: the paths joined by commas.
fn additional_files(paths: &[PathBuf]) -> std::ffi::OsString {
    let mut v = std::ffi::OsString::new();
    for (k, p) in paths.iter().enumerate() {
        if k > 0 {
            v.push(",");
        }
        v.push(p);
    }
    v
}

fn kill(child: &mut Child) {
    let _ = child.kill();
    let _ = child.wait();
    crate::procs::unregister_pid(child.id());
}

impl Sumo {
    /// Start SUMO and connect; checks the TraCI API version.
    pub fn start(o: &SumoOptions) -> Result<Self, AtscError> {
        Self::start_with(o, &[])
    }

    /// [`Sumo::start`] with `extra` arguments after the simulation's own
    /// (sumo-gui's `--start`, `--quit-on-end`, ...).
    pub fn start_with(o: &SumoOptions, extra: &[String]) -> Result<Self, AtscError> {
        let seed = i32::try_from(o.seed).map_err(|_| AtscError::Seed(o.seed))?;
        let attempts = o.port_attempts.max(1);
        let mut last_err = None;
        for _ in 0..attempts {
            match Self::try_start(o, seed, extra) {
                Ok(s) => return Ok(s),
                Err((e, port_taken)) => {
                    if !port_taken {
                        return Err(e);
                    }
                    last_err = Some(e);
                }
            }
        }
        Err(last_err.unwrap_or_else(|| AtscError::Tool("SUMO did not start".into())))
    }

    /// One attempt; the flag says whether the port was taken (retry).
    fn try_start(o: &SumoOptions, seed: i32, extra: &[String]) -> Result<Self, (AtscError, bool)> {
        let port = free_port().map_err(|e| (e, false))?;
        let log = File::create(&o.log).map_err(|e| {
            (
                AtscError::Tool(format!("cannot create SUMO's log {}: {e}", o.log.display())),
                false,
            )
        })?;
        let log2 = log.try_clone().map_err(|e| {
            (
                AtscError::Tool(format!("cannot share SUMO's log: {e}")),
                false,
            )
        })?;
        let mut cmd = tool_command(&o.binary).map_err(|e| (e, false))?;
        cmd.arg("-c")
            .arg(&o.sumocfg)
            .args(["--seed", &seed.to_string()])
            .args(["--remote-port", &port.to_string()])
            .args(["--no-step-log", "True"])
            .args(["--time-to-teleport", &o.time_to_teleport.to_string()])
            .args(["--no-warnings", "True"])
            .args(["--duration-log.disable", "True"])
            .args(["--end", &o.end_s.to_string()]);
        if let Some(t) = &o.tripinfo {
            cmd.arg("--tripinfo-output").arg(t);
        }
        if !o.additional.is_empty() {
            cmd.arg("--additional-files")
                .arg(additional_files(&o.additional));
        }
        cmd.args(extra);
        // Debian's SUMO keeps its XML schemas in /usr/share/sumo; without
        // SUMO_HOME it warns and skips the local validation.
        if std::env::var_os("SUMO_HOME").is_none() && Path::new("/usr/share/sumo").is_dir() {
            cmd.env("SUMO_HOME", "/usr/share/sumo");
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::from(log))
            .stderr(Stdio::from(log2));
        let mut child = cmd.spawn().map_err(|e| {
            (
                AtscError::Tool(format!("cannot start {}: {e}", o.binary)),
                false,
            )
        })?;
        // Killed with us on a terminating signal (the cleanup handler).
        crate::procs::register_pid(child.id());
        let deadline = Instant::now() + o.connect_timeout;
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
        let stream = loop {
            if let Ok(Some(status)) = child.try_wait() {
                crate::procs::unregister_pid(child.id());
                let tail = log_tail(&o.log, 2000);
                let taken = tail.contains("in use") || tail.contains("bind");
                return Err((
                    AtscError::Exited {
                        status: status.to_string(),
                        log: o.log.clone(),
                        tail,
                    },
                    taken,
                ));
            }
            match TcpStream::connect_timeout(&addr, Duration::from_millis(200)) {
                Ok(s) => break s,
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10))
                }
                Err(e) => {
                    kill(&mut child);
                    return Err((
                        AtscError::Tool(format!(
                            "cannot connect to SUMO on port {port} within {:?}: {e}; its log {} ends with:\n{}",
                            o.connect_timeout,
                            o.log.display(),
                            log_tail(&o.log, 2000)
                        )),
                        false,
                    ));
                }
            }
        };
        let mut sumo = Sumo {
            child: Some(child),
            client: Client::tcp(stream, o.read_timeout).map_err(|e| {
                (
                    AtscError::Tool(format!("cannot set up the TraCI socket: {e}")),
                    false,
                )
            })?,
            version: String::new(),
            log: o.log.clone(),
        };
        sumo.version = sumo
            .client
            .check_version()
            .map_err(|e| (sumo.traci_error(e), false))?;
        Ok(sumo)
    }

    /// Turn a TraCI error into one that also shows SUMO's log tail.
    pub fn traci_error(&mut self, e: TraciError) -> AtscError {
        // If SUMO died, its log usually says why.
        if let Some(c) = &mut self.child {
            let _ = c.try_wait();
        }
        AtscError::Traci {
            source: e,
            log: self.log.clone(),
            tail: log_tail(&self.log, 2000),
        }
    }

    /// The child's process id (tests check it is gone after drop).
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// End the simulation: TraCI close (SUMO then writes its outputs, e.g.
    /// the trip information, and exits), wait for the exit.
    pub fn close(mut self) -> Result<(), AtscError> {
        let closed = self.client.close();
        let Some(mut child) = self.child.take() else {
            return Ok(());
        };
        if let Err(e) = closed {
            kill(&mut child);
            return Err(AtscError::Traci {
                source: e,
                log: self.log.clone(),
                tail: log_tail(&self.log, 2000),
            });
        }
        // SUMO exits right after answering close; do not wait forever.
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            match child.try_wait() {
                Ok(Some(_)) => {
                    crate::procs::unregister_pid(child.id());
                    return Ok(());
                }
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                _ => {
                    kill(&mut child);
                    return Err(AtscError::Tool(
                        "SUMO did not exit within 30 s after TraCI close".into(),
                    ));
                }
            }
        }
    }
}

impl Drop for Sumo {
    fn drop(&mut self) {
        if let Some(c) = &mut self.child {
            kill(c);
        }
    }
}

/// Run plain `sumo` (no TraCI, the static signal programs of the network
/// file) for one episode of `cfg` on the same network, routes, seed and
/// flags, and return its wall time: the baseline of the speed target
/// (an environment episode should cost at most 1.15x this).
pub fn time_plain_sumo(
    cfg: &AtscConfig,
    cache_dir: &Path,
    seed: u64,
) -> Result<Duration, AtscError> {
    time_plain_sumo_with(cfg, cache_dir, seed, None, None)
}

/// [`time_plain_sumo`] with the signal programs of the additional file
/// `programs` (e.g. [`replay_programs`]) in place of the network's own,
/// and SUMO's trip information written to `tripinfo` if given.
pub fn time_plain_sumo_with(
    cfg: &AtscConfig,
    cache_dir: &Path,
    seed: u64,
    programs: Option<&Path>,
    tripinfo: Option<&Path>,
) -> Result<Duration, AtscError> {
    cfg.validate()?;
    let seed = i32::try_from(seed).map_err(|_| AtscError::Seed(seed))?;
    let net = network::build(
        cfg.cache_dir.as_deref().unwrap_or(cache_dir),
        &NetworkSettings {
            peak_flow1: cfg.peak_flow1,
            peak_flow2: cfg.peak_flow2,
            end_s: 3600,
        },
        &cfg.netconvert,
    )?;
    let mut cmd = network::tool_command(&cfg.sumo)?;
    cmd.arg("-c")
        .arg(net.sumocfg())
        .args(["--seed", &seed.to_string()])
        .args(["--no-step-log", "True"])
        .args(["--time-to-teleport", &cfg.time_to_teleport_s.to_string()])
        .args(["--no-warnings", "True"])
        .args(["--duration-log.disable", "True"])
        .args(["--end", &cfg.episode_s().to_string()])
        .stdin(std::process::Stdio::null());
    if let Some(p) = programs {
        // The network's detectors, then the programs (loaded last, so
        // they are the ones that run).
        let files = [net.dir.join("exp.add.xml"), p.to_path_buf()];
        cmd.arg("--additional-files").arg(additional_files(&files));
    }
    if let Some(t) = tripinfo {
        cmd.arg("--tripinfo-output").arg(t);
    }
    let start = std::time::Instant::now();
    let out = cmd
        .output()
        .map_err(|e| AtscError::Tool(format!("cannot run {}: {e}", cfg.sumo)))?;
    let t = start.elapsed();
    if !out.status.success() {
        return Err(AtscError::Tool(format!(
            "plain `{}` failed ({}): {}",
            cfg.sumo,
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(t)
}
