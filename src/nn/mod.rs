//! Small hand-derived neural-network core (docs/model.md sections 4 and 5).
//!
//! Why hand-derived: the networks of docs/model.md section 4 are tiny (a 64-unit
//! Linear, one 64-unit LSTMCell and two heads per agent), so an autodiff
//! framework would cost more in bookkeeping than the arithmetic itself. Every
//! layer here is a `Copy` descriptor holding offsets into one flat parameter
//! vector ([`ParamLayout`]); forward and backward passes read `&[T]` params
//! and accumulate into a `&mut [T]` gradient vector of the same layout, so the
//! optimizer ([`optim`]), gradient clipping, consensus on a sub-range
//! (docs/model.md section 6) and checkpoint export all work on flat slices.
//!
//! Everything is generic over [`Scalar`] (f32 for training, f64 for the
//! finite-difference gradient checks in the tests).
//!
//! Conventions shared by every backward pass: gradients with respect to
//! parameters *and* inputs are accumulated (`+=`), so the caller zeroes them
//! once and several consumers of one tensor (e.g. actor and critic heads
//! reading the same LSTM output) simply add into the same buffer. (Two
//! documented exceptions write instead: the loss gradient of
//! [`categorical::pg_entropy_grad`] and the workspace-owned dL/dh0, dL/dc0.)
//! Shape mismatches are programming errors of this internal core: they are
//! checked with `debug_assert!` (and by slice indexing), not reported as
//! `Result`s.
//!
//! Speed (the rollout and training hot loop of docs/model.md section 5): all buffers
//! live in caller-owned workspaces sized once, so the passes allocate nothing
//! themselves (only `matrixmultiply` allocates its packing buffer inside the
//! batched gemm calls that the no-pack AVX-512 kernel does not take). Single-row passes use matrix-vector kernels; for f32
//! they dispatch at run time to AVX2 + FMA versions (`simd`), otherwise to
//! portable loops.

pub mod categorical;
pub mod init;
mod kernels;
pub mod linear;
pub mod lstm;
pub mod optim;
pub mod params;
pub(crate) mod simd;

#[cfg(test)]
mod bench;
#[cfg(test)]
mod tests;

use std::fmt::Debug;
use std::iter::Sum;

use num_traits::Float;

pub use init::orthogonal;
pub use kernels::matvec_t_acc_cols;
pub use linear::Linear;
pub use lstm::{LstmCell, LstmWorkspace};
pub use optim::{RmsProp, RmsPropConfig, clip_grad_norm, sum_squares};
pub use params::{AlignedParams, AlignedVec, ParamLayout, TensorSpec};

