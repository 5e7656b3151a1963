//! Evaluation on the traffic grid (docs/model.md section 9): one episode per test
//! seed (10000, 20000, ...), actions sampled from the policy as the
//! reference evaluates (greedy as an option), reporting the mean per-step
//! global reward and the traffic metrics SUMO gives (queue, waiting time,
//! trip delay, arrivals).

use serde::Serialize;

use crate::algo::team::{Policy, SampledPolicy, greedy_episode};
use crate::env::EnvError;
use crate::env::atsc::{AtscEnv, EpisodeMetrics};

/// The reference's ATSC test seeds: 10000, 20000, ... (`episodes` of them).
pub fn default_seeds(episodes: usize) -> Vec<u64> {
    (1..=episodes as u64).map(|k| 10_000 * k).collect()
}

/// One evaluation episode.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EpisodeResult {
    pub seed: u64,
    /// Mean per-step global reward (minus the halting vehicles).
    pub reward: f64,
    pub steps: usize,
    #[serde(flatten)]
    pub metrics: EpisodeMetrics,
}

/// Means over the episodes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    pub reward: f64,
    /// Average queue length per controlled-lane entry [vehicles].
    pub avg_queue: f64,
    /// Average intersection waiting time [s].
    pub avg_wait_s: f64,
    /// Average trip delay (time loss) [s].
    pub avg_trip_delay_s: f64,
    /// Average trip duration [s].
    pub avg_trip_duration_s: f64,
    /// Average arrived vehicles per episode.
    pub arrived: f64,
    pub episodes: usize,
    /// Whether actions were sampled (the reference) or greedy.
    pub sampled: bool,
}

/// What `eval.json` holds.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    pub summary: Summary,
    pub episodes: Vec<EpisodeResult>,
}

/// Run one episode per seed with `policy` (sampled unless `greedy`; the
/// sampling RNG is seeded with the episode seed), with progress on stderr
/// when it takes long ([`super::progress`]).
pub fn evaluate(
    env: &mut AtscEnv,
    policy: Box<dyn Policy>,
    seeds: &[u64],
    greedy: bool,
) -> Result<Report, EnvError> {
    env.set_record_metrics(true);
    let mut sampled = SampledPolicy::new(policy);
    let episodes = super::progress::on_stderr(seeds, |chunk| {
        chunk
            .iter()
            .map(|&seed| episode(env, &mut sampled, seed, greedy))
            .collect::<Result<Vec<_>, _>>()
    })?;
    Ok(Report {
        summary: summarise(&episodes, !greedy),
        episodes,
    })
}

/// One evaluation episode on `seed`; the episode is finished (SUMO's
/// files read and removed) whether it succeeds or not.
fn episode(
    env: &mut AtscEnv,
    sampled: &mut SampledPolicy,
    seed: u64,
    greedy: bool,
) -> Result<EpisodeResult, EnvError> {
    sampled.seed(seed);
    let out = if greedy {
        greedy_episode(env, sampled.inner_mut(), seed, |_| {})
    } else {
        greedy_episode(env, sampled, seed, |_| {})
    };
    let out = match out {
        Ok(o) => o,
        Err(e) => {
            let _ = env.finish_episode();
            return Err(e);
        }
    };
    let metrics = env
        .finish_episode()?
        .ok_or_else(|| EnvError::Simulator("the episode recorded no traffic metrics".into()))?;
    Ok(EpisodeResult {
        seed,
        reward: out.reward,
        steps: out.steps,
        metrics,
    })
}

/// The means of `episodes`.
pub fn summarise(episodes: &[EpisodeResult], sampled: bool) -> Summary {
    let n = episodes.len();
    let mean = |f: &dyn Fn(&EpisodeResult) -> f64| {
        if n == 0 {
            f64::NAN
        } else {
            episodes.iter().map(f).sum::<f64>() / n as f64
        }
    };
    Summary {
        reward: mean(&|e| e.reward),
        avg_queue: mean(&|e| e.metrics.avg_queue),
        avg_wait_s: mean(&|e| e.metrics.avg_wait_s),
        avg_trip_delay_s: mean(&|e| e.metrics.avg_trip_delay_s),
        avg_trip_duration_s: mean(&|e| e.metrics.avg_trip_duration_s),
        arrived: mean(&|e| e.metrics.arrived as f64),
        episodes: n,
        sampled,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(reward: f64, queue: f64, arrived: usize) -> EpisodeResult {
        EpisodeResult {
            seed: 0,
            reward,
            steps: 720,
            metrics: EpisodeMetrics {
                seconds: 3600,
                avg_queue: queue,
                avg_wait_s: 2.0 * queue,
                arrived,
                avg_trip_duration_s: 100.0,
                avg_trip_delay_s: 40.0 + queue,
                avg_trip_wait_s: 10.0,
            },
        }
    }

    #[test]
    fn reference_test_seeds() {
        assert_eq!(default_seeds(3), vec![10_000, 20_000, 30_000]);
        assert_eq!(default_seeds(10)[9], 100_000);
    }

    #[test]
    fn summary_is_the_mean_of_the_episodes() {
        let s = summarise(&[ep(-100.0, 1.0, 3000), ep(-300.0, 3.0, 3500)], true);
        assert_eq!((s.reward, s.avg_queue, s.avg_wait_s), (-200.0, 2.0, 4.0));
        assert_eq!((s.avg_trip_delay_s, s.arrived), (42.0, 3250.0));
        assert_eq!((s.episodes, s.sampled), (2, true));
    }
}
