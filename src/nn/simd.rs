//! AVX2 + FMA f32 kernels, selected at run time (the build targets baseline
//! x86-64, i.e. SSE2 only).
//!
//! Why: the rollout LSTM step is two 256x64 matrix-vector products per agent
//! per environment step (SPEC section 5: 8M agent-steps per run); the
//! portable loops reach only a fraction of the machine's FMA throughput.
//! Results differ from the portable path only by floating-point rounding.

#[cfg(target_arch = "x86_64")]
mod imp {
    use std::arch::x86_64::*;

    use crate::nn::kernels::{sigmoid_f32, tanh_f32};

    /// True when the AVX2 + FMA kernels may be called (std caches the CPUID
    /// query, so this is a load and a bit test).
    #[inline(always)]
    pub(crate) fn available() -> bool {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }

    /// Sum of each of the eight accumulators: lane k of the result is the
    /// horizontal sum of `a[k]`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn hsum8(a: &[__m256; 8]) -> __m256 {
        let t01 = _mm256_hadd_ps(a[0], a[1]);
        let t23 = _mm256_hadd_ps(a[2], a[3]);
        let t45 = _mm256_hadd_ps(a[4], a[5]);
        let t67 = _mm256_hadd_ps(a[6], a[7]);
        let u0 = _mm256_hadd_ps(t01, t23);
        let u1 = _mm256_hadd_ps(t45, t67);
        let lo = _mm256_permute2f128_ps(u0, u1, 0x20);
        let hi = _mm256_permute2f128_ps(u0, u1, 0x31);
        _mm256_add_ps(lo, hi)
    }

    /// `y[r] += sum_j w[r, j] x[j]`, w row-major `[y.len(), x.len()]`.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn matvec_acc(w: &[f32], x: &[f32], y: &mut [f32]) {
        if x.len() == 64 {
            matvec_acc_fixed::<64>(w, x, y)
        } else {
            matvec_acc_any(w, x, y)
        }
    }

    /// [`matvec_acc`] for a compile-time width `C` (a multiple of 8): all
    /// addresses are a moving base plus constant displacements.
    #[target_feature(enable = "avx2,fma")]
    fn matvec_acc_fixed<const C: usize>(w: &[f32], x: &[f32], y: &mut [f32]) {
        const { assert!(C % 8 == 0) };
        let rows = y.len();
        assert!(w.len() >= rows * C && x.len() == C);
        let xp = x.as_ptr();
        let mut p = w.as_ptr();
        let blocks = rows / 8;
        for b in 0..blocks {
            let mut acc = [_mm256_setzero_ps(); 8];
            for j in (0..C).step_by(8) {
                // SAFETY: p points at row 8b of w, rows 8b..8b+8 exist and
                // j + 8 <= C, so every load is inside w and x.
                unsafe {
                    let xv = _mm256_loadu_ps(xp.add(j));
                    for (k, a) in acc.iter_mut().enumerate() {
                        *a = _mm256_fmadd_ps(_mm256_loadu_ps(p.add(k * C + j)), xv, *a);
                    }
                }
            }
            let yb = &mut y[8 * b..8 * b + 8];
            // SAFETY: yb has 8 elements; p + 8C is at most one past w's
            // end-of-block range, which `add` permits.
            unsafe {
                let yv = _mm256_add_ps(_mm256_loadu_ps(yb.as_ptr()), hsum8(&acc));
                _mm256_storeu_ps(yb.as_mut_ptr(), yv);
                p = p.add(8 * C);
            }
        }
        let r0 = blocks * 8;
        if r0 < rows {
            matvec_acc_any(&w[r0 * C..rows * C], x, &mut y[r0..]);
        }
    }

    /// [`matvec_acc`] for any width.
    #[target_feature(enable = "avx2,fma")]
    fn matvec_acc_any(w: &[f32], x: &[f32], y: &mut [f32]) {
        let (rows, cols) = (y.len(), x.len());
        assert!(w.len() >= rows * cols);
        let c8 = cols / 8 * 8;
        let (wp, xp) = (w.as_ptr(), x.as_ptr());
        let mut r = 0;
        while r + 8 <= rows {
            let mut acc = [_mm256_setzero_ps(); 8];
            // SAFETY: rows r..r+8 exist, so each row start is inside w.
            let rp: [*const f32; 8] = std::array::from_fn(|k| unsafe { wp.add((r + k) * cols) });
            let mut j = 0;
            while j < c8 {
                // SAFETY: j + 8 <= cols, so every load stays inside x and
                // inside its row of w.
                unsafe {
                    let xv = _mm256_loadu_ps(xp.add(j));
                    for (a, p) in acc.iter_mut().zip(&rp) {
                        *a = _mm256_fmadd_ps(_mm256_loadu_ps(p.add(j)), xv, *a);
                    }
                }
                j += 8;
            }
            let mut sums = hsum8(&acc);
            if c8 < cols {
                let mut s = [0.0f32; 8];
                for (k, sk) in s.iter_mut().enumerate() {
                    for jj in c8..cols {
                        *sk += w[(r + k) * cols + jj] * x[jj];
                    }
                }
                // SAFETY: s has 8 elements.
                sums = _mm256_add_ps(sums, unsafe { _mm256_loadu_ps(s.as_ptr()) });
            }
            let yb = &mut y[r..r + 8];
            // SAFETY: yb has 8 elements.
            unsafe {
                let yv = _mm256_add_ps(_mm256_loadu_ps(yb.as_ptr()), sums);
                _mm256_storeu_ps(yb.as_mut_ptr(), yv);
            }
            r += 8;
        }
        while r < rows {
            let mut a = _mm256_setzero_ps();
            let mut j = 0;
            while j < c8 {
                // SAFETY: as above for one row.
                unsafe {
                    a = _mm256_fmadd_ps(
                        _mm256_loadu_ps(wp.add(r * cols + j)),
                        _mm256_loadu_ps(xp.add(j)),
                        a,
                    );
                }
                j += 8;
            }
            let mut s = [0.0f32; 8];
            // SAFETY: s has 8 elements.
            unsafe { _mm256_storeu_ps(s.as_mut_ptr(), a) };
            let mut t = ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]));
            for jj in c8..cols {
                t += w[r * cols + jj] * x[jj];
            }
            y[r] += t;
            r += 1;
        }
    }

    /// `y[j] += sum_r v[r] w[r, j]`, w row-major `[v.len(), y.len()]`.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn matvec_t_acc(w: &[f32], v: &[f32], y: &mut [f32]) {
        if y.len() == 64 {
            matvec_t_acc_64(w, v, y)
        } else {
            matvec_t_acc_any(w, v, y)
        }
    }

    /// [`matvec_t_acc`] for width 64: y lives in eight registers while the
    /// rows stream past (eight independent FMA chains).
    #[target_feature(enable = "avx2,fma")]
    fn matvec_t_acc_64(w: &[f32], v: &[f32], y: &mut [f32]) {
        const C: usize = 64;
        let rows = v.len();
        assert!(w.len() >= rows * C && y.len() == C);
        let yp = y.as_mut_ptr();
        let mut acc = [_mm256_setzero_ps(); 8];
        for (k, a) in acc.iter_mut().enumerate() {
            // SAFETY: 8k + 8 <= 64 = y.len().
            *a = unsafe { _mm256_loadu_ps(yp.add(8 * k)) };
        }
        let mut p = w.as_ptr();
        for &vr in v {
            let vb = _mm256_set1_ps(vr);
            // SAFETY: p points at a row of w (rows * C elements), and the
            // loads cover exactly that row; `add(C)` moves to the next row or
            // one past the end.
            unsafe {
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(vb, _mm256_loadu_ps(p.add(8 * k)), *a);
                }
                p = p.add(C);
            }
        }
        for (k, a) in acc.iter().enumerate() {
            // SAFETY: 8k + 8 <= 64 = y.len().
            unsafe { _mm256_storeu_ps(yp.add(8 * k), *a) };
        }
    }

    /// [`matvec_t_acc`] for any width.
    #[target_feature(enable = "avx2,fma")]
    fn matvec_t_acc_any(w: &[f32], v: &[f32], y: &mut [f32]) {
        let (rows, cols) = (v.len(), y.len());
        assert!(w.len() >= rows * cols);
        let c8 = cols / 8 * 8;
        let wp = w.as_ptr();
        let yp = y.as_mut_ptr();
        let mut r = 0;
        while r + 8 <= rows {
            let mut vb = [_mm256_setzero_ps(); 8];
            for (k, b) in vb.iter_mut().enumerate() {
                *b = _mm256_set1_ps(v[r + k]);
            }
            // SAFETY: rows r..r+8 exist, so each row start is inside w.
            let rp: [*const f32; 8] = std::array::from_fn(|k| unsafe { wp.add((r + k) * cols) });
            let mut j = 0;
            while j < c8 {
                // SAFETY: j + 8 <= cols keeps every access inside y and
                // inside its row of w.
                unsafe {
                    let mut a = _mm256_loadu_ps(yp.add(j));
                    for (vk, p) in vb.iter().zip(&rp) {
                        a = _mm256_fmadd_ps(*vk, _mm256_loadu_ps(p.add(j)), a);
                    }
                    _mm256_storeu_ps(yp.add(j), a);
                }
                j += 8;
            }
            for jj in c8..cols {
                let mut a = y[jj];
                for k in 0..8 {
                    a += v[r + k] * w[(r + k) * cols + jj];
                }
                y[jj] = a;
            }
            r += 8;
        }
        while r < rows {
            let vr = v[r];
            for (yj, &wj) in y.iter_mut().zip(&w[r * cols..(r + 1) * cols]) {
                *yj += vr * wj;
            }
            r += 1;
        }
    }

    /// In-place sigmoid, auto-vectorised 8-wide.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn sigmoid_slice(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = sigmoid_f32(*v);
        }
    }

    /// In-place tanh, auto-vectorised 8-wide.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn tanh_slice(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = tanh_f32(*v);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    /// No SIMD kernels on this architecture.
    #[inline(always)]
    pub(crate) fn available() -> bool {
        false
    }
    pub(crate) unsafe fn matvec_acc(w: &[f32], x: &[f32], y: &mut [f32]) {
        crate::nn::kernels::matvec_acc_portable(w, x, y)
    }
    pub(crate) unsafe fn matvec_t_acc(w: &[f32], v: &[f32], y: &mut [f32]) {
        crate::nn::kernels::matvec_t_acc_portable(w, v, y)
    }
    pub(crate) unsafe fn sigmoid_slice(x: &mut [f32]) {
        crate::nn::kernels::sigmoid_slice_portable(x)
    }
    pub(crate) unsafe fn tanh_slice(x: &mut [f32]) {
        crate::nn::kernels::tanh_slice_portable(x)
    }
}

