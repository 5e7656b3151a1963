//! Fully connected layer `y = W x + b` (PyTorch `nn.Linear`, docs/model.md section 4).
//!
//! Batched passes use gemm (training re-runs a whole 60-step batch, docs/model.md
//! section 5); the single-row passes are plain dot-product loops for rollout,
//! where one row per environment step makes gemm's packing overhead dominate.

use rand::Rng;

use super::kernels::{dot, matvec_acc};
use super::params::ParamLayout;
use super::{Scalar, init};

/// Descriptor of a Linear layer inside a flat parameter vector: weight
/// `[n_out, n_in]` row-major at `w`, bias `[n_out]` at `b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Linear {
    /// Offset of the weight.
    pub w: usize,
    /// Offset of the bias.
    pub b: usize,
    /// Input width.
    pub n_in: usize,
    /// Output width.
    pub n_out: usize,
}

impl Linear {
    /// Registers `{prefix}.weight` `[n_out, n_in]` and `{prefix}.bias`
    /// `[n_out]` in `layout`.
    pub fn new(layout: &mut ParamLayout, prefix: &str, n_in: usize, n_out: usize) -> Self {
        let w = layout.add(format!("{prefix}.weight"), &[n_out, n_in]);
        let b = layout.add(format!("{prefix}.bias"), &[n_out]);
        Self { w, b, n_in, n_out }
    }

