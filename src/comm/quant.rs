//! The paper's unbiased stochastic quantizer (paper eqs. 9-11, Algorithm 2;
//! docs/model.md section 6 "Quantizer" and section 10 item 1).
//!
//! Per tensor, with `n >= 1` levels and range `r >= ||x||_inf`:
//! `q_i = r * sign(x_i) * b_i`, `b_i in {0, 1/n, ..., 1}`; with
//! `m = floor(n|x_i|/r)`, `P(b_i = (m+1)/n) = n|x_i|/r - m`, else
//! `b_i = m/n` (eq. 10; for n = 1 this is eq. 11, `P(b_i = 1) = |x_i|/r`).
//! Hence `E[q_i] = x_i` and `Var[q_i] = (r/n)^2 f (1 - f) <= (r/n)^2 / 4`
//! with `f = n|x_i|/r - m`. The reference code draws the upper level with
//! the complement probability `1 - f`, which is biased; we do not.
//!
//! A quantized tensor is stored exactly as `(n, r, levels)` with integer
//! levels `sign(x_i) * n * b_i in -n..=n`, so the wire codec can transmit it
//! losslessly; the dequantized value is `r * level / n`.

use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Largest supported number of levels `n` (levels then fit in 18 bits on
/// the wire; larger `n` would also exceed f32's resolution for `level / n`).
pub const MAX_LEVELS: u32 = 1 << 16;

/// Errors of the quantizer.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum QuantError {
    /// `n` must be in `1..=MAX_LEVELS`.
    #[error("number of quantization levels n = {0} is not in 1..={MAX_LEVELS}")]
    BadLevels(u32),
    /// A fixed range must be finite and > 0.
    #[error("fixed quantization range r = {0} must be finite and > 0")]
    BadRange(f32),
    /// The input tensor holds a NaN or an infinity.
    #[error("non-finite value {value} at index {index}")]
    NonFinite { index: usize, value: f32 },
    /// A buffer does not have the tensor's length.
    #[error("length mismatch: expected {expected}, got {got}")]
    LengthMismatch { expected: usize, got: usize },
    /// A level is outside `-n..=n`.
    #[error("level {level} at index {index} is outside -{n}..={n}")]
    LevelOutOfRange { index: usize, level: i32, n: u32 },
}

/// How the range `r` of eq. 9 is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub enum RangeMode {
    /// `r = ||x||_inf` of each tensor (docs/model.md section 6; the default). An
    /// all-zero tensor gets `r = 0` and all-zero levels.
    #[default]
    InfNorm,
    /// A fixed `r > 0` for every tensor. Coordinates with `|x_i| > r` are
    /// **clipped** to `sign(x_i) * r` (level `+-n`); the quantizer is then
    /// unbiased only for coordinates with `|x_i| <= r` (the paper requires
    /// `r >= ||x||_inf`, which clipping makes true for the clipped tensor).
    Fixed(f32),
}

/// The quantizer `Q` with `n` levels (QMACACC(n), n >= 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quantizer {
    n: u32,
    range: RangeMode,
    #[serde(default)]
    rule: QuantRule,
}

/// Which probability draws the upper level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum QuantRule {
    /// Eq. 10: the upper level `m + 1` with probability `t - m` (unbiased).
    #[default]
    Paper,
    /// The reference code's rule: the upper level with the complement
    /// `1 - (t - m)` (biased). For `n = 1` it is the reference's own
    /// formula, level 1 when the draw exceeds `|x|/r`, so a coordinate
    /// with `|x| >= r` gets level 0; for `n > 1` levels are clamped to `n`.
    Reference,
}

/// A consumer of a tensor's dequantized values (see
/// [`QuantizedTensor::with_values`]): one monomorphic loop per way of
/// computing them, so that each vectorises.
pub trait ValueSink {
    /// Consume the values, in index order.
    fn take(self, values: impl Iterator<Item = f32>);
}

/// A quantized tensor: `value_i = r * levels_i / n` exactly as sent on the
/// wire (levels in `-n..=n`, `r` finite and >= 0).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct QuantizedTensor {
    /// Number of levels `n >= 1`.
    pub n: u32,
    /// Range `r` (eq. 9).
    pub r: f32,
    /// Signed levels `sign(x_i) * n * b_i`.
    pub levels: Vec<i32>,
}

/// Infinity norm `max_i |x_i|` (0 for an empty slice); errors on NaN/inf.
pub fn inf_norm(x: &[f32]) -> Result<f32, QuantError> {
    // On the bit patterns with the sign cleared, the order of non-negative
    // floats is the integers' order, and every non-finite value lies at or
    // above the infinity's pattern: one branch-free maximum (which
    // vectorises) finds the norm and tells whether all values are finite.
    const ABS: u32 = 0x7fff_ffff;
    const INF: u32 = 0x7f80_0000;
    let m = crate::nn::simd::dispatch(|| x.iter().fold(0u32, |m, v| m.max(v.to_bits() & ABS)));
    if m >= INF {
        // The first offending value, for the error.
        if let Some((index, &value)) = x.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(QuantError::NonFinite { index, value });
        }
    }
    Ok(f32::from_bits(m))
}

