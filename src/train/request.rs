//! A training request, as `macacc train` and `macacc.train` make it: a new
//! run of a configuration, or the continuation of a run. Checked before
//! any work; a new run into a directory that already holds the same
//! finished run is done already (so a script that trains then evaluates
//! can run twice).

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use thiserror::Error;

use super::rundir::{CHECKPOINT_FILE, CONFIG_FILE, MODEL_FILE, differing_keys};
use super::{Observer, RunOptions, Trainer, train_run};
use crate::config::Config;
use crate::request::Spelling;
use crate::tensorfile::TensorFile;

/// What to train.
// One request per command: its size does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Request {
    /// A new run of `config` (validated when built with [`Request::new_run`])
    /// in `dir`.
    New { config: Config, dir: PathBuf },
    /// Continue the run in `dir` with its own configuration, to `steps`
    /// in total if given.
    Resume { dir: PathBuf, steps: Option<u64> },
}

/// A request that cannot be run as asked.
#[derive(Debug, Error, PartialEq)]
pub enum RequestError {
    #[error(
        "{resume} continues a run with its own configuration: only {steps} may be given with it, not {}",
        given.join(", ")
    )]
    ResumeWithSettings {
        resume: String,
        steps: String,
        given: Vec<String>,
    },
    #[error(
        "{} holds a finished run of another configuration (it differs in {}); choose another {output}{}",
        dir.display(),
        keys.join(", "),
        if keys.iter().all(|k| k == "train.steps") {
            format!(", or train this run further with {resume} {} {steps} N", dir.display())
        } else {
            String::new()
        }
    )]
    OtherConfiguration {
        dir: PathBuf,
        keys: Vec<String>,
        output: String,
        resume: String,
        steps: String,
    },
}

/// What a request did.
// One outcome per command: its size does not matter.
#[allow(clippy::large_enum_variant)]
pub enum Outcome {
    /// It trained (all of a new run, or the rest of a resumed one).
    Trained(Box<Trainer>),
    /// The directory already held this run, finished: nothing was done.
    AlreadyDone(Finished),
}

/// A finished run found in place of a new one.
#[derive(Debug, Clone, PartialEq)]
pub struct Finished {
    pub dir: PathBuf,
    /// The steps it trained (its configuration's `train.steps`).
    pub steps: u64,
    /// Its resolved configuration.
    pub config: Config,
}

impl Request {
    /// A new run of `config` in `dir`: the configuration is validated.
    pub fn new_run(config: Config, dir: PathBuf) -> Result<Self> {
        config.validate()?;
        Ok(Request::New { config, dir })
    }

    /// Continue the run in `dir`. `given` names the settings other than
    /// the steps that came with the request (as the caller spells them):
    /// a resumed run keeps its own, so any is refused.
    pub fn resume(
        dir: PathBuf,
        steps: Option<u64>,
        given: &[&str],
        spelling: Spelling,
    ) -> Result<Self, RequestError> {
        if !given.is_empty() {
            return Err(RequestError::ResumeWithSettings {
                resume: resume_arg(spelling),
                steps: spelling.arg("steps"),
                given: given.iter().map(|g| g.to_string()).collect(),
            });
        }
        Ok(Request::Resume { dir, steps })
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        match self {
            Request::New { dir, .. } | Request::Resume { dir, .. } => dir,
        }
    }

    /// Train as requested. A new run into a directory holding the same
    /// finished run returns [`Outcome::AlreadyDone`]; one holding a run of
    /// another configuration is refused, naming the keys that differ; an
    /// unfinished run is refused by [`train_run`] (continue it with a
    /// resume).
    pub fn run(&self, spelling: Spelling, observer: &mut dyn Observer) -> Result<Outcome> {
        match self {
            Request::New { config, dir } => {
                if let Some(done) = finished_run(config, dir, spelling)? {
                    return Ok(Outcome::AlreadyDone(done));
                }
                let opts = RunOptions {
                    dir: dir.clone(),
                    resume: false,
                    steps: None,
                };
                let t = train_run(Some(config.clone()), &opts, observer)?;
                Ok(Outcome::Trained(Box::new(t)))
            }
            Request::Resume { dir, steps } => {
                let opts = RunOptions {
                    dir: dir.clone(),
                    resume: true,
                    steps: *steps,
                };
                let t = train_run(None, &opts, observer)?;
                Ok(Outcome::Trained(Box::new(t)))
            }
        }
    }
}

/// How the caller spells the resume argument (`--resume`, `resume=True`).
fn resume_arg(spelling: Spelling) -> String {
    match spelling {
        Spelling::Flag => "--resume".into(),
        Spelling::Keyword => "resume=True".into(),
    }
}

