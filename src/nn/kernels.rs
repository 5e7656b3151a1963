//! Inner loops shared by the layers: dot products, matrix-vector products
//! and f32 activations.
//!
//! Why hand-written: in rollout every agent runs one LSTM step per
//! environment step (docs/model.md section 5), i.e. two 256x64 matrix-vector products
//! for a single row, where a gemm call's packing overhead dominates. The loops
//! below keep several independent accumulators over fixed-size chunks so that
//! LLVM turns them into SIMD code without reassociating float sums (which it
//! may not do on its own).

use super::Scalar;

/// Number of independent accumulator lanes per row.
const L: usize = 8;

/// `sum_j a[j] * b[j]` with `L` interleaved partial sums.
#[inline(always)]
pub(crate) fn dot<T: Scalar>(a: &[T], b: &[T]) -> T {
    debug_assert_eq!(a.len(), b.len());
    let n = a.len().min(b.len());
    let nl = n / L * L;
    let mut acc = [T::zero(); L];
    for (ac, bc) in a[..nl].chunks_exact(L).zip(b[..nl].chunks_exact(L)) {
        for l in 0..L {
            acc[l] = acc[l] + ac[l] * bc[l];
        }
    }
    let mut s = reduce(&acc);
    for (&x, &y) in a[nl..n].iter().zip(&b[nl..n]) {
        s = s + x * y;
    }
    s
}