impl Quantizer {
    /// Quantizer with `n` levels and `r = ||x||_inf` per tensor.
    pub fn new(n: u32) -> Result<Self, QuantError> {
        Self::with_range(n, RangeMode::InfNorm)
    }

    /// Quantizer with `n` levels and the given range rule.
    pub fn with_range(n: u32, range: RangeMode) -> Result<Self, QuantError> {
        if n == 0 || n > MAX_LEVELS {
            return Err(QuantError::BadLevels(n));
        }
        if let RangeMode::Fixed(r) = range
            && !(r > 0.0 && r.is_finite())
        {
            return Err(QuantError::BadRange(r));
        }
        Ok(Self {
            n,
            range,
            rule: QuantRule::Paper,
        })
    }

    /// The same quantizer with another probability rule.
    pub fn with_rule(self, rule: QuantRule) -> Self {
        Self { rule, ..self }
    }

    /// The same quantizer with another range rule (checked as
    /// [`Quantizer::with_range`] checks it).
    pub fn with_range_mode(self, range: RangeMode) -> Result<Self, QuantError> {
        Ok(Self::with_range(self.n, range)?.with_rule(self.rule))
    }

    /// The probability rule.
    pub fn rule(&self) -> QuantRule {
        self.rule
    }

    /// Number of levels `n`.
    pub fn levels(&self) -> u32 {
        self.n
    }

    /// The range rule.
    pub fn range_mode(&self) -> RangeMode {
        self.range
    }

    /// Quantize `x` into `out`, reusing `out.levels` (no allocation once its
    /// capacity suffices). Consumes exactly one `u64` from `rng` per
    /// coordinate, whatever the values (so agents' RNG streams stay aligned).
    pub fn quantize_into<R: Rng + ?Sized>(
        &self,
        x: &[f32],
        rng: &mut R,
        out: &mut QuantizedTensor,
    ) -> Result<(), QuantError> {
        let r = match self.range {
            RangeMode::InfNorm => inf_norm(x)?,
            RangeMode::Fixed(r) => {
                // Only validates finiteness; the norm itself is not needed.
                inf_norm(x)?;
                r
            }
        };
        out.n = self.n;
        out.r = r;
        // Every level is written below: no need to clear a buffer that
        // already has the length (the common case, a round after another).
        if out.levels.len() != x.len() {
            out.levels.clear();
            out.levels.resize(x.len(), 0);
        }
        match self.rule {
            QuantRule::Paper => quantize_levels(x, self.n, r, rng, &mut out.levels),
            QuantRule::Reference => reference_levels(x, self.n, r, rng, &mut out.levels),
        }
        Ok(())
    }

    /// Allocating convenience wrapper of [`Quantizer::quantize_into`].
    pub fn quantize<R: Rng + ?Sized>(
        &self,
        x: &[f32],
        rng: &mut R,
    ) -> Result<QuantizedTensor, QuantError> {
        let mut q = QuantizedTensor::default();
        self.quantize_into(x, rng, &mut q)?;
        Ok(q)
    }
}

/// Core of eq. 10 on finite `x` with a given `r >= 0` (values with
/// `|x_i| >= r` get level `sign(x_i) * n`; `r = 0` gives all zeros).
/// `levels.len()` must equal `x.len()` (extra entries are left untouched).
///
/// The draws come first, a chunk at a time, so that the arithmetic runs as
/// one branch-free loop that vectorises (the f64 division dominates it);
/// coordinate i still gets the i-th draw, and every value is computed by
/// the same operations as [`quantize_levels_scalar`], so the levels are the
/// same bits.
fn quantize_levels<R: Rng + ?Sized>(x: &[f32], n: u32, r: f32, rng: &mut R, levels: &mut [i32]) {
    debug_assert_eq!(x.len(), levels.len());
    const CHUNK: usize = 512;
    let mut draws = [0u64; CHUNK];
    for (xs, ls) in x.chunks(CHUNK).zip(levels.chunks_mut(CHUNK)) {
        let us = &mut draws[..xs.len()];
        us.iter_mut().for_each(|u| *u = rng.next_u64());
        if r == 0.0 {
            ls.fill(0);
        } else {
            levels_of_chunk(xs, us, n, r, ls);
        }
    }
}

/// The reference code's rule (see [`QuantRule::Reference`]), one draw per
/// coordinate as [`quantize_levels`] takes them.
fn reference_levels<R: Rng + ?Sized>(x: &[f32], n: u32, r: f32, rng: &mut R, levels: &mut [i32]) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    let (nf, rf) = (f64::from(n), f64::from(r));
    for (l, &v) in levels.iter_mut().zip(x) {
        let u = (rng.next_u64() >> 11) as f64 * SCALE;
        // sign(0) = 0 in the reference: a zero stays zero.
        let mag = if r == 0.0 || v == 0.0 {
            0
        } else {
            let t = f64::from(v.abs()) * nf / rf;
            if n == 1 {
                u32::from(u > t)
            } else {
                let m = t.floor();
                let up = u > t - m;
                // `m` is below 2^24 * n here or clamped anyway.
                (m.min(nf) as u32 + u32::from(up)).min(n)
            }
        } as i32;
        *l = if v < 0.0 { -mag } else { mag };
    }
}

