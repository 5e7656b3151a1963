//! A finished (or checkpointed) run directory, opened for evaluation and
//! `simulate --policy`.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

use crate::algo::team::Policy;
use crate::config::Config;
use crate::env::MultiAgentEnv;
use crate::model::load_model;
use crate::train::{CONFIG_FILE, CURVE_FILE, MODEL_FILE, new_team};

/// A run directory: its configuration and where its model is.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub dir: PathBuf,
    pub config: Config,
}

impl RunDir {
    /// Open `dir`, reading and validating its `config.toml`.
    pub fn open(dir: &Path) -> Result<Self> {
        if dir.exists() && !dir.is_dir() {
            bail!("{} is a file, not a run directory", dir.display());
        }
        if !dir.is_dir() {
            bail!("run directory {} does not exist", dir.display());
        }
        let config = Config::load(&dir.join(CONFIG_FILE))
            .with_context(|| format!("{} is not a macacc run directory", dir.display()))?
            .resolved();
        Ok(RunDir {
            dir: dir.to_path_buf(),
            config,
        })
    }

    /// The trained model's path.
    pub fn model_path(&self) -> PathBuf {
        self.dir.join(MODEL_FILE)
    }

    /// The first of `seeds` that the run also trained on, if any.
    pub fn overlapping_training_seed(&self, seeds: &[u64]) -> Option<u64> {
        let text = std::fs::read_to_string(self.dir.join(CURVE_FILE)).ok()?;
        let episodes = text.lines().count().saturating_sub(1) as u64;
        let first = self.config.training_seed(0);
        seeds
            .iter()
            .copied()
            .find(|&s| s.wrapping_sub(first) < episodes)
    }
}

/// The greedy policy of a run, for `env` (whose agents must match the run's).
pub fn load_team(run: &RunDir, env: &dyn MultiAgentEnv) -> Result<Box<dyn Policy>> {
    load_team_with(run, &run.config, env)
}

/// [`load_team`] with the run's configuration changed where it does not
/// touch the networks (an evaluation over another V2V channel).
pub fn load_team_with(
    run: &RunDir,
    cfg: &crate::config::Config,
    env: &dyn MultiAgentEnv,
) -> Result<Box<dyn Policy>> {
    let path = run.model_path();
    if !path.exists() {
        bail!(
            "{} has no trained model ({} is missing; is the run still training?)",
            run.dir.display(),
            path.display()
        );
    }
    let team = new_team(cfg, env).with_context(|| format!("cannot load {}", run.dir.display()))?;
    let params = load_model(&path, cfg.train.algorithm, &team.layouts())?;
    let mut policy = team.greedy();
    let refs: Vec<&[f32]> = params.iter().map(Vec::as_slice).collect();
    policy.set_params(&refs);
    Ok(policy)
}
