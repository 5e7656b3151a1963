//! What every PettingZoo env of the package does the same way: agent
//! names, per-agent inputs (docs/model.md section 2) built into numpy arrays,
//! reading a joint action from a dict, and neighbours' fingerprints.
//! [`crate::env`] (the platoon) and [`crate::atsc`] (the traffic grid)
//! each hold one [`Agents`] beside their environment.

use numpy::{PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString, PyTuple};

use macacc::algo::Algorithm;
use macacc::algo::inputs::{InputKind, input_dim, write_input};
use macacc::env::{EnvError, MultiAgentEnv};

use crate::{runtime_err, value_err};

/// The names `inputs=` accepts, besides the algorithm names.
const INPUT_NAMES: &str = "own, neighbours, fingerprints, or an algorithm name (macacc, ia2c, fprint, consensus, neurcomm, commnet, dial)";

/// `inputs=` -> the agent input of docs/model.md section 2.
pub fn parse_inputs(s: &str) -> Result<InputKind, String> {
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

/// The agents of one env and the buffers a step needs.
pub struct Agents {
    kind: InputKind,
    /// Interned agent names, in the environment's agent order.
    names: Vec<Py<PyString>>,
    /// Each agent's input length.
    dims: Vec<usize>,
    /// Each agent's fingerprint (previous action probabilities) for
    /// `InputKind::WithFingerprints`; uniform at every reset.
    fingerprints: Vec<Vec<f64>>,
    /// The joint action read by [`Agents::read_actions`].
    pub actions: Vec<usize>,
    /// The step's rewards, one per agent.
    pub rewards: Vec<f64>,
    /// Scratch for one agent's input row.
    row: Vec<f64>,
}

impl Agents {
    /// The agents of `env`, agent `i` named `name(i)`.
    pub fn new<E: MultiAgentEnv + ?Sized>(
        py: Python<'_>,
        env: &E,
        kind: InputKind,
        name: impl Fn(usize) -> String,
    ) -> Self {
        let n = env.n_agents();
        let dims: Vec<usize> = (0..n).map(|i| input_dim(env, i, kind)).collect();
        Agents {
            kind,
            names: (0..n)
                .map(|i| PyString::intern(py, &name(i)).unbind())
                .collect(),
            row: vec![0.0; dims.iter().copied().max().unwrap_or(0)],
            fingerprints: (0..n).map(|i| vec![0.0; env.n_actions(i)]).collect(),
            dims,
            actions: vec![0; n],
            rewards: vec![0.0; n],
        }
    }

    /// Agent `i`'s name.
    pub fn name<'py>(&self, py: Python<'py>, i: usize) -> &Bound<'py, PyString> {
        self.names[i].bind(py)
    }

    /// The names as a Python list.
    pub fn name_list<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        PyList::new(py, self.names.iter().map(|n| n.bind(py)))
    }

    /// Each agent's input length.
    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    /// Uniform fingerprints (an episode start).
    pub fn reset_fingerprints(&mut self) {
        for f in &mut self.fingerprints {
            let u = 1.0 / f.len() as f64;
            f.fill(u);
        }
    }

    /// Every agent's fingerprint (a copy of a mid-episode env carries them).
    pub fn fingerprints(&self) -> &[Vec<f64>] {
        &self.fingerprints
    }

    /// Replace every agent's fingerprint (`rows` as [`Agents::fingerprints`]
    /// returned them); on an error nothing changes.
    pub fn restore_fingerprints(&mut self, rows: Vec<Vec<f64>>) -> PyResult<()> {
        let fits = rows.len() == self.fingerprints.len()
            && rows
                .iter()
                .zip(&self.fingerprints)
                .all(|(r, f)| r.len() == f.len());
        if !fits {
            return Err(value_err(
                "invalid state: `fingerprints` must hold one row of action probabilities per agent",
            ));
        }
        self.fingerprints = rows;
        Ok(())
    }

    /// One dict `name -> new float64 array` of every agent's input.
    pub fn observations<'py, E: MultiAgentEnv + ?Sized>(
        &mut self,
        py: Python<'py>,
        env: &E,
    ) -> PyResult<Bound<'py, PyDict>> {
        let obs = PyDict::new(py);
        for (i, name) in self.names.iter().enumerate() {
            let row = &mut self.row[..self.dims[i]];
            write_input(env, i, self.kind, &self.fingerprints, row);
            obs.set_item(name.bind(py), PyArray1::from_slice(py, row))?;
        }
        Ok(obs)
    }

    /// Read the joint action from `actions` (one int per agent name) into
    /// [`Agents::actions`]; the range is the environment's to check.
    pub fn read_actions<E: MultiAgentEnv + ?Sized>(
        &mut self,
        env: &E,
        actions: &Bound<'_, PyDict>,
    ) -> PyResult<()> {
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
            // bool is an int to Python; an action is a number, not a flag.
            let is_bool = a.is_instance_of::<pyo3::types::PyBool>();
            let a: i64 = match a.extract() {
                Ok(v) if !is_bool => v,
                _ => {
                    let shown = a.repr().map(|r| r.to_string()).unwrap_or_default();
                    let ty = a
                        .get_type()
                        .name()
                        .map(|t| t.to_string())
                        .unwrap_or_default();
                    return Err(value_err(format!(
                        "the action of agent `{name}` is {shown} ({ty}): allowed integers 0..={}",
                        env.n_actions(i) - 1
                    )));
                }
            };
            self.actions[i] = usize::try_from(a).map_err(|_| {
                value_err(format!(
                    "action {a} of agent {i} (`{name}`) is out of range: allowed 0..={}",
                    env.n_actions(i) - 1
                ))
            })?;
        }
        Ok(())
    }

    /// An error of the environment's step as a Python exception: a bad
    /// action is a `ValueError` naming the agent, anything else (the
    /// simulator failing) a `RuntimeError`.
    pub fn step_error(&self, py: Python<'_>, e: EnvError) -> PyErr {
        match e {
            EnvError::ActionRange { agent, .. } => value_err(format!(
                "{e} (agent {agent} is `{}`)",
                self.names[agent].bind(py)
            )),
            EnvError::ActionCount { .. } => value_err(e),
            _ => runtime_err(e),
        }
    }

    /// The PettingZoo step tuple `(obs, rewards, terminations,
    /// truncations, infos)`: each agent's reward from [`Agents::rewards`],
    /// the same termination and truncation flags for every agent, and per
    /// agent an info dict filled by `info` (the keys [`Agents::reset_infos`]
    /// gives too: trainers build their info specs from reset's).
    pub fn step_tuple<'py>(
        &self,
        obs: Bound<'py, PyDict>,
        terminated: bool,
        truncated: bool,
        info: impl Fn(&Bound<'py, PyDict>) -> PyResult<()>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let py = obs.py();
        let rewards = PyDict::new(py);
        let terms = PyDict::new(py);
        let truncs = PyDict::new(py);
        for (name, &r) in self.names.iter().zip(&self.rewards) {
            let name = name.bind(py);
            rewards.set_item(name, r)?;
            terms.set_item(name, terminated)?;
            truncs.set_item(name, truncated)?;
        }
        let infos = self.infos(py, info)?;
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
    }

    /// `{name: info}` with every agent's info dict filled by `info`.
    pub fn infos<'py>(
        &self,
        py: Python<'py>,
        info: impl Fn(&Bound<'py, PyDict>) -> PyResult<()>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let infos = PyDict::new(py);
        for name in &self.names {
            let d = PyDict::new(py);
            info(&d)?;
            infos.set_item(name.bind(py), d)?;
        }
        Ok(infos)
    }

    /// The fingerprints the next observation carries (inputs
    /// "fingerprints"/"fprint"): `probs[name]` is that agent's action
    /// probabilities at this step; agents left out keep theirs.
    pub fn set_fingerprints(&mut self, probs: &Bound<'_, PyDict>) -> PyResult<()> {
        let py = probs.py();
        for (k, v) in probs.iter() {
            let name: String = k.extract()?;
            let Some(i) = self.names.iter().position(|n| n.bind(py) == name.as_str()) else {
                let last = self.names.len().saturating_sub(1);
                let (first, last) = (self.name(py, 0), self.name(py, last));
                return Err(value_err(format!(
                    "unknown agent `{name}`: allowed {first}..{last}"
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
    }
}
