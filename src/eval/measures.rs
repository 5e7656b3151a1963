//! String-stability, safety and comfort measures of one platoon episode
//! (docs/measures.md), from its recorded states. Pure arithmetic on the
//! recorded headways, speeds and accelerations, so that each measure is
//! checked against hand-computed trajectories.
//!
//! An episode that ends in a collision is measured up to and including the
//! step at which the collision was detected: after it the platoon's
//! dynamics are frozen (docs/model.md section 1), and the frozen steps would
//! only dilute the means.

use serde::{Deserialize, Serialize};

/// The constants the measures need (taken from the platoon's settings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Constants {
    /// Control interval dt [s].
    pub dt: f64,
    /// The equilibrium speed v* [m/s] the speed deviation is taken from.
    pub v_star: f64,
    /// The safe headway h_c [m] (the training reward's safety threshold).
    pub h_safe: f64,
}

/// The recorded states of one episode, t = 0 first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recorder {
    n: usize,
    /// Per recorded step: headways, speeds, accelerations (vehicle 1 first)
    /// and the virtual lead vehicle's speed.
    h: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
    u: Vec<Vec<f64>>,
    v0: Vec<f64>,
    /// Set once a collided state was recorded: later states are ignored.
    closed: bool,
}

impl Recorder {
    pub fn new(n: usize) -> Self {
        Self {
            n,
            ..Self::default()
        }
    }

    /// Record one step's state; `collided` says the state holds a collision
    /// (it is recorded, and nothing after it).
    pub fn push(&mut self, h: &[f64], v: &[f64], u: &[f64], v0: f64, collided: bool) {
        if self.closed {
            return;
        }
        debug_assert!(h.len() == self.n && v.len() == self.n && u.len() == self.n);
        self.h.push(h.to_vec());
        self.v.push(v.to_vec());
        self.u.push(u.to_vec());
        self.v0.push(v0);
        self.closed = collided;
    }

    /// Recorded steps (t = 0 included).
    pub fn len(&self) -> usize {
        self.h.len()
    }

    pub fn is_empty(&self) -> bool {
        self.h.is_empty()
    }

    /// The episode's measures (an empty recording gives empty measures).
    pub fn measures(&self, c: Constants) -> Measures {
        let n = self.n;
        let steps = self.len();
        // Speed deviation from the equilibrium speed, per vehicle: its L2
        // norm over the recorded steps and its largest magnitude.
        let mut l2 = vec![0.0f64; n];
        let mut linf = vec![0.0f64; n];
        for v in &self.v {
            for i in 0..n {
                let e = v[i] - c.v_star;
                l2[i] += e * e;
                linf[i] = linf[i].max(e.abs());
            }
        }
        let l2: Vec<f64> = l2.into_iter().map(f64::sqrt).collect();
        let ratio = |num: f64, den: f64| (den > 0.0).then(|| num / den);
        let string_l2: Vec<Option<f64>> = (1..n).map(|i| ratio(l2[i], l2[i - 1])).collect();
        let string_linf: Vec<Option<f64>> = (1..n).map(|i| ratio(linf[i], linf[i - 1])).collect();
        let max = |r: &[Option<f64>]| r.iter().flatten().copied().reduce(f64::max);
        // Compared on the norms, not the ratios, so that an undisturbed
        // follower of an undisturbed predecessor (0 <= 0) is stable and a
        // disturbed follower of an undisturbed one (x > 0) is not.
        let stable = (1..n).all(|i| l2[i] <= l2[i - 1]);

        let mut min_h = f64::INFINITY;
        let mut min_ttc = f64::INFINITY;
        let mut below = 0usize;
        for t in 0..steps {
            let (h, v) = (&self.h[t], &self.v[t]);
            min_h = h.iter().copied().fold(min_h, f64::min);
            if h.iter().any(|&x| x < c.h_safe) {
                below += 1;
            }
            for i in 0..n {
                let v_pred = if i == 0 { self.v0[t] } else { v[i - 1] };
                let closing = v[i] - v_pred;
                if closing > 0.0 {
                    min_ttc = min_ttc.min(h[i] / closing);
                }
            }
        }

        // Accelerations applied in steps 1..; t = 0 holds no applied one.
        let (mut a2, mut na) = (0.0, 0usize);
        for u in self.u.iter().skip(1) {
            a2 += u.iter().map(|x| x * x).sum::<f64>();
            na += n;
        }
        // Jerk between consecutive applied accelerations (steps 2..).
        let (mut j2, mut nj) = (0.0, 0usize);
        for t in 2..steps {
            for i in 0..n {
                let j = (self.u[t][i] - self.u[t - 1][i]) / c.dt;
                j2 += j * j;
            }
            nj += n;
        }
        let rms = |s: f64, k: usize| (k > 0).then(|| (s / k as f64).sqrt());

        Measures {
            steps,
            string_l2: string_l2.clone(),
            string_linf: string_linf.clone(),
            max_string_l2: max(&string_l2),
            max_string_linf: max(&string_linf),
            string_stable: (n > 1).then_some(stable),
            min_headway: min_h.is_finite().then_some(min_h),
            min_ttc_s: min_ttc.is_finite().then_some(min_ttc),
            below_safe_headway_s: below as f64 * c.dt,
            rms_accel: rms(a2, na),
            rms_jerk: rms(j2, nj),
        }
    }
}