/// The finished run in `dir`, if it has `config`'s configuration; an
/// error if it is a finished run of another one; `None` when `dir` holds
/// no finished run (nothing, or an unfinished run, which [`train_run`]
/// refuses).
fn finished_run(config: &Config, dir: &Path, spelling: Spelling) -> Result<Option<Finished>> {
    let (cfg_path, ck_path) = (dir.join(CONFIG_FILE), dir.join(CHECKPOINT_FILE));
    if !(dir.join(MODEL_FILE).is_file() && cfg_path.is_file() && ck_path.is_file()) {
        return Ok(None);
    }
    let on_disk = Config::load(&cfg_path)?.resolved();
    // A resume to more steps rewrites config.toml first, then trains: the
    // run is finished only when its checkpoint reached those steps.
    let done: u64 = TensorFile::load(&ck_path)
        .and_then(|f| Ok(f.meta("step")?.parse::<u64>()?))
        .with_context(|| format!("cannot read the step of {}", ck_path.display()))?;
    if done < on_disk.train.steps {
        return Ok(None);
    }
    let keys = differing_keys(&config.clone().resolved(), &on_disk);
    if !keys.is_empty() {
        return Err(RequestError::OtherConfiguration {
            dir: dir.to_path_buf(),
            keys,
            output: spelling.arg("output"),
            resume: resume_arg(spelling),
            steps: spelling.arg("steps"),
        }
        .into());
    }
    Ok(Some(Finished {
        dir: dir.to_path_buf(),
        steps: on_disk.train.steps,
        config: on_disk,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(steps: u64) -> Config {
        let mut c = Config::default();
        c.env.vehicles = 1;
        c.train.steps = steps;
        c
    }

    #[test]
    fn resume_refuses_other_settings_in_the_callers_spelling() {
        let e =
            Request::resume("r".into(), Some(5), &["--seed", "--env"], Spelling::Flag).unwrap_err();
        assert_eq!(
            e.to_string(),
            "--resume continues a run with its own configuration: only --steps may be given with it, not --seed, --env"
        );
        let e = Request::resume("r".into(), None, &["config"], Spelling::Keyword).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("resume=True continues a run with its own configuration: only steps"),
            "{e}"
        );
        assert!(Request::resume("r".into(), None, &[], Spelling::Flag).is_ok());
    }

    #[test]
    fn new_runs_are_validated() {
        let mut c = small(60);
        c.train.gamma = 1.5;
        let e = format!("{:#}", Request::new_run(c, "x".into()).unwrap_err());
        assert!(e.contains("train.gamma"), "{e}");
    }

    #[test]
    fn a_finished_run_of_the_same_configuration_is_done_and_others_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        let req = Request::new_run(small(60), dir.clone()).unwrap();
        assert!(matches!(
            req.run(Spelling::Flag, &mut ()).unwrap(),
            Outcome::Trained(_)
        ));
        let model = std::fs::read(dir.join(MODEL_FILE)).unwrap();
        // The same configuration again: done, nothing rewritten.
        match req.run(Spelling::Flag, &mut ()).unwrap() {
            Outcome::AlreadyDone(f) => {
                assert_eq!((f.steps, f.dir.as_path()), (60, dir.as_path()));
                assert_eq!(f.config, small(60).resolved());
            }
            Outcome::Trained(_) => panic!("retrained a finished run"),
        }
        assert_eq!(std::fs::read(dir.join(MODEL_FILE)).unwrap(), model);
        // More steps: another configuration, with the resume as the way on.
        let e = Request::new_run(small(120), dir.clone())
            .unwrap()
            .run(Spelling::Flag, &mut ())
            .err()
            .unwrap();
        let e = format!("{e:#}");
        assert!(
            e.contains("differs in train.steps")
                && e.contains("choose another --output")
                && e.contains("--resume"),
            "{e}"
        );
        // Another seed: no resume hint (a resume keeps the seed).
        let mut other = small(60);
        other.train.seed = 7;
        let e = Request::new_run(other, dir.clone())
            .unwrap()
            .run(Spelling::Keyword, &mut ())
            .err()
            .unwrap();
        let e = format!("{e:#}");
        assert!(
            e.contains("differs in train.seed") && e.contains("choose another output"),
            "{e}"
        );
        assert!(!e.contains("resume"), "{e}");
        // An unfinished run (its config asks for more than the checkpoint's
        // one 600-step episode): refused as before, pointing at --resume.
        let cfg = std::fs::read_to_string(dir.join(CONFIG_FILE)).unwrap();
        std::fs::write(
            dir.join(CONFIG_FILE),
            cfg.replace("\nsteps = 60\n", "\nsteps = 1200\n"),
        )
        .unwrap();
        let e = Request::new_run(small(1200), dir.clone())
            .unwrap()
            .run(Spelling::Flag, &mut ())
            .err()
            .unwrap();
        assert!(format!("{e:#}").contains("already holds a run"), "{e:#}");
    }
}