/// Floating-point element type of the networks: f32 for training, f64 for
/// gradient checks.
///
/// Besides [`Float`], it provides a strided general matrix multiply (backed by
/// `matrixmultiply`) and the two activations of the LSTM. The activations have
/// exact default implementations; f32 overrides them with branch-free
/// approximations (about 1e-7 absolute error) that LLVM can vectorise, since
/// libm's scalar `expf`/`tanhf` calls would otherwise cost as much as the
/// LSTM's matrix-vector products.
pub trait Scalar: Float + Copy + Default + Send + Sync + Debug + 'static + Sum {
    /// Raw `C <- alpha * A B + beta * C` with A `[m, k]`, B `[k, n]`,
    /// C `[m, n]`, each given by a pointer and (row, column) strides in
    /// elements.
    ///
    /// # Safety
    /// Every element addressed by the dimensions and strides must lie inside
    /// the allocation behind its pointer, and C must not overlap A or B. If
    /// `beta` is zero C is not read.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_unchecked(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );

    /// Bounds-checked `C <- alpha * A B + beta * C` on slices with
    /// non-negative (row, column) strides.
    ///
    /// # Panics
    /// If any addressed element lies outside its slice (a caller bug).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        rsb: usize,
        csb: usize,
        beta: Self,
        c: &mut [Self],
        rsc: usize,
        csc: usize,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        assert!(fits(c.len(), m, n, rsc, csc), "gemm: C too small");
        if k > 0 {
            assert!(fits(a.len(), m, k, rsa, csa), "gemm: A too small");
            assert!(fits(b.len(), k, n, rsb, csb), "gemm: B too small");
        }
        // `fits` checked that the strides of every matrix that is read fit in
        // isize (A's and B's are not read when k == 0).
        let s = |x: usize| x as isize;
        // SAFETY: the asserts above keep every addressed element of A, B and
        // C inside its slice; `c` is a unique borrow so it cannot overlap the
        // shared borrows `a` and `b`.
        unsafe {
            Self::gemm_unchecked(
                m,
                k,
                n,
                alpha,
                a.as_ptr(),
                s(rsa),
                s(csa),
                b.as_ptr(),
                s(rsb),
                s(csb),
                beta,
                c.as_mut_ptr(),
                s(rsc),
                s(csc),
            );
        }
    }

    /// Conversion from f64 (rounding for f32).
    fn from_f64(x: f64) -> Self;

    /// Conversion to f64 (exact).
    fn to_f64(self) -> f64;

    /// Logistic sigmoid `1 / (1 + exp(-x))`, used for the LSTM's i, f, o gates.
    #[inline(always)]
    fn sigmoid(self) -> Self {
        Self::one() / (Self::one() + (-self).exp())
    }

    /// Hyperbolic tangent, used for the LSTM's g gate and cell output.
    #[inline(always)]
    fn tanh_act(self) -> Self {
        self.tanh()
    }

    /// Kernel hook: `y += W x` (W row-major `[y.len(), x.len()]`).
    #[doc(hidden)]
    #[inline(always)]
    fn matvec_acc(w: &[Self], x: &[Self], y: &mut [Self]) {
        kernels::matvec_acc_portable(w, x, y);
    }

    /// Kernel hook: `y += W^T v` (row r of W at `w[r * ld..]`, `v.len()`
    /// rows of which the first `y.len()` columns are used).
    #[doc(hidden)]
    #[inline(always)]
    fn matvec_t_acc_ld(w: &[Self], ld: usize, v: &[Self], y: &mut [Self]) {
        kernels::matvec_t_acc_portable(w, ld, v, y);
    }

    /// Kernel hook: `y += W x` from `W^T` (`[x.len(), y.len()]`), zero
    /// inputs skipped.
    #[doc(hidden)]
    #[inline(always)]
    fn matvec_cols_acc(wt: &[Self], x: &[Self], y: &mut [Self]) {
        kernels::matvec_cols_acc_portable(wt, x, y);
    }

    /// Kernel hook: `dst[j * ld + r] = src[r * cols + j]`.
    #[doc(hidden)]
    #[inline(always)]
    fn transpose_into(src: &[Self], rows: usize, cols: usize, dst: &mut [Self], ld: usize) {
        kernels::transpose_into_portable(src, rows, cols, dst, ld);
    }

    /// Kernel hook: in-place [`Scalar::sigmoid`] over a slice.
    #[doc(hidden)]
    #[inline(always)]
    fn sigmoid_slice(x: &mut [Self]) {
        kernels::sigmoid_slice_portable(x);
    }

    /// Kernel hook: in-place [`Scalar::tanh_act`] over a slice.
    #[doc(hidden)]
    #[inline(always)]
    fn tanh_slice(x: &mut [Self]) {
        kernels::tanh_slice_portable(x);
    }
}

/// True when a non-empty `[rows, cols]` view with strides `(rs, cs)` lies
/// inside a slice of length `len` and its offsets fit in `isize` (checked
/// arithmetic: an overflowing extent must not pass the bounds check).
#[inline]
fn fits(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    let last = (rows - 1)
        .checked_mul(rs)
        .and_then(|a| (cols - 1).checked_mul(cs).and_then(|b| a.checked_add(b)));
    let max = isize::MAX as usize;
    matches!(last, Some(l) if l < len) && rs <= max && cs <= max
}

impl Scalar for f64 {
    #[inline]
    unsafe fn gemm_unchecked(
        m: usize,
        k: usize,
        n: usize,
        alpha: f64,
        a: *const f64,
        rsa: isize,
        csa: isize,
        b: *const f64,
        rsb: isize,
        csb: isize,
        beta: f64,
        c: *mut f64,
        rsc: isize,
        csc: isize,
    ) {
        // SAFETY: forwarded contract of `gemm_unchecked`.
        unsafe {
            matrixmultiply::dgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
        }
    }

    #[inline(always)]
    fn from_f64(x: f64) -> f64 {
        x
    }

    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

impl Scalar for f32 {
    #[inline]
    unsafe fn gemm_unchecked(
        m: usize,
        k: usize,
        n: usize,
        alpha: f32,
        a: *const f32,
        rsa: isize,
        csa: isize,
        b: *const f32,
        rsb: isize,
        csb: isize,
        beta: f32,
        c: *mut f32,
        rsc: isize,
        csc: isize,
    ) {
        if simd::gemm_acc_512_applies(k, n, alpha, beta, csb, csc) {
            // SAFETY: AVX-512F is available and the call's shape is one the
            // kernel handles; bounds and aliasing are this function's contract.
            unsafe { simd::gemm_acc_512(m, k, n, a, rsa, csa, b, rsb, c, rsc) };
            return;
        }
        // SAFETY: forwarded contract of `gemm_unchecked`.
        unsafe {
            matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
        }
    }