    /// Weight slice `[n_out * n_in]`.
    #[inline]
    pub fn weight<'a, T>(&self, params: &'a [T]) -> &'a [T] {
        &params[self.w..self.w + self.n_out * self.n_in]
    }

    /// Bias slice `[n_out]`.
    #[inline]
    pub fn bias<'a, T>(&self, params: &'a [T]) -> &'a [T] {
        &params[self.b..self.b + self.n_out]
    }

    /// Orthogonal weight (gain 1), zero bias (docs/model.md section 4).
    pub fn init<T: Scalar, R: Rng + ?Sized>(&self, params: &mut [T], rng: &mut R) {
        let (o, i) = (self.n_out, self.n_in);
        init::orthogonal(&mut params[self.w..self.w + o * i], o, i, 1.0, rng);
        params[self.b..self.b + o].fill(T::zero());
    }

    /// Batched forward `Y[B, out] = X[B, in] W^T + b` (overwrites `y`).
    pub fn forward<T: Scalar>(&self, params: &[T], x: &[T], batch: usize, y: &mut [T]) {
        let (ni, no) = (self.n_in, self.n_out);
        debug_assert_eq!(x.len(), batch * ni);
        debug_assert_eq!(y.len(), batch * no);
        let bias = self.bias(params);
        for row in y.chunks_exact_mut(no).take(batch) {
            row.copy_from_slice(bias);
        }
        if no == 1 {
            // Value heads: a gemm with n = 1 is all packing; dots are cheaper.
            let w = self.weight(params);
            for (yv, xr) in y.iter_mut().zip(x.chunks_exact(ni)) {
                *yv = *yv + dot(w, xr);
            }
            return;
        }
        // B = W^T viewed through strides: B[k][n] = W[n][k].
        T::gemm(
            batch,
            ni,
            no,
            T::one(),
            x,
            ni,
            1,
            self.weight(params),
            1,
            ni,
            T::one(),
            y,
            no,
            1,
        );
    }

    /// Batched forward followed by ReLU.
    pub fn forward_relu<T: Scalar>(&self, params: &[T], x: &[T], batch: usize, y: &mut [T]) {
        self.forward(params, x, batch, y);
        relu_inplace(y);
    }

    /// Single-row forward `y = W x + b` (overwrites `y`), for rollout.
    #[inline]
    pub fn forward_row<T: Scalar>(&self, params: &[T], x: &[T], y: &mut [T]) {
        debug_assert_eq!(x.len(), self.n_in);
        debug_assert_eq!(y.len(), self.n_out);
        y.copy_from_slice(self.bias(params));
        matvec_acc(self.weight(params), x, y);
    }

    /// Single-row forward followed by ReLU.
    #[inline]
    pub fn forward_row_relu<T: Scalar>(&self, params: &[T], x: &[T], y: &mut [T]) {
        self.forward_row(params, x, y);
        relu_inplace(y);
    }

    /// Parameter gradients of a batched forward: `dW += dY^T X`,
    /// `db += sum_rows dY` (accumulated into `grads`).
    pub fn backward_params<T: Scalar>(&self, grads: &mut [T], x: &[T], dy: &[T], batch: usize) {
        let (ni, no) = (self.n_in, self.n_out);
        debug_assert_eq!(x.len(), batch * ni);
        debug_assert_eq!(dy.len(), batch * no);
        {
            let db = &mut grads[self.b..self.b + no];
            for row in dy.chunks_exact(no).take(batch) {
                for (g, &d) in db.iter_mut().zip(row) {
                    *g = *g + d;
                }
            }
        }
        let dw = &mut grads[self.w..self.w + no * ni];
        if no == 1 {
            for (&d, xr) in dy.iter().zip(x.chunks_exact(ni)) {
                for (g, &xv) in dw.iter_mut().zip(xr) {
                    *g = *g + d * xv;
                }
            }
            return;
        }
        // A = dY^T through strides: A[m][k] = dY[k][m].
        T::gemm(
            no,
            batch,
            ni,
            T::one(),
            dy,
            1,
            no,
            x,
            ni,
            1,
            T::one(),
            dw,
            ni,
            1,
        );
    }

    /// Input gradient restricted to the first `cols` input columns:
    /// `dX[B, cols] += dY W[:, :cols]`. With `cols < n_in` this gives the
    /// gradient of only the leading part of a concatenated input (the critic
    /// head's `[h, neighbour one-hots]`, docs/model.md section 4).
    pub fn backward_input<T: Scalar>(
        &self,
        params: &[T],
        dy: &[T],
        batch: usize,
        cols: usize,
        dx: &mut [T],
    ) {
        let (ni, no) = (self.n_in, self.n_out);
        debug_assert!(cols <= ni);
        debug_assert_eq!(dy.len(), batch * no);
        debug_assert_eq!(dx.len(), batch * cols);
        let w = self.weight(params);
        if no == 1 {
            for (dxr, &d) in dx.chunks_exact_mut(cols).zip(dy) {
                for (g, &wv) in dxr.iter_mut().zip(&w[..cols]) {
                    *g = *g + d * wv;
                }
            }
            return;
        }
        T::gemm(
            batch,
            no,
            cols,
            T::one(),
            dy,
            no,
            1,
            w,
            ni,
            1,
            T::one(),
            dx,
            cols,
            1,
        );
    }

    /// Full backward: parameter gradients and, if `dx` is given, `dX[B, in]
    /// += dY W`.
    pub fn backward<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        dy: &[T],
        batch: usize,
        dx: Option<&mut [T]>,
    ) {
        self.backward_params(grads, x, dy, batch);
        if let Some(dx) = dx {
            self.backward_input(params, dy, batch, self.n_in, dx);
        }
    }
}

/// In-place ReLU.
#[inline]
pub fn relu_inplace<T: Scalar>(y: &mut [T]) {
    for v in y.iter_mut() {
        if *v < T::zero() {
            *v = T::zero();
        }
    }
}

/// ReLU backward given the ReLU *output* `y`: zeroes `dy` where `y <= 0`
/// (PyTorch's convention: the derivative at 0 is 0).
#[inline]
pub fn relu_backward<T: Scalar>(y: &[T], dy: &mut [T]) {
    debug_assert_eq!(y.len(), dy.len());
    for (d, &v) in dy.iter_mut().zip(y) {
        if v <= T::zero() {
            *d = T::zero();
        }
    }
}
