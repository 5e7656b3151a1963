//! The run directory a `macacc train` writes and resumes:
//!
//! | file | what |
//! |---|---|
//! | `config.toml` | the resolved configuration |
//! | `train.csv` | the curve, one row per training episode |
//! | `checkpoint.safetensors` | everything needed to continue |
//! | `model.safetensors` | the final model (reference `state_dict` names) |
//! | `comm.json` | the communication accounting |
//! | `events.out.tfevents.0.macacc` | the curve as TensorBoard scalars (live view) |
//! | `timing.json` | the training wall time up to the checkpoint, over all attempts |
//!
//! Every file is written atomically (temporary file, then rename), the
//! curve and its TensorBoard copy at every checkpoint, so that they always
//! agree with it.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::Trainer;
use super::curve::{EpisodeRow, curve_csv};
use crate::config::Config;
use crate::config::Environment;
use crate::env::atsc::episodes::TrainingEnv;
use crate::env::atsc::{AtscEnv, default_cache_dir};
use crate::env::cacc::CaccEnv;
use crate::io::{DirLock, remove_stale_temporaries, write_atomic};
use crate::model::save_model;
use crate::tensorfile::TensorFile;

/// File names inside a run directory.
pub const CONFIG_FILE: &str = "config.toml";
pub const CURVE_FILE: &str = "train.csv";
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
pub const MODEL_FILE: &str = "model.safetensors";
pub const COMM_FILE: &str = "comm.json";
/// The TensorBoard event file (the name TensorBoard looks for).
pub const EVENTS_FILE: &str = "events.out.tfevents.0.macacc";
pub const TIMING_FILE: &str = "timing.json";

/// `timing.json`: the wall seconds of training that led to the checkpoint
/// at `step`, summed over the run's attempts (a killed attempt counts up
/// to its last checkpoint: the work after it is redone and counted then).
/// Kept apart from the checkpoint, whose bits do not depend on time.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    pub step: u64,
    pub train_seconds: f64,
    /// The step the count began at: 0 when every attempt was counted; the
    /// checkpoint's step when a resume found no timing file (a run begun
    /// before they existed) or a damaged one. Then `train_seconds` covers
    /// only the steps from here to `step`: a lower bound of the run's time.
    #[serde(default)]
    pub from_step: u64,
}

impl Timing {
    /// Read and check `dir`'s timing file; `None` when absent.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(TIMING_FILE);
        if !path.exists() {
            return Ok(None);
        }
        // Bounded, regular files only: a report reads this for every run.
        let text = String::from_utf8(crate::io::read_bounded(&path, 1 << 20)?)
            .with_context(|| format!("{} is not UTF-8", path.display()))?;
        let t: Timing = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a macacc timing file", path.display()))?;
        if !(t.train_seconds.is_finite() && t.train_seconds >= 0.0) {
            bail!(
                "{}: train_seconds is {}, expected a finite number >= 0",
                path.display(),
                t.train_seconds
            );
        }
        Ok(Some(t))
    }
}

/// The wall clock of a run's training: what earlier attempts counted plus
/// this attempt's time.
struct Clock {
    base: f64,
    from_step: u64,
    start: Instant,
}

impl Clock {
    fn write(&self, dir: &Path, step: u64) -> Result<()> {
        let t = Timing {
            step,
            train_seconds: self.base + self.start.elapsed().as_secs_f64(),
            from_step: self.from_step,
        };
        write_atomic(
            &dir.join(TIMING_FILE),
            serde_json::to_string(&t)?.as_bytes(),
        )
    }
}

