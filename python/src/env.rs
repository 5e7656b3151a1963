//! The platoon behind `macacc.cacc_v0`: one `CaccCore` owns a
//! [`CaccEnv`] and every buffer a step needs, so a PettingZoo step is one
//! call into Rust that allocates only the Python objects the API returns
//! (the five dicts, one observation array per agent, the reward floats and
//! the info dicts).

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString, PyTuple};
use std::fmt::Write;

use macacc::algo::Algorithm;
use macacc::algo::inputs::{InputKind, input_dim, write_input};
use macacc::env::cacc::CaccConfig as EnvConfig;
use macacc::env::cacc::CaccEnv;
use macacc::env::{EnvError, MultiAgentEnv};

use crate::{guard, runtime_err, value_err};

/// The names `inputs=` accepts, besides the algorithm names.
const INPUT_NAMES: &str = "own, neighbours, fingerprints, or an algorithm name (macacc, ia2c, fprint, consensus, neurcomm, commnet, dial)";

/// `inputs=` -> the agent input of SPEC section 2.
fn parse_inputs(s: &str) -> Result<InputKind, String> {
    match s {
        "own" => Ok(InputKind::Own),
        "neighbours" | "neighbors" => Ok(InputKind::WithNeighbours),
        "fingerprints" => Ok(InputKind::WithFingerprints),
        _ => s
            .parse::<Algorithm>()
            .map(macacc::algo::input_kind)
            .map_err(|_| format!("unknown inputs `{s}`: allowed {INPUT_NAMES}")),
    }
}

/// `init_factor` check, worded as the CLI's `--init-factor`.
fn check_factor(f: f64) -> PyResult<f64> {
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
    kind: InputKind,
    /// Interned agent names, "vehicle_1".."vehicle_N".
    names: Vec<Py<PyString>>,
    /// Each agent's input length.
    dims: Vec<usize>,
    /// Each agent's fingerprint (previous action probabilities) for
    /// `InputKind::WithFingerprints`; uniform at every reset.
    fingerprints: Vec<Vec<f64>>,
    actions: Vec<usize>,
    rewards: Vec<f64>,
    /// Scratch for one agent's input row.
    row: Vec<f64>,
    /// A fixed initial-condition factor for every reset (None: seeded draw).
    fixed_factor: Option<f64>,
    /// Seed of the next `reset(seed=None)`.
    next_seed: u64,
    /// The PettingZoo episode is over (collision or time limit), or not started.
    over: bool,
}

impl CaccCore {
    fn reset_fingerprints(&mut self) {
        for f in &mut self.fingerprints {
            let u = 1.0 / f.len() as f64;
            f.fill(u);
        }
    }

    /// One dict `name -> new float64 array` of every agent's input.
    fn observations<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let obs = PyDict::new(py);
        for (i, name) in self.names.iter().enumerate() {
            let row = &mut self.row[..self.dims[i]];
            write_input(&self.env, i, self.kind, &self.fingerprints, row);
            obs.set_item(name.bind(py), PyArray1::from_slice(py, row))?;
        }
        Ok(obs)
    }

    /// Read the joint action from `actions` (one int per agent name).
    fn read_actions(&mut self, actions: &Bound<'_, PyDict>) -> PyResult<()> {
        let py = actions.py();
        let n = self.names.len();
        if actions.len() != n {
            return Err(value_err(EnvError::ActionCount {
                expected: n,
                got: actions.len(),
            }));
        }
        for (i, name) in self.names.iter().enumerate() {
            let name = name.bind(py);
            let Some(a) = actions.get_item(name)? else {
                return Err(value_err(format!(
                    "no action for agent `{name}`: give one action per agent of env.agents"
                )));
            };
            let a: i64 = a.extract().map_err(|_| {
                value_err(format!(
                    "the action of agent `{name}` is {a}: allowed integers 0..={}",
                    self.env.n_actions(i) - 1
                ))
            })?;
            self.actions[i] = usize::try_from(a).map_err(|_| {
                value_err(format!(
                    "action {a} of agent {i} (`{name}`) is out of range: allowed 0..={}",
                    self.env.n_actions(i) - 1
                ))
            })?;
        }
        Ok(())
    }
}