    #[inline(always)]
    fn from_f64(x: f64) -> f32 {
        x as f32
    }

    #[inline(always)]
    fn to_f64(self) -> f64 {
        f64::from(self)
    }

    #[inline(always)]
    fn sigmoid(self) -> f32 {
        kernels::sigmoid_f32(self)
    }

    #[inline(always)]
    fn tanh_act(self) -> f32 {
        kernels::tanh_f32(self)
    }

    #[inline(always)]
    fn matvec_acc(w: &[f32], x: &[f32], y: &mut [f32]) {
        if simd::available() {
            // SAFETY: the CPU supports AVX2 and FMA.
            unsafe { simd::matvec_acc(w, x, y) }
        } else {
            kernels::matvec_acc_portable(w, x, y);
        }
    }

    #[inline(always)]
    fn transpose_into(src: &[f32], rows: usize, cols: usize, dst: &mut [f32], ld: usize) {
        if simd::available() {
            // SAFETY: the CPU supports AVX2.
            unsafe { simd::transpose_into(src, rows, cols, dst, ld) }
        } else {
            kernels::transpose_into_portable(src, rows, cols, dst, ld);
        }
    }

    #[inline(always)]
    fn matvec_cols_acc(wt: &[f32], x: &[f32], y: &mut [f32]) {
        if simd::available() {
            // SAFETY: the CPU supports AVX2 and FMA.
            unsafe { simd::matvec_cols_acc(wt, x, y) }
        } else {
            kernels::matvec_cols_acc_portable(wt, x, y);
        }
    }

    #[inline(always)]
    fn matvec_t_acc_ld(w: &[f32], ld: usize, v: &[f32], y: &mut [f32]) {
        if simd::available() {
            // SAFETY: the CPU supports AVX2 and FMA.
            unsafe { simd::matvec_t_acc_ld(w, ld, v, y) }
        } else {
            kernels::matvec_t_acc_portable(w, ld, v, y);
        }
    }

    #[inline(always)]
    fn sigmoid_slice(x: &mut [f32]) {
        if simd::available() {
            // SAFETY: the CPU supports AVX2 and FMA.
            unsafe { simd::sigmoid_slice(x) }
        } else {
            kernels::sigmoid_slice_portable(x);
        }
    }

    #[inline(always)]
    fn tanh_slice(x: &mut [f32]) {
        if simd::available() {
            // SAFETY: the CPU supports AVX2 and FMA.
            unsafe { simd::tanh_slice(x) }
        } else {
            kernels::tanh_slice_portable(x);
        }
    }
}

#[cfg(test)]
mod gemm_tests {
    use super::Scalar;

    #[test]
    fn gemm_strided_by_hand() {
        // A = [[1, 2], [3, 4]] row-major, B = A^T via strides: C = A A^T.
        let a = [1.0f64, 2.0, 3.0, 4.0];
        let mut c = [1.0f64; 4];
        f64::gemm(2, 2, 2, 1.0, &a, 2, 1, &a, 1, 2, 0.5, &mut c, 2, 1);
        assert_eq!(c, [5.5, 11.5, 11.5, 25.5]);
        let a32 = [1.0f32, 2.0, 3.0, 4.0];
        let mut c32 = [0.0f32; 4];
        f32::gemm(2, 2, 2, 2.0, &a32, 2, 1, &a32, 2, 1, 0.0, &mut c32, 1, 2);
        // 2 * A A, stored column-major.
        assert_eq!(c32, [14.0, 30.0, 20.0, 44.0]);
        // k = 0 only scales C.
        f64::gemm(2, 0, 2, 1.0, &[], 0, 0, &[], 0, 0, 2.0, &mut c, 2, 1);
        assert_eq!(c, [11.0, 23.0, 23.0, 51.0]);
    }

    #[test]
    #[should_panic(expected = "C too small")]
    fn gemm_checks_bounds() {
        let a = [1.0f64; 4];
        let mut c = [0.0f64; 3];
        f64::gemm(2, 2, 2, 1.0, &a, 2, 1, &a, 2, 1, 0.0, &mut c, 2, 1);
    }

    #[test]
    #[should_panic(expected = "A too small")]
    fn gemm_checks_overflowing_strides() {
        let a = [1.0f64; 4];
        let mut c = [0.0f64; 4];
        f64::gemm(
            2,
            2,
            2,
            1.0,
            &a,
            usize::MAX / 2 + 1,
            1,
            &a,
            2,
            1,
            0.0,
            &mut c,
            2,
            1,
        );
    }
}
