//! The one file that names macacc's run-directory, greedy-team, training
//! and evaluation API (`macacc::run`, `macacc::algo::team`, the requests of
//! `macacc::train::request` and `macacc::eval::request`, which check the
//! arguments as the CLI's do). When that API changes, this file is what
//! adapts; the rest of the bindings see only [`Greedy`], [`train`],
//! [`evaluate`] and [`evaluate_policy`].

use anyhow::Result;
use pyo3::prelude::*;
use std::path::{Path, PathBuf};

use macacc::algo::team::Policy;
use macacc::config::{Config, Environment};
use macacc::env::MultiAgentEnv;
use macacc::env::atsc::AtscEnv;
use macacc::env::cacc::CaccEnv;
use macacc::eval::request::{self as eval, Actions, EvalRequest};
use macacc::request::Spelling;
use macacc::run::{RunDir, load_team};
use macacc::train::request::{Outcome, Request};
use macacc::train::{EpisodeRow, Observer, Stopped, atsc_cache_dir};

use crate::mirror::ObsMirror;
use crate::{anyhow_err, guard, value_err};

/// Open a run directory; a path that is no directory is a bad argument.
fn open_run(dir: &Path) -> PyResult<RunDir> {
    RunDir::open(dir).map_err(|e| {
        if dir.is_dir() {
            anyhow_err(e)
        } else {
            value_err(format!("{e:#}"))
        }
    })
}

/// A trained run's greedy joint policy, choosing from the observations
/// held in an [`ObsMirror`] (as `simulate --policy` chooses from the env).
pub struct Greedy {
    team: Box<dyn Policy>,
    /// The agents' own observations of the current step.
    pub mirror: ObsMirror,
    /// The run's resolved configuration.
    pub config: Config,
    /// Agent `i`'s name in the environment's PettingZoo env.
    pub agent_name: fn(usize) -> String,
}

/// The platoon's agent names (`macacc.cacc_v0`).
pub fn vehicle_name(i: usize) -> String {
    format!("vehicle_{}", i + 1)
}

/// The traffic grid's agent names (`macacc.atsc_v0`).
pub fn intersection_name(i: usize) -> String {
    format!("nt{}", i + 1)
}

/// The environment of a run, as its team sees it (the traffic grid's
/// network is built, or found in the run's cache; SUMO is not started).
fn run_env(py: Python<'_>, run: &RunDir) -> PyResult<Box<dyn MultiAgentEnv + Send>> {
    Ok(match run.config.environment {
        Environment::Cacc => Box::new(CaccEnv::new(&run.config.env)),
        Environment::Atsc => {
            let cfg = run.config.atsc_config();
            let cache = atsc_cache_dir(&run.dir);
            Box::new(
                py.detach(|| AtscEnv::new(&cfg, &cache))
                    .map_err(|e| anyhow_err(e.into()))?,
            )
        }
    })
}

impl Greedy {
    /// Load the greedy team of the run in `dir`.
    pub fn load(py: Python<'_>, dir: &Path) -> PyResult<Self> {
        let run = open_run(dir)?;
        let env = run_env(py, &run)?;
        let team = load_team(&run, &*env).map_err(anyhow_err)?;
        let agent_name = match run.config.environment {
            Environment::Cacc => vehicle_name,
            Environment::Atsc => intersection_name,
        };
        Ok(Greedy {
            team,
            mirror: ObsMirror::of(&*env),
            config: run.config,
            agent_name,
        })
    }

    /// Episode start (recurrent states, fingerprints, messages).
    pub fn reset(&mut self) {
        self.team.reset();
    }

    /// Every agent's greedy action for the observations in `mirror`.
    pub fn choose(&mut self, actions: &mut [usize]) {
        self.team.choose(&self.mirror, actions);
    }
}

/// Training seen from Python: each episode's row goes to `progress` (with
/// the GIL taken for that call only), and after every batch Python's
/// signal handlers run, so Ctrl-C stops the run (after a checkpoint).
struct PyObserver {
    progress: Option<Py<PyAny>>,
    /// The exception that stops the run (the callback's, or
    /// KeyboardInterrupt).
    error: Option<PyErr>,
}

impl Observer for PyObserver {
    fn episode(&mut self, row: &EpisodeRow, total_steps: u64) {
        let Some(cb) = &self.progress else { return };
        if self.error.is_some() {
            return;
        }
        Python::attach(|py| {
            let call = || -> PyResult<()> {
                let d = pyo3::types::PyDict::new(py);
                d.set_item("step", row.step)?;
                d.set_item("total_steps", total_steps)?;
                d.set_item("episode", row.episode)?;
                d.set_item("seed", row.seed)?;
                d.set_item("reward", row.reward)?;
                d.set_item("train_reward", row.train_reward)?;
                d.set_item("test_collided", row.test_collided)?;
                d.set_item("train_collided", row.train_collided)?;
                cb.call1(py, (d,))?;
                Ok(())
            };
            if let Err(e) = call() {
                self.error = Some(e);
            }
        });
    }

