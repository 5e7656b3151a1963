//! An evaluation request, as `macacc evaluate` and `macacc.evaluate` make
//! it: which seeds, which actions, which initial conditions, where the
//! report goes. [`run`] checks it against the run (a platoon setting on a
//! traffic-grid run is refused, and the other way round) before any
//! episode, evaluates, and writes the report.

use anyhow::{Context, Result};
use serde::Serialize;
use std::path::PathBuf;
use thiserror::Error;

use crate::comm::channel::{ChannelConfig, ChannelReport};
use crate::config::Environment;
use crate::env::atsc::AtscEnv;
use crate::env::cacc::CaccEnv;
use crate::io::write_atomic;
use crate::request::{MAX_SUMO_SEED, Spelling, check_output};
use crate::run::{RunDir, load_team_with};
use crate::train::atsc_cache_dir;

/// The most evaluation episodes (or seeds) in one request.
pub const MAX_EPISODES: usize = 1_000_000;

/// The largest initial-condition factor accepted (catchup: the leader
/// starts up to 10^6 h* behind; slowdown: speeds up to 10^6 v*), so that
/// every reward stays finite.
pub const MAX_INIT_FACTOR: f64 = 1e6;

/// How the agents act.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Actions {
    /// The most probable action (the platoon's only way).
    Greedy,
    /// Sampled from the policy (the traffic grid's reference way).
    Sampled,
}

/// What to evaluate; `None` fields take the environment's defaults (the
/// platoon: 50 greedy episodes on seeds 2000, 2010, ...; the traffic grid:
/// 10 sampled episodes on seeds 10000, 20000, ...).
#[derive(Debug, Clone, Default)]
pub struct EvalRequest {
    pub episodes: Option<usize>,
    /// Explicit seeds (instead of `episodes` default seeds).
    pub seeds: Option<Vec<u64>>,
    pub actions: Option<Actions>,
    /// The platoon: the range of initial-condition factors (unseen
    /// conditions); absent: the run's own.
    pub init_range: Option<[f64; 2]>,
    /// Where the report (`eval.json`'s content) is written, if anywhere.
    pub output: Option<PathBuf>,
    /// The V2V channel to evaluate over instead of the run's own
    /// (docs/channel.md); `channel.age_input` must be the run's.
    pub channel: Option<ChannelConfig>,
    /// How errors name the arguments.
    pub spelling: Spelling,
}

/// A request that does not fit the run.
#[derive(Debug, Error, PartialEq)]
pub enum EvalError {
    #[error("{arg} {value} is out of range: allowed 1..={MAX_EPISODES}")]
    Episodes { arg: String, value: usize },
    #[error("{arg} needs at least one seed")]
    NoSeeds { arg: String },
    #[error("{arg} gives {count} seeds: allowed at most {MAX_EPISODES}")]
    TooManySeeds { arg: String, count: usize },
    #[error("seed {seed} is out of range: SUMO takes seeds in 0..={MAX_SUMO_SEED}")]
    SumoSeed { seed: u64 },
    #[error("{arg} is a platoon setting; this run is on the traffic grid (atsc)")]
    PlatoonOnly { arg: String },
    #[error("{what} is for the traffic grid; the platoon's evaluation is always greedy")]
    GridOnly { what: String },
    #[error(
        "{arg} {lo},{hi} is out of range: allowed LO,HI with 0 < LO <= HI <= {MAX_INIT_FACTOR:e}"
    )]
    InitRange { arg: String, lo: f64, hi: f64 },
    #[error(
        "the evaluation reward is not finite ({reward}): the initial conditions are outside what the platoon model can represent"
    )]
    NotFinite { reward: f64 },
    #[error(
        "{arg}: channel.age_input must be the run's ({run}): the age inputs are part of the networks it trained"
    )]
    AgeInput { arg: String, run: bool },
}

