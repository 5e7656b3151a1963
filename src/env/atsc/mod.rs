//! Adaptive traffic-signal control (ATSC, SPEC section 9): the 5x5 grid of
//! signalised intersections in SUMO, one agent per intersection.
//!
//! [`network`] writes and builds the SUMO network (cached), [`process`]
//! runs SUMO, [`traci`] talks to it, [`simulate`] is
//! `macacc simulate --env atsc`. [`AtscEnv`] is the [`MultiAgentEnv`]:
//! agent `i` is intersection `nt{i+1}`, 5 actions (the phases of
//! [`PHASES`]), 12 observations (the waves of its controlled lanes), reward
//! minus the halting vehicles on them. A step is one TraCI round trip:
//! every signal runs a static program of ours ([`control_programs`]) in
//! which each change of phase is a yellow phase of `yellow_s` followed by
//! the new green, so SUMO itself switches from yellow to green, and the
//! step's one message carries a `setPhase` per changed signal and a 5 s
//! simulation step; its answer carries the subscribed detectors (150) and
//! the signals' phase indices and states (25). SUMO 1.15 drops the answers
//! of commands sent with a multi-second step, so the subscribed phase
//! indices confirm that every jump took effect. This simulates exactly
//! what setting the two parts' states over TraCI simulates (what the
//! reference does), with half the round trips and a quarter of the
//! commands at most.

pub mod episodes;
pub mod network;
pub mod process;
pub mod simulate;
pub mod traci;

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;
use thiserror::Error;

use crate::check::{RangeError, range_err};
use crate::env::{EnvError, MultiAgentEnv, check_actions};
use network::{BuiltNetwork, NetworkSettings};
use process::{Sumo, SumoOptions};
use traci::{SubId, cmd, var};

/// The five phases (signal states of the 12 links: N r/s/l, E, S, W).
pub const PHASES: [&str; 5] = [
    "GGgrrrGGgrrr",
    "rrrGrGrrrGrG",
    "rrrGGrrrrGGr",
    "rrrGGGrrrrrr",
    "rrrrrrrrrGGG",
];
/// Actions per agent.
pub const N_ACTIONS: usize = PHASES.len();
/// Observation length per agent (signal links of an intersection).
pub const OBS_DIM: usize = 12;
/// Agents (intersections).
pub const N_AGENTS: usize = network::N * network::N;

/// Errors of the ATSC environment (wrapped in [`EnvError::Simulator`] at
/// the trait boundary).
#[derive(Debug, Error)]
pub enum AtscError {
    #[error(
        "`{0}` was not found on PATH: the traffic-signal environment needs SUMO \
         (on Debian/Ubuntu: `apt-get install sumo`, which provides sumo and netconvert)"
    )]
    Missing(String),
    #[error("{0}")]
    Tool(String),
    #[error("SUMO's seed {0} is out of range: allowed 0..=2147483647 (SUMO takes a 32-bit int)")]
    Seed(u64),
    #[error(
        "SUMO exited ({status}) before accepting the TraCI connection; its log {log} ends with:\n{tail}"
    )]
    Exited {
        status: String,
        log: PathBuf,
        tail: String,
    },
    #[error("{source}; SUMO's log {log} ends with:\n{tail}")]
    Traci {
        source: traci::TraciError,
        log: PathBuf,
        tail: String,
    },
    #[error("SUMO's network is not the expected grid: {0}")]
    Network(String),
    #[error(transparent)]
    Config(#[from] RangeError),
}

impl From<AtscError> for EnvError {
    fn from(e: AtscError) -> Self {
        EnvError::Simulator(Box::new(e))
    }
}

/// Settings of the traffic-signal environment (SPEC section 9 defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AtscConfig {
    /// Intersections per side (only the paper's 5 is built).
    pub grid: usize,
    /// Control interval [s] (one agent step).
    pub control_interval_s: u32,
    /// Yellow time at the start of a step that turns a green link red [s].
    pub yellow_s: u32,
    /// Episode length [steps] (720 = 3600 s).
    pub episode_steps: usize,
    /// Training batch length n_step (SPEC section 9: 120); used by the
    /// learner, not by the simulation.
    pub n_step: usize,
    /// Wave normalisation (vehicles per lane divided by this).
    pub norm_wave: f64,
    /// Clip of the normalised wave.
    pub clip_wave: f64,
    /// Peak of flow group 1 [veh/h].
    pub peak_flow1: f64,
    /// Peak of flow group 2 [veh/h].
    pub peak_flow2: f64,
    /// SUMO's `--time-to-teleport` [s].
    pub time_to_teleport_s: i64,
    /// The SUMO binary (a name on PATH or a path).
    pub sumo: String,
    /// The netconvert binary.
    pub netconvert: String,
    /// Seconds to wait for SUMO to accept the TraCI connection.
    pub connect_timeout_s: f64,
    /// Seconds any TraCI read may wait.
    pub read_timeout_s: f64,
    /// Start attempts with a fresh port when SUMO finds its port taken.
    pub port_attempts: usize,
    /// Where built networks are cached; absent = the caller's choice (the
    /// run directory or `$XDG_CACHE_HOME/macacc/atsc`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cache_dir: Option<PathBuf>,
}