/// The curve as a TensorBoard event file: per row `test/reward` (the
/// curve), `train/reward`, `test/collided` and `train/collided` at its
/// step, stamped with the wall time it was written.
pub fn events_bytes(rows: &[EpisodeRow], wall_time: f64) -> Vec<u8> {
    use crate::tensorboard::{record, scalar_event, version_event};
    let mut out = record(&version_event(wall_time));
    for r in rows {
        let step = r.step as i64;
        for (tag, v) in [
            ("test/reward", r.reward),
            ("train/reward", r.train_reward),
            ("test/collided", f64::from(u8::from(r.test_collided))),
            ("train/collided", f64::from(u8::from(r.train_collided))),
        ] {
            out.extend(record(&scalar_event(wall_time, step, tag, v as f32)));
        }
    }
    out
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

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
    /// Asked after every batch of episodes: `true` stops the run there,
    /// after a checkpoint, with the error [`Stopped`] (`--resume`
    /// continues it with the same result as an uninterrupted run).
    fn stop(&mut self) -> bool {
        false
    }
}

/// A run stopped by its [`Observer`] (a Python callback that raised, or
/// Ctrl-C seen by one); its checkpoint is current.
#[derive(Debug, thiserror::Error)]
#[error("training stopped at step {step} on request; `macacc train --resume {}` continues it", dir.display())]
pub struct Stopped {
    pub step: u64,
    pub dir: PathBuf,
}

impl Observer for () {
    fn episode(&mut self, _: &EpisodeRow, _: u64) {}
}

/// The curve first, then the checkpoint: a kill between the two leaves a
/// curve ahead of the checkpoint, which the next open rewrites from the
/// checkpoint (the checkpoint is the run's state; see [`open_run`]).
fn write_checkpoint(t: &mut Trainer, dir: &Path, clock: &Clock) -> Result<()> {
    let f = t.checkpoint()?;
    write_curve(t, dir)?;
    f.save(&dir.join(CHECKPOINT_FILE))?;
    clock.write(dir, t.step())
}

/// `train.csv` and its TensorBoard copy.
fn write_curve(t: &Trainer, dir: &Path) -> Result<()> {
    write_atomic(&dir.join(CURVE_FILE), curve_csv(t.rows()).as_bytes())?;
    write_atomic(&dir.join(EVENTS_FILE), &events_bytes(t.rows(), now()))
}

/// The keys (dotted) whose values differ between two configurations.
pub(crate) fn differing_keys(a: &Config, b: &Config) -> Vec<String> {
    fn flat(prefix: &str, v: &toml::Value, out: &mut Vec<(String, String)>) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    flat(&key, v, out);
                }
            }
            other => out.push((prefix.to_string(), other.to_string())),
        }
    }
    let table = |c: &Config| {
        let mut out = Vec::new();
        if let Ok(v) = toml::Value::try_from(c) {
            flat("", &v, &mut out);
        }
        out
    };
    let (ta, tb) = (table(a), table(b));
    let mut keys: Vec<String> = ta
        .iter()
        .filter(|kv| !tb.contains(kv))
        .chain(tb.iter().filter(|kv| !ta.contains(kv)))
        .map(|(k, _)| k.clone())
        .collect();
    keys.sort();
    keys.dedup();
    keys
}

/// What `train` and `train --resume` both say of a run directory that
/// holds a run but no checkpoint: it cannot be continued, only restarted.
fn no_checkpoint_words(dir: &Path) -> String {
    let what = if dir.join(MODEL_FILE).exists() {
        "holds a model but no checkpoint (the run was stopped, or its disk filled, between the two writes)"
    } else {
        "has no checkpoint yet (a run writes its first within a minute or `train.checkpoint_every` steps)"
    };
    format!(
        "{d} {what}, so it cannot be resumed: start it again from scratch in a new directory \
         (`macacc train --config {d}/{CONFIG_FILE} --output NEW_DIR`), or remove {d} and train into it again; \
         `macacc sweep local` / `sweep run` restart such an entry themselves",
        d = dir.display()
    )
}

/// An opened run directory: its lock (held while the value lives), the
/// configuration to run and, when resuming, the checkpoint.
struct OpenRun {
    _lock: DirLock,
    cfg: Config,
    checkpoint: Option<TensorFile>,
}

