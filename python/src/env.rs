//! The platoon behind `macacc.cacc_v0`: one `CaccCore` owns a
//! [`CaccEnv`] and every buffer a step needs, so a PettingZoo step is one
//! call into Rust that allocates only the Python objects the API returns
//! (the five dicts, one observation array per agent, the reward floats and
//! the info dicts).

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::fmt::Write;

use macacc::env::cacc::CaccConfig as EnvConfig;
use macacc::env::cacc::{CaccEnv, CaccState};
use macacc::env::{EnvError, MultiAgentEnv};

use crate::agents::{Agents, parse_inputs};
use crate::{guard, runtime_err, value_err};

/// `init_factor` check, worded as the CLI's `--init-factor`.
pub(crate) fn check_factor(f: f64) -> PyResult<f64> {
    if f.is_finite() && f > 0.0 {
        Ok(f)
    } else {
        Err(value_err(format!(
            "init_factor {f} is out of range: allowed a finite number > 0"
        )))
    }
}

/// The platoon with its Python-facing buffers.
#[pyclass(module = "macacc._core")]
pub struct CaccCore {
    env: CaccEnv,
    /// Names ("vehicle_1".."vehicle_N"), inputs and step buffers.
    agents: Agents,
    /// A fixed initial-condition factor for every reset (None: seeded draw).
    fixed_factor: Option<f64>,
    /// Seed of the next `reset(seed=None)`.
    next_seed: u64,
    /// The PettingZoo episode is over (collision or time limit), or not started.
    over: bool,
}

impl CaccCore {
    /// One agent's info, the same keys at reset and at every step:
    /// the episode's initial-condition factor and whether it collided.
    fn info(&self, d: &Bound<'_, PyDict>) -> PyResult<()> {
        let py = d.py();
        d.set_item(pyo3::intern!(py, "init_factor"), self.env.init_factor())?;
        d.set_item(pyo3::intern!(py, "collided"), self.env.collided())
    }
}

/// `state[key]`, with an error naming the key.
fn state_item<'py, T: FromPyObjectOwned<'py>>(
    state: &Bound<'py, PyDict>,
    key: &str,
) -> PyResult<T> {
    match state.get_item(key)? {
        None => Err(value_err(format!("invalid state: no `{key}`"))),
        Some(v) => v
            .extract()
            .map_err(|_| value_err(format!("invalid state: `{key}` = {v} has the wrong type"))),
    }
}

#[pymethods]
impl CaccCore {
    /// `config_json`: an object of `EnvConfig` keys (missing keys take
    /// docs/model.md's defaults); `inputs`: the agent input (see [`parse_inputs`]).
    #[new]
    #[pyo3(signature = (config_json, inputs="own", train_reward=false, init_factor=None))]
    fn new(
        py: Python<'_>,
        config_json: &str,
        inputs: &str,
        train_reward: bool,
        init_factor: Option<f64>,
    ) -> PyResult<Self> {
        guard(|| {
            let cfg: EnvConfig = serde_json::from_str(config_json)
                .map_err(|e| value_err(format!("invalid environment configuration: {e}")))?;
            cfg.validate().map_err(value_err)?;
            let kind = parse_inputs(inputs).map_err(value_err)?;
            let fixed_factor = init_factor.map(check_factor).transpose()?;
            let mut env = CaccEnv::new(&cfg);
            env.set_train_mode(train_reward);
            let agents = Agents::new(py, &env, kind, |i| format!("vehicle_{}", i + 1));
            Ok(CaccCore {
                env,
                agents,
                fixed_factor,
                next_seed: 0,
                over: true,
            })
        })
    }

