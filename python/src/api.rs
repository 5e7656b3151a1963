//! The one file that names macacc's run-directory, greedy-team, training
//! and evaluation API (`macacc::run`, `macacc::algo::team`,
//! `macacc::train`, `macacc::eval`). When that API changes, this file is
//! what adapts; the rest of the bindings see only [`Greedy`], [`train`]
//! and [`evaluate`].

use anyhow::Result;
use pyo3::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};

use macacc::algo::team::Policy;
use macacc::config::{Config, Environment};
use macacc::env::MultiAgentEnv;
use macacc::env::atsc::AtscEnv;
use macacc::env::cacc::{CaccEnv, validate_init_range};
use macacc::eval;
use macacc::io::write_atomic;
use macacc::run::{RunDir, load_team};
use macacc::train::{EpisodeRow, Observer, RunOptions, Stopped, atsc_cache_dir, train_run};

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
/// returns the run's resolved configuration as JSON. `progress(row)` is
/// called after every episode; an exception it raises (or Ctrl-C) stops
/// the run after a checkpoint and is raised here.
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
        let cfg = match (config_json, config_path) {
            (Some(_), Some(_)) => return Err(value_err("give a config dict or a path, not both")),
            (Some(text), None) => {
                let cfg: Config = serde_json::from_str(&text)
                    .map_err(|e| value_err(format!("invalid config: {e}")))?;
                Some(cfg)
            }
            (None, Some(p)) => Some(Config::load(&p).map_err(value_err)?),
            (None, None) => (!resume).then(Config::default),
        };
        if resume && cfg.is_some() {
            return Err(value_err(
                "resume=True continues a run with its own configuration: only steps may be given with it",
            ));
        }
        let cfg = cfg
            .map(|mut c| {
                if let Some(s) = steps {
                    c.train.steps = s;
                }
                c.validate().map(|_| c).map_err(value_err)
            })
            .transpose()?;
        let opts = RunOptions {
            dir: output,
            resume,
            steps: if resume { steps } else { None },
        };
        let mut observer = PyObserver {
            progress,
            error: None,
        };
        let out = py.detach(|| -> Result<String> {
            let t = train_run(cfg, &opts, &mut observer)?;
            Ok(serde_json::to_string(t.config())?)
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

/// What `macacc.evaluate` returns: `eval.json`'s content, and the first
/// evaluation seed the run also trained on (the CLI's warning).
#[derive(Serialize)]
struct Evaluation<R: Serialize> {
    #[serde(flatten)]
    report: R,
    overlapping_training_seed: Option<u64>,
}

/// `report` (and the overlap) as JSON, also written to `output` if given.
fn evaluation_json<R: Serialize>(
    report: R,
    overlap: Option<u64>,
    output: Option<&Path>,
) -> Result<String> {
    if let Some(out) = output {
        write_atomic(out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    }
    Ok(serde_json::to_string(&Evaluation {
        report,
        overlapping_training_seed: overlap,
    })?)
}

/// `macacc.evaluate`: a run's episodes on fixed seeds, as `macacc
/// evaluate` runs them (the platoon: greedy, seeds 2000, 2010, ...; the
/// traffic grid: sampled unless `greedy`, seeds 10000, 20000, ...);
/// writes the report to `output` if given and returns it as JSON.
#[pyfunction]
#[pyo3(signature = (run_dir, episodes=None, seeds=None, init_range=None, output=None, greedy=None))]
pub fn evaluate(
    py: Python<'_>,
    run_dir: PathBuf,
    episodes: Option<usize>,
    seeds: Option<Vec<u64>>,
    init_range: Option<[f64; 2]>,
    output: Option<PathBuf>,
    greedy: Option<bool>,
) -> PyResult<String> {
    guard(|| {
        let run = open_run(&run_dir)?;
        let atsc = run.config.environment == Environment::Atsc;
        let seeds = match seeds {
            Some(s) if s.is_empty() => return Err(value_err("seeds needs at least one seed")),
            Some(s) => s,
            None if episodes == Some(0) => return Err(value_err("episodes must be >= 1")),
            None if atsc => eval::atsc::default_seeds(episodes.unwrap_or(10)),
            None => eval::default_seeds(episodes.unwrap_or(50)),
        };
        let overlap = run.overlapping_training_seed(&seeds);
        let output = output.as_deref();
        if atsc {
            if init_range.is_some() {
                return Err(value_err(
                    "init_range is a platoon setting; this run is on the traffic grid (atsc)",
                ));
            }
            if let Some(&s) = seeds.iter().find(|&&s| s > i32::MAX as u64) {
                return Err(value_err(format!(
                    "seed {s} is out of range: SUMO takes seeds in 0..=2147483647"
                )));
            }
            let cfg = run.config.atsc_config();
            let cache = atsc_cache_dir(&run.dir);
            let greedy = greedy.unwrap_or(false);
            let json = py.detach(|| -> Result<String> {
                let mut env = AtscEnv::new(&cfg, &cache)?;
                let policy = load_team(&run, &env)?;
                let report = eval::atsc::evaluate(&mut env, policy, &seeds, greedy)?;
                evaluation_json(report, overlap, output)
            });
            return json.map_err(anyhow_err);
        }
        if greedy == Some(false) {
            return Err(value_err(
                "greedy=False is for the traffic grid; the platoon's evaluation is always greedy",
            ));
        }
        let mut cfg = run.config.clone();
        if let Some(r) = init_range {
            validate_init_range("init_range", r).map_err(value_err)?;
            cfg.env.init_range = r;
        }
        let mut env = CaccEnv::new(&cfg.env);
        let mut team = load_team(&run, &env).map_err(anyhow_err)?;
        let json = py.detach(|| -> Result<String> {
            let report = eval::evaluate(&mut env, &mut *team, &seeds)?;
            evaluation_json(report, overlap, output)
        });
        json.map_err(anyhow_err)
    })
}
