//! RMSprop and gradient-norm clipping with PyTorch semantics (docs/model.md
//! section 5), on flat parameter / gradient slices.

use super::{Scalar, simd};

/// RMSprop hyperparameters (PyTorch `torch.optim.RMSprop` without momentum,
/// centering or weight decay).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RmsPropConfig {
    /// Learning rate.
    pub lr: f64,
    /// Smoothing constant of the squared-gradient average.
    pub alpha: f64,
    /// Term added to the root mean square, outside the square root.
    pub eps: f64,
}

impl Default for RmsPropConfig {
    /// The reference settings of docs/model.md section 5: lr 5e-4, alpha 0.99,
    /// eps 1e-5.
    fn default() -> Self {
        Self {
            lr: 5e-4,
            alpha: 0.99,
            eps: 1e-5,
        }
    }
}

/// RMSprop's constants in the parameters' type, for one step.
struct Consts<T> {
    a: T,
    one_m_a: T,
    neg_lr: T,
    eps: T,
    tiny: T,
}

/// RMSprop state for one flat parameter vector:
/// `s = alpha*s + (1-alpha)*g^2; p -= lr * g / (sqrt(s) + eps)`, `s0 = 0`.
#[derive(Clone, Debug, PartialEq)]
pub struct RmsProp<T> {
    cfg: RmsPropConfig,
    square_avg: Vec<T>,
    steps: u64,
}

impl<T: Scalar> RmsProp<T> {
    /// Panics unless `params` and `grads` have the optimizer's length.
    fn check_lengths(&self, params: &[T], grads: &[T]) {
        assert_eq!(grads.len(), self.square_avg.len(), "RMSprop: grads length");
        assert_eq!(
            params.len(),
            self.square_avg.len(),
            "RMSprop: params length"
        );
    }

    fn consts(&self) -> Consts<T> {
        Consts {
            a: T::from_f64(self.cfg.alpha),
            one_m_a: T::from_f64(1.0 - self.cfg.alpha),
            neg_lr: T::from_f64(-self.cfg.lr),
            eps: T::from_f64(self.cfg.eps),
            tiny: T::min_positive_value(),
        }
    }

    /// Fresh optimizer (zero squared averages) for `n` parameters.
    pub fn new(n: usize, cfg: RmsPropConfig) -> Self {
        Self {
            cfg,
            square_avg: vec![T::zero(); n],
            steps: 0,
        }
    }

    /// Restores an optimizer from checkpointed state.
    pub fn from_state(cfg: RmsPropConfig, square_avg: Vec<T>, steps: u64) -> Self {
        Self {
            cfg,
            square_avg,
            steps,
        }
    }

    /// Hyperparameters.
    pub fn config(&self) -> &RmsPropConfig {
        &self.cfg
    }

    /// Mutable hyperparameters (e.g. a learning-rate schedule).
    pub fn config_mut(&mut self) -> &mut RmsPropConfig {
        &mut self.cfg
    }

    /// Squared-gradient running average (PyTorch state `square_avg`).
    pub fn square_avg(&self) -> &[T] {
        &self.square_avg
    }

    /// Mutable squared-gradient running average (checkpoint restore).
    pub fn square_avg_mut(&mut self) -> &mut [T] {
        &mut self.square_avg
    }

    /// Number of steps taken (PyTorch state `step`).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Updates the state with `grads` and writes the parameter change
    /// `delta = -lr * g / (sqrt(s) + eps)` without applying it. MACACC
    /// (docs/model.md section 6) combines this `step_i` with the consensus term.
    ///
    /// # Panics
    /// If the slice lengths differ from the optimizer's.
    pub fn step_delta(&mut self, grads: &[T], delta: &mut [T]) {
        assert_eq!(grads.len(), self.square_avg.len(), "RMSprop: grads length");
        assert_eq!(delta.len(), self.square_avg.len(), "RMSprop: delta length");
        let Consts {
            a,
            one_m_a,
            neg_lr,
            eps,
            tiny,
        } = self.consts();
        let sq = &mut self.square_avg;
        // Inside an AVX2 function this loop is vectorised 8-wide; sqrt and
        // division are correctly rounded either way, so the bits match.
        simd::dispatch(
            #[inline(always)]
            || {
                for ((s, &g), d) in sq.iter_mut().zip(grads).zip(delta.iter_mut()) {
                    *s = flush_subnormal(a * *s + one_m_a * g * g, tiny);
                    *d = neg_lr * (g / (s.sqrt() + eps));
                }
            },
        );
        self.steps += 1;
    }

    /// One in-place RMSprop step `params += delta`.
    ///
    /// # Panics
    /// If the slice lengths differ from the optimizer's.
    pub fn step(&mut self, params: &mut [T], grads: &[T]) {
        self.check_lengths(params, grads);
        let Consts {
            a,
            one_m_a,
            neg_lr,
            eps,
            tiny,
        } = self.consts();
        let sq = &mut self.square_avg;
        simd::dispatch(
            #[inline(always)]
            || {
                for ((s, &g), p) in sq.iter_mut().zip(grads).zip(params.iter_mut()) {
                    *s = flush_subnormal(a * *s + one_m_a * g * g, tiny);
                    *p = *p + neg_lr * (g / (s.sqrt() + eps));
                }
            },
        );
        self.steps += 1;
    }