/// Open (or create) the run directory of `opts`: take its lock, remove the
/// temporaries of killed writers, and for a resume check the checkpoint
/// against the directory's `config.toml` (only `--steps` may change, and
/// only beyond the steps done).
fn open_run(cfg: Option<Config>, opts: &RunOptions) -> Result<OpenRun> {
    let dir = &opts.dir;
    if dir.exists() && !dir.is_dir() {
        bail!("{} is a file, not a run directory", dir.display());
    }
    crate::procs::check_rayon_env(std::env::var("RAYON_NUM_THREADS").ok().as_deref())
        .map_err(anyhow::Error::msg)?;
    if let Some(c) = &cfg {
        // Before anything is created: the machine that trains decides.
        c.check_memory(None)?;
    }
    if !opts.resume {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    } else if !dir.is_dir() {
        bail!("run directory {} does not exist", dir.display());
    }
    let lock = DirLock::acquire(dir)?;
    remove_stale_temporaries(dir)?;
    if !opts.resume {
        let cfg = cfg.context("a new run needs a configuration")?.resolved();
        if dir.join(CHECKPOINT_FILE).exists() {
            bail!(
                "{} already holds a run; continue it with --resume {} or choose another --output",
                dir.display(),
                dir.display()
            );
        }
        if dir.join(MODEL_FILE).exists() {
            // A model without a checkpoint (killed or out of disk between
            // the two writes): nothing to resume, so say the same as --resume.
            bail!("{}", no_checkpoint_words(dir));
        }
        return Ok(OpenRun {
            _lock: lock,
            cfg,
            checkpoint: None,
        });
    }
    let ck_path = dir.join(CHECKPOINT_FILE);
    if !ck_path.exists() {
        bail!("{}", no_checkpoint_words(dir));
    }
    let f = TensorFile::load(&ck_path)?;
    let stored = Config::from_toml(
        f.meta("config")?,
        &format!("stored in {}", ck_path.display()),
    )?
    .resolved();
    let cfg_path = dir.join(CONFIG_FILE);
    if cfg_path.exists() {
        let on_disk = Config::load(&cfg_path)?.resolved();
        let mut keys = differing_keys(&stored, &on_disk);
        keys.retain(|k| k != "train.steps");
        if !keys.is_empty() {
            bail!(
                "{} differs from the configuration the checkpoint was trained with in {}; a run resumes with its own configuration (only --steps may change): restore the file or start a new run",
                cfg_path.display(),
                keys.join(", ")
            );
        }
    }
    let mut cfg = stored;
    let done: u64 = f
        .meta("step")?
        .parse()
        .map_err(|_| anyhow::anyhow!("corrupt `step` in the checkpoint"))?;
    if let Some(s) = opts.steps {
        if s <= done {
            bail!(
                "--steps {s} is not more than the {done} steps this run has done: give a larger total"
            );
        }
        cfg.train.steps = s;
    }
    cfg.check_memory(None)?;
    Ok(OpenRun {
        _lock: lock,
        cfg,
        checkpoint: Some(f),
    })
}

/// The trainer of a (resolved) configuration in its environment: the
/// platoon with its greedy test episodes, or the traffic grid without
/// (the curve is the training episodes', as the reference logs ATSC),
/// its networks cached in `cache_dir`.
pub fn new_trainer(cfg: Config, cache_dir: &Path) -> Result<Trainer> {
    match cfg.environment {
        Environment::Cacc => {
            let env = CaccEnv::new(&cfg.env);
            Trainer::new(cfg, env)
        }
        Environment::Atsc => {
            let env = AtscEnv::new(&cfg.atsc_config(), cache_dir)?;
            Trainer::without_tests(cfg, Box::new(TrainingEnv::new(env)))
        }
    }
}

/// The network cache of ATSC runs in `dir`: its parent directory (shared
/// by the runs beside it), else the user's cache.
pub fn atsc_cache_dir(dir: &Path) -> PathBuf {
    match std::fs::canonicalize(dir)
        .ok()
        .and_then(|d| d.parent().map(Path::to_path_buf))
    {
        Some(p) => p,
        None => default_cache_dir(),
    }
}