/// Eq. 10 for one chunk with `r > 0`: eight coordinates at a time with
/// AVX-512 where the CPU has it, else [`levels_of_chunk_portable`].
fn levels_of_chunk(xs: &[f32], us: &[u64], n: u32, r: f32, ls: &mut [i32]) {
    #[cfg(target_arch = "x86_64")]
    if avx512::available() {
        let whole = xs.len() / 8 * 8;
        // SAFETY: the CPU has the features; the slices hold `whole` values.
        unsafe { avx512::levels(&xs[..whole], &us[..whole], n, r, &mut ls[..whole]) };
        levels_of_chunk_portable(&xs[whole..], &us[whole..], n, r, &mut ls[whole..]);
        return;
    }
    if n == 1 {
        crate::nn::simd::dispatch(|| levels_of_chunk_one(xs, us, r, ls));
    } else if crate::nn::simd::available() {
        crate::nn::simd::dispatch(|| levels_of_chunk_floor(xs, us, n, r, ls));
    } else {
        levels_of_chunk_portable(xs, us, n, r, ls);
    }
}

/// [`levels_of_chunk_portable`] in f64 throughout, as the AVX-512 kernel
/// has it, so that it vectorises with AVX2 (which has a vector floor but
/// no f64-to-u32 conversion): `floor(t)` is `t as u32` for `0 <= t <
/// 2^32`, `m + 1 <= n + 1` is exact, and a clipped coordinate (`|x| >= r`,
/// where `t` may be large) takes `n` whatever `m` is. Without SSE4.1 the
/// floor is a library call, hence only under [`crate::nn::simd::dispatch`].
#[inline(always)]
fn levels_of_chunk_floor(xs: &[f32], us: &[u64], n: u32, r: f32, ls: &mut [i32]) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    let nf = f64::from(n);
    let rf = f64::from(r);
    for ((l, &v), &w) in ls.iter_mut().zip(xs).zip(us) {
        let u = (w >> 11) as f64 * SCALE;
        let a = f64::from(v.abs());
        let t = a * nf / rf;
        let m = t.floor();
        let f = t - m;
        let inner = (m + if u < f { 1.0 } else { 0.0 }).min(nf);
        let mag = if a >= rf { nf } else { inner } as i32;
        *l = if v < 0.0 { -mag } else { mag };
    }
}

/// [`levels_of_chunk_portable`] at `n = 1`, where it reduces to one
/// compare: with `t = |x| / r`, `t < 1` gives `m = 0`, `f = t` and level
/// `u < t`; `t >= 1` (which `|x| >= r` implies) gives level 1, and so
/// does `u < t`, as `u < 1`.
#[inline(always)]
fn levels_of_chunk_one(xs: &[f32], us: &[u64], r: f32, ls: &mut [i32]) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    let rf = f64::from(r);
    for ((l, &v), &w) in ls.iter_mut().zip(xs).zip(us) {
        let u = (w >> 11) as f64 * SCALE;
        let mag = i32::from(u < f64::from(v.abs()) / rf);
        *l = if v < 0.0 { -mag } else { mag };
    }
}

/// Eq. 10 for one chunk with `r > 0`, branch-free. For `|x| = 0`, `t = 0`
/// and the level is 0 (no draw is below 0); for `|x| >= r` the level is
/// `n` whatever `t` is.
#[inline(always)]
fn levels_of_chunk_portable(xs: &[f32], us: &[u64], n: u32, r: f32, ls: &mut [i32]) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    let nf = f64::from(n);
    let rf = f64::from(r);
    for ((l, &v), &w) in ls.iter_mut().zip(xs).zip(us) {
        // The draw in [0, 1), a multiple of 2^-53.
        let u = (w >> 11) as f64 * SCALE;
        let a = f64::from(v.abs());
        // Correctly rounded n|x|/r (a*n is exact); floor by truncation
        // where it matters (0 <= t < n).
        let t = a * nf / rf;
        let m = t as u32;
        let f = t - f64::from(m);
        let inner = m.saturating_add(u32::from(u < f)).min(n);
        let mag = if a >= rf { n } else { inner } as i32;
        *l = if v < 0.0 { -mag } else { mag };
    }
}