    /// One step in which the parameters of each `(range, lr)` segment use
    /// their own learning rate and the rest the configured one (the paper's
    /// separate critic learning rate). Same arithmetic as [`RmsProp::step`]
    /// element by element.
    ///
    /// # Panics
    /// If the slice lengths differ from the optimizer's or a range is
    /// outside them.
    pub fn step_segments(
        &mut self,
        params: &mut [T],
        grads: &[T],
        segments: &[(std::ops::Range<usize>, f64)],
    ) {
        self.check_lengths(params, grads);
        let Consts {
            a,
            one_m_a,
            neg_lr: default_lr,
            eps,
            tiny,
        } = self.consts();
        for (k, ((s, &g), p)) in self
            .square_avg
            .iter_mut()
            .zip(grads)
            .zip(params.iter_mut())
            .enumerate()
        {
            let neg_lr = segments
                .iter()
                .find(|(r, _)| r.contains(&k))
                .map_or(default_lr, |(_, lr)| T::from_f64(-lr));
            *s = flush_subnormal(a * *s + one_m_a * g * g, tiny);
            *p = *p + neg_lr * (g / (s.sqrt() + eps));
        }
        self.steps += 1;
    }
}

/// A square average below the smallest normal float becomes 0. Why: the
/// average of a weight whose gradient stays 0 (a dead ReLU unit) decays
/// geometrically into the subnormal range, where every multiply takes a
/// microcode assist of about 100 cycles; measured on NeurComm after 1M
/// steps, 8% of the averages were subnormal and RMSprop took 22% of the
/// run. The step is unchanged for any `eps >= 1e-11` (the reference's is
/// 1e-5): `sqrt(s) < 1.1e-19` is below half an ulp of `eps`, so
/// `sqrt(s) + eps` rounds to the same value either way; only the stored
/// state differs from PyTorch's, by less than the smallest normal float.
#[inline(always)]
fn flush_subnormal<T: Scalar>(s: T, tiny: T) -> T {
    if s < tiny { T::zero() } else { s }
}

/// Scales `grads` so that its L2 norm is at most `max_norm`, like PyTorch's
/// `clip_grad_norm_`: `coef = max_norm / (norm + 1e-6)`, applied only when
/// `coef < 1`. Returns the norm before clipping. The sum of squares is
/// accumulated in f64. A non-finite norm leaves the gradient untouched (and
/// is returned so the caller can notice).
pub fn clip_grad_norm<T: Scalar>(grads: &mut [T], max_norm: T) -> T {
    // Vectorised 4-wide (f64) / 8-wide inside an AVX2 function; the lanes
    // are explicit and nothing is contracted, so the bits do not change.
    simd::dispatch(
        #[inline(always)]
        || clip_grad_norm_body(grads, max_norm),
    )
}

#[inline(always)]
fn clip_grad_norm_body<T: Scalar>(grads: &mut [T], max_norm: T) -> T {
    let norm = sum_squares_body(grads).sqrt();
    let coef = max_norm.to_f64() / (norm + 1e-6);
    if coef < 1.0 {
        let c = T::from_f64(coef);
        for g in grads.iter_mut() {
            *g = *g * c;
        }
    }
    T::from_f64(norm)
}

#[inline(always)]
fn sum_squares_body<T: Scalar>(g: &[T]) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut chunks = g.chunks_exact(4);
    for c in &mut chunks {
        for l in 0..4 {
            let v = c[l].to_f64();
            acc[l] += v * v;
        }
    }
    let mut sq = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for &v in chunks.remainder() {
        sq += v.to_f64() * v.to_f64();
    }
    sq
}