impl Default for AtscConfig {
    fn default() -> Self {
        Self {
            grid: 5,
            control_interval_s: 5,
            yellow_s: 2,
            episode_steps: 720,
            n_step: 120,
            norm_wave: 5.0,
            clip_wave: 2.0,
            peak_flow1: 1100.0,
            peak_flow2: 925.0,
            time_to_teleport_s: 600,
            sumo: "sumo".into(),
            netconvert: "netconvert".into(),
            connect_timeout_s: 30.0,
            read_timeout_s: 120.0,
            port_attempts: 5,
            cache_dir: None,
        }
    }
}

fn range(key: &'static str, value: impl std::fmt::Display, allowed: &'static str) -> RangeError {
    range_err(key, value, allowed)
}

impl AtscConfig {
    /// Reject out-of-range values, naming the key and the allowed range.
    pub fn validate(&self) -> Result<(), RangeError> {
        if self.grid != 5 {
            return Err(range("atsc.grid", self.grid, "5 (the paper's 5x5 grid)"));
        }
        if !(1..=3600).contains(&self.control_interval_s) {
            return Err(range(
                "atsc.control_interval_s",
                self.control_interval_s,
                "an integer in 1..=3600",
            ));
        }
        if self.yellow_s >= self.control_interval_s {
            return Err(range(
                "atsc.yellow_s",
                self.yellow_s,
                "an integer in 0..control_interval_s",
            ));
        }
        if self.episode_steps == 0
            || self.episode_steps as u64 * u64::from(self.control_interval_s) > 1_000_000_000
        {
            return Err(range(
                "atsc.episode_steps",
                self.episode_steps,
                "an integer >= 1 (episode up to 1e9 s)",
            ));
        }
        for (k, v) in [
            ("atsc.norm_wave", self.norm_wave),
            ("atsc.clip_wave", self.clip_wave),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(range(k, v, "a finite number > 0"));
            }
        }
        for (k, v) in [
            ("atsc.peak_flow1", self.peak_flow1),
            ("atsc.peak_flow2", self.peak_flow2),
        ] {
            if !(v.is_finite() && (0.0..=1e6).contains(&v)) {
                return Err(range(k, v, "a number in 0..=1e6 [veh/h]"));
            }
        }
        if self.time_to_teleport_s < -1 || self.time_to_teleport_s > i64::from(i32::MAX) {
            return Err(range(
                "atsc.time_to_teleport_s",
                self.time_to_teleport_s,
                "-1 (never) or an integer in 0..=2147483647",
            ));
        }
        for (k, v) in [
            ("atsc.connect_timeout_s", self.connect_timeout_s),
            ("atsc.read_timeout_s", self.read_timeout_s),
        ] {
            if !(v.is_finite() && (0.01..=86_400.0).contains(&v)) {
                return Err(range(k, v, "seconds in 0.01..=86400"));
            }
        }
        if !(1..=100).contains(&self.port_attempts) {
            return Err(range(
                "atsc.port_attempts",
                self.port_attempts,
                "an integer in 1..=100",
            ));
        }
        if self.sumo.is_empty() {
            return Err(range("atsc.sumo", "\"\"", "a binary name or path"));
        }
        if self.netconvert.is_empty() {
            return Err(range("atsc.netconvert", "\"\"", "a binary name or path"));
        }
        Ok(())
    }

    /// Simulated seconds of one episode.
    pub fn episode_s(&self) -> u64 {
        self.episode_steps as u64 * u64::from(self.control_interval_s)
    }
}

/// The default network cache: `$XDG_CACHE_HOME/macacc/atsc`, else
/// `~/.cache/macacc/atsc`, else the temporary directory.
pub fn default_cache_dir() -> PathBuf {
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").filter(|x| !x.is_empty()) {
        return PathBuf::from(x).join("macacc/atsc");
    }
    if let Some(h) = std::env::var_os("HOME").filter(|x| !x.is_empty()) {
        return PathBuf::from(h).join(".cache/macacc/atsc");
    }
    std::env::temp_dir().join("macacc-atsc-cache")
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
        cmd.arg("--additional-files")
            .arg(process::additional_files(&files));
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