/// An evaluation's report, by environment (`eval.json`'s content).
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(untagged)]
pub enum Report {
    Platoon(super::Report),
    Grid(super::atsc::Report),
}

/// What [`run`] returns: the report and the first evaluation seed the run
/// also trained on (worth a warning).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Evaluation {
    #[serde(flatten)]
    pub report: Report,
    pub overlapping_training_seed: Option<u64>,
    /// The channel evaluated over when it is not the perfect one, and what
    /// it carried, lost and delayed (per flow).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub channel: Option<ChannelConfig>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub channel_stats: Vec<ChannelReport>,
}

impl EvalRequest {
    /// The seeds this request evaluates on in the environment `env`, after
    /// checking the counts.
    pub fn seeds(&self, env: Environment) -> Result<Vec<u64>, EvalError> {
        let sp = self.spelling;
        let seeds = match (&self.seeds, self.episodes) {
            (Some(s), _) if s.is_empty() => {
                return Err(EvalError::NoSeeds {
                    arg: sp.arg("seeds"),
                });
            }
            (Some(s), _) if s.len() > MAX_EPISODES => {
                return Err(EvalError::TooManySeeds {
                    arg: sp.arg("seeds"),
                    count: s.len(),
                });
            }
            (Some(s), _) => s.clone(),
            (None, Some(n)) if !(1..=MAX_EPISODES).contains(&n) => {
                return Err(EvalError::Episodes {
                    arg: sp.arg("episodes"),
                    value: n,
                });
            }
            (None, n) => match env {
                Environment::Cacc => super::default_seeds(n.unwrap_or(50)),
                Environment::Atsc => super::atsc::default_seeds(n.unwrap_or(10)),
            },
        };
        if env == Environment::Atsc
            && let Some(&seed) = seeds.iter().find(|&&s| s > MAX_SUMO_SEED)
        {
            return Err(EvalError::SumoSeed { seed });
        }
        Ok(seeds)
    }