/// `sum_k g[k]^2` in f64, in the lanes of [`clip_grad_norm`] (so the bits
/// do not depend on the CPU); for one norm over several vectors.
pub fn sum_squares<T: Scalar>(g: &[T]) -> f64 {
    simd::dispatch(
        #[inline(always)]
        || sum_squares_body(g),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmsprop_two_steps_by_hand() {
        // alpha 0.9, lr 0.01, eps 0. Step 1: s = 0.1 g^2 = [0.025, 0.1],
        // g / sqrt(s) = [sqrt(10), sqrt(10)]. Step 2: s = [0.1225, 0.49],
        // sqrt(s) = [0.35, 0.7], g / sqrt(s) = [-1/0.35, 2/0.7].
        let cfg = RmsPropConfig {
            lr: 0.01,
            alpha: 0.9,
            eps: 0.0,
        };
        let mut opt = RmsProp::<f64>::new(2, cfg);
        let mut p = [1.0, -2.0];
        opt.step(&mut p, &[0.5, 1.0]);
        let r10 = 10f64.sqrt();
        assert!((p[0] - (1.0 - 0.01 * r10)).abs() < 1e-12);
        assert!((p[1] - (-2.0 - 0.01 * r10)).abs() < 1e-12);
        opt.step(&mut p, &[-1.0, 2.0]);
        assert!((opt.square_avg()[0] - 0.1225).abs() < 1e-12);
        assert!((opt.square_avg()[1] - 0.49).abs() < 1e-12);
        assert!((p[0] - (1.0 - 0.01 * r10 + 0.01 / 0.35)).abs() < 1e-12);
        assert!((p[1] - (-2.0 - 0.01 * r10 - 0.01 * 2.0 / 0.7)).abs() < 1e-12);
        assert_eq!(opt.steps(), 2);
    }

    #[test]
    fn rmsprop_eps_outside_sqrt_and_delta() {
        // alpha 0.5, lr 1, eps 1, g = 1: s = 0.5, step = -1/(1/sqrt(2) + 1)
        // = -(2 - sqrt(2)). An eps inside the sqrt would give -1/sqrt(1.5).
        let cfg = RmsPropConfig {
            lr: 1.0,
            alpha: 0.5,
            eps: 1.0,
        };
        let mut opt = RmsProp::<f32>::new(1, cfg);
        let mut d = [0.0f32];
        opt.step_delta(&[1.0], &mut d);
        assert!((d[0] as f64 + (2.0 - 2f64.sqrt())).abs() < 1e-6);
        // step == params + step_delta from the same state.
        let mut a = RmsProp::<f64>::new(3, RmsPropConfig::default());
        let mut b = a.clone();
        let g = [0.3, -1.2, 0.0];
        let mut p = [1.0, 2.0, 3.0];
        let mut delta = [0.0; 3];
        a.step(&mut p, &g);
        b.step_delta(&g, &mut delta);
        for k in 0..3 {
            assert_eq!(p[k], [1.0, 2.0, 3.0][k] + delta[k]);
        }
        assert_eq!(a.square_avg(), b.square_avg());
        let restored = RmsProp::from_state(*a.config(), a.square_avg().to_vec(), a.steps());
        assert_eq!(restored, a);
    }

    /// A weight whose gradient stops: its average decays to 0 without ever
    /// being subnormal, and every step (before, during and after the
    /// silence) has the bits of the unflushed PyTorch rule.
    #[test]
    fn subnormal_averages_flush_without_changing_steps() {
        let cfg = RmsPropConfig::default();
        let mut opt = RmsProp::<f32>::new(1, cfg);
        let (a, lr, eps) = (cfg.alpha as f32, cfg.lr as f32, cfg.eps as f32);
        let one_m_a = (1.0 - cfg.alpha) as f32;
        let (mut p, mut p_ref, mut s_ref) = ([0.25f32], 0.25f32, 0.0f32);
        let grads = std::iter::once(0.7f32)
            .chain(std::iter::repeat_n(0.0, 12_000))
            .chain([0.3, -0.2]);
        let mut saw_subnormal = false;
        for g in grads {
            opt.step(&mut p, &[g]);
            s_ref = a * s_ref + one_m_a * g * g;
            p_ref += -lr * (g / (s_ref.sqrt() + eps));
            saw_subnormal |= s_ref != 0.0 && !s_ref.is_normal();
            let s = opt.square_avg()[0];
            assert!(s == 0.0 || s.is_normal(), "subnormal average {s:e}");
            assert_eq!(p[0].to_bits(), p_ref.to_bits());
        }
        // The unflushed rule did pass through the subnormal range.
        assert!(saw_subnormal);
    }

    #[test]
    fn sum_squares_by_hand() {
        // 9 lanes: two full chunks of 4 and a remainder.
        let g = [3.0f32, 4.0, 12.0, 0.0, 1.0, -2.0, 2.0, 0.5, -0.5];
        assert_eq!(
            sum_squares(&g),
            9.0 + 16.0 + 144.0 + 1.0 + 4.0 + 4.0 + 0.25 + 0.25
        );
        assert_eq!(sum_squares::<f64>(&[]), 0.0);
    }

    #[test]
    fn clip_by_hand() {
        let mut g = [3.0f64, 4.0];
        assert_eq!(clip_grad_norm(&mut g, 10.0), 5.0);
        assert_eq!(g, [3.0, 4.0]);
        let n = clip_grad_norm(&mut g, 1.0);
        assert_eq!(n, 5.0);
        let c = 1.0 / (5.0 + 1e-6);
        assert!((g[0] - 3.0 * c).abs() < 1e-15 && (g[1] - 4.0 * c).abs() < 1e-15);
        // Exactly at the limit: coef = 5/(5+1e-6) < 1 still scales (PyTorch).
        let mut h = [3.0f32, 4.0, 0.0, 0.0, 0.0];
        clip_grad_norm(&mut h, 5.0);
        assert!(h[0] < 3.0);
        let mut z = [0.0f32; 3];
        assert_eq!(clip_grad_norm(&mut z, 40.0), 0.0);
        let mut nan = [f32::NAN, 1.0];
        assert!(clip_grad_norm(&mut nan, 1.0).is_nan());
        assert_eq!(nan[1], 1.0);
    }
}