/// The environment's signal programs (a SUMO additional file, program
/// `macacc` of every signal) and the phase index a change of phase jumps
/// to, `jump[prev * 5 + a]`. Phases 0..5 are [`PHASES`]; every change
/// from `prev` to `a` in which a green link turns red gets its own yellow
/// phase ([`yellow_state`], `yellow_s` long) followed by a copy of phase
/// `a`, so that SUMO switches from yellow to green by itself, at the same
/// second at which the reference's second TraCI command would. Green
/// phases last longer than an episode: a held phase is simply not touched.
pub fn control_programs(cfg: &AtscConfig) -> (String, Vec<i32>) {
    use std::fmt::Write as _;
    let hold = cfg.episode_s() + u64::from(cfg.control_interval_s);
    let mut phases: Vec<(u64, String)> = PHASES.iter().map(|p| (hold, p.to_string())).collect();
    let mut jump = vec![0; N_ACTIONS * N_ACTIONS];
    for p in 0..N_ACTIONS {
        for a in 0..N_ACTIONS {
            let y = yellow_state(PHASES[p], PHASES[a]);
            jump[p * N_ACTIONS + a] = if y != PHASES[a] && cfg.yellow_s > 0 {
                phases.push((u64::from(cfg.yellow_s), y));
                phases.push((hold, PHASES[a].to_string()));
                (phases.len() - 2) as i32
            } else {
                a as i32
            };
        }
    }
    let mut s = String::from("<additional>\n");
    for i in 0..N_AGENTS {
        let _ = writeln!(
            s,
            "  <tlLogic id=\"nt{}\" programID=\"macacc\" offset=\"0\" type=\"static\">",
            i + 1
        );
        for (d, state) in &phases {
            let _ = writeln!(s, "    <phase duration=\"{d}\" state=\"{state}\"/>");
        }
        s.push_str("  </tlLogic>\n");
    }
    s.push_str("</additional>\n");
    (s, jump)
}

/// Static signal programs (a SUMO additional file) that replay `actions`,
/// one joint action per control step from the reset on, with the
/// environment's timings: each step shows its yellow part (when a green
/// link turns red, [`yellow_state`]) for `yellow_s`, then the phase, as
/// [`AtscEnv`]'s step runs them, but with no TraCI at all. Plain `sumo` with these
/// programs simulates what the environment's episode simulated, so it is
/// the baseline of the speed target with the same signal timings.
pub fn replay_programs(cfg: &AtscConfig, actions: &[Vec<usize>]) -> Result<String, AtscError> {
    use std::fmt::Write as _;
    let (dt, yellow) = (cfg.control_interval_s, cfg.yellow_s);
    let mut s = String::from("<additional>\n");
    for i in 0..N_AGENTS {
        let _ = writeln!(
            s,
            "  <tlLogic id=\"nt{}\" programID=\"replay\" offset=\"0\" type=\"static\">",
            i + 1
        );
        let mut prev = 0;
        for (t, joint) in actions.iter().enumerate() {
            let a = match joint.get(i) {
                Some(&a) if a < N_ACTIONS && joint.len() == N_AGENTS => a,
                _ => {
                    return Err(AtscError::Tool(format!(
                        "replay: step {t} is not a joint action of {N_AGENTS} phases in 0..{N_ACTIONS}"
                    )));
                }
            };
            let y = yellow_state(PHASES[prev], PHASES[a]);
            if y != PHASES[a] && yellow > 0 {
                let _ = writeln!(s, "    <phase duration=\"{yellow}\" state=\"{y}\"/>");
                let _ = writeln!(
                    s,
                    "    <phase duration=\"{}\" state=\"{}\"/>",
                    dt - yellow,
                    PHASES[a]
                );
            } else {
                let _ = writeln!(s, "    <phase duration=\"{dt}\" state=\"{}\"/>", PHASES[a]);
            }
            prev = a;
        }
        if actions.is_empty() {
            let _ = writeln!(s, "    <phase duration=\"{dt}\" state=\"{}\"/>", PHASES[0]);
        }
        s.push_str("  </tlLogic>\n");
    }
    s.push_str("</additional>\n");
    Ok(s)
}

/// Traffic measures of one episode (recorded when
/// [`AtscEnv::set_record_metrics`] is on), as the reference evaluates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    /// Simulated seconds sampled.
    pub seconds: usize,
    /// Mean over seconds of the mean halting vehicles per controlled-lane
    /// entry (the 300 entries of the 25 intersections, whole lanes).
    pub avg_queue: f64,
    /// Mean over seconds of the vehicles' mean waiting time [s].
    pub avg_wait_s: f64,
    /// Vehicles that arrived (trip information).
    pub arrived: usize,
    /// Mean trip duration of the arrived vehicles [s].
    pub avg_trip_duration_s: f64,
    /// Mean trip time loss (delay against free flow) [s].
    pub avg_trip_delay_s: f64,
    /// Mean trip waiting time [s].
    pub avg_trip_wait_s: f64,
}

