//! The traffic grid behind `macacc.atsc_v0`: one `AtscCore` owns an
//! [`AtscEnv`] (and so its SUMO process) and the buffers a step needs. A
//! PettingZoo step is one call into Rust, which releases the GIL while
//! SUMO simulates the 5 s; SUMO runs from `reset` to the episode's last
//! step (or `close`), and is killed and reaped when the object goes away.

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::fmt::Write;
use std::path::PathBuf;

use macacc::env::atsc::{
    AtscConfig, AtscEnv, EpisodeMetrics, N_ACTIONS, OBS_DIM, PHASES, default_cache_dir,
};
use macacc::env::{EnvError, MultiAgentEnv};

use crate::agents::{Agents, parse_inputs};
use crate::{guard, runtime_err, value_err};

/// SUMO's largest seed (`--seed` is a C int).
const MAX_SEED: u64 = i32::MAX as u64;

/// The traffic grid with its Python-facing buffers.
#[pyclass(module = "macacc._core")]
pub struct AtscCore {
    env: AtscEnv,
    /// Names ("nt1".."nt25"), inputs and step buffers.
    agents: Agents,
    /// Seed of the next `reset(seed=None)`.
    next_seed: u64,
    /// The episode's seed.
    seed: u64,
    /// The PettingZoo episode is over (time limit), or not started.
    over: bool,
    /// The traffic metrics of the last finished episode (when recorded).
    metrics: Option<EpisodeMetrics>,
}

impl AtscCore {
    /// End the running episode's SUMO, keeping its metrics.
    fn finish(&mut self) -> PyResult<()> {
        self.over = true;
        if let Some(m) = self.env.finish_episode().map_err(runtime_err)? {
            self.metrics = Some(m);
        }
        Ok(())
    }
}

/// One agent's info at reset and at every step: the episode's seed and
/// the steps taken.
fn atsc_info(d: &Bound<'_, PyDict>, seed: u64, t: usize) -> PyResult<()> {
    let py = d.py();
    d.set_item(pyo3::intern!(py, "seed"), seed)?;
    d.set_item(pyo3::intern!(py, "t"), t)
}

#[pymethods]
impl AtscCore {
    /// `config_json`: an object of `[atsc]` keys (missing keys take docs/model.md
    /// section 9's values); `inputs`: the agent input (see
    /// [`parse_inputs`]); `record_metrics`: record the traffic metrics
    /// (queue, waiting time, trips) of every episode; `cache_dir`: where
    /// the built network is cached (default: the user's cache).
    #[new]
    #[pyo3(signature = (config_json, inputs="own", record_metrics=false, cache_dir=None))]
    fn new(
        py: Python<'_>,
        config_json: &str,
        inputs: &str,
        record_metrics: bool,
        cache_dir: Option<PathBuf>,
    ) -> PyResult<Self> {
        guard(|| {
            let cfg: AtscConfig = serde_json::from_str(config_json)
                .map_err(|e| value_err(format!("invalid environment configuration: {e}")))?;
            cfg.validate().map_err(value_err)?;
            let kind = parse_inputs(inputs).map_err(value_err)?;
            let cache = cache_dir.unwrap_or_else(default_cache_dir);
            // Building the network (the first time) runs netconvert.
            let mut env = py
                .detach(|| AtscEnv::new(&cfg, &cache))
                .map_err(runtime_err)?;
            env.set_record_metrics(record_metrics);
            let agents = Agents::new(py, &env, kind, |i| format!("nt{}", i + 1));
            Ok(AtscCore {
                env,
                agents,
                next_seed: 0,
                seed: 0,
                over: true,
                metrics: None,
            })
        })
    }

