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
use macacc::config::Config;
use macacc::env::cacc::{CaccEnv, validate_init_range};
use macacc::eval;
use macacc::io::write_atomic;
use macacc::run::{RunDir, load_team};
use macacc::train::{RunOptions, train_cacc};

use crate::policy::ObsMirror;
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
}

impl Greedy {
    /// Load the greedy team of the run in `dir`.
    pub fn load(dir: &Path) -> PyResult<Self> {
        let run = open_run(dir)?;
        let env = CaccEnv::new(&run.config.env);
        let team = load_team(&run, &env).map_err(anyhow_err)?;
        Ok(Greedy {
            team,
            mirror: ObsMirror::of(&env),
            config: run.config,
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

/// `macacc.train`: a new run from a configuration (JSON object text or a
/// TOML file), or `resume` the run in `output`. Writes the CLI's files;
/// returns the run's resolved configuration as JSON.
#[pyfunction]
#[pyo3(signature = (output, config_json=None, config_path=None, resume=false, steps=None))]
pub fn train(
    py: Python<'_>,
    output: PathBuf,
    config_json: Option<String>,
    config_path: Option<PathBuf>,
    resume: bool,
    steps: Option<u64>,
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
        let out = py.detach(|| -> Result<String> {
            let t = train_cacc(cfg, &opts, &mut ())?;
            Ok(serde_json::to_string(t.config())?)
        });
        out.map_err(anyhow_err)
    })
}

/// What `macacc.evaluate` returns: `eval.json`'s content, and the first
/// evaluation seed the run also trained on (the CLI's warning).
#[derive(Serialize)]
struct Evaluation {
    #[serde(flatten)]
    report: eval::Report,
    overlapping_training_seed: Option<u64>,
}

/// `macacc.evaluate`: greedy test-mode episodes of a run on fixed seeds
/// (as `macacc evaluate`); writes the report to `output` if given and
/// returns it as JSON.
#[pyfunction]
#[pyo3(signature = (run_dir, episodes=50, seeds=None, init_range=None, output=None))]
pub fn evaluate(
    py: Python<'_>,
    run_dir: PathBuf,
    episodes: usize,
    seeds: Option<Vec<u64>>,
    init_range: Option<[f64; 2]>,
    output: Option<PathBuf>,
) -> PyResult<String> {
    guard(|| {
        let run = open_run(&run_dir)?;
        let mut cfg = run.config.clone();
        if let Some(r) = init_range {
            validate_init_range("init_range", r).map_err(value_err)?;
            cfg.env.init_range = r;
        }
        let seeds = match seeds {
            Some(s) if s.is_empty() => return Err(value_err("seeds needs at least one seed")),
            Some(s) => s,
            None if episodes == 0 => return Err(value_err("episodes must be >= 1")),
            None => eval::default_seeds(episodes),
        };
        let mut env = CaccEnv::new(&cfg.env);
        let mut team = load_team(&run, &env).map_err(anyhow_err)?;
        let overlap = run.overlapping_training_seed(&seeds);
        let json = py.detach(|| -> Result<String> {
            let report = eval::evaluate(&mut env, &mut *team, &seeds)?;
            if let Some(out) = &output {
                write_atomic(out, serde_json::to_string_pretty(&report)?.as_bytes())?;
            }
            Ok(serde_json::to_string(&Evaluation {
                report,
                overlapping_training_seed: overlap,
            })?)
        });
        json.map_err(anyhow_err)
    })
}
