//! Categorical policy over logits (the actor head's softmax, docs/model.md section 4)
//! and the policy-gradient + entropy part of the A2C loss (docs/model.md section 5).
//!
//! All functions work on one row of logits; a batch is a loop over rows.
//! Log-probabilities use the max-shifted log-sum-exp so large logits cannot
//! overflow.

use super::Scalar;

/// `max + ln(sum_k exp(z_k - max))`.
#[inline]
pub fn log_sum_exp<T: Scalar>(logits: &[T]) -> T {
    let m = logits.iter().copied().fold(T::neg_infinity(), T::max);
    if !m.is_finite() {
        return m;
    }
    let s: T = logits.iter().map(|&z| (z - m).exp()).sum();
    m + s.ln()
}

/// Probabilities `softmax(logits)` into `out` (same length).
#[inline]
pub fn softmax<T: Scalar>(logits: &[T], out: &mut [T]) {
    debug_assert_eq!(logits.len(), out.len());
    let lse = log_sum_exp(logits);
    for (p, &z) in out.iter_mut().zip(logits) {
        *p = (z - lse).exp();
    }
}

/// Log-probabilities `log_softmax(logits)` into `out` (same length).
#[inline]
pub fn log_softmax<T: Scalar>(logits: &[T], out: &mut [T]) {
    debug_assert_eq!(logits.len(), out.len());
    let lse = log_sum_exp(logits);
    for (lp, &z) in out.iter_mut().zip(logits) {
        *lp = z - lse;
    }
}

/// `log pi(action)`.
///
/// # Panics
/// If `action >= logits.len()`.
#[inline]
pub fn log_prob<T: Scalar>(logits: &[T], action: usize) -> T {
    logits[action] - log_sum_exp(logits)
}

/// Entropy `H = -sum_k p_k log p_k`.
#[inline]
pub fn entropy<T: Scalar>(logits: &[T]) -> T {
    let lse = log_sum_exp(logits);
    let mut h = T::zero();
    for &z in logits {
        let lp = z - lse;
        h = h - lp.exp() * lp;
    }
    h
}

/// Samples an index from probabilities `probs` given a uniform `u` in
/// `[0, 1)`, like numpy's `choice(p=probs)` (used by the reference rollout):
/// the first index whose normalised cumulative probability exceeds `u`.
/// Zero-probability entries are never returned (unless all are zero, then 0).
pub fn sample<T: Scalar>(probs: &[T], u: f64) -> usize {
    let total: f64 = probs.iter().map(|&p| Scalar::to_f64(p)).sum();
    let target = u * total;
    let mut cum = 0.0;
    let mut last_pos = 0;
    for (k, &p) in probs.iter().enumerate() {
        let p = Scalar::to_f64(p);
        if p > 0.0 {
            cum += p;
            last_pos = k;
            if cum > target {
                return k;
            }
        }
    }
    // Rounding can leave `cum <= target` for u close to 1.
    last_pos
}

/// Index of the largest value, ties to the lowest index (as torch / numpy
/// `argmax`); a NaN counts as the largest value (also as numpy).
/// Returns 0 for an empty slice.
pub fn argmax<T: Scalar>(x: &[T]) -> usize {
    let mut best = 0;
    for (k, &v) in x.iter().enumerate().skip(1) {
        let b = x[best];
        if b.is_nan() {
            return best;
        }
        if v.is_nan() || v > b {
            best = k;
        }
    }
    best
}

/// Gradient with respect to the logits of
/// `coef_pg * (-log pi(a) * adv) + coef_ent * (-H(pi))` for one row, written
/// (not accumulated) into `dlogits`. Returns `(log pi(a), H(pi))`.
///
/// With `p = softmax(z)`: `d(-log p_a)/dz_k = p_k - [k = a]` and
/// `d(-H)/dz_k = p_k (log p_k + H)`. For the batch means of docs/model.md section 5
/// use `coef_pg = 1/B` and `coef_ent = 0.05/B`.
///
/// # Panics
/// If `action >= logits.len()`.
pub fn pg_entropy_grad<T: Scalar>(
    logits: &[T],
    action: usize,
    adv: T,
    coef_pg: T,
    coef_ent: T,
    dlogits: &mut [T],
) -> (T, T) {
    debug_assert_eq!(logits.len(), dlogits.len());
    let lse = log_sum_exp(logits);
    let mut h = T::zero();
    for &z in logits {
        let lp = z - lse;
        h = h - lp.exp() * lp;
    }
    let pg = coef_pg * adv;
    for (k, (d, &z)) in dlogits.iter_mut().zip(logits).enumerate() {
        let lp = z - lse;
        let p = lp.exp();
        let ind = if k == action { T::one() } else { T::zero() };
        *d = pg * (p - ind) + coef_ent * p * (lp + h);
    }
    (logits[action] - lse, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_logprob_entropy_by_hand() {
        let z = [0.0f64, 1.0, 2.0, 3.0];
        let mut p = [0.0; 4];
        softmax(&z, &mut p);
        let s: f64 = z.iter().map(|v| v.exp()).sum();
        for k in 0..4 {
            assert!((p[k] - z[k].exp() / s).abs() < 1e-15);
            assert!((log_prob(&z, k) - (z[k].exp() / s).ln()).abs() < 1e-14);
        }
        let h: f64 = -p.iter().map(|q| q * q.ln()).sum::<f64>();
        assert!((entropy(&z) - h).abs() < 1e-14);
        let mut lp = [0.0; 4];
        log_softmax(&z, &mut lp);
        assert!((lp[2] - p[2].ln()).abs() < 1e-14);
        // Uniform: H = ln 4.
        assert!((entropy(&[5.0f64; 4]) - 4f64.ln()).abs() < 1e-14);
        // Stable for huge logits.
        let big = [1000.0f32, 0.0, -1000.0, 999.0];
        assert!(log_prob(&big, 0).is_finite() && entropy(&big).is_finite());
        assert!((log_prob(&big, 3) - (-1.0f32 - (1.0f32 + (-1.0f32).exp()).ln())).abs() < 1e-4);
    }

    #[test]
    fn sampling_follows_cdf() {
        let p = [0.1f64, 0.0, 0.6, 0.3];
        assert_eq!(sample(&p, 0.0), 0);
        assert_eq!(sample(&p, 0.0999), 0);
        assert_eq!(sample(&p, 0.1), 2);
        assert_eq!(sample(&p, 0.6999), 2);
        assert_eq!(sample(&p, 0.7), 3);
        assert_eq!(sample(&p, 0.999_999_999), 3);
        assert_eq!(sample(&[0.3f64, 0.7, 0.0], 1.0), 1);
        // Unnormalised input is normalised.
        assert_eq!(sample(&[1.0f32, 1.0], 0.49), 0);
        assert_eq!(sample(&[1.0f32, 1.0], 0.51), 1);
    }

    #[test]
    fn argmax_ties_lowest() {
        assert_eq!(argmax(&[1.0f64, 3.0, 3.0, 2.0]), 1);
        assert_eq!(argmax(&[2.0f32, 2.0]), 0);
        assert_eq!(argmax(&[-1.0f64, -0.5, -2.0]), 1);
        assert_eq!(argmax(&[0.0f64, f64::NAN, 5.0]), 1);
        assert_eq!(argmax::<f64>(&[]), 0);
    }
}