    /// The agent names: intersection nt1..nt25, row by row.
    #[getter]
    fn agent_names<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        self.agents.name_list(py)
    }

    /// Each agent's input length.
    #[getter]
    fn input_dims(&self) -> Vec<usize> {
        self.agents.dims().to_vec()
    }

    /// Discrete actions (phases) per agent.
    #[getter]
    fn n_actions(&self) -> usize {
        N_ACTIONS
    }

    /// Each agent's neighbours as indices into the agent names.
    #[getter]
    fn neighbours(&self) -> Vec<Vec<usize>> {
        (0..self.env.n_agents())
            .map(|i| self.env.neighbors(i).to_vec())
            .collect()
    }

    /// Steps taken in the current episode.
    #[getter]
    fn t(&self) -> usize {
        self.env.t()
    }

    /// Maximum episode length in steps.
    #[getter]
    fn episode_steps(&self) -> usize {
        self.env.episode_steps()
    }

    /// Whether the episode is over (or was never started).
    #[getter]
    fn over(&self) -> bool {
        self.over
    }

    /// The running SUMO's process id (None between episodes).
    #[getter]
    fn sumo_pid(&self) -> Option<u32> {
        self.env.sumo_pid()
    }

    /// The SUMO version (after a reset).
    #[getter]
    fn sumo_version(&self) -> Option<String> {
        self.env.sumo_version().map(str::to_string)
    }

    /// The directory of the built network (`exp.sumocfg` and its files).
    #[getter]
    fn network_dir(&self) -> PathBuf {
        self.env.network().dir.clone()
    }

    /// Each intersection's phase chosen at the last step (0 before one).
    #[getter]
    fn last_actions(&self) -> Vec<usize> {
        self.agents.actions.clone()
    }

    /// Each intersection's halting vehicles after the last step (minus
    /// its reward).
    #[getter]
    fn last_halting(&self) -> Vec<f64> {
        self.agents.rewards.iter().map(|r| -r).collect()
    }

    /// The resolved environment configuration as JSON.
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(self.env.config()).map_err(runtime_err)
    }

    /// The traffic metrics of the last finished episode as JSON (None
    /// when not recorded or no episode finished).
    fn metrics_json(&self) -> PyResult<Option<String>> {
        self.metrics
            .as_ref()
            .map(|m| serde_json::to_string(m).map_err(runtime_err))
            .transpose()
    }

    /// Start an episode on a fresh SUMO seeded with `seed` (or, with no
    /// seed, the seed after the previous reset's); a running episode's
    /// SUMO is closed first. Returns (obs, infos).
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        guard(|| {
            let seed = match seed {
                None => self.next_seed,
                Some(s) => s
                    .extract::<u64>()
                    .ok()
                    .filter(|&s| s <= MAX_SEED)
                    .ok_or_else(|| {
                        value_err(format!(
                            "seed {s} is out of range: SUMO takes seeds in 0..={MAX_SEED}"
                        ))
                    })?,
            };
            if !self.over {
                self.finish()?;
            }
            self.metrics = None;
            let env = &mut self.env;
            py.detach(|| env.reset(seed)).map_err(runtime_err)?;
            self.seed = seed;
            self.next_seed = (seed + 1) % (MAX_SEED + 1);
            self.agents.reset_fingerprints();
            self.over = false;
            let obs = self.agents.observations(py, &self.env)?;
            // The keys of every step's infos too (trainers build their
            // info specs from reset's).
            let infos = self.agents.infos(py, |d| atsc_info(d, seed, 0))?;
            PyTuple::new(py, [obs, infos])
        })
    }

    /// One joint step (5 s of traffic). Returns (obs, rewards,
    /// terminations, truncations, infos): the reward is minus the halting
    /// vehicles on the intersection's incoming lanes; nothing terminates,
    /// the episode's end (720 steps = 3600 s) truncates every agent, and
    /// SUMO is then closed.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyDict>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        guard(|| {
            if self.over {
                return Err(runtime_err(EnvError::EpisodeOver));
            }
            self.agents.read_actions(&self.env, actions)?;
            let (env, a) = (&mut self.env, &mut self.agents);
            let stepped = py.detach(|| env.step(&a.actions, &mut a.rewards));
            let done = match stepped {
                Ok(done) => done,
                Err(e) => {
                    let bad_action = matches!(
                        e,
                        EnvError::ActionRange { .. } | EnvError::ActionCount { .. }
                    );
                    let err = self.agents.step_error(py, e);
                    if !bad_action {
                        // SUMO failed: the episode cannot go on.
                        self.over = true;
                        let _ = self.env.finish_episode();
                    }
                    return Err(err);
                }
            };
            if done {
                let env = &mut self.env;
                let finished = py.detach(|| env.finish_episode());
                self.over = true;
                self.metrics = finished.map_err(runtime_err)?;
            }
            let obs = self.agents.observations(py, &self.env)?;
            let (seed, t) = (self.seed, self.env.t());
            self.agents
                .step_tuple(obs, false, done, |d| atsc_info(d, seed, t))
        })
    }

    /// The fingerprints the next observation carries (inputs
    /// "fingerprints"/"fprint"): `probs[name]` is that agent's action
    /// probabilities (5 values) at this step; agents left out keep theirs.
    fn set_fingerprints(&mut self, probs: &Bound<'_, PyDict>) -> PyResult<()> {
        guard(|| self.agents.set_fingerprints(probs))
    }

    /// The global state: every intersection's 12 waves, nt1 first.
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let n = self.env.n_agents();
        let s = PyArray1::zeros(py, n * OBS_DIM, false);
        // A fresh array nobody else holds: writing through it is sound.
        if let Ok(out) = unsafe { s.as_slice_mut() } {
            for (i, o) in out.chunks_exact_mut(OBS_DIM).enumerate() {
                self.env.observe(i, o);
            }
        }
        s
    }

    /// A text picture of the grid: each intersection's phase and the
    /// halting vehicles of the last step.
    fn render(&self) -> String {
        let e = &self.env;
        let cfg = e.config();
        let mut s = String::new();
        let _ = writeln!(
            s,
            "atsc seed={} t={}/{} simulated {} s{}",
            self.seed,
            e.t(),
            e.episode_steps(),
            e.t() as u64 * u64::from(cfg.control_interval_s),
            if self.over { " (over)" } else { "" }
        );
        let side = cfg.grid;
        for r in 0..side {
            for c in 0..side {
                let i = r * side + c;
                let a = self.agents.actions[i];
                let _ = write!(
                    s,
                    "nt{:<3} p{} {} q{:<4}",
                    i + 1,
                    a,
                    PHASES[a],
                    -self.agents.rewards[i]
                );
                s.push_str(if c + 1 < side { " | " } else { "\n" });
            }
        }
        s
    }

    /// End the episode and stop SUMO (also done at the episode's end and
    /// when the object is collected).
    fn close(&mut self) -> PyResult<()> {
        guard(|| {
            if !self.over {
                self.finish()?;
            }
            Ok(())
        })
    }
}
