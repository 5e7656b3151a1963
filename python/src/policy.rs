//! `macacc.load_policy`: a trained run's greedy joint policy acting on
//! PettingZoo observation dicts.
//!
//! The team reads observations from an environment; here that environment
//! is an [`ObsMirror`], which holds the observations the caller passes (each
//! agent's own observation: the first 5 values of its input on the platoon,
//! the first 12 on the traffic grid, whatever `inputs=` the env uses) and
//! the environment's graph. Since the team sees exactly the numbers
//! `simulate --policy` shows it, the actions are the same.

use numpy::PyReadonlyArray1;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use macacc::env::{EnvError, MultiAgentEnv};

use crate::api::Greedy;
use crate::{guard, runtime_err, value_err};

/// An environment that only holds observations: what a greedy team reads.
pub struct ObsMirror {
    n_actions: Vec<usize>,
    obs_dims: Vec<usize>,
    /// Offset of agent i's observation in `obs`.
    offsets: Vec<usize>,
    neighbors: Vec<Vec<usize>>,
    episode_steps: usize,
    obs: Vec<f64>,
}

impl ObsMirror {
    /// A mirror of `env`'s agents and graph (observations zero).
    pub fn of<E: MultiAgentEnv + ?Sized>(env: &E) -> Self {
        let n = env.n_agents();
        let obs_dims: Vec<usize> = (0..n).map(|i| env.obs_dim(i)).collect();
        let offsets = obs_dims
            .iter()
            .scan(0, |at, &d| {
                let o = *at;
                *at += d;
                Some(o)
            })
            .collect();
        ObsMirror {
            n_actions: (0..n).map(|i| env.n_actions(i)).collect(),
            obs: vec![0.0; obs_dims.iter().sum()],
            obs_dims,
            offsets,
            neighbors: (0..n).map(|i| env.neighbors(i).to_vec()).collect(),
            episode_steps: env.episode_steps(),
        }
    }

    /// Agent `i`'s observation slot.
    pub fn obs_mut(&mut self, i: usize) -> &mut [f64] {
        let at = self.offsets[i];
        &mut self.obs[at..at + self.obs_dims[i]]
    }
}

impl MultiAgentEnv for ObsMirror {
    fn n_agents(&self) -> usize {
        self.obs_dims.len()
    }
    fn n_actions(&self, i: usize) -> usize {
        self.n_actions[i]
    }
    fn obs_dim(&self, i: usize) -> usize {
        self.obs_dims[i]
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        &self.neighbors[i]
    }
    /// Graph distances shape training rewards only; a greedy team never
    /// asks (this is the chain's, not the environment's).
    fn distance(&self, i: usize, j: usize) -> usize {
        i.abs_diff(j)
    }
    fn episode_steps(&self) -> usize {
        self.episode_steps
    }
    fn t(&self) -> usize {
        0
    }
    fn reset(&mut self, _: u64) -> Result<(), EnvError> {
        Ok(())
    }
    fn set_train_mode(&mut self, _: bool) {}
    /// A mirror is never stepped: the caller's environment is.
    fn step(&mut self, _: &[usize], _: &mut [f64]) -> Result<bool, EnvError> {
        Err(EnvError::EpisodeOver)
    }
    fn observe(&self, i: usize, out: &mut [f64]) {
        let at = self.offsets[i];
        out.copy_from_slice(&self.obs[at..at + self.obs_dims[i]]);
    }
}

/// The Python-facing policy.
#[pyclass(module = "macacc._core")]
pub struct PolicyCore {
    greedy: Greedy,
    names: Vec<Py<PyString>>,
    actions: Vec<usize>,
}

#[pymethods]
impl PolicyCore {
    /// Load the greedy policy of the run in `run_dir`.
    #[new]
    fn new(py: Python<'_>, run_dir: std::path::PathBuf) -> PyResult<Self> {
        guard(|| {
            let greedy = Greedy::load(py, &run_dir)?;
            let n = greedy.mirror.n_agents();
            let name = greedy.agent_name;
            Ok(PolicyCore {
                greedy,
                names: (0..n)
                    .map(|i| PyString::intern(py, &name(i)).unbind())
                    .collect(),
                actions: vec![0; n],
            })
        })
    }

    /// The run's resolved configuration as JSON.
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.greedy.config).map_err(runtime_err)
    }

    /// Episode start: clear recurrent states and fingerprints.
    fn reset(&mut self) {
        self.greedy.reset();
    }

    /// The greedy joint action for `obs` (agent name -> its input array,
    /// whose first 5 values are its own observation). Advances the
    /// policies' recurrent state by one step.
    fn act<'py>(&mut self, obs: &Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
        let py = obs.py();
        guard(|| {
            let n = self.names.len();
            if obs.len() != n {
                return Err(value_err(format!(
                    "expected the observations of {n} agents (the run's environment), got {}",
                    obs.len()
                )));
            }
            for (i, name) in self.names.iter().enumerate() {
                let name = name.bind(py);
                let Some(o) = obs.get_item(name)? else {
                    return Err(value_err(format!("no observation for agent `{name}`")));
                };
                let slot = self.greedy.mirror.obs_mut(i);
                let d = slot.len();
                let bad = || {
                    value_err(format!(
                        "the observation of `{name}` must be a 1-d float64 array of at least {d} values"
                    ))
                };
                let arr: PyReadonlyArray1<f64> = o.extract().map_err(|_| bad())?;
                let a = arr.as_slice().map_err(|_| bad())?;
                if a.len() < d {
                    return Err(bad());
                }
                slot.copy_from_slice(&a[..d]);
            }
            self.greedy.choose(&mut self.actions);
            let out = PyDict::new(py);
            for (name, &a) in self.names.iter().zip(&self.actions) {
                out.set_item(name.bind(py), a)?;
            }
            Ok(out)
        })
    }
}