/// A temporary directory removed on drop (SUMO's log, trip information).
struct EpisodeDir(PathBuf);

impl EpisodeDir {
    fn new() -> Result<Self, AtscError> {
        use std::sync::atomic::{AtomicU64, Ordering};
        static N: AtomicU64 = AtomicU64::new(0);
        let p = std::env::temp_dir().join(format!(
            "macacc-sumo-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p)
            .map_err(|e| AtscError::Tool(format!("cannot create {}: {e}", p.display())))?;
        Ok(Self(p))
    }
}

impl Drop for EpisodeDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Metric subscriptions and accumulators of a recorded episode.
struct Recorder {
    /// Position of each detector's lane in the `all_lanes` subscription.
    det_lane: Vec<usize>,
    all_lanes: SubId,
    seconds: usize,
    queue_sum: f64,
    wait_sum: f64,
}

/// The traffic-signal environment on a real SUMO.
pub struct AtscEnv {
    cfg: AtscConfig,
    net: BuiltNetwork,
    tls: Vec<String>,
    neighbors: Vec<Vec<usize>>,
    /// [`control_programs`]' additional file.
    programs: String,
    /// `jump[prev * 5 + a]`: the phase index a change from phase `prev`
    /// to `a` jumps to (its yellow, or `a` itself when no link turns red).
    jump: Vec<i32>,
    /// Per agent, its 12 entries as indices into `det_ids`.
    entries: Vec<[usize; OBS_DIM]>,
    det_ids: Vec<String>,
    sumo: Option<Sumo>,
    dir: Option<EpisodeDir>,
    det_sub: Option<SubId>,
    /// The signals' phase indices and states, subscribed: they confirm the
    /// jumps.
    tl_sub: Option<SubId>,
    /// Per agent, the phase index it must show after the step.
    expect: Vec<i32>,
    recorder: Option<Recorder>,
    record: bool,
    prev: Vec<usize>,
    obs: Vec<f64>,
    t: usize,
    sim_s: u64,
}

/// The first part of a step from phase `prev` to `next`: the links that
/// turn from green to red show yellow and those turning red to green stay
/// red; no such link (or the same phase) means the new phase directly.
fn yellow_state(prev: &str, next: &str) -> String {
    let turns_red = prev
        .bytes()
        .zip(next.bytes())
        .any(|(p, n)| matches!(p, b'G' | b'g') && n == b'r');
    if prev == next || !turns_red {
        return next.to_string();
    }
    prev.bytes()
        .zip(next.bytes())
        .map(|(p, n)| match (p, n) {
            (b'G' | b'g', b'r') => 'y',
            (b'r', b'G' | b'g') => 'r',
            (_, n) => n as char,
        })
        .collect()
}

impl AtscEnv {
    /// Build (or find in `cache_dir`) the network; SUMO starts at
    /// [`MultiAgentEnv::reset`].
    pub fn new(cfg: &AtscConfig, cache_dir: &Path) -> Result<Self, AtscError> {
        cfg.validate()?;
        let settings = NetworkSettings {
            peak_flow1: cfg.peak_flow1,
            peak_flow2: cfg.peak_flow2,
            end_s: 3600,
        };
        let dir = cfg.cache_dir.as_deref().unwrap_or(cache_dir);
        let net = network::build(dir, &settings, &cfg.netconvert)?;
        let n = network::N;
        let tls: Vec<String> = (1..=N_AGENTS).map(|k| format!("nt{k}")).collect();
        let neighbors = (0..N_AGENTS)
            .map(|i| {
                let (r, c) = (i / n, i % n);
                let mut v = Vec::with_capacity(4);
                if r > 0 {
                    v.push(i - n);
                }
                if c > 0 {
                    v.push(i - 1);
                }
                if c + 1 < n {
                    v.push(i + 1);
                }
                if r + 1 < n {
                    v.push(i + n);
                }
                v
            })
            .collect();
        let (programs, jump) = control_programs(cfg);
        Ok(Self {
            cfg: cfg.clone(),
            net,
            tls,
            neighbors,
            programs,
            jump,
            entries: Vec::new(),
            det_ids: Vec::new(),
            sumo: None,
            dir: None,
            det_sub: None,
            tl_sub: None,
            expect: vec![0; N_AGENTS],
            recorder: None,
            record: false,
            prev: vec![0; N_AGENTS],
            obs: vec![0.0; N_AGENTS * OBS_DIM],
            t: 0,
            sim_s: 0,
        })
    }

    /// The built network (its directory holds `exp.sumocfg`).
    pub fn network(&self) -> &BuiltNetwork {
        &self.net
    }

    /// The settings.
    pub fn config(&self) -> &AtscConfig {
        &self.cfg
    }

    /// Record traffic metrics and trip information from the next reset on
    /// (steps then run second by second: 5 round trips instead of 1).
    pub fn set_record_metrics(&mut self, on: bool) {
        self.record = on;
    }

    /// The running SUMO's process id.
    pub fn sumo_pid(&self) -> Option<u32> {
        self.sumo.as_ref().and_then(Sumo::pid)
    }

    /// The lane of each of agent `i`'s 12 signal links (after a reset).
    pub fn controlled_lanes(&self, i: usize) -> Vec<&str> {
        self.entries
            .get(i)
            .map(|e| e.iter().map(|&d| self.det_ids[d].as_str()).collect())
            .unwrap_or_default()
    }

    /// Agent `i`'s signal state as SUMO reports it now (one round trip).
    pub fn tl_state(&mut self, i: usize) -> Result<String, EnvError> {
        let Some(sumo) = self.sumo.as_mut() else {
            return Err(EnvError::EpisodeOver);
        };
        let tl = &self.tls[i];
        sumo.client
            .tl_state(tl)
            .map_err(|e| sumo.traci_error(e).into())
    }

    /// SUMO's version text (after a reset).
    pub fn sumo_version(&self) -> Option<&str> {
        self.sumo.as_ref().map(|s| s.version.as_str())
    }

    /// End the episode's SUMO (TraCI close) and, if metrics were recorded,
    /// return them (trip information read from SUMO's output).
    pub fn finish_episode(&mut self) -> Result<Option<EpisodeMetrics>, EnvError> {
        let Some(sumo) = self.sumo.take() else {
            return Ok(None);
        };
        sumo.close()?;
        let rec = self.recorder.take();
        let dir = self.dir.take();
        let (Some(rec), Some(dir)) = (rec, dir) else {
            return Ok(None);
        };
        let path = dir.0.join("tripinfo.xml");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            AtscError::Tool(format!(
                "cannot read SUMO's trip information {}: {e}",
                path.display()
            ))
        })?;
        let trips = parse_tripinfo(&text)?;
        let n = trips.len();
        let mean = |f: fn(&Trip) -> f64| {
            if n == 0 {
                0.0
            } else {
                trips.iter().map(f).sum::<f64>() / n as f64
            }
        };
        let secs = rec.seconds.max(1) as f64;
        Ok(Some(EpisodeMetrics {
            seconds: rec.seconds,
            avg_queue: rec.queue_sum / secs,
            avg_wait_s: rec.wait_sum / secs,
            arrived: n,
            avg_trip_duration_s: mean(|t| t.duration),
            avg_trip_delay_s: mean(|t| t.time_loss),
            avg_trip_wait_s: mean(|t| t.waiting),
        }))
    }