/// One episode's measures (docs/measures.md); `None` where a measure is
/// undefined (no predecessor deviation, never closing in, too few steps).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Measures {
    /// Recorded steps measured (t = 0 up to the collision or the end).
    pub steps: usize,
    /// Per follower (vehicles 2..N): ||e_i||_2 / ||e_{i-1}||_2.
    pub string_l2: Vec<Option<f64>>,
    /// Per follower: ||e_i||_inf / ||e_{i-1}||_inf.
    pub string_linf: Vec<Option<f64>>,
    /// The largest ratio of the platoon.
    pub max_string_l2: Option<f64>,
    pub max_string_linf: Option<f64>,
    /// Every follower's L2 norm at most its predecessor's (None for N = 1).
    pub string_stable: Option<bool>,
    /// Smallest headway of any vehicle at any step [m].
    pub min_headway: Option<f64>,
    /// Smallest time-to-collision h_i / (v_i - v_{i-1}) over closing
    /// vehicles [s] (None if no vehicle ever closes in).
    pub min_ttc_s: Option<f64>,
    /// Time during which some vehicle's headway is below h_c [s].
    pub below_safe_headway_s: f64,
    /// RMS of the applied accelerations [m/s^2].
    pub rms_accel: Option<f64>,
    /// RMS of the jerk (u(t) - u(t-1)) / dt [m/s^3].
    pub rms_jerk: Option<f64>,
}

/// The measures of a set of episodes, over its collision-free episodes
/// (as the average headway and velocity are).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct MeasuresSummary {
    /// Collision-free episodes the summary is over.
    pub episodes: usize,
    /// Of them, the string-stable ones.
    pub string_stable: usize,
    /// Means over episodes of the platoon's largest ratio.
    pub max_string_l2: Option<f64>,
    pub max_string_linf: Option<f64>,
    /// Mean L2 ratio per follower position (vehicles 2..N).
    pub string_l2_by_position: Vec<Option<f64>>,
    /// The smallest over episodes.
    pub min_headway: Option<f64>,
    pub min_ttc_s: Option<f64>,
    /// Means over episodes.
    pub below_safe_headway_s: Option<f64>,
    pub rms_accel: Option<f64>,
    pub rms_jerk: Option<f64>,
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, k) = xs.fold((0.0, 0usize), |(s, k), x| (s + x, k + 1));
    (k > 0).then(|| s / k as f64)
}