/// [`levels_of_chunk_portable`] eight lanes wide: the same IEEE operations
/// (f64 multiply and divide, floor, compare), so the same levels.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// std caches the CPUID query: a load and a bit test per feature.
    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }

    /// # Safety
    /// The CPU has AVX-512 F, DQ and VL; all slices have the same length,
    /// a multiple of 8; `r > 0`.
    #[target_feature(enable = "avx512f,avx512dq,avx512vl")]
    pub(super) unsafe fn levels(xs: &[f32], us: &[u64], n: u32, r: f32, ls: &mut [i32]) {
        debug_assert!(xs.len() == us.len() && xs.len() == ls.len() && xs.len().is_multiple_of(8));
        let scale = _mm512_set1_pd(1.0 / (1u64 << 53) as f64);
        let nf = _mm512_set1_pd(f64::from(n));
        let rf = _mm512_set1_pd(f64::from(r));
        let one = _mm512_set1_pd(1.0);
        let abs = _mm256_set1_epi32(0x7fff_ffff);
        let zero = _mm256_setzero_si256();
        for k in (0..xs.len()).step_by(8) {
            // SAFETY: k + 8 <= len for all three slices.
            let (v, w) = unsafe {
                (
                    _mm256_loadu_ps(xs.as_ptr().add(k)),
                    _mm512_loadu_si512(us.as_ptr().add(k).cast()),
                )
            };
            // u = (w >> 11) * 2^-53, exact (below 2^53).
            let u = _mm512_mul_pd(_mm512_cvtepi64_pd(_mm512_srli_epi64::<11>(w)), scale);
            let a = _mm512_cvtps_pd(_mm256_castsi256_ps(_mm256_and_si256(
                _mm256_castps_si256(v),
                abs,
            )));
            let t = _mm512_div_pd(_mm512_mul_pd(a, nf), rf);
            // floor, as truncation is for t >= 0.
            let m = _mm512_roundscale_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(t);
            let f = _mm512_sub_pd(t, m);
            let up = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(u, f);
            let inner = _mm512_min_pd(_mm512_mask_add_pd(m, up, m, one), nf);
            let clipped = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(a, rf);
            let mag = _mm512_cvttpd_epi32(_mm512_mask_blend_pd(clipped, inner, nf));
            let neg = _mm256_cmp_ps_mask::<_CMP_LT_OQ>(v, _mm256_setzero_ps());
            let lv = _mm256_mask_sub_epi32(mag, neg, zero, mag);
            // SAFETY: k + 8 <= ls.len().
            unsafe { _mm256_storeu_si256(ls.as_mut_ptr().add(k).cast(), lv) };
        }
    }
}

/// The coordinate-at-a-time form of eq. 10 that [`quantize_levels`]
/// must reproduce bit for bit (kept as the tests' reference).
#[cfg(test)]
fn quantize_levels_scalar<R: Rng + ?Sized>(
    x: &[f32],
    n: u32,
    r: f32,
    rng: &mut R,
    levels: &mut [i32],
) {
    const SCALE: f64 = 1.0 / (1u64 << 53) as f64;
    let nf = f64::from(n);
    let rf = f64::from(r);
    for (l, &v) in levels.iter_mut().zip(x) {
        let u = (rng.next_u64() >> 11) as f64 * SCALE;
        let a = f64::from(v.abs());
        let mag = if r == 0.0 || a == 0.0 {
            0
        } else if a >= rf {
            n
        } else {
            let t = a * nf / rf;
            let m = t as u32;
            let f = t - f64::from(m);
            (m + u32::from(u < f)).min(n)
        };
        let mag = mag as i32;
        *l = if v < 0.0 { -mag } else { mag };
    }
}

impl QuantizedTensor {
    /// Number of coordinates.
    pub fn len(&self) -> usize {
        self.levels.len()
    }

