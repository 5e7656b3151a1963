//! Training speed without writing files (`macacc bench`): on the platoon,
//! steps per second of fresh runs; on the traffic grid, one training
//! episode against plain `sumo` for the same simulated time.

use anyhow::{Context, Result, anyhow};
use std::fmt;
use std::time::Instant;
use thiserror::Error;

use crate::config::{Config, Environment};
use crate::env::atsc::episodes::TrainingEnv;
use crate::env::atsc::{
    AtscEnv, default_cache_dir, replay_programs, time_plain_sumo, time_plain_sumo_with,
};
use crate::env::cacc::CaccEnv;
use crate::request::Spelling;
use crate::train::Trainer;

/// The platoon's steps per run when the request gives none.
pub const DEFAULT_STEPS: u64 = 100_000;

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchRequest {
    /// The run's configuration (validated by [`run`]).
    pub config: Config,
    /// The platoon: steps per run; absent: [`DEFAULT_STEPS`] (the
    /// configuration's `train.steps` is a full run's, far too long). The
    /// traffic grid always times one episode.
    pub steps: Option<u64>,
    /// Timed repetitions (a fresh run each), >= 1.
    pub repeats: usize,
    pub spelling: Spelling,
}

#[derive(Debug, Error, PartialEq)]
pub enum BenchError {
    #[error("{arg} {value} is out of range: allowed an integer >= 1")]
    Repeats { arg: String, value: usize },
}

/// The medians of a benchmark (its one-line summary is its `Display`).
#[derive(Debug, Clone, PartialEq)]
pub enum BenchReport {
    Platoon {
        config: Config,
        threads: usize,
        /// Steps per second of each repeat, ascending.
        rates: Vec<f64>,
    },
    Grid {
        config: Config,
        threads: usize,
        /// Medians: the training episode, plain sumo replaying its signal
        /// timings, plain sumo with the network's programs [s], and the
        /// learner's share of the episode.
        episode_s: f64,
        replay_s: f64,
        own_s: f64,
        learner_share: f64,
    },
}

/// Run the benchmark; `log` gets one line per repeat.
pub fn run(req: &BenchRequest, log: &mut dyn FnMut(String)) -> Result<BenchReport> {
    if req.repeats == 0 {
        return Err(BenchError::Repeats {
            arg: req.spelling.arg("repeats"),
            value: req.repeats,
        }
        .into());
    }
    let mut cfg = req.config.clone();
    if cfg.environment == Environment::Cacc {
        cfg.train.steps = req.steps.unwrap_or(DEFAULT_STEPS);
    }
    cfg.validate()?;
    match cfg.environment {
        Environment::Cacc => platoon(cfg.resolved(), req.repeats, log),
        Environment::Atsc => grid(cfg.resolved(), req.repeats, log),
    }
}

