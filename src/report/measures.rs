//! String stability, safety and comfort in the report (docs/measures.md):
//! a group's measures over its seeds, and the OVM baseline (the classical
//! controller without learning) evaluated on the same seeds as the runs.

use super::load::Run;
use crate::env::cacc::CaccEnv;
use crate::eval::measures::MeasuresSummary;
use crate::run::RunDir;

/// The OVM baseline's row label.
pub const OVM_LABEL: &str = "OVM (no learning)";

/// A group's measures over its seeds' evaluation summaries.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Agg {
    /// Seeds (evaluations) that have measures.
    pub seeds: usize,
    /// String-stable and collision-free episodes, summed over seeds.
    pub stable: usize,
    pub episodes: usize,
    /// Means over seeds of the per-seed means.
    pub max_l2: Option<f64>,
    pub max_linf: Option<f64>,
    pub below_s: Option<f64>,
    pub rms_accel: Option<f64>,
    pub rms_jerk: Option<f64>,
    /// The smallest over seeds.
    pub min_headway: Option<f64>,
    pub min_ttc_s: Option<f64>,
    /// Per follower position (vehicle k + 2): mean, min and max over seeds
    /// of the mean L2 ratio (None where no seed has one).
    pub by_position: Vec<Option<(f64, f64, f64)>>,
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, k) = xs.fold((0.0, 0usize), |(s, k), x| (s + x, k + 1));
    (k > 0).then(|| s / k as f64)
}

/// Aggregate per-seed summaries (None when there are none).
pub fn aggregate(ms: &[&MeasuresSummary]) -> Option<Agg> {
    if ms.is_empty() {
        return None;
    }
    let positions = ms
        .iter()
        .map(|m| m.string_l2_by_position.len())
        .max()
        .unwrap_or(0);
    let by_position = (0..positions)
        .map(|p| {
            let xs: Vec<f64> = ms
                .iter()
                .filter_map(|m| m.string_l2_by_position.get(p).copied().flatten())
                .collect();
            let lo = xs.iter().copied().reduce(f64::min)?;
            let hi = xs.iter().copied().reduce(f64::max)?;
            Some((mean(xs.iter().copied())?, lo, hi))
        })
        .collect();
    Some(Agg {
        seeds: ms.len(),
        stable: ms.iter().map(|m| m.string_stable).sum(),
        episodes: ms.iter().map(|m| m.episodes).sum(),
        max_l2: mean(ms.iter().filter_map(|m| m.max_string_l2)),
        max_linf: mean(ms.iter().filter_map(|m| m.max_string_linf)),
        below_s: mean(ms.iter().filter_map(|m| m.below_safe_headway_s)),
        rms_accel: mean(ms.iter().filter_map(|m| m.rms_accel)),
        rms_jerk: mean(ms.iter().filter_map(|m| m.rms_jerk)),
        min_headway: ms.iter().filter_map(|m| m.min_headway).reduce(f64::min),
        min_ttc_s: ms.iter().filter_map(|m| m.min_ttc_s).reduce(f64::min),
        by_position,
    })
}

/// The measures of `runs`' evaluation `eval` (runs without measures, made
/// before they existed, are left out).
pub fn of_runs(runs: &[&Run], eval: &str) -> Option<Agg> {
    let ms: Vec<&MeasuresSummary> = runs
        .iter()
        .filter_map(|r| r.evals.get(eval)?.summary.measures.as_ref())
        .collect();
    aggregate(&ms)
}

/// The OVM baseline's evaluation on the platoon of the first of `runs`
/// that has an evaluation `eval` with episodes, on that evaluation's seeds
/// (which, with the run's initial-condition range, give the same initial
/// conditions). Returns its measures and `(collisions, episodes)`; None
/// when no run fits or its configuration cannot be read.
pub fn ovm(runs: &[&Run], eval: &str) -> Option<(Agg, usize, usize)> {
    let (run, e) = runs.iter().find_map(|r| {
        let e = r.evals.get(eval)?;
        (!e.episodes.is_empty()).then_some((r, e))
    })?;
    let cfg = RunDir::open(&run.dir).ok()?.config;
    let mut env = CaccEnv::new(&cfg.env);
    let seeds: Vec<u64> = e.episodes.iter().map(|ep| ep.seed).collect();
    let rep = crate::eval::evaluate_ovm(&mut env, &seeds).ok()?;
    let s = rep.summary;
    Some((aggregate(&[&s.measures])?, s.collisions, s.episodes))
}

/// A number with two decimals, or "-".
fn f2(x: Option<f64>) -> String {
    match x {
        Some(v) if v.is_finite() => format!("{v:.2}"),
        _ => "-".into(),
    }
}

/// The measure columns' names, in [`cells`]' order.
pub const COLUMNS: [&str; 8] = [
    "String-stable",
    "Max ratio L2",
    "Max ratio Linf",
    "Min headway [m]",
    "Min TTC [s]",
    "Below h_c [s]",
    "RMS accel [m/s^2]",
    "RMS jerk [m/s^3]",
];

/// The measure cells of one row ("-" throughout without measures).
pub fn cells(a: Option<&Agg>) -> Vec<String> {
    match a {
        None => vec!["-".into(); COLUMNS.len()],
        Some(a) => vec![
            format!("{}/{}", a.stable, a.episodes),
            f2(a.max_l2),
            f2(a.max_linf),
            f2(a.min_headway),
            f2(a.min_ttc_s),
            f2(a.below_s),
            f2(a.rms_accel),
            f2(a.rms_jerk),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(stable: usize, max_l2: f64, min_h: f64, pos: Vec<Option<f64>>) -> MeasuresSummary {
        MeasuresSummary {
            episodes: 10,
            string_stable: stable,
            max_string_l2: Some(max_l2),
            max_string_linf: None,
            string_l2_by_position: pos,
            min_headway: Some(min_h),
            min_ttc_s: None,
            below_safe_headway_s: Some(1.0),
            rms_accel: Some(0.5),
            rms_jerk: Some(2.0),
        }
    }

    #[test]
    fn seeds_aggregate_by_hand() {
        let a = summary(4, 1.2, 9.0, vec![Some(0.8), Some(1.0)]);
        let b = summary(6, 0.8, 7.5, vec![Some(0.6), None]);
        let g = aggregate(&[&a, &b]).unwrap();
        assert_eq!((g.seeds, g.stable, g.episodes), (2, 10, 20));
        assert!((g.max_l2.unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(g.min_headway, Some(7.5));
        assert_eq!(g.min_ttc_s, None);
        assert!((g.by_position[0].unwrap().0 - 0.7).abs() < 1e-12);
        assert_eq!(
            (g.by_position[0].unwrap().1, g.by_position[0].unwrap().2),
            (0.6, 0.8)
        );
        assert_eq!(g.by_position[1], Some((1.0, 1.0, 1.0)));
        assert_eq!(
            cells(Some(&g)),
            ["10/20", "1.00", "-", "7.50", "-", "1.00", "0.50", "2.00"]
        );
        assert_eq!(aggregate(&[]), None);
        assert_eq!(cells(None), vec!["-"; 8]);
    }
}