    fn stop(&mut self) -> bool {
        if self.error.is_none() {
            self.error = Python::attach(|py| py.check_signals().err());
        }
        self.error.is_some()
    }
}

/// `macacc.train`: a new run from a configuration (JSON object text or a
/// TOML file), or `resume` the run in `output`. Writes the CLI's files;
/// returns the run's resolved configuration as JSON. A new run into a
/// directory holding the same finished run returns at once (as `macacc
/// train` does). `progress(row)` is called after every episode; an
/// exception it raises (or Ctrl-C) stops the run after a checkpoint and is
/// raised here.
#[pyfunction]
#[pyo3(signature = (output, config_json=None, config_path=None, resume=false, steps=None, progress=None))]
pub fn train(
    py: Python<'_>,
    output: PathBuf,
    config_json: Option<String>,
    config_path: Option<PathBuf>,
    resume: bool,
    steps: Option<u64>,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    guard(|| {
        let req = if resume {
            let given: &[&str] = if config_json.is_some() || config_path.is_some() {
                &["config"]
            } else {
                &[]
            };
            Request::resume(output, steps, given, Spelling::Keyword).map_err(value_err)?
        } else {
            let mut cfg = match (config_json, config_path) {
                (Some(_), Some(_)) => {
                    return Err(value_err("give a config dict or a path, not both"));
                }
                (Some(text), None) => serde_json::from_str::<Config>(&text)
                    .map_err(|e| value_err(format!("invalid config: {e}")))?,
                (None, Some(p)) => Config::load(&p).map_err(value_err)?,
                (None, None) => Config::default(),
            };
            if let Some(s) = steps {
                cfg.train.steps = s;
            }
            Request::new_run(cfg, output).map_err(anyhow_err)?
        };
        let mut observer = PyObserver {
            progress,
            error: None,
        };
        let out = py.detach(|| -> Result<String> {
            Ok(match req.run(Spelling::Keyword, &mut observer)? {
                Outcome::Trained(t) => serde_json::to_string(t.config())?,
                Outcome::AlreadyDone(f) => serde_json::to_string(&f.config)?,
            })
        });
        match (out, observer.error) {
            // The callback's exception (or KeyboardInterrupt) stopped the
            // run, or came with its last rows: it propagates either way.
            (Ok(_), Some(py_err)) => Err(py_err),
            (Ok(json), None) => Ok(json),
            (Err(e), Some(py_err)) if e.downcast_ref::<Stopped>().is_some() => Err(py_err),
            (Err(e), _) => Err(anyhow_err(e)),
        }
    })
}

/// `macacc.evaluate`: a run's episodes on fixed seeds, as `macacc
/// evaluate` runs them (the platoon: greedy, seeds 2000, 2010, ...; the
/// traffic grid: sampled unless `greedy`, seeds 10000, 20000, ...);
/// writes the report to `output` if given and returns it as JSON, with
/// the first evaluation seed the run also trained on
/// (`overlapping_training_seed`, the CLI's warning).
#[pyfunction]
#[pyo3(signature = (run_dir, episodes=None, seeds=None, init_range=None, output=None, greedy=None, channel_json=None))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    py: Python<'_>,
    run_dir: PathBuf,
    episodes: Option<usize>,
    seeds: Option<Vec<u64>>,
    init_range: Option<[f64; 2]>,
    output: Option<PathBuf>,
    greedy: Option<bool>,
    channel_json: Option<&str>,
) -> PyResult<String> {
    guard(|| {
        // The `[channel]` table's keys (docs/channel.md), as the CLI's
        // --channel-toml takes them, checked the same way.
        let channel = match channel_json {
            None => None,
            Some(t) => {
                let c: macacc::comm::channel::ChannelConfig =
                    serde_json::from_str(t).map_err(|e| {
                        value_err(format!(
                            "channel: not a [channel] table ({e}); docs/channel.md lists its keys"
                        ))
                    })?;
                c.validate()
                    .map_err(|e| value_err(format!("channel: {e:#}")))?;
                Some(c)
            }
        };
        let run = open_run(&run_dir)?;
        let req = EvalRequest {
            episodes,
            seeds,
            actions: greedy.map(|g| if g { Actions::Greedy } else { Actions::Sampled }),
            init_range,
            output,
            spelling: Spelling::Keyword,
            channel,
        };
        let json = py.detach(|| -> Result<String> {
            let ev = eval::run(&run, &req)?;
            Ok(serde_json::to_string(&ev)?)
        });
        json.map_err(anyhow_err)
    })
}

