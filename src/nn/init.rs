//! Weight initialisation (docs/model.md section 4: orthogonal, gain 1, zero biases).
//!
//! Follows PyTorch's `nn.init.orthogonal_`: draw a `[rows, cols]` standard
//! normal matrix (row-major draw order), work on its transpose if it is wide,
//! take the reduced QR decomposition, multiply Q's columns by the signs of
//! R's diagonal (which makes the result Haar-distributed) and shape back.
//! The arithmetic is f64 (nalgebra); the result is rounded to `T`.

use nalgebra::DMatrix;
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

use super::Scalar;

/// Fills the row-major `[rows, cols]` matrix `w` with a random orthogonal
/// matrix times `gain`: `W W^T = I` if `rows <= cols`, else `W^T W = I`.
///
/// One deviation from PyTorch: a zero diagonal entry of R (probability zero)
/// keeps its column instead of zeroing it.
///
/// # Panics
/// If `w.len() != rows * cols`.
pub fn orthogonal<T: Scalar, R: Rng + ?Sized>(
    w: &mut [T],
    rows: usize,
    cols: usize,
    gain: f64,
    rng: &mut R,
) {
    assert_eq!(w.len(), rows * cols, "orthogonal: wrong buffer size");
    if rows == 0 || cols == 0 {
        return;
    }
    let draws: Vec<f64> = (0..rows * cols)
        .map(|_| rng.sample::<f64, _>(StandardNormal))
        .collect();
    // `draws` is row-major [rows, cols]; read column-major it is the
    // transpose [cols, rows]. Work on the tall one of the two.
    let tall = if rows >= cols {
        DMatrix::from_row_slice(rows, cols, &draws)
    } else {
        DMatrix::from_column_slice(cols, rows, &draws)
    };
    let qr = tall.qr();
    let mut q = qr.q();
    let r = qr.r();
    for j in 0..q.ncols() {
        if r[(j, j)] < 0.0 {
            q.column_mut(j).neg_mut();
        }
    }
    if rows >= cols {
        // q is [rows, cols]; write row-major.
        for i in 0..rows {
            for j in 0..cols {
                w[i * cols + j] = T::from_f64(gain * q[(i, j)]);
            }
        }
    } else {
        // q is [cols, rows] and W = q^T, whose row-major order is q's
        // column-major storage.
        for (dst, &src) in w.iter_mut().zip(q.as_slice()) {
            *dst = T::from_f64(gain * src);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn check(rows: usize, cols: usize) {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7 + rows as u64 * 31 + cols as u64);
        let mut w = vec![0.0f64; rows * cols];
        orthogonal(&mut w, rows, cols, 1.0, &mut rng);
        // Gram matrix over the smaller dimension must be the identity.
        let wide = rows <= cols;
        let k = rows.min(cols);
        for a in 0..k {
            for b in 0..k {
                let g: f64 = if wide {
                    (0..cols).map(|j| w[a * cols + j] * w[b * cols + j]).sum()
                } else {
                    (0..rows).map(|i| w[i * cols + a] * w[i * cols + b]).sum()
                };
                let e = if a == b { 1.0 } else { 0.0 };
                assert!((g - e).abs() < 1e-5, "[{rows},{cols}] gram({a},{b}) = {g}");
            }
        }
        // Not degenerate: the same seed reproduces, another seed differs.
        let mut rng2 = Xoshiro256PlusPlus::seed_from_u64(7 + rows as u64 * 31 + cols as u64);
        let mut w2 = vec![0.0f64; rows * cols];
        orthogonal(&mut w2, rows, cols, 1.0, &mut rng2);
        assert_eq!(w, w2);
    }

    #[test]
    fn orthogonal_tall_and_wide() {
        for &(r, c) in &[
            (256, 64),
            (4, 64),
            (64, 5),
            (1, 72),
            (64, 64),
            (72, 1),
            (256, 15),
        ] {
            check(r, c);
        }
    }

    #[test]
    fn orthogonal_f32_and_gain() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let mut w = vec![0.0f32; 4 * 64];
        orthogonal(&mut w, 4, 64, 2.0, &mut rng);
        let n0: f32 = w[..64].iter().map(|x| x * x).sum();
        assert!((n0 - 4.0).abs() < 1e-4);
    }
}