/// Summarise the measures of the collision-free episodes in `ms`.
pub fn summarise<'a>(ms: impl IntoIterator<Item = &'a Measures>) -> MeasuresSummary {
    let ms: Vec<&Measures> = ms.into_iter().collect();
    let positions = ms.iter().map(|m| m.string_l2.len()).max().unwrap_or(0);
    MeasuresSummary {
        episodes: ms.len(),
        string_stable: ms.iter().filter(|m| m.string_stable == Some(true)).count(),
        max_string_l2: mean(ms.iter().filter_map(|m| m.max_string_l2)),
        max_string_linf: mean(ms.iter().filter_map(|m| m.max_string_linf)),
        string_l2_by_position: (0..positions)
            .map(|p| {
                mean(
                    ms.iter()
                        .filter_map(|m| m.string_l2.get(p).copied().flatten()),
                )
            })
            .collect(),
        min_headway: ms.iter().filter_map(|m| m.min_headway).reduce(f64::min),
        min_ttc_s: ms.iter().filter_map(|m| m.min_ttc_s).reduce(f64::min),
        below_safe_headway_s: mean(ms.iter().map(|m| m.below_safe_headway_s)),
        rms_accel: mean(ms.iter().filter_map(|m| m.rms_accel)),
        rms_jerk: mean(ms.iter().filter_map(|m| m.rms_jerk)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const C: Constants = Constants {
        dt: 0.5,
        v_star: 10.0,
        h_safe: 10.0,
    };

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }

    /// Two vehicles, three recorded steps (t = 0, 1, 2), numbers by hand.
    fn two_vehicles() -> Recorder {
        let mut r = Recorder::new(2);
        // t = 0: vehicle 1 at v* + 2, vehicle 2 at v*; no applied accel.
        r.push(&[20.0, 12.0], &[12.0, 10.0], &[0.0, 0.0], 10.0, false);
        // t = 1: e = (-1, +1); vehicle 2 closes in on vehicle 1 at 1 m/s.
        r.push(&[19.0, 8.0], &[9.0, 11.0], &[-6.0, 2.0], 10.0, false);
        // t = 2: e = (0, -1); vehicle 1 closes in on the lead at 1 m/s.
        r.push(&[18.0, 9.0], &[11.0, 9.0], &[4.0, -4.0], 10.0, false);
        r
    }

    #[test]
    fn string_stability_by_hand() {
        let m = two_vehicles().measures(C);
        assert_eq!(m.steps, 3);
        // Vehicle 1: e = (2, -1, 1): ||e||_2 = sqrt(6), ||e||_inf = 2.
        // Vehicle 2: e = (0, 1, -1): ||e||_2 = sqrt(2), ||e||_inf = 1.
        let r2 = m.string_l2[0].unwrap();
        close(r2, (2.0f64 / 6.0).sqrt());
        close(m.string_linf[0].unwrap(), 0.5);
        assert_eq!(m.max_string_l2, Some(r2));
        assert_eq!(m.string_stable, Some(true));
    }

    #[test]
    fn safety_and_comfort_by_hand() {
        let m = two_vehicles().measures(C);
        assert_eq!(m.min_headway, Some(8.0));
        // Closing: t = 0 vehicle 1 at 12 vs lead 10 -> 20/2 = 10 s;
        // t = 1 vehicle 2 at 11 vs 9 -> 8/2 = 4 s; t = 2 vehicle 1 at
        // 11 vs 10 -> 18/1 = 18 s, vehicle 2 at 9 vs 11 is opening.
        assert_eq!(m.min_ttc_s, Some(4.0));
        // Below h_c = 10 at t = 1 (8) and t = 2 (9): 2 steps of 0.5 s.
        assert_eq!(m.below_safe_headway_s, 1.0);
        // Accelerations of t = 1, 2: 36 + 4 + 16 + 16 = 72 over 4.
        close(m.rms_accel.unwrap(), 18.0f64.sqrt());
        // Jerk at t = 2: (4 - -6)/0.5 = 20, (-4 - 2)/0.5 = -12:
        // (400 + 144)/2 = 272.
        close(m.rms_jerk.unwrap(), 272.0f64.sqrt());
    }

    #[test]
    fn amplification_is_unstable_and_undisturbed_followers_are_stable() {
        // Vehicle 2 amplifies vehicle 1's deviation: e1 = (0, 1), e2 = (0, 3).
        let mut r = Recorder::new(3);
        r.push(&[20.0; 3], &[10.0; 3], &[0.0; 3], 10.0, false);
        r.push(&[20.0; 3], &[11.0, 13.0, 10.0], &[0.0; 3], 10.0, false);
        let m = r.measures(C);
        assert_eq!(m.string_l2[0], Some(3.0));
        // Vehicle 3 is undisturbed: 0 / 3.
        assert_eq!(m.string_l2[1], Some(0.0));
        assert_eq!(m.max_string_l2, Some(3.0));
        assert_eq!(m.string_stable, Some(false));
        // Nobody disturbed: no ratio is defined, and 0 <= 0 is stable.
        let mut r = Recorder::new(2);
        r.push(&[20.0; 2], &[10.0; 2], &[0.0; 2], 10.0, false);
        let m = r.measures(C);
        assert_eq!(m.string_l2, vec![None]);
        assert_eq!((m.max_string_l2, m.string_stable), (None, Some(true)));
        // Only the follower disturbed: undefined ratio, not stable.
        let mut r = Recorder::new(2);
        r.push(&[20.0; 2], &[10.0, 12.0], &[0.0; 2], 10.0, false);
        let m = r.measures(C);
        assert_eq!((m.string_l2[0], m.string_stable), (None, Some(false)));
        // One step only: no acceleration applied, no jerk.
        assert_eq!((m.rms_accel, m.rms_jerk), (None, None));
        // A lone vehicle at the lead's speed: no follower, never closing.
        let mut r = Recorder::new(1);
        r.push(&[20.0], &[10.0], &[0.0], 10.0, false);
        let m = r.measures(C);
        assert_eq!((m.string_stable, m.min_ttc_s), (None, None));
    }

    #[test]
    fn a_collision_ends_the_measured_steps() {
        let mut r = Recorder::new(1);
        r.push(&[5.0], &[12.0], &[0.0], 10.0, false);
        r.push(&[0.5], &[13.0], &[2.0], 10.0, true);
        // Frozen after the collision: these are not measured.
        r.push(&[0.5], &[13.0], &[2.0], 10.0, true);
        r.push(&[0.5], &[13.0], &[2.0], 10.0, true);
        let m = r.measures(C);
        assert_eq!(m.steps, 2);
        assert_eq!(m.min_headway, Some(0.5));
        // 0.5 / (13 - 10) at the collision step.
        close(m.min_ttc_s.unwrap(), 0.5 / 3.0);
        assert_eq!(m.below_safe_headway_s, 1.0);
        assert_eq!(m.rms_accel, Some(2.0));
    }

    #[test]
    fn summary_by_hand() {
        let a = two_vehicles().measures(C);
        let mut b = a.clone();
        b.string_l2 = vec![Some(2.0)];
        b.max_string_l2 = Some(2.0);
        b.string_stable = Some(false);
        b.min_headway = Some(3.0);
        b.min_ttc_s = None;
        b.below_safe_headway_s = 3.0;
        let s = summarise([&a, &b]);
        assert_eq!((s.episodes, s.string_stable), (2, 1));
        close(
            s.max_string_l2.unwrap(),
            (a.max_string_l2.unwrap() + 2.0) / 2.0,
        );
        close(
            s.string_l2_by_position[0].unwrap(),
            (a.string_l2[0].unwrap() + 2.0) / 2.0,
        );
        assert_eq!(s.min_headway, Some(3.0));
        assert_eq!(s.min_ttc_s, Some(4.0));
        assert_eq!(s.below_safe_headway_s, Some(2.0));
        let s = summarise([]);
        assert_eq!(
            (s.episodes, s.max_string_l2, s.min_headway),
            (0, None, None)
        );
    }
}
