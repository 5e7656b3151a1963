//! Statistics for few-seed comparisons, as rliable and marl-eval recommend
//! (Agarwal et al., "Deep RL at the edge of the statistical precipice"):
//! the interquartile mean, percentile bootstrap confidence intervals over
//! seeds, and the probability of improvement. Every resample comes from a
//! seeded RNG, so a report is the same bytes every time.

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Resamples of every bootstrap interval.
pub const BOOTSTRAP_SAMPLES: usize = 2000;

/// The mean (NaN for no values).
pub fn mean(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    x.iter().sum::<f64>() / x.len() as f64
}

/// The interquartile mean: the mean after dropping `floor(n/4)` values at
/// each end of the sorted sample (scipy's `trim_mean(x, 0.25)`, which
/// rliable uses); for fewer than 4 values it is the mean.
pub fn iqm(x: &[f64]) -> f64 {
    let mut v: Vec<f64> = x.to_vec();
    v.sort_by(f64::total_cmp);
    let k = v.len() / 4;
    mean(&v[k..v.len() - k])
}

/// A two-sided percentile interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

/// The `q`-quantile of sorted values, linearly interpolated (numpy's
/// default).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let n = sorted.len();
    if n == 0 {
        return f64::NAN;
    }
    let pos = q * (n - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    if i + 1 < n {
        sorted[i] * (1.0 - f) + sorted[i + 1] * f
    } else {
        sorted[n - 1]
    }
}

/// The 95% percentile bootstrap interval of `stat` over resamples (with
/// replacement, same size) of each of `groups`, drawn from an RNG seeded
/// with `seed`. With several groups (strata) each is resampled on its own
/// and `stat` sees them side by side: rliable's stratified bootstrap.
pub fn bootstrap(groups: &[&[f64]], seed: u64, stat: impl Fn(&[Vec<f64>]) -> f64) -> Interval {
    if groups.iter().any(|g| g.is_empty()) {
        return Interval {
            lo: f64::NAN,
            hi: f64::NAN,
        };
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut bufs: Vec<Vec<f64>> = groups.iter().map(|g| vec![0.0; g.len()]).collect();
    let mut stats = Vec::with_capacity(BOOTSTRAP_SAMPLES);
    for _ in 0..BOOTSTRAP_SAMPLES {
        for (b, g) in bufs.iter_mut().zip(groups) {
            for v in b.iter_mut() {
                *v = g[rng.random_range(0..g.len())];
            }
        }
        stats.push(stat(&bufs));
    }
    stats.sort_by(f64::total_cmp);
    Interval {
        lo: quantile(&stats, 0.025),
        hi: quantile(&stats, 0.975),
    }
}

/// 95% bootstrap interval of the mean of `x`.
pub fn mean_interval(x: &[f64], seed: u64) -> Interval {
    bootstrap(&[x], seed, |b| mean(&b[0]))
}

/// 95% bootstrap interval of the interquartile mean of `x`.
pub fn iqm_interval(x: &[f64], seed: u64) -> Interval {
    bootstrap(&[x], seed, |b| iqm(&b[0]))
}

/// 95% bootstrap interval of `mean(a) - mean(b)` (each resampled on its
/// own: the seeds of two settings are independent runs).
pub fn difference_interval(a: &[f64], b: &[f64], seed: u64) -> Interval {
    bootstrap(&[a, b], seed, |s| mean(&s[0]) - mean(&s[1]))
}

/// The probability that a run of `a` beats a run of `b`:
/// `P(X > Y) + P(X = Y) / 2` over all pairs (the Mann-Whitney statistic
/// divided by the number of pairs; rliable's probability of improvement).
pub fn probability_of_improvement(a: &[f64], b: &[f64]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    let mut wins = 0.0;
    for &x in a {
        for &y in b {
            wins += if x > y {
                1.0
            } else if x == y {
                0.5
            } else {
                0.0
            };
        }
    }
    wins / (a.len() * b.len()) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_drops_a_quarter_at_each_end() {
        // 8 values: drop 2 at each end, mean of the middle 4.
        let x = [100.0, 1.0, 2.0, 3.0, 4.0, -50.0, 5.0, 6.0];
        assert_eq!(iqm(&x), (2.0 + 3.0 + 4.0 + 5.0) / 4.0);
        // 5 values: drop 1 at each end.
        assert_eq!(iqm(&[9.0, 1.0, 2.0, 3.0, -9.0]), 2.0);
        // 3 values: nothing dropped.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
    }

    #[test]
    fn quantile_interpolates_like_numpy() {
        let s = [1.0, 2.0, 3.0, 4.0];
        // numpy.quantile([1,2,3,4], 0.025) = 1.075, 0.975 -> 3.925.
        assert!((quantile(&s, 0.025) - 1.075).abs() < 1e-12);
        assert!((quantile(&s, 0.975) - 3.925).abs() < 1e-12);
    }

    #[test]
    fn bootstrap_of_a_constant_is_a_point() {
        let i = mean_interval(&[2.5; 6], 1);
        assert_eq!((i.lo, i.hi), (2.5, 2.5));
    }

    #[test]
    fn bootstrap_interval_brackets_the_mean_and_has_the_normal_width() {
        // 40 values 0..39: mean 19.5, standard error sd/sqrt(n) with
        // sd = sqrt((n^2 - 1)/12) (population) = 11.54, se = 1.826; the
        // 95% interval is about +-1.96 se = +-3.58.
        let x: Vec<f64> = (0..40).map(f64::from).collect();
        let i = mean_interval(&x, 7);
        assert!(i.lo < 19.5 && 19.5 < i.hi);
        let half = (i.hi - i.lo) / 2.0;
        assert!((half - 3.58).abs() < 0.6, "half width {half}");
        // Seeded: the same interval again.
        assert_eq!(mean_interval(&x, 7), i);
    }

    #[test]
    fn difference_interval_excludes_zero_for_separated_groups() {
        let a = [10.0, 11.0, 12.0, 13.0];
        let b = [0.0, 1.0, 2.0, 3.0];
        let i = difference_interval(&a, &b, 3);
        assert!(i.lo > 5.0 && i.hi < 15.0, "{i:?}");
        let j = difference_interval(&a, &a, 3);
        assert!(j.lo < 0.0 && j.hi > 0.0);
    }

    #[test]
    fn probability_of_improvement_counts_pairs() {
        // a wins 2 of the 4 pairs and ties 1 (counted half).
        assert_eq!(probability_of_improvement(&[2.0, 3.0], &[1.0, 3.0]), 0.625);
        assert_eq!(probability_of_improvement(&[5.0], &[1.0, 2.0]), 1.0);
        assert!(probability_of_improvement(&[], &[1.0]).is_nan());
    }
}
