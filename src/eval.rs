//! Evaluation (docs/model.md section 7): greedy episodes in test mode on fixed seeds
//! disjoint from training; per episode the mean per-step global reward, and
//! over collision-free episodes the average headway (vehicles 2..N) and
//! velocity (all vehicles), over every recorded step (t = 0 included).

pub mod atsc;
pub mod measures;
pub mod progress;
pub mod request;

use serde::Serialize;

use crate::algo::team::{Policy, greedy_episode};
use crate::env::cacc::CaccEnv;
use crate::env::{EnvError, MultiAgentEnv};
use measures::{Constants, Measures, MeasuresSummary, Recorder};

/// The reference's evaluation seeds: 2000, 2010, ..., 50 of them by default.
pub fn default_seeds(episodes: usize) -> Vec<u64> {
    (0..episodes as u64).map(|k| 2000 + 10 * k).collect()
}

/// One evaluation episode.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EpisodeResult {
    pub seed: u64,
    pub init_factor: f64,
    pub reward: f64,
    pub collided: bool,
    pub steps: usize,
    /// Mean headway of vehicles 2..N (None for a single vehicle).
    pub avg_headway: Option<f64>,
    pub avg_velocity: f64,
    /// String stability, safety and comfort (docs/measures.md).
    pub measures: Measures,
}

/// The table row.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// Mean episode reward over all episodes.
    pub reward: f64,
    /// Over collision-free episodes (None if there are none).
    pub avg_headway: Option<f64>,
    pub avg_velocity: Option<f64>,
    /// Episodes with a collision.
    pub collisions: usize,
    pub episodes: usize,
    /// String stability, safety and comfort over collision-free episodes.
    pub measures: MeasuresSummary,
}

/// What `eval.json` holds.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    pub summary: Summary,
    pub episodes: Vec<EpisodeResult>,
}

/// Run one greedy episode per seed.
pub fn evaluate(
    env: &mut CaccEnv,
    team: &mut dyn Policy,
    seeds: &[u64],
) -> Result<Report, EnvError> {
    let n = env.n_agents();
    let c = env.config();
    let consts = Constants {
        dt: c.dt,
        v_star: c.v_star,
        h_safe: c.h_c,
    };
    let mut episodes = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let (mut h_sum, mut v_sum, mut rows) = (0.0, 0.0, 0usize);
        let mut rec = Recorder::new(n);
        let out = greedy_episode(env, team, seed, |e: &CaccEnv| {
            h_sum += e.headways()[1..].iter().sum::<f64>();
            v_sum += e.speeds().iter().sum::<f64>();
            rows += 1;
            let v0 = e.lead_profile()[e.t()];
            rec.push(
                e.headways(),
                e.speeds(),
                e.accelerations(),
                v0,
                e.collided(),
            );
        })?;
        episodes.push(EpisodeResult {
            seed,
            init_factor: env.init_factor(),
            reward: out.reward,
            collided: out.collided,
            steps: out.steps,
            avg_headway: (n > 1).then(|| h_sum / (rows * (n - 1)) as f64),
            avg_velocity: v_sum / (rows * n) as f64,
            measures: rec.measures(consts),
        });
    }
    Ok(Report {
        summary: summarise(&episodes),
        episodes,
    })
}

/// The OVM action: `alpha = beta = 0.5`, the optimal velocity model with
/// both of its terms (docs/measures.md, "The OVM baseline").
pub const OVM_ACTION: usize = 3;

/// A policy that takes one action everywhere, always: the classical
/// controller without learning.
#[derive(Debug, Clone, Copy)]
pub struct FixedAction(pub usize);

impl Policy for FixedAction {
    fn reset(&mut self) {}
    fn choose(&mut self, _: &dyn MultiAgentEnv, actions: &mut [usize]) {
        actions.fill(self.0);
    }
    fn set_params(&mut self, _: &[&[f32]]) {}
}

/// The OVM baseline on `seeds`: [`evaluate`] with [`OVM_ACTION`] fixed.
pub fn evaluate_ovm(env: &mut CaccEnv, seeds: &[u64]) -> Result<Report, EnvError> {
    evaluate(env, &mut FixedAction(OVM_ACTION), seeds)
}

/// The summary of a set of episodes.
pub fn summarise(episodes: &[EpisodeResult]) -> Summary {
    let mean = |xs: Vec<f64>| (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64);
    let safe: Vec<&EpisodeResult> = episodes.iter().filter(|e| !e.collided).collect();
    Summary {
        reward: mean(episodes.iter().map(|e| e.reward).collect()).unwrap_or(f64::NAN),
        avg_headway: mean(safe.iter().filter_map(|e| e.avg_headway).collect()),
        avg_velocity: mean(safe.iter().map(|e| e.avg_velocity).collect()),
        collisions: episodes.len() - safe.len(),
        episodes: episodes.len(),
        measures: measures::summarise(safe.iter().map(|e| &e.measures)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(reward: f64, collided: bool, h: f64, v: f64) -> EpisodeResult {
        EpisodeResult {
            seed: 0,
            init_factor: 2.0,
            reward,
            collided,
            steps: 600,
            avg_headway: Some(h),
            avg_velocity: v,
            measures: Recorder::new(2).measures(Constants {
                dt: 0.1,
                v_star: 15.0,
                h_safe: 10.0,
            }),
        }
    }

    #[test]
    fn summary_excludes_collisions_from_headway_and_velocity() {
        let s = summarise(&[
            ep(-10.0, false, 20.0, 15.0),
            ep(-1000.0, true, 2.0, 30.0),
            ep(-20.0, false, 22.0, 16.0),
        ]);
        assert_eq!(s.reward, -1030.0 / 3.0);
        assert_eq!(s.avg_headway, Some(21.0));
        assert_eq!(s.avg_velocity, Some(15.5));
        assert_eq!((s.collisions, s.episodes), (1, 3));
        let s = summarise(&[ep(-1000.0, true, 2.0, 30.0)]);
        assert_eq!((s.avg_headway, s.avg_velocity), (None, None));
    }

    #[test]
    fn reference_seeds() {
        let s = default_seeds(50);
        assert_eq!((s[0], s[1], s[49], s.len()), (2000, 2010, 2490, 50));
    }
}