#[pymethods]
impl CaccCore {
    /// `config_json`: an object of `EnvConfig` keys (missing keys take
    /// SPEC's defaults); `inputs`: the agent input (see `INPUT_NAMES`).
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
            let n = env.n_agents();
            let dims: Vec<usize> = (0..n).map(|i| input_dim(&env, i, kind)).collect();
            Ok(CaccCore {
                names: (1..=n)
                    .map(|i| PyString::intern(py, &format!("vehicle_{i}")).unbind())
                    .collect(),
                row: vec![0.0; dims.iter().copied().max().unwrap_or(0)],
                fingerprints: (0..n).map(|i| vec![0.0; env.n_actions(i)]).collect(),
                dims,
                actions: vec![0; n],
                rewards: vec![0.0; n],
                env,
                kind,
                fixed_factor,
                next_seed: 0,
                over: true,
            })
        })
    }

    /// The agent names, in platoon order (vehicle_1 leads).
    #[getter]
    fn agent_names<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        PyList::new(py, self.names.iter().map(|n| n.bind(py)))
    }

    /// Each agent's input length.
    #[getter]
    fn input_dims(&self) -> Vec<usize> {
        self.dims.clone()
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
            self.reset_fingerprints();
            self.over = false;
            let obs = self.observations(py)?;
            let infos = PyDict::new(py);
            let factor = self.env.init_factor();
            for name in &self.names {
                let info = PyDict::new(py);
                info.set_item(pyo3::intern!(py, "init_factor"), factor)?;
                infos.set_item(name.bind(py), info)?;
            }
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
            self.read_actions(actions)?;
            self.env
                .step(&self.actions, &mut self.rewards)
                .map_err(|e| match e {
                    EnvError::ActionRange { agent, .. } => value_err(format!(
                        "{e} (agent {agent} is `{}`)",
                        self.names[agent].bind(py)
                    )),
                    EnvError::ActionCount { .. } => value_err(e),
                    _ => runtime_err(e),
                })?;
            let collided = self.env.collided();
            let truncated = !collided && self.env.t() >= self.env.episode_steps();
            self.over = collided || truncated;
            let obs = self.observations(py)?;
            let rewards = PyDict::new(py);
            let terms = PyDict::new(py);
            let truncs = PyDict::new(py);
            let infos = PyDict::new(py);
            let key = pyo3::intern!(py, "collided");
            for (name, &r) in self.names.iter().zip(&self.rewards) {
                let name = name.bind(py);
                rewards.set_item(name, r)?;
                terms.set_item(name, collided)?;
                truncs.set_item(name, truncated)?;
                let info = PyDict::new(py);
                info.set_item(key, collided)?;
                infos.set_item(name, info)?;
            }
            PyTuple::new(
                py,
                [
                    obs.into_any(),
                    rewards.into_any(),
                    terms.into_any(),
                    truncs.into_any(),
                    infos.into_any(),
                ],
            )
        })
    }

    /// The fingerprints the next observation carries (inputs
    /// "fingerprints"/"fprint"): `probs[name]` is that agent's action
    /// probabilities at this step; agents left out keep theirs.
    fn set_fingerprints(&mut self, probs: &Bound<'_, PyDict>) -> PyResult<()> {
        guard(|| {
            for (k, v) in probs.iter() {
                let name: String = k.extract()?;
                let n = self.names.len();
                let Some(i) = name
                    .strip_prefix("vehicle_")
                    .and_then(|k| k.parse::<usize>().ok())
                    .filter(|k| (1..=n).contains(k))
                    .map(|k| k - 1)
                else {
                    return Err(value_err(format!(
                        "unknown agent `{name}`: allowed vehicle_1..vehicle_{n}"
                    )));
                };
                let p: PyReadonlyArray1<f64> = v.extract().map_err(|_| {
                    value_err(format!(
                        "the fingerprint of `{name}` must be a 1-d float64 array"
                    ))
                })?;
                let p = p.as_slice().map_err(value_err)?;
                let f = &mut self.fingerprints[i];
                if p.len() != f.len() {
                    return Err(value_err(format!(
                        "the fingerprint of `{name}` has {} values: expected {} (one per action)",
                        p.len(),
                        f.len()
                    )));
                }
                f.copy_from_slice(p);
            }
            Ok(())
        })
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
