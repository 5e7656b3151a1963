//! The run directory a `macacc train` writes and resumes:
//!
//! | file | what |
//! |---|---|
//! | `config.toml` | the resolved configuration |
//! | `train.csv` | the curve, one row per training episode |
//! | `checkpoint.safetensors` | everything needed to continue |
//! | `model.safetensors` | the final model (reference `state_dict` names) |
//! | `comm.json` | the communication accounting |
//!
//! Every file is written atomically (temporary file, then rename).

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

use super::Trainer;
use super::curve::{EpisodeRow, curve_csv};
use crate::config::Config;
use crate::env::cacc::CaccEnv;
use crate::io::write_atomic;
use crate::model::save_model;
use crate::tensorfile::TensorFile;

/// File names inside a run directory.
pub const CONFIG_FILE: &str = "config.toml";
pub const CURVE_FILE: &str = "train.csv";
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
pub const MODEL_FILE: &str = "model.safetensors";
pub const COMM_FILE: &str = "comm.json";

/// What `macacc train` does with a run directory.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub dir: PathBuf,
    /// Continue the run in `dir` instead of starting a new one.
    pub resume: bool,
    /// With `resume`: a new total number of steps.
    pub steps: Option<u64>,
}

/// Called after every episode (progress display).
pub trait Observer {
    fn episode(&mut self, row: &EpisodeRow, total_steps: u64);
}

impl Observer for () {
    fn episode(&mut self, _: &EpisodeRow, _: u64) {}
}

fn write_checkpoint(t: &mut Trainer, dir: &Path) -> Result<()> {
    t.checkpoint()?.save(&dir.join(CHECKPOINT_FILE))?;
    write_atomic(&dir.join(CURVE_FILE), curve_csv(t.rows()).as_bytes())
}

/// Train on the CACC platoon into a run directory: a new run from `cfg`
/// (validated), or with `opts.resume` the run already in `opts.dir`.
pub fn train_cacc(
    cfg: Option<Config>,
    opts: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<Trainer> {
    let dir = &opts.dir;
    let (cfg, checkpoint) = if opts.resume {
        let ck_path = dir.join(CHECKPOINT_FILE);
        if !ck_path.exists() {
            bail!(
                "no checkpoint to resume from: {} does not exist",
                ck_path.display()
            );
        }
        let f = TensorFile::load(&ck_path)?;
        let mut cfg = Config::from_toml(
            f.meta("config")?,
            &format!("stored in {}", ck_path.display()),
        )?
        .resolved();
        if let Some(s) = opts.steps {
            cfg.train.steps = s;
        }
        (cfg, Some(f))
    } else {
        let cfg = cfg.context("a new run needs a configuration")?.resolved();
        if dir.join(CHECKPOINT_FILE).exists() || dir.join(MODEL_FILE).exists() {
            bail!(
                "{} already holds a run; continue it with --resume {} or choose another --output",
                dir.display(),
                dir.display()
            );
        }
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        (cfg, None)
    };
    write_atomic(&dir.join(CONFIG_FILE), cfg.to_toml().as_bytes())?;
    let env = CaccEnv::new(&cfg.env);
    let mut t = Trainer::new(cfg, env)?;
    if let Some(f) = &checkpoint {
        t.restore(f).with_context(|| {
            format!("cannot resume from {}", dir.join(CHECKPOINT_FILE).display())
        })?;
    }
    let every = t.config().train.checkpoint_every;
    let total = t.config().train.steps;
    let mut last_ckpt = t.step();
    while !t.finished() {
        match t.advance() {
            Ok(rows) => rows.iter().for_each(|r| observer.episode(r, total)),
            Err(e) => {
                return Err(e.context(format!(
                    "the last good checkpoint (step {last_ckpt}) is in {}",
                    dir.join(CHECKPOINT_FILE).display()
                )));
            }
        }
        if t.step() - last_ckpt >= every && !t.finished() {
            t.flush()?.iter().for_each(|r| observer.episode(r, total));
            write_checkpoint(&mut t, dir)?;
            last_ckpt = t.step();
        }
    }
    t.flush()?.iter().for_each(|r| observer.episode(r, total));
    write_checkpoint(&mut t, dir)?;
    write_atomic(
        &dir.join(COMM_FILE),
        serde_json::to_string_pretty(&t.comm_file())?.as_bytes(),
    )?;
    save_model(
        &dir.join(MODEL_FILE),
        t.config().train.algorithm,
        &t.team().layouts(),
        &t.params(),
    )?;
    Ok(t)
}
