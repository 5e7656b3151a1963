//! `macacc.load_policy`: a trained run's greedy joint policy acting on
//! PettingZoo observation dicts.
//!
//! The team reads observations from an environment; here that environment
//! is a [`crate::mirror::ObsMirror`] holding the observations the caller
//! passes. Since the team sees exactly the numbers `simulate --policy`
//! shows it, the actions are the same.

use numpy::PyReadonlyArray1;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use macacc::env::MultiAgentEnv;

use crate::api::Greedy;
use crate::{guard, runtime_err, value_err};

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
                // A NaN or infinity would pass through the network into an
                // arbitrary argmax: refuse it rather than act on it.
                if let Some((j, x)) = a[..d].iter().enumerate().find(|(_, x)| !x.is_finite()) {
                    return Err(value_err(format!(
                        "the observation of `{name}` holds {x} at index {j}: allowed finite numbers"
                    )));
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