/// Pairwise sum of the accumulator lanes.
#[inline(always)]
fn reduce<T: Scalar>(acc: &[T; L]) -> T {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// `y[r] += sum_j w[r, j] * x[j]` for a row-major `w` of shape
/// `[y.len(), x.len()]` (dispatches to SIMD kernels for f32 when available).
#[inline(always)]
pub(crate) fn matvec_acc<T: Scalar>(w: &[T], x: &[T], y: &mut [T]) {
    T::matvec_acc(w, x, y);
}

/// `y[j] += sum_r v[r] * w[r, j]` (i.e. `y += w^T v`) for a row-major `w` of
/// shape `[v.len(), y.len()]` (dispatches to SIMD kernels for f32).
#[inline(always)]
pub(crate) fn matvec_t_acc<T: Scalar>(w: &[T], v: &[T], y: &mut [T]) {
    T::matvec_t_acc_ld(w, y.len(), v, y);
}

/// [`matvec_t_acc`] with row r of `w` at `w[r * ld..r * ld + y.len()]`
/// (`ld >= y.len()`): the product with a column block of a wider matrix.
#[inline(always)]
pub(crate) fn matvec_t_acc_ld<T: Scalar>(w: &[T], ld: usize, v: &[T], y: &mut [T]) {
    T::matvec_t_acc_ld(w, ld, v, y);
}

/// `y += W x` from the transposed weights `wt` (`[x.len(), y.len()]`
/// row-major: row j is column j of W), skipping zero inputs. Every `y[r]`
/// is summed in the order of j, so skipping a zero term changes nothing
/// (dispatches to SIMD kernels for f32; see [`simd::matvec_cols_acc`]).
///
/// [`simd::matvec_cols_acc`]: super::simd
#[inline(always)]
pub(crate) fn matvec_cols_acc<T: Scalar>(wt: &[T], x: &[T], y: &mut [T]) {
    T::matvec_cols_acc(wt, x, y);
}

/// `x[i] = sigmoid(x[i])` over a slice.
#[inline(always)]
pub(crate) fn sigmoid_slice<T: Scalar>(x: &mut [T]) {
    T::sigmoid_slice(x);
}

/// `x[i] = tanh(x[i])` over a slice.
#[inline(always)]
pub(crate) fn tanh_slice<T: Scalar>(x: &mut [T]) {
    T::tanh_slice(x);
}

/// Portable [`matvec_acc`].
#[inline]
pub(crate) fn matvec_acc_portable<T: Scalar>(w: &[T], x: &[T], y: &mut [T]) {
    let cols = x.len();
    let rows = y.len();
    debug_assert!(w.len() >= rows * cols);
    if cols == 0 {
        return;
    }
    for (yv, wr) in y.iter_mut().zip(w[..rows * cols].chunks_exact(cols)) {
        *yv = *yv + dot(wr, x);
    }
}

/// Portable [`matvec_t_acc_ld`]: rows are added in order, one product
/// then one add per term (no fused multiply-add).
#[inline]
pub(crate) fn matvec_t_acc_portable<T: Scalar>(w: &[T], ld: usize, v: &[T], y: &mut [T]) {
    let cols = y.len();
    let rows = v.len();
    debug_assert!(cols <= ld && (rows == 0 || w.len() >= (rows - 1) * ld + cols));
    if cols == 0 {
        return;
    }
    let row = |r: usize| &w[r * ld..r * ld + cols];
    let mut r = 0;
    // Four rows per pass over y: a quarter of the loads and stores of y.
    while r + 4 <= rows {
        let (w0, w1, w2, w3) = (row(r), row(r + 1), row(r + 2), row(r + 3));
        let (v0, v1, v2, v3) = (v[r], v[r + 1], v[r + 2], v[r + 3]);
        for j in 0..cols {
            y[j] = y[j] + v0 * w0[j] + v1 * w1[j] + v2 * w2[j] + v3 * w3[j];
        }
        r += 4;
    }
    for (&vr, r) in v[r..].iter().zip(r..) {
        for (yv, &wv) in y.iter_mut().zip(row(r)) {
            *yv = *yv + vr * wv;
        }
    }
}

/// Portable [`matvec_cols_acc`] (unfused multiply-add, so its rounding
/// differs from the SIMD kernels' FMA).
#[inline]
pub(crate) fn matvec_cols_acc_portable<T: Scalar>(wt: &[T], x: &[T], y: &mut [T]) {
    let ny = y.len();
    assert!(
        wt.len() >= x.len() * ny,
        "matvec_cols_acc: weights too small"
    );
    if ny == 0 {
        return;
    }
    for (&xj, row) in x.iter().zip(wt.chunks_exact(ny)) {
        if xj != T::zero() {
            for (yv, &w) in y.iter_mut().zip(row) {
                *yv = *yv + xj * w;
            }
        }
    }
}

/// `dst[j * ld + r] = src[r * cols + j]` (row-major `src` `[rows, cols]`).
pub(crate) fn transpose_into_portable<T: Copy>(
    src: &[T],
    rows: usize,
    cols: usize,
    dst: &mut [T],
    ld: usize,
) {
    // 16 rows at a time, so each written run is about one cache line.
    for r0 in (0..rows).step_by(16) {
        let n = (rows - r0).min(16);
        for j in 0..cols {
            for (k, d) in dst[j * ld + r0..][..n].iter_mut().enumerate() {
                *d = src[(r0 + k) * cols + j];
            }
        }
    }
}

/// Branch-free `exp` for f32 (Cephes-style range reduction and degree-6
/// polynomial, about 1 ulp); inputs are clamped to `[-87, 88]` so the result
/// is always a normal number. Vectorisable, unlike a call to libm's `expf`.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = if x > 88.0 { 88.0 } else { x };
    let x = if x < -87.0 { -87.0 } else { x };
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    // The low mantissa bits of `t` hold the integer n (|n| <= 127).
    let ni = t.to_bits() as i32 - 0x4B40_0000;
    // r = x - n ln 2, with ln 2 split in an exactly representable high part.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let p = (((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2)
        * r
        + 1.666_666_5e-1)
        * r
        + 0.5)
        * z
        + r
        + 1.0;
    p * f32::from_bits(((ni + 127) << 23) as u32)
}

/// Logistic sigmoid for f32 via [`exp_f32`].
#[inline(always)]
pub(crate) fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// `tanh` for f32: `(1 - e) / (1 + e)` with `e = exp(-2|x|)`, and an odd
/// Taylor polynomial near zero where that quotient loses relative precision.
#[inline(always)]
pub(crate) fn tanh_f32(x: f32) -> f32 {
    let a = x.abs();
    let e = exp_f32(-2.0 * a);
    let big = (1.0 - e) / (1.0 + e);
    let z = a * a;
    // a - a^3/3 + 2a^5/15 - 17a^7/315; next term < 2e-10 for a < 0.125.
    let small = a + a * z * (-1.0 / 3.0 + z * (2.0 / 15.0 + z * (-17.0 / 315.0)));
    let t = if a < 0.125 { small } else { big };
    t.copysign(x)
}