    fn start(&mut self, seed: u64) -> Result<(), AtscError> {
        self.sumo = None;
        self.recorder = None;
        self.dir = None;
        let dir = EpisodeDir::new()?;
        let programs = dir.0.join("programs.xml");
        std::fs::write(&programs, &self.programs)
            .map_err(|e| AtscError::Tool(format!("cannot write {}: {e}", programs.display())))?;
        let opts = SumoOptions {
            binary: self.cfg.sumo.clone(),
            sumocfg: self.net.sumocfg(),
            seed,
            time_to_teleport: self.cfg.time_to_teleport_s,
            end_s: self.cfg.episode_s(),
            tripinfo: self.record.then(|| dir.0.join("tripinfo.xml")),
            // The detectors, then our programs (loaded last, so they run
            // from time 0 in phase 0, as the reset assumes).
            additional: vec![self.net.dir.join("exp.add.xml"), programs],
            log: dir.0.join("sumo.log"),
            connect_timeout: Duration::from_secs_f64(self.cfg.connect_timeout_s),
            read_timeout: Duration::from_secs_f64(self.cfg.read_timeout_s),
            port_attempts: self.cfg.port_attempts,
        };
        let mut sumo = Sumo::start(&opts)?;
        self.dir = Some(dir);
        let r = self.connect(&mut sumo);
        let r = r.map_err(|e| sumo.traci_error(e));
        self.sumo = Some(sumo);
        r
    }