fn platoon(cfg: Config, repeats: usize, log: &mut dyn FnMut(String)) -> Result<BenchReport> {
    let mut rates = Vec::with_capacity(repeats);
    for r in 0..repeats {
        let env = CaccEnv::new(&cfg.env);
        let mut t = Trainer::new(cfg.clone(), env)?;
        let start = Instant::now();
        while !t.finished() {
            t.advance()?;
        }
        t.flush()?;
        let secs = start.elapsed().as_secs_f64();
        let rate = t.step() as f64 / secs;
        log(format!(
            "run {}: {} steps in {secs:.2} s = {rate:.0} steps/s",
            r + 1,
            t.step()
        ));
        rates.push(rate);
    }
    rates.sort_by(f64::total_cmp);
    Ok(BenchReport::Platoon {
        config: cfg,
        threads: rayon::current_num_threads(),
        rates,
    })
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Per repeat one training episode (the learner on the SUMO grid), then
/// plain `sumo` for the same simulated time and seed twice: with static
/// programs replaying the episode's signal timings (the same simulation:
/// the speed target's baseline) and with the network's own programs.
fn grid(mut cfg: Config, repeats: usize, log: &mut dyn FnMut(String)) -> Result<BenchReport> {
    use std::sync::atomic::Ordering;
    let atsc = cfg.atsc_config();
    cfg.train.steps = atsc.episode_steps as u64;
    let cache = default_cache_dir();
    let seed = cfg.training_seed(0);
    let programs = std::env::temp_dir().join(format!("macacc-replay-{}.xml", std::process::id()));
    let (mut episode, mut replay, mut own, mut share) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for r in 0..repeats {
        let mut env = TrainingEnv::new(AtscEnv::new(&atsc, &cache)?);
        let nanos = env.env_nanos();
        let actions_log = env.action_log();
        let mut t = Trainer::without_tests(cfg.clone(), Box::new(env))?;
        let start = Instant::now();
        t.advance()?;
        let secs = start.elapsed().as_secs_f64();
        let env_secs = nanos.load(Ordering::Relaxed) as f64 / 1e9;
        let actions = actions_log
            .lock()
            .map_err(|_| anyhow!("the action log is poisoned"))?;
        std::fs::write(&programs, replay_programs(&atsc, &actions)?)
            .with_context(|| format!("cannot write {}", programs.display()))?;
        let same = time_plain_sumo_with(&atsc, &cache, seed, Some(&programs), None);
        let _ = std::fs::remove_file(&programs);
        let same = same?.as_secs_f64();
        let sumo = time_plain_sumo(&atsc, &cache, seed)?.as_secs_f64();
        let learner = ((secs - env_secs) / secs).max(0.0);
        log(format!(
            "run {}: training episode {secs:.2} s (environment {env_secs:.2} s, learner {:.1}%), plain sumo with the episode's timings {same:.2} s, with the network's own programs {sumo:.2} s",
            r + 1,
            100.0 * learner
        ));
        episode.push(secs);
        replay.push(same);
        own.push(sumo);
        share.push(learner);
    }
    Ok(BenchReport::Grid {
        config: cfg,
        threads: rayon::current_num_threads(),
        episode_s: median(&mut episode),
        replay_s: median(&mut replay),
        own_s: median(&mut own),
        learner_share: median(&mut share),
    })
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BenchReport::Platoon {
                config: cfg,
                threads,
                rates,
            } => {
                let (lo, hi) = (rates[0], rates[rates.len() - 1]);
                let med = rates[rates.len() / 2];
                write!(
                    f,
                    "{} {} vehicles={} steps={} threads={threads}: steps/s min {lo:.0} median {med:.0} max {hi:.0}; 1M steps ~ {:.1} s",
                    cfg.train.algorithm,
                    cfg.env.scenario,
                    cfg.env.vehicles,
                    cfg.train.steps,
                    1e6 / med
                )
            }
            BenchReport::Grid {
                config: cfg,
                threads,
                episode_s: e,
                replay_s: p,
                own_s: o,
                learner_share: l,
            } => {
                let atsc = cfg.atsc_config();
                write!(
                    f,
                    "{} atsc {} s simulated, {} steps, threads={threads}: median training episode {e:.2} s, plain sumo with its signal timings {p:.2} s, ratio {:.3} (target <= 1.15); learner share {:.1}% (target < 10%); plain sumo with the network's own programs {o:.2} s",
                    cfg.train.algorithm,
                    atsc.episode_s(),
                    atsc.episode_steps,
                    e / p,
                    100.0 * l
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> BenchRequest {
        let mut config = Config::default();
        config.env.vehicles = 2;
        BenchRequest {
            config,
            // Two 600-step episodes (a run ends at an episode's end).
            steps: Some(1200),
            repeats: 2,
            spelling: Spelling::Flag,
        }
    }

    #[test]
    fn repeats_must_be_positive() {
        let req = BenchRequest {
            repeats: 0,
            spelling: Spelling::Keyword,
            ..small()
        };
        let e = run(&req, &mut |_| {}).unwrap_err();
        assert_eq!(
            e.to_string(),
            "repeats 0 is out of range: allowed an integer >= 1"
        );
    }

    #[test]
    fn platoon_runs_the_requested_steps_per_repeat() {
        let mut lines = Vec::new();
        let r = run(&small(), &mut |l| lines.push(l)).unwrap();
        assert_eq!(lines.len(), 2);
        assert!(
            lines.iter().all(|l| l.contains(" 1200 steps in ")),
            "{lines:?}"
        );
        let BenchReport::Platoon { rates, config, .. } = &r else {
            panic!("not a platoon report: {r:?}");
        };
        assert_eq!(config.train.steps, 1200);
        assert!(rates.len() == 2 && rates[0] <= rates[1] && rates[0] > 0.0);
        let text = r.to_string();
        assert!(
            text.starts_with("macacc catchup vehicles=2 steps=1200 threads="),
            "{text}"
        );
    }
}