/// A Python function as a team: `act(obs)` gets `{agent: own observation
/// (5 float64)}` and returns `{agent: action}`; `reset()`, if given, is
/// called at every episode start. The first error it raises is kept (the
/// episode runs on with action 0) and raised when the evaluation returns.
struct CallbackPolicy {
    act: Py<PyAny>,
    reset: Option<Py<PyAny>>,
    names: Vec<Py<pyo3::types::PyString>>,
    error: Option<PyErr>,
}

impl CallbackPolicy {
    fn call(&self, py: Python<'_>, env: &dyn MultiAgentEnv, actions: &mut [usize]) -> PyResult<()> {
        let obs = pyo3::types::PyDict::new(py);
        let mut row = vec![0.0; macacc::env::cacc::OBS_DIM];
        for (i, name) in self.names.iter().enumerate() {
            env.observe(i, &mut row);
            obs.set_item(name.bind(py), numpy::PyArray1::from_slice(py, &row))?;
        }
        let out = self.act.call1(py, (obs,))?;
        let out = out.bind(py);
        for (i, name) in self.names.iter().enumerate() {
            let name = name.bind(py);
            let a = out.get_item(name).map_err(|_| {
                value_err(format!(
                    "the policy's actions have no action for agent `{name}`: return {{agent: int action}} for every agent"
                ))
            })?;
            let n = env.n_actions(i);
            actions[i] = a
                .extract::<i64>()
                .ok()
                .filter(|_| !a.is_instance_of::<pyo3::types::PyBool>())
                .and_then(|x| usize::try_from(x).ok())
                .filter(|&x| x < n)
                .ok_or_else(|| {
                    value_err(format!(
                        "the policy's action of agent `{name}` is {a}: allowed integers 0..={}",
                        n - 1
                    ))
                })?;
        }
        Ok(())
    }
}

impl Policy for CallbackPolicy {
    fn reset(&mut self) {
        if self.error.is_some() {
            return;
        }
        if let Some(f) = &self.reset {
            self.error = Python::attach(|py| f.call0(py).err());
        }
    }

    fn choose(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]) {
        if self.error.is_some() {
            actions.fill(0);
            return;
        }
        if let Err(e) = Python::attach(|py| self.call(py, env, actions)) {
            actions.fill(0);
            self.error = Some(e);
        }
    }

    /// Never called: evaluation does not train.
    fn set_params(&mut self, _: &[&[f32]]) {}
}

/// `macacc.evaluate_policy`: a Python policy on the platoon `config_json`
/// (an `[env]` table), evaluated exactly as `macacc evaluate` evaluates a
/// run (the same seeds, test reward, the same report).
#[pyfunction]
#[pyo3(signature = (act, config_json, reset=None, episodes=None, seeds=None, init_range=None))]
pub fn evaluate_policy(
    py: Python<'_>,
    act: Py<PyAny>,
    config_json: &str,
    reset: Option<Py<PyAny>>,
    episodes: Option<usize>,
    seeds: Option<Vec<u64>>,
    init_range: Option<[f64; 2]>,
) -> PyResult<String> {
    guard(|| {
        let mut cfg: macacc::env::cacc::CaccConfig = serde_json::from_str(config_json)
            .map_err(|e| value_err(format!("invalid environment configuration: {e}")))?;
        cfg.validate().map_err(value_err)?;
        let req = EvalRequest {
            episodes,
            seeds,
            actions: None,
            init_range,
            output: None,
            spelling: Spelling::Keyword,
            channel: None,
        };
        req.check(Environment::Cacc).map_err(value_err)?;
        let seeds = req.seeds(Environment::Cacc).map_err(value_err)?;
        if let Some(r) = init_range {
            cfg.init_range = r;
        }
        let mut env = CaccEnv::new(&cfg);
        let mut policy = CallbackPolicy {
            act,
            reset,
            names: (0..cfg.vehicles)
                .map(|i| pyo3::types::PyString::intern(py, &vehicle_name(i)).unbind())
                .collect(),
            error: None,
        };
        let report = macacc::eval::evaluate(&mut env, &mut policy, &seeds)
            .map_err(|e| anyhow_err(e.into()))?;
        if let Some(e) = policy.error {
            return Err(e);
        }
        serde_json::to_string(&report).map_err(crate::runtime_err)
    })
}