/// Train on the CACC platoon: [`train_run`] (kept under this name for the
/// Python package).
pub fn train_cacc(
    cfg: Option<Config>,
    opts: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<Trainer> {
    train_run(cfg, opts, observer)
}

/// Train into a run directory in the configuration's environment: a new
/// run from `cfg` (validated), or with `opts.resume` the run already in
/// `opts.dir`.
pub fn train_run(
    cfg: Option<Config>,
    opts: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<Trainer> {
    let dir = &opts.dir;
    let run = open_run(cfg, opts)?;
    // A resumed run adds to its earlier attempts' time; a new one starts
    // from 0. Without a usable file the count starts at the checkpoint's
    // step (known once it is restored), which the file then says.
    let earlier = match run.checkpoint.as_ref().map(|_| Timing::load(dir)) {
        Some(Ok(t)) => t,
        // The time is informative only: a damaged file does not stop a
        // resume, the count restarts.
        Some(Err(e)) => {
            tracing::warn!("{e:#}; the training time restarts from the checkpoint");
            None
        }
        None => None,
    };
    let start = Instant::now();
    let cfg = run.cfg.clone();
    write_atomic(&dir.join(CONFIG_FILE), cfg.to_toml().as_bytes())?;
    let mut t = new_trainer(cfg, &atsc_cache_dir(dir))?;
    if let Some(f) = &run.checkpoint {
        t.restore(f).with_context(|| {
            format!("cannot resume from {}", dir.join(CHECKPOINT_FILE).display())
        })?;
        // The curve as the checkpoint has it (a kill may have left it ahead).
        write_curve(&t, dir)?;
        // Traces count updates from the run's start (docs/trace.md).
        t.stop_tracing();
    }
    let clock = match earlier {
        Some(e) => Clock {
            base: e.train_seconds,
            from_step: e.from_step,
            start,
        },
        None => Clock {
            base: 0.0,
            from_step: t.step(),
            start,
        },
    };
    let every = t.config().train.checkpoint_every;
    let every_secs = t.config().train.checkpoint_seconds;
    let total = t.config().train.steps;
    let mut last_ckpt = run.checkpoint.is_some().then_some(t.step());
    let mut last_time = Instant::now();
    while !t.finished() {
        let advanced = t.advance();
        let (traces, nbrs) = t.take_traces();
        for u in &traces {
            super::trace::write(dir, t.config(), t.team(), &nbrs, u)
                .with_context(|| format!("cannot write the trace of update {}", u.index))?;
        }
        match advanced {
            Ok(rows) => rows.iter().for_each(|r| observer.episode(r, total)),
            Err(e) => {
                let where_ = match last_ckpt {
                    Some(s) => format!(
                        "the last good checkpoint (step {s}) is in {}",
                        dir.join(CHECKPOINT_FILE).display()
                    ),
                    None => "no checkpoint was written yet, so the run cannot be resumed".into(),
                };
                return Err(e.context(where_));
            }
        }
        let since = t.step() - last_ckpt.unwrap_or(0);
        let due = since >= every || last_time.elapsed().as_secs_f64() >= every_secs;
        if due && !t.finished() {
            t.flush()?.iter().for_each(|r| observer.episode(r, total));
            write_checkpoint(&mut t, dir, &clock)?;
            last_ckpt = Some(t.step());
            last_time = Instant::now();
        }
        if !t.finished() && observer.stop() {
            t.flush()?.iter().for_each(|r| observer.episode(r, total));
            write_checkpoint(&mut t, dir, &clock)?;
            return Err(Stopped {
                step: t.step(),
                dir: dir.clone(),
            }
            .into());
        }
    }
    t.flush()?.iter().for_each(|r| observer.episode(r, total));
    // The model first: whatever happens after it, the run can be evaluated.
    save_model(
        &dir.join(MODEL_FILE),
        t.config().train.algorithm,
        &t.team().layouts(),
        &t.params(),
    )?;
    write_atomic(
        &dir.join(COMM_FILE),
        serde_json::to_string_pretty(&t.comm_file())?.as_bytes(),
    )?;
    write_checkpoint(&mut t, dir, &clock)?;
    Ok(t)
}
