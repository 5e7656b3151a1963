//! [`AtscEnv`], the [`MultiAgentEnv`] on a real SUMO: one step is one
//! TraCI round trip (see the module documentation of `env::atsc`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::AtscError;
use super::config::AtscConfig;
use super::gui::{self, GuiOptions};
use super::metrics::{EpisodeMetrics, Recorder, parse_tripinfo};
use super::network::{self, BuiltNetwork, NetworkSettings};
use super::process::{Sumo, SumoOptions};
use super::programs::{N_ACTIONS, N_AGENTS, OBS_DIM, PHASES, control_programs};
use super::traci::{Domain, SubId, TraciError, Var};
use crate::env::{EnvError, MultiAgentEnv, check_actions};

/// A temporary directory removed on drop (SUMO's log, trip information),
/// and on a terminating signal of a command that installed
/// [`crate::procs::install_cleanup_on_signal`].
struct EpisodeDir(PathBuf, #[allow(dead_code)] crate::procs::TempRegistration);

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
        let reg = crate::procs::TempRegistration::new(p.clone());
        Ok(Self(p, reg))
    }
}

impl Drop for EpisodeDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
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
    /// Run episodes in sumo-gui instead of sumo.
    gui: Option<GuiOptions>,
    prev: Vec<usize>,
    obs: Vec<f64>,
    t: usize,
    sim_s: u64,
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
            gui: None,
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

    /// Run the next episodes in sumo-gui (`Some`) or in sumo (`None`, the
    /// default). Checks that a display is named in `DISPLAY` and that
    /// the GUI binary exists.
    pub fn set_gui(&mut self, gui: Option<GuiOptions>) -> Result<(), AtscError> {
        if let Some(g) = &gui {
            g.check(std::env::var_os("DISPLAY").as_deref())?;
        }
        self.gui = gui;
        Ok(())
    }

    /// Ask sumo-gui to save its view to `path` (PNG by the extension) once
    /// it has drawn the next simulation step; the file appears during the
    /// next [`MultiAgentEnv::step`] or at the latest when the GUI closes
    /// (see [`gui::wait_for_png`]).
    pub fn screenshot(&mut self, path: &Path) -> Result<(), EnvError> {
        if self.gui.is_none() {
            return Err(AtscError::Tool("a screenshot needs the GUI (sumo-gui)".into()).into());
        }
        let Some(sumo) = self.sumo.as_mut() else {
            return Err(EnvError::EpisodeOver);
        };
        let file = path.to_str().ok_or_else(|| {
            AtscError::Tool(format!(
                "the screenshot path {} is not UTF-8, which TraCI's strings need",
                path.display()
            ))
        })?;
        sumo.client
            .screenshot(gui::VIEW, file)
            .map_err(|e| sumo.traci_error(e).into())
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
        Ok(Some(rec.finish(&parse_tripinfo(&text)?)))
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
            binary: match &self.gui {
                Some(g) => g.binary.clone(),
                None => self.cfg.sumo.clone(),
            },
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
        let extra = self.gui.as_ref().map(GuiOptions::args).unwrap_or_default();
        let mut sumo = Sumo::start_with(&opts, &extra)?;
        self.dir = Some(dir);
        let r = self.connect(&mut sumo);
        let r = r.map_err(|e| sumo.traci_error(e));
        self.sumo = Some(sumo);
        r
    }

    /// Learn the controlled lanes (first episode) and subscribe.
    fn connect(&mut self, sumo: &mut Sumo) -> Result<(), TraciError> {
        if self.entries.is_empty() {
            let mut entries = Vec::with_capacity(N_AGENTS);
            let mut ids: Vec<String> = Vec::new();
            for tl in &self.tls {
                let lanes = sumo.client.controlled_lanes(tl)?;
                if lanes.len() != OBS_DIM {
                    return Err(TraciError::Malformed(format!(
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
            Domain::LaneArea,
            self.det_ids.clone(),
            vec![Var::VehicleNumber, Var::HaltingNumber],
        )?);
        self.tl_sub = Some(sumo.client.subscribe(
            Domain::TrafficLight,
            self.tls.clone(),
            vec![Var::TlCurrentPhase, Var::TlState],
        )?);
        if self.record {
            // One subscription per lane (SUMO merges subscriptions of the
            // same object): all lanes, internal ones included, so the
            // waiting time covers every vehicle on the network.
            let all = sumo.client.id_list(Domain::Lane)?;
            let det_lane = self
                .det_ids
                .iter()
                .map(|d| {
                    all.iter().position(|l| l == d).ok_or_else(|| {
                        TraciError::Malformed(format!("lane {d} is not in SUMO's lane list"))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let all_lanes = sumo.client.subscribe(
                Domain::Lane,
                all,
                vec![Var::HaltingNumber, Var::WaitingTime, Var::VehicleNumber],
            )?;
            self.recorder = Some(Recorder::new(det_lane, all_lanes));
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
                rec.sample(sumo.client.subscription(rec.all_lanes), &self.entries);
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
                    // The yellow part (if any), then phase a: docs/model.md section 9's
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