    /// Check the settings that belong to one environment.
    pub fn check(&self, env: Environment) -> Result<(), EvalError> {
        let sp = self.spelling;
        match env {
            Environment::Atsc => {
                if self.init_range.is_some() {
                    return Err(EvalError::PlatoonOnly {
                        arg: sp.arg("init_range"),
                    });
                }
            }
            Environment::Cacc => {
                if self.actions == Some(Actions::Sampled) {
                    return Err(EvalError::GridOnly {
                        what: match sp {
                            Spelling::Flag => "sampling".into(),
                            Spelling::Keyword => "greedy=False".into(),
                        },
                    });
                }
                if let Some([lo, hi]) = self.init_range {
                    let ok = lo.is_finite() && lo > 0.0 && lo <= hi && hi <= MAX_INIT_FACTOR;
                    if !ok {
                        return Err(EvalError::InitRange {
                            arg: sp.arg("init_range"),
                            lo,
                            hi,
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// Evaluate the run in `run` as `req` asks, writing the report to
/// `req.output` if given (checked before any episode).
pub fn run(run: &RunDir, req: &EvalRequest) -> Result<Evaluation> {
    let env_kind = run.config.environment;
    req.check(env_kind)?;
    let seeds = req.seeds(env_kind)?;
    if let Some(out) = &req.output {
        check_output(req.spelling.arg("output"), out)?;
    }
    let overlap = run.overlapping_training_seed(&seeds);
    let mut cfg = run.config.clone();
    if let Some(ch) = &req.channel {
        ch.validate()?;
        if ch.age_input != run.config.channel.age_input {
            return Err(EvalError::AgeInput {
                arg: req.spelling.arg("channel"),
                run: run.config.channel.age_input,
            }
            .into());
        }
        cfg.channel = ch.clone();
    }
    let mut stats = Vec::new();
    let report = match env_kind {
        Environment::Cacc => {
            if let Some(r) = req.init_range {
                cfg.env.init_range = r;
            }
            let mut env = CaccEnv::new(&cfg.env);
            let mut team = load_team_with(run, &cfg, &env)?;
            let report = evaluate_with_progress(&seeds, |chunk| {
                super::evaluate(&mut env, &mut *team, chunk)
            })?;
            let reward = report.summary.reward;
            if !reward.is_finite() {
                return Err(EvalError::NotFinite { reward }.into());
            }
            stats = team.channel_reports();
            Report::Platoon(report)
        }
        Environment::Atsc => {
            let acfg = cfg.atsc_config();
            let mut env = AtscEnv::new(&acfg, &atsc_cache_dir(&run.dir))?;
            let policy = load_team_with(run, &cfg, &env)?;
            let greedy = req.actions == Some(Actions::Greedy);
            Report::Grid(super::atsc::evaluate(&mut env, policy, &seeds, greedy)?)
        }
    };
    if let Some(out) = &req.output {
        let mut value = serde_json::to_value(&report)?;
        if let (Some(obj), Some(ch)) = (value.as_object_mut(), &req.channel)
            && !ch.is_default()
        {
            obj.insert("channel".into(), serde_json::to_value(ch)?);
            obj.insert("channel_stats".into(), serde_json::to_value(&stats)?);
        }
        let json = serde_json::to_string_pretty(&value)?;
        write_atomic(out, json.as_bytes())
            .with_context(|| format!("cannot write the evaluation to {}", out.display()))?;
    }
    Ok(Evaluation {
        report,
        overlapping_training_seed: overlap,
        channel: (!cfg.channel.is_default()).then(|| cfg.channel.clone()),
        channel_stats: stats,
    })
}

/// Evaluate `seeds` through `eval` with progress on stderr for long work
/// ([`super::progress`]); the report equals one call's.
fn evaluate_with_progress(
    seeds: &[u64],
    mut eval: impl FnMut(&[u64]) -> Result<super::Report, crate::env::EnvError>,
) -> Result<super::Report> {
    let episodes = super::progress::on_stderr(seeds, |chunk| eval(chunk).map(|r| r.episodes))?;
    Ok(super::Report {
        summary: super::summarise(&episodes),
        episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req() -> EvalRequest {
        EvalRequest::default()
    }

    #[test]
    fn chunked_evaluation_equals_one_call() {
        // A fake evaluation: the reward of seed s is -s, every 3rd collides.
        let fake = |seeds: &[u64]| -> super::super::Report {
            let episodes: Vec<super::super::EpisodeResult> = seeds
                .iter()
                .map(|&s| super::super::EpisodeResult {
                    seed: s,
                    init_factor: 2.0,
                    reward: -(s as f64),
                    collided: s % 3 == 0,
                    steps: 600,
                    avg_headway: Some(s as f64),
                    avg_velocity: 1.0,
                    measures: crate::eval::measures::Measures {
                        steps: 600,
                        string_l2: Vec::new(),
                        string_linf: Vec::new(),
                        max_string_l2: None,
                        max_string_linf: None,
                        string_stable: None,
                        min_headway: Some(s as f64),
                        min_ttc_s: None,
                        below_safe_headway_s: 0.0,
                        rms_accel: None,
                        rms_jerk: None,
                    },
                })
                .collect();
            super::super::Report {
                summary: super::super::summarise(&episodes),
                episodes,
            }
        };
        let seeds: Vec<u64> = (1..=2500).collect();
        let mut calls = 0;
        let chunked = evaluate_with_progress(&seeds, |c| {
            calls += 1;
            Ok(fake(c))
        })
        .unwrap();
        assert_eq!(chunked, fake(&seeds));
        assert!(calls >= 2, "the first episode is evaluated alone ({calls})");
    }

    #[test]
    fn default_seeds_by_environment() {
        assert_eq!(
            req().seeds(Environment::Cacc).unwrap(),
            (0..50).map(|k| 2000 + 10 * k).collect::<Vec<u64>>()
        );
        let r = EvalRequest {
            episodes: Some(2),
            ..req()
        };
        assert_eq!(r.seeds(Environment::Atsc).unwrap(), vec![10_000, 20_000]);
        assert_eq!(r.seeds(Environment::Cacc).unwrap(), vec![2000, 2010]);
        // Explicit seeds win over the episode count.
        let r = EvalRequest {
            episodes: Some(0),
            seeds: Some(vec![7]),
            ..req()
        };
        assert_eq!(r.seeds(Environment::Cacc).unwrap(), vec![7]);
    }

    #[test]
    fn counts_and_sumo_seeds_are_checked_in_the_callers_spelling() {
        let r = EvalRequest {
            episodes: Some(0),
            ..req()
        };
        assert_eq!(
            r.seeds(Environment::Cacc).unwrap_err().to_string(),
            "--episodes 0 is out of range: allowed 1..=1000000"
        );
        let r = EvalRequest {
            episodes: Some(MAX_EPISODES + 1),
            spelling: Spelling::Keyword,
            ..req()
        };
        assert_eq!(
            r.seeds(Environment::Atsc).unwrap_err().to_string(),
            "episodes 1000001 is out of range: allowed 1..=1000000"
        );
        let r = EvalRequest {
            seeds: Some(vec![]),
            ..req()
        };
        assert_eq!(
            r.seeds(Environment::Cacc).unwrap_err().to_string(),
            "--seeds needs at least one seed"
        );
        // SUMO's seed is an i32; the platoon's is any u64.
        let r = EvalRequest {
            seeds: Some(vec![5, 2_147_483_648]),
            ..req()
        };
        assert_eq!(
            r.seeds(Environment::Atsc).unwrap_err(),
            EvalError::SumoSeed {
                seed: 2_147_483_648
            }
        );
        assert!(r.seeds(Environment::Cacc).is_ok());
        let r = EvalRequest {
            seeds: Some(vec![2_147_483_647]),
            ..req()
        };
        assert!(r.seeds(Environment::Atsc).is_ok());
    }

    #[test]
    fn settings_of_the_other_environment_are_refused() {
        let r = EvalRequest {
            init_range: Some([2.5, 3.5]),
            spelling: Spelling::Keyword,
            ..req()
        };
        assert_eq!(
            r.check(Environment::Atsc).unwrap_err().to_string(),
            "init_range is a platoon setting; this run is on the traffic grid (atsc)"
        );
        r.check(Environment::Cacc).unwrap();
        let r = EvalRequest {
            actions: Some(Actions::Sampled),
            spelling: Spelling::Keyword,
            ..req()
        };
        assert_eq!(
            r.check(Environment::Cacc).unwrap_err().to_string(),
            "greedy=False is for the traffic grid; the platoon's evaluation is always greedy"
        );
        r.check(Environment::Atsc).unwrap();
        // Greedy is what the platoon does anyway.
        let r = EvalRequest {
            actions: Some(Actions::Greedy),
            ..req()
        };
        r.check(Environment::Cacc).unwrap();
    }

    #[test]
    fn init_ranges_are_bounded() {
        for (lo, hi, ok) in [
            (2.5, 3.5, true),
            (1.0, 1.0, true),
            (1.0, MAX_INIT_FACTOR, true),
            (0.0, 1.0, false),
            (-1.0, 1.0, false),
            (2.0, 1.0, false),
            (1.0, 2e6, false),
            (f64::NAN, 1.0, false),
            (1.0, f64::INFINITY, false),
        ] {
            let r = EvalRequest {
                init_range: Some([lo, hi]),
                ..req()
            };
            let got = r.check(Environment::Cacc);
            assert_eq!(got.is_ok(), ok, "{lo},{hi}: {got:?}");
            if let Err(e) = got {
                assert!(e.to_string().starts_with("--init-range "), "{e}");
                assert!(e.to_string().contains("allowed"), "{e}");
            }
        }
    }
}