/// Portable [`sigmoid_slice`].
#[inline]
pub(crate) fn sigmoid_slice_portable<T: Scalar>(x: &mut [T]) {
    for v in x.iter_mut() {
        *v = v.sigmoid();
    }
}

/// Portable [`tanh_slice`].
#[inline]
pub(crate) fn tanh_slice_portable<T: Scalar>(x: &mut [T]) {
    for v in x.iter_mut() {
        *v = v.tanh_act();
    }
}

/// `y[i] += x[i]`.
#[inline]
pub(crate) fn add_assign<T: Scalar>(y: &mut [T], x: &[T]) {
    debug_assert_eq!(y.len(), x.len());
    for (a, &b) in y.iter_mut().zip(x) {
        *a = *a + b;
    }
}

/// `y += W[:, col0..col0 + y.len()]^T v` for a row-major `W` of `v.len()`
/// rows and row stride `ld`: the input gradient of a column block of a
/// layer's input (the message part of NeurComm's LSTM input), without
/// computing the other columns.
pub fn matvec_t_acc_cols<T: Scalar>(w: &[T], ld: usize, col0: usize, v: &[T], y: &mut [T]) {
    let n = y.len();
    assert!(col0 + n <= ld && w.len() >= v.len() * ld);
    matvec_t_acc_ld(&w[col0..], ld, v, y);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_activations_match_std() {
        let mut worst = [0.0f64; 3];
        let mut x = -30.0f32;
        while x <= 30.0 {
            let e = exp_f32(x) as f64;
            let ex = (x as f64).exp();
            worst[0] = worst[0].max(((e - ex) / ex).abs());
            worst[1] =
                worst[1].max((sigmoid_f32(x) as f64 - 1.0 / (1.0 + (-x as f64).exp())).abs());
            worst[2] = worst[2].max((tanh_f32(x) as f64 - (x as f64).tanh()).abs());
            x += 0.000_37;
        }
        assert!(worst[0] < 3e-7, "exp rel err {}", worst[0]);
        assert!(worst[1] < 2e-7, "sigmoid abs err {}", worst[1]);
        assert!(worst[2] < 2e-7, "tanh abs err {}", worst[2]);
        // tanh keeps its relative precision near zero and its sign.
        for &x in &[1e-6f32, -3e-4, 0.1, -0.124, 0.126] {
            let rel = ((tanh_f32(x) as f64 - (x as f64).tanh()) / (x as f64).tanh()).abs();
            assert!(rel < 1e-6, "tanh({x}) rel err {rel}");
        }
        assert_eq!(tanh_f32(100.0), 1.0);
        assert_eq!(tanh_f32(-100.0), -1.0);
        assert_eq!(sigmoid_f32(200.0), 1.0);
        assert!(sigmoid_f32(-200.0) >= 0.0 && sigmoid_f32(-200.0) < 1e-37);
        assert!(exp_f32(f32::NAN).is_nan() && tanh_f32(f32::NAN).is_nan());
    }

    #[test]
    fn matvec_kernels_match_naive() {
        for &(rows, cols) in &[(1usize, 1usize), (3, 7), (4, 8), (9, 13), (256, 64), (5, 0)] {
            let w: Vec<f64> = (0..rows * cols)
                .map(|i| ((i * 37 % 11) as f64) - 5.0)
                .collect();
            let x: Vec<f64> = (0..cols).map(|i| (i as f64) * 0.5 - 1.0).collect();
            let v: Vec<f64> = (0..rows).map(|i| 2.0 - (i as f64) * 0.25).collect();
            let mut y = vec![1.0; rows];
            matvec_acc_portable(&w, &x, &mut y);
            for r in 0..rows {
                let e: f64 = 1.0 + (0..cols).map(|j| w[r * cols + j] * x[j]).sum::<f64>();
                assert!((y[r] - e).abs() < 1e-9);
            }
            let mut z = vec![-1.0; cols];
            matvec_t_acc_portable(&w, cols, &v, &mut z);
            for j in 0..cols {
                let e: f64 = -1.0 + (0..rows).map(|r| w[r * cols + j] * v[r]).sum::<f64>();
                assert!((z[j] - e).abs() < 1e-9);
            }
            assert!((dot(&x, &x) - x.iter().map(|a| a * a).sum::<f64>()).abs() < 1e-9);
        }
    }
}