pub(crate) use imp::*;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::kernels;

    #[test]
    fn simd_kernels_match_portable() {
        if !available() {
            return;
        }
        for &(rows, cols) in &[
            (256usize, 64usize),
            (64, 15),
            (13, 64),
            (3, 64),
            (64, 64),
            (7, 9),
            (9, 8),
            (17, 72),
            (1, 3),
            (4, 0),
        ] {
            let w: Vec<f32> = (0..rows * cols)
                .map(|i| ((i * 29 % 13) as f32) * 0.1 - 0.6)
                .collect();
            let x: Vec<f32> = (0..cols).map(|i| (i as f32) * 0.05 - 0.3).collect();
            let v: Vec<f32> = (0..rows).map(|i| 0.7 - (i as f32) * 0.01).collect();
            let (mut y1, mut y2) = (vec![0.5f32; rows], vec![0.5f32; rows]);
            // SAFETY: `available()` checked above.
            unsafe { matvec_acc(&w, &x, &mut y1) };
            kernels::matvec_acc_portable(&w, &x, &mut y2);
            assert!(
                y1.iter().zip(&y2).all(|(a, b)| (a - b).abs() < 1e-4),
                "{rows}x{cols}"
            );
            let (mut z1, mut z2) = (vec![-0.5f32; cols], vec![-0.5f32; cols]);
            // SAFETY: `available()` checked above.
            unsafe { matvec_t_acc(&w, &v, &mut z1) };
            kernels::matvec_t_acc_portable(&w, &v, &mut z2);
            assert!(
                z1.iter().zip(&z2).all(|(a, b)| (a - b).abs() < 1e-4),
                "T {rows}x{cols}"
            );
        }
        let mut a: Vec<f32> = (0..37).map(|i| i as f32 * 0.4 - 7.0).collect();
        let mut b = a.clone();
        let mut c = a.clone();
        let mut d = a.clone();
        // SAFETY: `available()` checked above.
        unsafe {
            sigmoid_slice(&mut a);
            tanh_slice(&mut c);
        }
        kernels::sigmoid_slice_portable(&mut b);
        kernels::tanh_slice_portable(&mut d);
        assert_eq!(a, b);
        assert_eq!(c, d);
    }
}