    /// The agent names, in platoon order (vehicle_1 leads).
    #[getter]
    fn agent_names<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        self.agents.name_list(py)
    }

    /// Each agent's input length.
    #[getter]
    fn input_dims(&self) -> Vec<usize> {
        self.agents.dims().to_vec()
    }

    /// Discrete actions per agent.
    #[getter]
    fn n_actions(&self) -> usize {
        self.env.n_actions(0)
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

    /// The current episode's initial-condition factor.
    #[getter]
    fn init_factor(&self) -> f64 {
        self.env.init_factor()
    }

    /// Whether the episode ended in a collision.
    #[getter]
    fn collided(&self) -> bool {
        self.env.collided()
    }

    /// Whether the episode is over (or was never started).
    #[getter]
    fn over(&self) -> bool {
        self.over
    }

    /// The resolved environment configuration as JSON.
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(self.env.config()).map_err(runtime_err)
    }

    /// Start an episode: from `init_factor` if given (or fixed at
    /// construction), else from the factor drawn for `seed` (or, with no
    /// seed, for the seed after the previous reset's). Returns (obs, infos).
    #[pyo3(signature = (seed=None, init_factor=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<&Bound<'py, PyAny>>,
        init_factor: Option<f64>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        guard(|| {
            let seed = match seed {
                None => self.next_seed,
                Some(s) => s.extract::<u64>().map_err(|_| {
                    value_err(format!(
                        "seed {s} is out of range: allowed integers 0..2^64"
                    ))
                })?,
            };
            self.next_seed = seed.wrapping_add(1);
            match init_factor
                .map(check_factor)
                .transpose()?
                .or(self.fixed_factor)
            {
                Some(f) => self.env.reset_with_factor(f),
                None => self.env.reset(seed).map_err(runtime_err)?,
            }
            self.agents.reset_fingerprints();
            self.over = false;
            let obs = self.agents.observations(py, &self.env)?;
            let infos = self.agents.infos(py, |d| self.info(d))?;
            PyTuple::new(py, [obs, infos])
        })
    }

    /// One joint step. Returns (obs, rewards, terminations, truncations,
    /// infos); a collision terminates every agent (info "collided" True),
    /// the time limit truncates them.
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
            let a = &mut self.agents;
            self.env
                .step(&a.actions, &mut a.rewards)
                .map_err(|e| a.step_error(py, e))?;
            let collided = self.env.collided();
            let truncated = !collided && self.env.t() >= self.env.episode_steps();
            self.over = collided || truncated;
            let obs = self.agents.observations(py, &self.env)?;
            self.agents
                .step_tuple(obs, collided, truncated, |d| self.info(d))
        })
    }

    /// Everything a copy needs to continue this env bit for bit: the
    /// platoon's state, the next reset's seed, whether the episode is over
    /// and the fingerprints. Plain Python values (floats are exact).
    fn snapshot<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.env.snapshot();
        let d = PyDict::new(py);
        d.set_item("h", s.h)?;
        d.set_item("v", s.v)?;
        d.set_item("u", s.u)?;
        d.set_item("t", s.t)?;
        d.set_item("collided", s.collided)?;
        d.set_item("done", s.done)?;
        d.set_item("init_factor", s.init_factor)?;
        d.set_item("next_seed", self.next_seed)?;
        d.set_item("over", self.over)?;
        d.set_item("fingerprints", self.agents.fingerprints().to_vec())?;
        Ok(d)
    }

    /// Continue from a [`CaccCore::snapshot`] of an env of the same
    /// settings; on an error nothing changes.
    fn restore(&mut self, state: &Bound<'_, PyDict>) -> PyResult<()> {
        guard(|| {
            let s = CaccState {
                h: state_item(state, "h")?,
                v: state_item(state, "v")?,
                u: state_item(state, "u")?,
                t: state_item(state, "t")?,
                collided: state_item(state, "collided")?,
                done: state_item(state, "done")?,
                init_factor: state_item(state, "init_factor")?,
            };
            let next_seed: u64 = state_item(state, "next_seed")?;
            let over: bool = state_item(state, "over")?;
            let fingerprints: Vec<Vec<f64>> = state_item(state, "fingerprints")?;
            let mut env = self.env.clone();
            env.restore(&s).map_err(value_err)?;
            self.agents.restore_fingerprints(fingerprints)?;
            self.env = env;
            self.next_seed = next_seed;
            self.over = over;
            Ok(())
        })
    }

    /// The fingerprints the next observation carries (inputs
    /// "fingerprints"/"fprint"): `probs[name]` is that agent's action
    /// probabilities at this step; agents left out keep theirs.
    fn set_fingerprints(&mut self, probs: &Bound<'_, PyDict>) -> PyResult<()> {
        guard(|| self.agents.set_fingerprints(probs))
    }

    /// The global state: headways h_1..h_N [m], speeds v_1..v_N [m/s] and
    /// the last accelerations u_1..u_N [m/s^2].
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let n = self.env.n_agents();
        let s = PyArray1::zeros(py, 3 * n, false);
        // A fresh array nobody else holds: writing through it is sound.
        if let Ok(out) = unsafe { s.as_slice_mut() } {
            out[..n].copy_from_slice(self.env.headways());
            out[n..2 * n].copy_from_slice(self.env.speeds());
            out[2 * n..].copy_from_slice(self.env.accelerations());
        }
        s
    }

    /// A text picture of the platoon at the current step.
    fn render(&self) -> String {
        let e = &self.env;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} t={}/{} init_factor={} collided={}",
            e.config().scenario,
            e.t(),
            e.episode_steps(),
            e.init_factor(),
            e.collided()
        );
        let _ = writeln!(s, "vehicle     headway[m]  speed[m/s]  accel[m/s^2]");
        for i in 0..e.n_agents() {
            let _ = writeln!(
                s,
                "vehicle_{:<3} {:>10.3} {:>11.3} {:>13.3}",
                i + 1,
                e.headways()[i],
                e.speeds()[i],
                e.accelerations()[i]
            );
        }
        s
    }
}