    /// Learn the controlled lanes (first episode) and subscribe.
    fn connect(&mut self, sumo: &mut Sumo) -> Result<(), traci::TraciError> {
        if self.entries.is_empty() {
            let mut entries = Vec::with_capacity(N_AGENTS);
            let mut ids: Vec<String> = Vec::new();
            for tl in &self.tls {
                let lanes = sumo.client.controlled_lanes(tl)?;
                if lanes.len() != OBS_DIM {
                    return Err(traci::TraciError::Malformed(format!(
                        "{tl} controls {} links, expected {OBS_DIM}",
                        lanes.len()
                    )));
                }
                let mut e = [0; OBS_DIM];
                for (k, l) in lanes.into_iter().enumerate() {
                    e[k] = match ids.iter().position(|x| *x == l) {
                        Some(p) => p,
                        None => {
                            ids.push(l);
                            ids.len() - 1
                        }
                    };
                }
                entries.push(e);
            }
            self.entries = entries;
            self.det_ids = ids;
        }
        self.det_sub = Some(sumo.client.subscribe(
            cmd::SUBSCRIBE_LANEAREA,
            self.det_ids.clone(),
            vec![var::LAST_STEP_VEHICLE_NUMBER, var::LAST_STEP_HALTING_NUMBER],
        )?);
        self.tl_sub = Some(sumo.client.subscribe(
            cmd::SUBSCRIBE_TL,
            self.tls.clone(),
            vec![var::TL_CURRENT_PHASE, var::TL_STATE],
        )?);
        if self.record {
            // One subscription per lane (SUMO merges subscriptions of the
            // same object): all lanes, internal ones included, so the
            // waiting time covers every vehicle on the network.
            let all = sumo.client.id_list(cmd::GET_LANE)?;
            let det_lane = self
                .det_ids
                .iter()
                .map(|d| {
                    all.iter().position(|l| l == d).ok_or_else(|| {
                        traci::TraciError::Malformed(format!("lane {d} is not in SUMO's lane list"))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let all_lanes = sumo.client.subscribe(
                cmd::SUBSCRIBE_LANE,
                all,
                vec![
                    var::LAST_STEP_HALTING_NUMBER,
                    var::WAITING_TIME,
                    var::LAST_STEP_VEHICLE_NUMBER,
                ],
            )?;
            self.recorder = Some(Recorder {
                det_lane,
                all_lanes,
                seconds: 0,
                queue_sum: 0.0,
                wait_sum: 0.0,
            });
        }
        Ok(())
    }

    /// Simulate `secs` seconds after the queued jumps: one step command,
    /// or one per second when recording metrics (the first one carries the
    /// commands and gets their answers). Then check that every signal is in
    /// the phase it must be in and shows its state (subscribed), which
    /// confirms the jumps whose answers SUMO drops on a multi-second step.
    fn advance(&mut self, secs: u64) -> Result<(), EnvError> {
        if secs == 0 {
            return Ok(());
        }
        let Some(sumo) = self.sumo.as_mut() else {
            return Err(EnvError::EpisodeOver);
        };
        let per_second = self.recorder.is_some();
        let calls = if per_second { secs } else { 1 };
        for k in 1..=calls {
            let s = if per_second { k } else { secs };
            if let Err(e) = sumo.client.step_unconfirmed((self.sim_s + s) as f64) {
                return Err(sumo.traci_error(e).into());
            }
            if let Some(rec) = self.recorder.as_mut() {
                let all = sumo.client.subscription(rec.all_lanes);
                let mut q = 0.0;
                for e in &self.entries {
                    q += e.iter().map(|&d| all.get(rec.det_lane[d], 0)).sum::<f64>();
                }
                rec.queue_sum += q / (self.entries.len() * OBS_DIM) as f64;
                let (mut w, mut n) = (0.0, 0.0);
                for o in 0..all.ids.len() {
                    w += all.get(o, 1);
                    n += all.get(o, 2);
                }
                rec.wait_sum += if n > 0.0 { w / n } else { 0.0 };
                rec.seconds += 1;
            }
        }
        self.sim_s += secs;
        if let Some(tl) = self.tl_sub {
            let states = sumo.client.subscription(tl);
            for (i, &e) in self.expect.iter().enumerate() {
                let want = PHASES[self.prev[i]];
                if states.get(i, 0) != f64::from(e) || states.text(i, 1) != want {
                    return Err(AtscError::Tool(format!(
                        "SUMO did not apply the signal program of {}: it shows phase {} `{}`, macacc expects phase {e} `{want}` (at {} s)",
                        self.tls[i],
                        states.get(i, 0),
                        states.text(i, 1),
                        self.sim_s
                    ))
                    .into());
                }
            }
        }
        Ok(())
    }

    fn read_observation(&mut self, rewards: Option<&mut [f64]>) {
        let (Some(sumo), Some(sub)) = (self.sumo.as_ref(), self.det_sub) else {
            return;
        };
        let d = sumo.client.subscription(sub);
        let (norm, clip) = (self.cfg.norm_wave, self.cfg.clip_wave);
        for (i, e) in self.entries.iter().enumerate() {
            for (k, &det) in e.iter().enumerate() {
                self.obs[i * OBS_DIM + k] = (d.get(det, 0) / norm).clamp(0.0, clip);
            }
        }
        if let Some(r) = rewards {
            for (i, e) in self.entries.iter().enumerate() {
                // 0 - x, not -x: no negative zero for an empty queue.
                r[i] = 0.0 - e.iter().map(|&det| d.get(det, 1)).sum::<f64>();
            }
        }
    }
}

impl MultiAgentEnv for AtscEnv {
    fn n_agents(&self) -> usize {
        N_AGENTS
    }
    fn n_actions(&self, _i: usize) -> usize {
        N_ACTIONS
    }
    fn obs_dim(&self, _i: usize) -> usize {
        OBS_DIM
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        &self.neighbors[i]
    }
    fn distance(&self, i: usize, j: usize) -> usize {
        let n = network::N;
        (i / n).abs_diff(j / n) + (i % n).abs_diff(j % n)
    }
    fn episode_steps(&self) -> usize {
        self.cfg.episode_steps
    }
    fn t(&self) -> usize {
        self.t
    }
    /// Start a fresh SUMO seeded with `seed` (SUMO restarts every episode;
    /// seeds above 2147483647 are rejected).
    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        self.t = 0;
        self.sim_s = 0;
        self.prev.fill(0);
        self.expect.fill(0);
        self.obs.fill(0.0);
        self.start(seed)?;
        // The first observation: the detectors before any step.
        self.read_observation(None);
        Ok(())
    }
    /// The ATSC reward is the same in training and test.
    fn set_train_mode(&mut self, _train: bool) {}
    fn step(&mut self, actions: &[usize], rewards: &mut [f64]) -> Result<bool, EnvError> {
        check_actions(self, actions)?;
        if rewards.len() != N_AGENTS {
            return Err(EnvError::Simulator(
                format!(
                    "the rewards buffer has {} entries, expected {N_AGENTS}",
                    rewards.len()
                )
                .into(),
            ));
        }
        if self.t >= self.cfg.episode_steps || self.sumo.is_none() {
            return Err(EnvError::EpisodeOver);
        }
        if let Some(sumo) = self.sumo.as_mut() {
            for (i, &a) in actions.iter().enumerate() {
                let p = std::mem::replace(&mut self.prev[i], a);
                if a != p {
                    // The yellow part (if any), then phase a: SPEC 9's
                    // control, run by the signal's program.
                    let j = self.jump[p * N_ACTIONS + a];
                    sumo.client.set_phase(&self.tls[i], j);
                    self.expect[i] = if j == a as i32 { j } else { j + 1 };
                }
            }
        }
        self.advance(u64::from(self.cfg.control_interval_s))?;
        self.read_observation(Some(rewards));
        self.t += 1;
        Ok(self.t >= self.cfg.episode_steps)
    }
    fn observe(&self, i: usize, out: &mut [f64]) {
        out.copy_from_slice(&self.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
    }
}

/// One arrived vehicle of SUMO's trip information.
#[derive(Debug, Clone, PartialEq)]
pub struct Trip {
    pub duration: f64,
    pub time_loss: f64,
    pub waiting: f64,
}

/// Read the `<tripinfo .../>` elements of a `--tripinfo-output` file.
pub fn parse_tripinfo(text: &str) -> Result<Vec<Trip>, AtscError> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(p) = rest.find("<tripinfo ") {
        rest = &rest[p + 10..];
        let end = rest.find('>').ok_or_else(|| {
            AtscError::Tool("SUMO's trip information ends inside a <tripinfo> element".into())
        })?;
        let elem = &rest[..end];
        let attr = |name: &str| -> Result<f64, AtscError> {
            let key = format!(" {name}=\"");
            let s = format!(" {elem}");
            let v = s
                .find(&key)
                .and_then(|i| s[i + key.len()..].split('"').next().map(str::to_owned))
                .ok_or_else(|| AtscError::Tool(format!("a <tripinfo> lacks `{name}`")))?;
            v.parse::<f64>().map_err(|_| {
                AtscError::Tool(format!("<tripinfo> `{name}`=\"{v}\" is not a number"))
            })
        };
        out.push(Trip {
            duration: attr("duration")?,
            time_loss: attr("timeLoss")?,
            waiting: attr("waitingTime")?,
        });
        rest = &rest[end..];
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yellow_only_when_a_green_link_turns_red() {
        // Same phase: no yellow.
        assert_eq!(yellow_state(PHASES[0], PHASES[0]), PHASES[0]);
        // Phase 0 -> 1: N/S links 0,1,2 and 6,7,8 turn red (yellow); E/W
        // links 3,5,9,11 turn green (stay red during the yellow).
        assert_eq!(yellow_state(PHASES[0], PHASES[1]), "yyyrrryyyrrr");
        // 1 -> 3 (rrrGrGrrrGrG -> rrrGGGrrrrrr): links 9, 11 turn red,
        // link 4 turns green, link 3 and 5 stay green.
        assert_eq!(yellow_state(PHASES[1], PHASES[3]), "rrrGrGrrryry");
        // Every change between two different phases turns a link red.
        for (p, from) in PHASES.iter().enumerate() {
            for (a, to) in PHASES.iter().enumerate() {
                assert_eq!(yellow_state(from, to).contains('y'), p != a);
            }
        }
    }

    /// (duration, state) of every phase of signal `id`'s program.
    fn program_of(xml: &str, id: &str) -> Vec<(u64, String)> {
        let head = format!("<tlLogic id=\"{id}\" programID=\"macacc\"");
        let start = xml.find(&head).unwrap();
        let body = &xml[start..start + xml[start..].find("</tlLogic>").unwrap()];
        body.lines()
            .filter(|l| l.trim_start().starts_with("<phase "))
            .map(|l| {
                let attr = |k: &str| {
                    let i = l.find(&format!("{k}=\"")).unwrap() + k.len() + 2;
                    l[i..i + l[i..].find('"').unwrap()].to_string()
                };
                (attr("duration").parse().unwrap(), attr("state"))
            })
            .collect()
    }

    #[test]
    fn control_programs_put_each_change_behind_its_yellow() {
        let cfg = AtscConfig::default();
        let (xml, jump) = control_programs(&cfg);
        let hold = 3600 + 5;
        let prog = program_of(&xml, "nt1");
        // The 5 phases, then a yellow + green pair for each of the 20
        // changes (every change turns a link red).
        assert_eq!(prog.len(), 5 + 2 * 20);
        for (a, p) in PHASES.iter().enumerate() {
            assert_eq!(prog[a], (hold, p.to_string()));
            assert_eq!(jump[a * N_ACTIONS + a], a as i32);
        }
        // 0 -> 1 by hand: N/S links yellow for 2 s, then phase 1.
        let j = jump[1] as usize;
        assert_eq!(prog[j], (2, "yyyrrryyyrrr".to_string()));
        assert_eq!(prog[j + 1], (hold, PHASES[1].to_string()));
        let mut seen = std::collections::BTreeSet::new();
        for p in 0..N_ACTIONS {
            for a in (0..N_ACTIONS).filter(|&a| a != p) {
                let j = jump[p * N_ACTIONS + a] as usize;
                assert!(seen.insert(j), "two changes share phase {j}");
                assert_eq!(prog[j], (2, yellow_state(PHASES[p], PHASES[a])));
                assert_eq!(prog[j + 1], (hold, PHASES[a].to_string()));
            }
        }
        // Every signal runs the same program.
        assert_eq!(xml.matches("<tlLogic ").count(), N_AGENTS);
        assert_eq!(program_of(&xml, "nt25"), prog);
        // No yellow: the five phases, and a change jumps to its phase.
        let (xml, jump) = control_programs(&AtscConfig {
            yellow_s: 0,
            ..Default::default()
        });
        assert_eq!(program_of(&xml, "nt7").len(), 5);
        assert!((0..25).all(|k| jump[k] == (k % N_ACTIONS) as i32));
    }

    #[test]
    fn config_validation_names_the_key() {
        assert!(AtscConfig::default().validate().is_ok());
        let c = AtscConfig {
            yellow_s: 5,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("atsc.yellow_s") && e.contains("0..control_interval_s"),
            "{e}"
        );
        let c = AtscConfig {
            grid: 4,
            ..Default::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("atsc.grid"));
        let t: Result<AtscConfig, _> = toml::from_str("episode_step = 3");
        assert!(t.unwrap_err().to_string().contains("episode_step"));
        let t: AtscConfig = toml::from_str("episode_steps = 12").unwrap();
        assert_eq!(t.episode_steps, 12);
        assert_eq!(t.episode_s(), 60);
    }

    #[test]
    fn tripinfo_attributes() {
        let x = r#"<tripinfos>
    <tripinfo id="f0_0.0" depart="3.00" departLane="np12_nt24_0" arrival="120.00" duration="117.00" routeLength="1034.40" waitingTime="12.00" waitingCount="2" stopTime="0.00" timeLoss="24.57" rerouteNo="0" devices="tripinfo_f0_0.0" vType="type1" speedFactor="1.02" vaporized=""/>
    <tripinfo id="f0_1.0" depart="5.00" duration="100.00" waitingTime="0.00" timeLoss="3.50"/>
</tripinfos>"#;
        let t = parse_tripinfo(x).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(
            t[0],
            Trip {
                duration: 117.0,
                time_loss: 24.57,
                waiting: 12.0
            }
        );
        assert_eq!(t[1].time_loss, 3.5);
        assert!(parse_tripinfo("<tripinfo id=\"x\" duration=\"1\"/>").is_err());
    }
}