    /// True iff the tensor has no coordinates.
    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }

    /// Check `n in 1..=MAX_LEVELS`, `r` finite and >= 0, levels in `-n..=n`.
    pub fn validate(&self) -> Result<(), QuantError> {
        self.validate_params()?;
        let n = self.n as i32;
        // A branch-free scan first (vectorises); locate only on failure.
        // `l + n` maps -n..=n to 0..=2n and everything else above 2n.
        let span = 2 * self.n;
        let bad = self.levels.iter().fold(0u32, |acc, &l| {
            acc | u32::from(l.wrapping_add(n) as u32 > span)
        });
        if bad == 0 {
            return Ok(());
        }
        if let Some((index, &level)) = self
            .levels
            .iter()
            .enumerate()
            .find(|&(_, &l)| l < -n || l > n)
        {
            return Err(QuantError::LevelOutOfRange {
                index,
                level,
                n: self.n,
            });
        }
        Ok(())
    }

    /// Check `n in 1..=MAX_LEVELS` and `r` finite and >= 0 (not the levels).
    pub fn validate_params(&self) -> Result<(), QuantError> {
        if self.n == 0 || self.n > MAX_LEVELS {
            return Err(QuantError::BadLevels(self.n));
        }
        if !(self.r >= 0.0 && self.r.is_finite()) {
            return Err(QuantError::BadRange(self.r));
        }
        Ok(())
    }

    /// Dequantized value of one level: `r * level / n` (exactly `+-r` at
    /// `level = +-n`, exactly 0 at level 0).
    #[inline]
    pub fn dequantize_level(&self, level: i32) -> f32 {
        (f64::from(self.r) * f64::from(level) / f64::from(self.n)) as f32
    }

    /// Write `Q(x)` into `out` (must have the tensor's length).
    pub fn dequantize_into(&self, out: &mut [f32]) -> Result<(), QuantError> {
        self.check_len(out.len())?;
        struct Store<'a>(&'a mut [f32]);
        impl ValueSink for Store<'_> {
            #[inline(always)]
            fn take(self, values: impl Iterator<Item = f32>) {
                self.0.iter_mut().zip(values).for_each(|(o, v)| *o = v);
            }
        }
        self.with_values(Store(out));
        Ok(())
    }

    /// Hand `sink` the dequantized values `r * level / n` in order, as
    /// [`QuantizedTensor::dequantize_level`] computes them bit for bit, but
    /// without its f64 division where `n` allows (the consensus sums spend
    /// most of their time here): for `n = 1` the values are `+-r` and `+0`,
    /// which an f32 multiply gives exactly; for a power of two, dividing
    /// by `n` is multiplying by `1 / n` (both exact in f64: `r * level`
    /// has at most 24 + 17 significant bits). The levels must lie in
    /// `-n..=n` (as [`QuantizedTensor::validate`] checks).
    #[inline(always)]
    pub fn with_values<S: ValueSink>(&self, sink: S) {
        let ls = self.levels.iter();
        let r = self.r;
        let (rf, nf) = (f64::from(r), f64::from(self.n));
        if self.n == 1 {
            sink.take(ls.map(|&l| l as f32 * r));
        } else if self.n.is_power_of_two() {
            let inv = 1.0 / nf;
            sink.take(ls.map(|&l| (rf * f64::from(l) * inv) as f32));
        } else {
            sink.take(ls.map(|&l| (rf * f64::from(l) / nf) as f32));
        }
    }

    /// Allocating wrapper of [`QuantizedTensor::dequantize_into`].
    pub fn dequantize(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.len()];
        // Length matches by construction.
        let _ = self.dequantize_into(&mut v);
        v
    }

    /// `acc += alpha * Q(x)`, for the consensus sum of Algorithm 2
    /// (`eps * sum_j w_ij (Q(x_j) - Q(x_i))`).
    pub fn add_scaled_to(&self, alpha: f32, acc: &mut [f32]) -> Result<(), QuantError> {
        self.check_len(acc.len())?;
        let (r, n) = (f64::from(self.r), f64::from(self.n));
        for (a, &l) in acc.iter_mut().zip(&self.levels) {
            *a += alpha * (r * f64::from(l) / n) as f32;
        }
        Ok(())
    }

    fn check_len(&self, got: usize) -> Result<(), QuantError> {
        if got != self.len() {
            return Err(QuantError::LengthMismatch {
                expected: self.len(),
                got,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn rng(seed: u64) -> Xoshiro256PlusPlus {
        Xoshiro256PlusPlus::seed_from_u64(seed)
    }

    /// Test vector: on-level, near-level, tiny and extreme values (r = 1.3).
    fn test_vector() -> Vec<f32> {
        vec![
            1.3, -1.3, 0.0, 0.65, -0.2, 0.01, -1e-6, 1.29, 0.433, -0.977, 0.5, 1e-3, -0.3, 0.7,
            0.9, -1.1,
        ]
    }

    /// Per-coordinate mean and (population) variance of Q(x) over `draws`.
    fn moments(q: &Quantizer, x: &[f32], draws: usize, seed: u64) -> (Vec<f64>, Vec<f64>, f32) {
        let mut rng = rng(seed);
        let mut out = QuantizedTensor::default();
        let mut deq = vec![0.0f32; x.len()];
        let mut s1 = vec![0.0f64; x.len()];
        let mut s2 = vec![0.0f64; x.len()];
        let mut r = 0.0;
        for _ in 0..draws {
            q.quantize_into(x, &mut rng, &mut out).unwrap();
            r = out.r;
            out.dequantize_into(&mut deq).unwrap();
            for i in 0..x.len() {
                let v = f64::from(deq[i]);
                s1[i] += v;
                s2[i] += v * v;
            }
        }
        let d = draws as f64;
        let mean: Vec<f64> = s1.iter().map(|s| s / d).collect();
        let var = s2
            .iter()
            .zip(&mean)
            .map(|(s, m)| (s / d - m * m).max(0.0))
            .collect();
        (mean, var, r)
    }

    /// Exact per-coordinate variance (r/n)^2 f (1 - f) of eq. 10.
    fn exact_var(x: f32, n: u32, r: f32) -> f64 {
        let t = f64::from(x.abs()) * f64::from(n) / f64::from(r);
        let f = t - t.floor();
        (f64::from(r) / f64::from(n)).powi(2) * f * (1.0 - f)
    }

    #[test]
    fn unbiased_within_five_sigma() {
        let x = test_vector();
        let draws = 20_000;
        for (k, n) in [1u32, 2, 3, 4, 8].into_iter().enumerate() {
            let q = Quantizer::new(n).unwrap();
            let (mean, _, r) = moments(&q, &x, draws, 100 + k as u64);
            assert_eq!(r, 1.3);
            for i in 0..x.len() {
                let sigma = exact_var(x[i], n, r).sqrt();
                let bound = 5.0 * sigma / (draws as f64).sqrt() + 1e-6;
                let err = (mean[i] - f64::from(x[i])).abs();
                assert!(
                    err <= bound,
                    "n={n} x={} mean={} err={err} bound={bound}",
                    x[i],
                    mean[i]
                );
            }
        }
    }

    #[test]
    fn variance_bounded_and_matches_eq10() {
        let x = test_vector();
        let draws = 20_000;
        for n in [1u32, 2, 4, 8] {
            let q = Quantizer::new(n).unwrap();
            let (_, var, r) = moments(&q, &x, draws, 7 + u64::from(n));
            let cap = (f64::from(r) / f64::from(n)).powi(2) / 4.0;
            for i in 0..x.len() {
                // A two-valued sample has population variance
                // s^2 p_hat (1 - p_hat) <= s^2/4 deterministically.
                assert!(var[i] <= cap * (1.0 + 1e-6), "n={n} i={i}");
                // And it matches the exact variance statistically: the sample
                // variance s^2 p(1-p) has std <= s^2 sqrt(p(1-p)/D).
                let s2 = (f64::from(r) / f64::from(n)).powi(2);
                let tol = 5.0 * s2 * 0.5 / (draws as f64).sqrt() + 1e-9;
                let ev = exact_var(x[i], n, r);
                assert!((var[i] - ev).abs() <= tol, "n={n} i={i} {} {ev}", var[i]);
            }
        }
    }

    #[test]
    fn outputs_are_on_the_grid() {
        let x = test_vector();
        let mut rng = rng(1);
        for n in [1u32, 2, 3, 4, 8, 255, 256, MAX_LEVELS] {
            let q = Quantizer::new(n).unwrap();
            for _ in 0..200 {
                let t = q.quantize(&x, &mut rng).unwrap();
                t.validate().unwrap();
                for (i, (&l, &xi)) in t.levels.iter().zip(&x).enumerate() {
                    assert!(l.unsigned_abs() <= n);
                    assert!(f64::from(l) * f64::from(xi) >= 0.0, "sign flip at {i}");
                    // Only the two neighbouring levels of n|x|/r occur.
                    let t_exact = f64::from(xi.abs()) * f64::from(n) / f64::from(t.r);
                    let m = l.unsigned_abs() as f64;
                    assert!(m == t_exact.floor() || m == t_exact.ceil(), "i={i}");
                    let v = t.dequantize_level(l);
                    let expect = f64::from(t.r) * f64::from(l) / f64::from(n);
                    assert!((f64::from(v) - expect).abs() <= 1e-7 * f64::from(t.r));
                }
            }
        }
    }

    #[test]
    fn exact_on_levels_is_deterministic() {
        // r = 2, n = 4: step 0.5; every value lies on a level.
        let x = [2.0f32, -2.0, 0.0, 0.5, -0.5, 1.0, -1.5, 1.5, -0.0];
        let q = Quantizer::new(4).unwrap();
        for seed in 0..50 {
            let t = q.quantize(&x, &mut rng(seed)).unwrap();
            assert_eq!(t.r, 2.0);
            assert_eq!(t.levels, vec![4, -4, 0, 1, -1, 2, -3, 3, 0]);
            assert_eq!(t.dequantize(), x.to_vec());
        }
        // The extremes +-r are exact for any r and n.
        let x = [0.3f32, -0.3, 0.1];
        for n in [1u32, 3, 7] {
            let t = Quantizer::new(n)
                .unwrap()
                .quantize(&x, &mut rng(9))
                .unwrap();
            assert_eq!(t.levels[0], n as i32);
            assert_eq!(t.levels[1], -(n as i32));
            assert_eq!(t.dequantize_level(t.levels[0]), 0.3);
            assert_eq!(t.dequantize_level(t.levels[1]), -0.3);
        }
    }

    #[test]
    fn n1_hand_computed_probabilities() {
        // r = 1: P(|q| = 1) = |x| (eq. 11); 0.25 -> 1/4, -0.75 -> 3/4
        // (the reference's complement rule would give 3/4 and 1/4).
        let x = [1.0f32, 0.25, -0.75, 0.0, 0.5];
        let p = [1.0f64, 0.25, 0.75, 0.0, 0.5];
        let q = Quantizer::new(1).unwrap();
        let draws = 40_000;
        let mut hits = [0usize; 5];
        let mut rng = rng(11);
        let mut t = QuantizedTensor::default();
        for _ in 0..draws {
            q.quantize_into(&x, &mut rng, &mut t).unwrap();
            for i in 0..5 {
                let l = t.levels[i];
                let expected_sign = if x[i] < 0.0 { -1 } else { 1 };
                assert!(l == 0 || l == expected_sign);
                hits[i] += usize::from(l != 0);
            }
        }
        for i in 0..5 {
            let freq = hits[i] as f64 / draws as f64;
            let sigma = (p[i] * (1.0 - p[i]) / draws as f64).sqrt();
            assert!((freq - p[i]).abs() <= 5.0 * sigma + 1e-12, "i={i} {freq}");
        }
        assert_eq!(hits[0], draws);
        assert_eq!(hits[3], 0);
    }

    #[test]
    fn zero_tensor_gives_zeros_without_nan() {
        let x = [0.0f32; 17];
        let q = Quantizer::new(3).unwrap();
        let t = q.quantize(&x, &mut rng(0)).unwrap();
        assert_eq!(t.r, 0.0);
        assert!(t.levels.iter().all(|&l| l == 0));
        assert!(t.dequantize().iter().all(|&v| v == 0.0 && !v.is_nan()));
        let e = q.quantize(&[], &mut rng(0)).unwrap();
        assert!(e.is_empty() && e.r == 0.0);
    }

    #[test]
    fn fixed_range_clips_and_validates() {
        let q = Quantizer::with_range(2, RangeMode::Fixed(0.5)).unwrap();
        let t = q.quantize(&[3.0, -0.7, 0.5, 0.25], &mut rng(0)).unwrap();
        assert_eq!(t.r, 0.5);
        assert_eq!(t.levels, vec![2, -2, 2, 1]);
        assert!(Quantizer::with_range(2, RangeMode::Fixed(0.0)).is_err());
        assert!(Quantizer::with_range(2, RangeMode::Fixed(f32::NAN)).is_err());
        assert!(Quantizer::new(0).is_err());
        assert!(Quantizer::new(MAX_LEVELS + 1).is_err());
    }

    #[test]
    fn non_finite_input_is_an_error() {
        let q = Quantizer::new(1).unwrap();
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let e = q.quantize(&[0.1, bad], &mut rng(0)).unwrap_err();
            assert!(matches!(e, QuantError::NonFinite { index: 1, .. }));
        }
    }

    proptest! {
        #[test]
        fn chunked_levels_equal_the_coordinate_at_a_time_form(
            x in prop::collection::vec(prop_oneof![
                -2.0f32..2.0,
                -1e-38f32..1e-38f32,
                Just(0.0f32),
                Just(-0.0f32),
                Just(1.0f32),
                Just(-1.0f32),
            ], 0..1400),
            n in prop_oneof![Just(1u32), Just(2), Just(4), 1u32..70_000],
            r in prop_oneof![Just(0.0f32), Just(1.0), 1e-3f32..3.0, Just(f32::MIN_POSITIVE)],
            seed in 0u64..1000,
        ) {
            // Lengths up to 1400 cross the chunks' ends; r below some |x|
            // is the fixed range's clipping.
            let n = n.min(MAX_LEVELS);
            let (mut fast, mut slow) = (rng(seed), rng(seed));
            let mut a = vec![7i32; x.len()];
            let mut b = vec![-7i32; x.len()];
            quantize_levels(&x, n, r, &mut fast, &mut a);
            quantize_levels_scalar(&x, n, r, &mut slow, &mut b);
            prop_assert_eq!(&a, &b);
            // Both took one draw per coordinate.
            prop_assert_eq!(fast.next_u64(), slow.next_u64());
            // The portable form alone (the CPUs without AVX-512) too.
            if r > 0.0 {
                let mut g = rng(seed);
                let draws: Vec<u64> = x.iter().map(|_| g.next_u64()).collect();
                let mut c = vec![9i32; x.len()];
                levels_of_chunk_portable(&x, &draws, n, r, &mut c);
                prop_assert_eq!(&c, &b);
                let mut d = vec![9i32; x.len()];
                levels_of_chunk_floor(&x, &draws, n, r, &mut d);
                prop_assert_eq!(&d, &b);
                if n == 1 {
                    let mut d = vec![9i32; x.len()];
                    levels_of_chunk_one(&x, &draws, r, &mut d);
                    prop_assert_eq!(&d, &b);
                }
            }
        }

        #[test]
        fn inf_norm_is_the_largest_magnitude(
            x in prop::collection::vec(prop_oneof![
                -1e30f32..1e30f32,
                -1e-38f32..1e-38f32,
                Just(-0.0f32),
                Just(f32::MIN_POSITIVE / 4.0),
            ], 0..300),
            bad in prop::option::of((0usize..300, prop_oneof![
                Just(f32::NAN),
                Just(-f32::NAN),
                Just(f32::INFINITY),
                Just(f32::NEG_INFINITY),
            ])),
        ) {
            let mut x = x;
            let want = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            match bad {
                Some((at, v)) if !x.is_empty() => {
                    let at = at % x.len();
                    x[at] = v;
                    // The first non-finite value is named (one at `at`).
                    let first = x.iter().position(|v| !v.is_finite()).unwrap();
                    let got = match inf_norm(&x) {
                        Err(QuantError::NonFinite { index, .. }) => Some(index),
                        _ => None,
                    };
                    prop_assert_eq!(got, Some(first));
                }
                _ => prop_assert_eq!(inf_norm(&x).unwrap().to_bits(), want.to_bits()),
            }
        }
    }

    proptest! {
        #[test]
        fn dequantized_values_are_r_level_over_n_bit_for_bit(
            n in prop_oneof![Just(1u32), Just(2), Just(3), Just(4), Just(64), Just(MAX_LEVELS), 1u32..=MAX_LEVELS],
            r in prop_oneof![
                Just(0.0f32),
                Just(f32::MIN_POSITIVE),
                Just(1e-45f32),
                Just(f32::MAX),
                0.0f32..4.0,
                1e-38f32..1e-30,
            ],
            raw in prop::collection::vec(any::<u32>(), 0..300),
        ) {
            // Levels anywhere in -n..=n, the ends always among them.
            let span = 2 * u64::from(n) + 1;
            let mut levels: Vec<i32> = raw
                .iter()
                .map(|&v| (u64::from(v) % span) as i32 - n as i32)
                .collect();
            levels.extend([n as i32, -(n as i32), 0]);
            let q = QuantizedTensor { n, r, levels };
            let mut out = vec![f32::NAN; q.len()];
            q.dequantize_into(&mut out).unwrap();
            for (&l, &v) in q.levels.iter().zip(&out) {
                // Eq. 9's value, computed the direct way in f64.
                let want = (f64::from(r) * f64::from(l) / f64::from(n)) as f32;
                prop_assert_eq!(v.to_bits(), want.to_bits(), "n={} r={} l={}", n, r, l);
            }
        }
    }

    #[test]
    fn rng_consumption_is_one_draw_per_coordinate() {
        use rand::Rng as _;
        let q = Quantizer::new(2).unwrap();
        for x in [vec![0.0f32; 10], vec![0.3; 10], test_vector()] {
            let mut a = rng(5);
            let mut b = rng(5);
            q.quantize(&x, &mut a).unwrap();
            for _ in 0..x.len() {
                b.next_u64();
            }
            assert_eq!(a.next_u64(), b.next_u64());
        }
    }

    #[test]
    fn add_scaled_and_lengths() {
        let q = QuantizedTensor {
            n: 2,
            r: 1.0,
            levels: vec![2, -1, 0],
        };
        let mut acc = vec![1.0f32, 1.0, 1.0];
        q.add_scaled_to(0.5, &mut acc).unwrap();
        assert_eq!(acc, vec![1.5, 0.75, 1.0]);
        assert!(q.add_scaled_to(1.0, &mut [0.0; 2]).is_err());
        assert!(q.dequantize_into(&mut [0.0; 4]).is_err());
        let bad = QuantizedTensor {
            n: 2,
            r: 1.0,
            levels: vec![3],
        };
        assert!(matches!(
            bad.validate(),
            Err(QuantError::LevelOutOfRange { .. })
        ));
    }

    proptest! {
        #[test]
        fn prop_levels_valid(
            x in prop::collection::vec(-1e30f32..1e30f32, 0..200),
            n in 1u32..=64,
            seed in any::<u64>(),
        ) {
            let t = Quantizer::new(n).unwrap().quantize(&x, &mut rng(seed)).unwrap();
            prop_assert!(t.validate().is_ok());
            prop_assert_eq!(t.len(), x.len());
            for (&l, &xi) in t.levels.iter().zip(&x) {
                prop_assert!(f64::from(l) * f64::from(xi) >= 0.0);
                let v = t.dequantize_level(l);
                prop_assert!(v.is_finite());
                // |q - x| < r/n: Q only picks the two neighbouring levels.
                let err = (f64::from(v) - f64::from(xi)).abs();
                prop_assert!(err <= f64::from(t.r) / f64::from(n) * (1.0 + 1e-6));
            }
        }
    }
}

/// Micro-benchmark of the quantizer (not a test: no timing assertions).
/// `cargo test --release comm::quant::bench -- --ignored --nocapture`.
#[cfg(test)]
mod bench {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;
    use std::time::Instant;

    #[test]
    #[ignore]
    fn bench_quantize_levels() {
        // One critic LSTM block (docs/model.md section 6: 33,280 parameters).
        let mut g = Xoshiro256PlusPlus::seed_from_u64(3);
        let x: Vec<f32> = (0..33_280)
            .map(|_| (g.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
            .collect();
        let r = inf_norm(&x).unwrap_or(1.0);
        let mut levels = vec![0i32; x.len()];
        let mut time = |f: &mut dyn FnMut(&mut Xoshiro256PlusPlus, &mut [i32])| {
            let mut t: Vec<f64> = (0..15)
                .map(|_| {
                    let s = Instant::now();
                    for _ in 0..200 {
                        f(&mut g, &mut levels);
                    }
                    s.elapsed().as_secs_f64() * 1e6 / 200.0
                })
                .collect();
            t.sort_by(f64::total_cmp);
            (t[0], t[7], t[14])
        };
        for n in [1u32, 4] {
            for _ in 0..3 {
                let c = time(&mut |g, l| quantize_levels(&x, n, r, g, l));
                let s = time(&mut |g, l| quantize_levels_scalar(&x, n, r, g, l));
                println!(
                    "n={n}: chunked {:.1}/{:.1}/{:.1} us, scalar {:.1}/{:.1}/{:.1} us (min/median/max)",
                    c.0, c.1, c.2, s.0, s.1, s.2
                );
            }
        }
    }
}
