//! AVX2 + FMA f32 kernels, selected at run time (the build targets baseline
//! x86-64, i.e. SSE2 only).
//!
//! Why: the rollout LSTM step is two 256x64 matrix-vector products per agent
//! per environment step (docs/model.md section 5: 8M agent-steps per run); the
//! portable loops reach only a fraction of the machine's FMA throughput.
//! Results differ from the portable path only by floating-point rounding.
//!
//! Where the CPU has AVX-512F, elementwise loops (`dispatch`) and the
//! activations compile 16-wide, and the backward pass's small gemms run a
//! no-pack kernel (`gemm_acc_512`). Both perform the same operations in the
//! same order per element as the 8-wide code and `matrixmultiply`, so the
//! bits do not depend on which of the two the CPU has.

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

    /// Runs `f` inside a function compiled with AVX-512F (else AVX2 + FMA)
    /// enabled when the CPU has it, so that plain elementwise loops inlined
    /// into it are auto-vectorised 16- (8-) wide. No FMA contraction
    /// happens (Rust does not fuse `a * b + c`), so every path rounds
    /// identically.
    #[inline(always)]
    pub(crate) fn dispatch<R>(f: impl FnOnce() -> R) -> R {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if available512() {
            // SAFETY: the CPU supports AVX-512F, AVX2 and FMA.
            unsafe { avx512(f) }
        } else if available() {
            // SAFETY: the CPU supports AVX2 and FMA.
            unsafe { avx2(f) }
        } else {
            f()
        }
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
        // Fixed widths of the networks' products: LSTM hidden (64), DIAL's
        // and NeurComm's two-neighbour message (128), NeurComm's LSTM input
        // (192).
        match x.len() {
            64 => matvec_acc_fixed::<64>(w, x, y),
            128 => matvec_acc_fixed::<128>(w, x, y),
            192 => matvec_acc_fixed::<192>(w, x, y),
            _ => matvec_acc_any(w, x, y),
        }
    }

    /// [`matvec_acc`] for a compile-time width `C` (a multiple of 8): all
    /// addresses are a moving base plus constant displacements.
    #[target_feature(enable = "avx2,fma")]
    fn matvec_acc_fixed<const C: usize>(w: &[f32], x: &[f32], y: &mut [f32]) {
        const { assert!(C.is_multiple_of(8)) };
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

    /// Lane mask with the first `rem` (< 8) lanes set.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn tail_mask(rem: usize) -> __m256i {
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(rem as i32), lanes)
    }

    /// [`matvec_acc`] for any width; the last partial chunk of each row is a
    /// masked load (masked-off lanes are not accessed), so there is no
    /// latency-bound scalar tail.
    #[target_feature(enable = "avx2,fma")]
    fn matvec_acc_any(w: &[f32], x: &[f32], y: &mut [f32]) {
        let (rows, cols) = (y.len(), x.len());
        assert!(w.len() >= rows * cols);
        if cols == 0 {
            return;
        }
        let (full, rem) = (cols / 8, cols % 8);
        let mask = tail_mask(rem);
        let (wp, xp) = (w.as_ptr(), x.as_ptr());
        let mut r = 0;
        while r + 8 <= rows {
            let mut acc = [_mm256_setzero_ps(); 8];
            let mut rp = [wp; 8];
            for (k, p) in rp.iter_mut().enumerate() {
                // SAFETY: row r + k < rows exists, so its start is inside w.
                *p = unsafe { wp.add((r + k) * cols) };
            }
            // SAFETY (all loads below): chunk c covers columns 8c..8c+8 <=
            // cols of a row that exists; the tail chunk is masked to the
            // `rem` columns that exist.
            for c in 0..full {
                unsafe {
                    let xv = _mm256_loadu_ps(xp.add(8 * c));
                    for (a, p) in acc.iter_mut().zip(&rp) {
                        *a = _mm256_fmadd_ps(_mm256_loadu_ps(p.add(8 * c)), xv, *a);
                    }
                }
            }
            if rem > 0 {
                unsafe {
                    let xv = _mm256_maskload_ps(xp.add(8 * full), mask);
                    for (a, p) in acc.iter_mut().zip(&rp) {
                        *a = _mm256_fmadd_ps(_mm256_maskload_ps(p.add(8 * full), mask), xv, *a);
                    }
                }
            }
            let yb = &mut y[r..r + 8];
            // SAFETY: yb has 8 elements.
            unsafe {
                let yv = _mm256_add_ps(_mm256_loadu_ps(yb.as_ptr()), hsum8(&acc));
                _mm256_storeu_ps(yb.as_mut_ptr(), yv);
            }
            r += 8;
        }
        while r < rows {
            let mut a = _mm256_setzero_ps();
            // SAFETY: as above, for the single existing row r.
            unsafe {
                let p = wp.add(r * cols);
                for c in 0..full {
                    a = _mm256_fmadd_ps(
                        _mm256_loadu_ps(p.add(8 * c)),
                        _mm256_loadu_ps(xp.add(8 * c)),
                        a,
                    );
                }
                if rem > 0 {
                    a = _mm256_fmadd_ps(
                        _mm256_maskload_ps(p.add(8 * full), mask),
                        _mm256_maskload_ps(xp.add(8 * full), mask),
                        a,
                    );
                }
            }
            let mut s = [0.0f32; 8];
            // SAFETY: s has 8 elements.
            unsafe { _mm256_storeu_ps(s.as_mut_ptr(), a) };
            y[r] += ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]));
            r += 1;
        }
    }

    /// `y[j] += sum_r v[r] w[r, j]` with row r of w at `w[r * ld..]`
    /// (`ld >= y.len()`; `ld = y.len()` is a plain row-major `[v.len(),
    /// y.len()]` matrix, a larger `ld` a column block of a wider one).
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn matvec_t_acc_ld(w: &[f32], ld: usize, v: &[f32], y: &mut [f32]) {
        let (rows, cols) = (v.len(), y.len());
        assert!(cols <= ld && (rows == 0 || w.len() >= (rows - 1) * ld + cols));
        if cols == 64 {
            matvec_t_acc_64_avx2(w, ld, v, y)
        } else {
            matvec_t_acc_any(w, ld, v, y)
        }
    }

    /// [`matvec_t_acc_ld`] for width 64: y lives in eight registers while the
    /// rows stream past (eight independent FMA chains).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn matvec_t_acc_64_avx2(w: &[f32], ld: usize, v: &[f32], y: &mut [f32]) {
        const C: usize = 64;
        let rows = v.len();
        assert!(y.len() == C && ld >= C && (rows == 0 || w.len() >= (rows - 1) * ld + C));
        let yp = y.as_mut_ptr();
        let mut acc = [_mm256_setzero_ps(); 8];
        for (k, a) in acc.iter_mut().enumerate() {
            // SAFETY: 8k + 8 <= 64 = y.len().
            *a = unsafe { _mm256_loadu_ps(yp.add(8 * k)) };
        }
        let mut p = w.as_ptr();
        for &vr in v {
            let vb = _mm256_set1_ps(vr);
            // SAFETY: p points at the start of a row (at most (rows - 1) ld
            // into w, which then has C more elements); the loads cover its
            // first C elements. The last `add(ld)` is never dereferenced and
            // is computed with `wrapping_add`, as it may pass w's end.
            unsafe {
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(vb, _mm256_loadu_ps(p.add(8 * k)), *a);
                }
            }
            p = p.wrapping_add(ld);
        }
        for (k, a) in acc.iter().enumerate() {
            // SAFETY: 8k + 8 <= 64 = y.len().
            unsafe { _mm256_storeu_ps(yp.add(8 * k), *a) };
        }
    }

    /// [`matvec_t_acc_ld`] for any width, 8 rows per pass, with a masked
    /// load/store for the last partial chunk of columns.
    #[target_feature(enable = "avx2,fma")]
    fn matvec_t_acc_any(w: &[f32], ld: usize, v: &[f32], y: &mut [f32]) {
        let (rows, cols) = (v.len(), y.len());
        assert!(cols <= ld && (rows == 0 || w.len() >= (rows - 1) * ld + cols));
        if cols == 0 {
            return;
        }
        let (full, rem) = (cols / 8, cols % 8);
        let mask = tail_mask(rem);
        let wp = w.as_ptr();
        let yp = y.as_mut_ptr();
        let mut r = 0;
        while r < rows {
            let n = (rows - r).min(8);
            let mut vb = [_mm256_setzero_ps(); 8];
            let mut rp = [wp; 8];
            for k in 0..n {
                vb[k] = _mm256_set1_ps(v[r + k]);
                // SAFETY: row r + k < rows exists.
                rp[k] = unsafe { wp.add((r + k) * ld) };
            }
            // SAFETY (all accesses below): chunk c covers columns 8c..8c+8 <=
            // cols of y and of the n existing rows; the tail chunk is masked
            // to the `rem` columns that exist.
            for c in 0..full {
                unsafe {
                    let mut a = _mm256_loadu_ps(yp.add(8 * c));
                    for k in 0..n {
                        a = _mm256_fmadd_ps(vb[k], _mm256_loadu_ps(rp[k].add(8 * c)), a);
                    }
                    _mm256_storeu_ps(yp.add(8 * c), a);
                }
            }
            if rem > 0 {
                unsafe {
                    let mut a = _mm256_maskload_ps(yp.add(8 * full), mask);
                    for k in 0..n {
                        a = _mm256_fmadd_ps(
                            vb[k],
                            _mm256_maskload_ps(rp[k].add(8 * full), mask),
                            a,
                        );
                    }
                    _mm256_maskstore_ps(yp.add(8 * full), mask, a);
                }
            }
            r += n;
        }
    }

    /// Whether the AVX-512F kernels may be called.
    #[inline(always)]
    pub(crate) fn available512() -> bool {
        is_x86_feature_detected!("avx512f") && available()
    }

    /// `y += W x` from the transposed weights `wt` (`[x.len(), y.len()]`
    /// row-major: row j is column j of W), skipping zero inputs (ReLU
    /// outputs): each `y[r]` is `y[r] + sum_j x[j] W[r, j]` summed in order
    /// of j, one FMA per term, so skipping a zero term changes no bit.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn matvec_cols_acc(wt: &[f32], x: &[f32], y: &mut [f32]) {
        let ny = y.len();
        assert!(wt.len() >= x.len() * ny);
        if ny.is_multiple_of(256) && available512() {
            // SAFETY: AVX-512F is available.
            unsafe { cols_acc_512(wt, x, y) }
        } else {
            cols_acc_avx2(wt, x, y)
        }
    }

    /// [`matvec_cols_acc`] in 256-bit registers (the same FMAs in the same
    /// order as [`cols_acc_512`], so the same bits).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn cols_acc_avx2(wt: &[f32], x: &[f32], y: &mut [f32]) {
        let ny = y.len();
        assert!(wt.len() >= x.len() * ny);
        let mut r0 = 0;
        while r0 + 128 <= ny {
            cols_tile_avx2::<16>(wt, ny, r0, x, y);
            r0 += 128;
        }
        while r0 + 8 <= ny {
            cols_tile_avx2::<1>(wt, ny, r0, x, y);
            r0 += 8;
        }
        for r in r0..ny {
            let mut acc = y[r];
            for (j, &xj) in x.iter().enumerate() {
                if xj != 0.0 {
                    acc = xj.mul_add(wt[j * ny + r], acc);
                }
            }
            y[r] = acc;
        }
    }

    /// Rows `r0..r0 + 8K` of [`matvec_cols_acc`] in K registers.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn cols_tile_avx2<const K: usize>(wt: &[f32], ny: usize, r0: usize, x: &[f32], y: &mut [f32]) {
        assert!(r0 + 8 * K <= ny && wt.len() >= x.len() * ny);
        let yp = y[r0..].as_mut_ptr();
        let mut acc = [_mm256_setzero_ps(); K];
        for (k, a) in acc.iter_mut().enumerate() {
            // SAFETY: r0 + 8k + 8 <= ny = y.len().
            *a = unsafe { _mm256_loadu_ps(yp.add(8 * k)) };
        }
        for (j, &xj) in x.iter().enumerate() {
            if xj == 0.0 {
                continue;
            }
            let xb = _mm256_set1_ps(xj);
            // SAFETY: row j of wt has ny elements; r0 + 8K <= ny.
            let p = unsafe { wt.as_ptr().add(j * ny + r0) };
            for (k, a) in acc.iter_mut().enumerate() {
                // SAFETY: see above, 8k + 8 <= 8K.
                *a = _mm256_fmadd_ps(xb, unsafe { _mm256_loadu_ps(p.add(8 * k)) }, *a);
            }
        }
        for (k, a) in acc.iter().enumerate() {
            // SAFETY: r0 + 8k + 8 <= ny.
            unsafe { _mm256_storeu_ps(yp.add(8 * k), *a) };
        }
    }

    /// [`matvec_cols_acc`] with 16 zmm accumulators per 256 rows.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) fn cols_acc_512(wt: &[f32], x: &[f32], y: &mut [f32]) {
        let ny = y.len();
        assert!(ny.is_multiple_of(256) && wt.len() >= x.len() * ny);
        for r0 in (0..ny).step_by(256) {
            let yp = y[r0..].as_mut_ptr();
            let mut acc = [_mm512_setzero_ps(); 16];
            for (k, a) in acc.iter_mut().enumerate() {
                // SAFETY: r0 + 16k + 16 <= ny.
                *a = unsafe { _mm512_loadu_ps(yp.add(16 * k)) };
            }
            for (j, &xj) in x.iter().enumerate() {
                if xj == 0.0 {
                    continue;
                }
                let xb = _mm512_set1_ps(xj);
                // SAFETY: row j of wt has ny elements; r0 + 256 <= ny.
                let p = unsafe { wt.as_ptr().add(j * ny + r0) };
                for (k, a) in acc.iter_mut().enumerate() {
                    // SAFETY: 16k + 16 <= 256.
                    *a = _mm512_fmadd_ps(xb, unsafe { _mm512_loadu_ps(p.add(16 * k)) }, *a);
                }
            }
            for (k, a) in acc.iter().enumerate() {
                // SAFETY: r0 + 16k + 16 <= ny.
                unsafe { _mm512_storeu_ps(yp.add(16 * k), *a) };
            }
        }
    }

    /// Whether [`gemm_acc_512`] computes `C += A B` for this call: AVX-512F,
    /// `alpha = beta = 1`, B and C rows contiguous, whole 16-wide columns.
    #[inline(always)]
    pub(crate) fn gemm_acc_512_applies(
        k: usize,
        n: usize,
        alpha: f32,
        beta: f32,
        csb: isize,
        csc: isize,
    ) -> bool {
        alpha == 1.0
            && beta == 1.0
            && csb == 1
            && csc == 1
            && k > 0
            && n.is_multiple_of(16)
            && available512()
    }

    /// `C += A B` without packing, for the small products of the backward
    /// pass (K is a batch of 60 steps or a 4H = 256 gate axis), where
    /// `matrixmultiply` spends a fifth of its time copying A and B into
    /// panels.
    ///
    /// Bits: `matrixmultiply`'s AVX-512 path with `alpha = beta = 1`
    /// computes each element as `c + sum_k a_ik b_kj`, the sum an FMA chain
    /// in k order from +0 over chunks of 256 (its `kc`), each chunk added to
    /// C in turn. This kernel performs the same operations in the same order
    /// per element, so it returns the same bits (tested against it).
    ///
    /// # Safety
    /// The CPU must support AVX-512F ([`available512`]); `n` is a multiple
    /// of 16; every addressed element of A (`a + i*rsa + k*csa`), B
    /// (`b + k*rsb + j`) and C (`c + i*rsc + j`) is in bounds, and C does
    /// not overlap A or B.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn gemm_acc_512(
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        rsa: isize,
        csa: isize,
        b: *const f32,
        rsb: isize,
        c: *mut f32,
        rsc: isize,
    ) {
        let mut j0 = 0;
        while j0 < n {
            let nv = ((n - j0) / 16).min(4);
            // SAFETY: columns j0..j0 + 16 nv of B and C are in bounds.
            let (bj, cj) = unsafe { (b.add(j0), c.add(j0)) };
            // SAFETY: forwarded; AVX-512F is enabled here.
            unsafe {
                match nv {
                    4 => gemm_cols_512::<4>(m, k, a, rsa, csa, bj, rsb, cj, rsc),
                    3 => gemm_cols_512::<3>(m, k, a, rsa, csa, bj, rsb, cj, rsc),
                    2 => gemm_cols_512::<2>(m, k, a, rsa, csa, bj, rsb, cj, rsc),
                    _ => gemm_cols_512::<1>(m, k, a, rsa, csa, bj, rsb, cj, rsc),
                }
            }
            j0 += 16 * nv;
        }
    }

    /// Every row of one `16 NV`-column strip of [`gemm_acc_512`], six rows
    /// per tile.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_cols_512<const NV: usize>(
        m: usize,
        k: usize,
        a: *const f32,
        rsa: isize,
        csa: isize,
        b: *const f32,
        rsb: isize,
        c: *mut f32,
        rsc: isize,
    ) {
        let mut i0 = 0;
        while i0 < m {
            let mr = (m - i0).min(6);
            let off = i0 as isize;
            // SAFETY: rows i0..i0 + mr of A and C are in bounds (caller).
            let (ai, ci) = unsafe { (a.offset(off * rsa), c.offset(off * rsc)) };
            // SAFETY: forwarded.
            unsafe {
                match mr {
                    6 => gemm_tile_512::<6, NV>(k, ai, rsa, csa, b, rsb, ci, rsc),
                    5 => gemm_tile_512::<5, NV>(k, ai, rsa, csa, b, rsb, ci, rsc),
                    4 => gemm_tile_512::<4, NV>(k, ai, rsa, csa, b, rsb, ci, rsc),
                    3 => gemm_tile_512::<3, NV>(k, ai, rsa, csa, b, rsb, ci, rsc),
                    2 => gemm_tile_512::<2, NV>(k, ai, rsa, csa, b, rsb, ci, rsc),
                    _ => gemm_tile_512::<1, NV>(k, ai, rsa, csa, b, rsb, ci, rsc),
                }
            }
            i0 += mr;
        }
    }

    /// An `MR x 16 NV` tile of C: `MR * NV` accumulators (at most 24, plus
    /// NV rows of B and one broadcast, within the 32 registers).
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_tile_512<const MR: usize, const NV: usize>(
        k: usize,
        a: *const f32,
        rsa: isize,
        csa: isize,
        b: *const f32,
        rsb: isize,
        c: *mut f32,
        rsc: isize,
    ) {
        const KC: usize = 256;
        let mut k0 = 0;
        while k0 < k {
            let kc = (k - k0).min(KC);
            let mut acc = [[_mm512_setzero_ps(); NV]; MR];
            for kk in k0..k0 + kc {
                let kk = kk as isize;
                let mut bv = [_mm512_setzero_ps(); NV];
                for (v, x) in bv.iter_mut().enumerate() {
                    // SAFETY: row kk of B, columns 16v..16v + 16 (caller).
                    *x = unsafe { _mm512_loadu_ps(b.offset(kk * rsb).add(16 * v)) };
                }
                for (r, row) in acc.iter_mut().enumerate() {
                    // SAFETY: element (r, kk) of A (caller).
                    let av = _mm512_set1_ps(unsafe { *a.offset(r as isize * rsa + kk * csa) });
                    for (x, &bw) in row.iter_mut().zip(&bv) {
                        *x = _mm512_fmadd_ps(av, bw, *x);
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    // SAFETY: element (r, 16v..16v + 16) of C (caller).
                    unsafe {
                        let p = c.offset(r as isize * rsc).add(16 * v);
                        _mm512_storeu_ps(p, _mm512_add_ps(_mm512_loadu_ps(p), *x));
                    }
                }
            }
            k0 += kc;
        }
    }

    /// `dst[j * ld + r] = src[r * cols + j]` for a row-major `src` of shape
    /// `[rows, cols]`: 8x8 blocks transposed in registers, edges scalar.
    ///
    /// # Safety
    /// The CPU must support AVX2 ([`available`]).
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn transpose_into(
        src: &[f32],
        rows: usize,
        cols: usize,
        dst: &mut [f32],
        ld: usize,
    ) {
        assert!(src.len() >= rows * cols && ld >= rows);
        assert!(cols == 0 || dst.len() >= (cols - 1) * ld + rows);
        let (r8, c8) = (rows / 8 * 8, cols / 8 * 8);
        let (sp, dp) = (src.as_ptr(), dst.as_mut_ptr());
        // Column blocks outside: each pass writes 8 destination rows
        // sequentially (row blocks outside would scatter the stores over
        // rows 4 KB apart, which share L1 sets).
        for c0 in (0..c8).step_by(8) {
            for r0 in (0..r8).step_by(8) {
                // SAFETY: rows r0..r0+8 <= rows and columns c0..c0+8 <= cols
                // of src; rows c0..c0+8 of dst hold r0 + 8 <= rows <= ld
                // elements each (asserted above).
                unsafe {
                    let l = |k: usize| _mm256_loadu_ps(sp.add((r0 + k) * cols + c0));
                    let (a0, a1, a2, a3) = (l(0), l(1), l(2), l(3));
                    let (a4, a5, a6, a7) = (l(4), l(5), l(6), l(7));
                    let (t0, t1) = (_mm256_unpacklo_ps(a0, a1), _mm256_unpackhi_ps(a0, a1));
                    let (t2, t3) = (_mm256_unpacklo_ps(a2, a3), _mm256_unpackhi_ps(a2, a3));
                    let (t4, t5) = (_mm256_unpacklo_ps(a4, a5), _mm256_unpackhi_ps(a4, a5));
                    let (t6, t7) = (_mm256_unpacklo_ps(a6, a7), _mm256_unpackhi_ps(a6, a7));
                    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                    let s = |k: usize, v: __m256| _mm256_storeu_ps(dp.add((c0 + k) * ld + r0), v);
                    s(0, _mm256_permute2f128_ps::<0x20>(u0, u4));
                    s(1, _mm256_permute2f128_ps::<0x20>(u1, u5));
                    s(2, _mm256_permute2f128_ps::<0x20>(u2, u6));
                    s(3, _mm256_permute2f128_ps::<0x20>(u3, u7));
                    s(4, _mm256_permute2f128_ps::<0x31>(u0, u4));
                    s(5, _mm256_permute2f128_ps::<0x31>(u1, u5));
                    s(6, _mm256_permute2f128_ps::<0x31>(u2, u6));
                    s(7, _mm256_permute2f128_ps::<0x31>(u3, u7));
                }
            }
        }
        for r in 0..rows {
            let cs = if r < r8 { c8 } else { 0 };
            for j in cs..cols {
                dst[j * ld + r] = src[r * cols + j];
            }
        }
    }

    /// In-place sigmoid, auto-vectorised through [`dispatch`] (16-wide with
    /// AVX-512F, else 8-wide).
    ///
    /// # Safety
    /// None beyond the other kernels' contract: [`dispatch`] checks the CPU.
    pub(crate) unsafe fn sigmoid_slice(x: &mut [f32]) {
        dispatch(
            #[inline(always)]
            || x.iter_mut().for_each(|v| *v = sigmoid_f32(*v)),
        );
    }

    /// In-place tanh, auto-vectorised through [`dispatch`] (16-wide with
    /// AVX-512F, else 8-wide).
    ///
    /// # Safety
    /// None beyond the other kernels' contract: [`dispatch`] checks the CPU.
    pub(crate) unsafe fn tanh_slice(x: &mut [f32]) {
        dispatch(
            #[inline(always)]
            || x.iter_mut().for_each(|v| *v = tanh_f32(*v)),
        );
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    /// Runs `f` (no SIMD variants on this architecture).
    #[inline(always)]
    pub(crate) fn dispatch<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
    /// No SIMD kernels on this architecture.
    #[inline(always)]
    pub(crate) fn available() -> bool {
        false
    }
    pub(crate) unsafe fn matvec_acc(w: &[f32], x: &[f32], y: &mut [f32]) {
        crate::nn::kernels::matvec_acc_portable(w, x, y)
    }
    pub(crate) unsafe fn matvec_t_acc_ld(w: &[f32], ld: usize, v: &[f32], y: &mut [f32]) {
        crate::nn::kernels::matvec_t_acc_portable(w, ld, v, y)
    }
    pub(crate) unsafe fn matvec_cols_acc(wt: &[f32], x: &[f32], y: &mut [f32]) {
        crate::nn::kernels::matvec_cols_acc_portable(wt, x, y)
    }
    pub(crate) unsafe fn transpose_into(
        src: &[f32],
        rows: usize,
        cols: usize,
        dst: &mut [f32],
        ld: usize,
    ) {
        crate::nn::kernels::transpose_into_portable(src, rows, cols, dst, ld)
    }
    /// No AVX-512 gemm on this architecture.
    #[inline(always)]
    pub(crate) fn gemm_acc_512_applies(
        _k: usize,
        _n: usize,
        _alpha: f32,
        _beta: f32,
        _csb: isize,
        _csc: isize,
    ) -> bool {
        false
    }
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn gemm_acc_512(
        _m: usize,
        _k: usize,
        _n: usize,
        _a: *const f32,
        _rsa: isize,
        _csa: isize,
        _b: *const f32,
        _rsb: isize,
        _c: *mut f32,
        _rsc: isize,
    ) {
        unreachable!("gemm_acc_512_applies is false here")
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
            unsafe { matvec_t_acc_ld(&w, cols, &v, &mut z1) };
            kernels::matvec_t_acc_portable(&w, cols, &v, &mut z2);
            assert!(
                z1.iter().zip(&z2).all(|(a, b)| (a - b).abs() < 1e-4),
                "T {rows}x{cols}"
            );
            // The same block embedded at column 3 of a wider matrix (NaN
            // elsewhere, so reading outside the block would show): the same
            // bits as the dense product.
            let ld = cols + 7;
            let mut wide = vec![f32::NAN; rows * ld];
            for r in 0..rows {
                wide[r * ld + 3..r * ld + 3 + cols].copy_from_slice(&w[r * cols..(r + 1) * cols]);
            }
            let mut z3 = vec![-0.5f32; cols];
            // SAFETY: `available()` checked above; the slice from column 3
            // holds (rows - 1) ld + cols elements and more.
            unsafe { matvec_t_acc_ld(&wide[3..], ld, &v, &mut z3) };
            assert_eq!(
                z1.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                z3.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                "strided T {rows}x{cols}"
            );
            let mut z4 = vec![-0.5f32; cols];
            kernels::matvec_t_acc_portable(&wide[3..], ld, &v, &mut z4);
            assert_eq!(
                z2.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                z4.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                "portable strided T {rows}x{cols}"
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

    #[cfg(target_arch = "x86_64")]
    /// `y[r] + sum_j x[j] W[r, j]` in order of j, one rounding per term
    /// (what the column kernels promise), zero inputs skipped.
    fn cols_reference(wt: &[f32], x: &[f32], y: &mut [f32]) {
        let ny = y.len();
        for (r, yv) in y.iter_mut().enumerate() {
            for (j, &xj) in x.iter().enumerate() {
                if xj != 0.0 {
                    *yv = xj.mul_add(wt[j * ny + r], *yv);
                }
            }
        }
    }

    #[test]
    fn transpose_is_exact() {
        if !available() {
            return;
        }
        for &(rows, cols, ld) in &[
            (256usize, 64usize, 256usize),
            (256, 15, 260),
            (13, 9, 13),
            (8, 8, 8),
            (17, 24, 20),
            (0, 3, 0),
            (5, 0, 5),
        ] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32 * 0.5 - 3.0).collect();
            let mut dst = vec![f32::NAN; cols * ld];
            // SAFETY: `available()` checked above.
            unsafe { transpose_into(&src, rows, cols, &mut dst, ld) };
            for r in 0..rows {
                for j in 0..cols {
                    assert_eq!(
                        dst[j * ld + r],
                        src[r * cols + j],
                        "{rows}x{cols} ({r}, {j})"
                    );
                }
            }
            // Padding beyond `rows` in each dst row is untouched.
            for j in 0..cols {
                assert!(dst[j * ld + rows..(j + 1) * ld].iter().all(|v| v.is_nan()));
            }
            let mut p = vec![f32::NAN; cols * ld];
            kernels::transpose_into_portable(&src, rows, cols, &mut p, ld);
            assert_eq!(
                p.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                dst.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn column_kernels_are_ordered_fmas() {
        if !available() {
            return;
        }
        for &(ny, nx) in &[
            (256usize, 128usize),
            (512, 64),
            (256, 7),
            (128, 64),
            (136, 5),
            (13, 9),
            (1, 3),
            (0, 4),
            (256, 0),
        ] {
            let wt: Vec<f32> = (0..nx * ny)
                .map(|i| ((i * 37 % 101) as f32) * 0.013 - 0.6)
                .collect();
            // Every third input is zero (a ReLU encoding), one is -0.0.
            let x: Vec<f32> = (0..nx)
                .map(|j| match j % 3 {
                    0 => 0.0,
                    _ if j == 4 => -0.0,
                    _ => (j as f32) * 0.07 - 1.1,
                })
                .collect();
            let y0: Vec<f32> = (0..ny).map(|r| 0.25 - r as f32 * 0.003).collect();
            let mut want = y0.clone();
            cols_reference(&wt, &x, &mut want);
            let mut got = y0.clone();
            // SAFETY: `available()` checked above.
            unsafe { matvec_cols_acc(&wt, &x, &mut got) };
            assert_eq!(got, want, "dispatch {ny}x{nx}");
            let mut got2 = y0.clone();
            // SAFETY: as above.
            unsafe { imp::cols_acc_avx2(&wt, &x, &mut got2) };
            assert_eq!(got2, want, "avx2 {ny}x{nx}");
            if ny.is_multiple_of(256) && imp::available512() {
                let mut got3 = y0.clone();
                // SAFETY: AVX-512F checked.
                unsafe { imp::cols_acc_512(&wt, &x, &mut got3) };
                assert_eq!(got3, want, "avx512 {ny}x{nx}");
            }
            // And it is W x: against an f64 sum.
            let mut p = y0.clone();
            kernels::matvec_cols_acc_portable(&wt, &x, &mut p);
            for r in 0..ny {
                let exact: f64 = f64::from(y0[r])
                    + (0..nx)
                        .map(|j| f64::from(x[j]) * f64::from(wt[j * ny + r]))
                        .sum::<f64>();
                assert!(
                    (f64::from(got[r]) - exact).abs() < 1e-4,
                    "{ny}x{nx} row {r}"
                );
                assert!(
                    (f64::from(p[r]) - exact).abs() < 1e-4,
                    "portable {ny}x{nx} row {r}"
                );
            }
        }
    }

    /// `y += W^T v` at width 64 is, per output, the FMAs of the rows in
    /// order: the same bits as a scalar `mul_add` loop, with or without a
    /// row stride (an AVX-512 variant of the kernel measured no faster:
    /// it streams the same 64 KB from L2).
    #[test]
    fn transposed_64_kernels_are_ordered_fmas() {
        if !available() {
            return;
        }
        for &(rows, ld) in &[(256usize, 64usize), (256, 192), (13, 70), (1, 64), (0, 64)] {
            let w: Vec<f32> = (0..rows * ld)
                .map(|i| ((i * 31 % 97) as f32) * 0.017 - 0.8)
                .collect();
            let v: Vec<f32> = (0..rows).map(|r| 0.6 - r as f32 * 0.011).collect();
            let y0: Vec<f32> = (0..64).map(|j| j as f32 * 0.01 - 0.3).collect();
            let mut want = y0.clone();
            for (r, &vr) in v.iter().enumerate() {
                for (j, y) in want.iter_mut().enumerate() {
                    *y = vr.mul_add(w[r * ld + j], *y);
                }
            }
            let mut a = y0.clone();
            // SAFETY: `available()` checked above.
            unsafe { matvec_t_acc_ld(&w, ld, &v, &mut a) };
            assert_eq!(a, want, "dispatch {rows}x{ld}");
            let mut b = y0.clone();
            // SAFETY: as above.
            unsafe { imp::matvec_t_acc_64_avx2(&w, ld, &v, &mut b) };
            assert_eq!(b, want, "avx2 {rows}x{ld}");
        }
    }

    /// The no-pack AVX-512 gemm returns `matrixmultiply`'s bits on the
    /// shapes and strides the backward pass uses (and ragged ones: row and
    /// column remainders, K over one 256 chunk), on data where a different
    /// summation order shows (checked: an FMA chain into C differs).
    #[test]
    fn avx512_gemm_is_matrixmultiply_bit_for_bit() {
        use rand::{RngExt, SeedableRng};
        if !available512() {
            return;
        }
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        let mut draw = |len: usize| -> Vec<f32> {
            (0..len)
                .map(|i| match i % 11 {
                    0 => 0.0,
                    1 => -0.0,
                    _ => {
                        let e: i32 = rng.random_range(-8..8);
                        (rng.random::<f32>() - 0.5) * 2f32.powi(e)
                    }
                })
                .collect()
        };
        let mut reordered_differs = false;
        // (m, k, n, A transposed, padding of B and C rows)
        for &(m, k, n, at, pad) in &[
            (256usize, 60usize, 64usize, true, 0usize),
            (256, 60, 64, true, 0),
            (60, 256, 64, false, 0),
            (60, 4, 64, false, 0),
            (256, 37, 64, true, 3),
            (7, 300, 32, false, 5),
            (13, 513, 48, true, 16),
            (1, 1, 16, false, 0),
            (6, 5, 80, true, 1),
            (11, 60, 144, false, 7),
        ] {
            let a = draw(m * k);
            let (rsa, csa) = if at { (1, m) } else { (k, 1) };
            let (rsb, rsc) = (n + pad, n + pad);
            let b = draw(k * rsb);
            let c0 = draw(m * rsc);
            let mut want = c0.clone();
            let mut got = c0.clone();
            let s = |x: usize| x as isize;
            // SAFETY: every matrix fits its slice; AVX-512F checked above.
            unsafe {
                matrixmultiply::sgemm(
                    m,
                    k,
                    n,
                    1.0,
                    a.as_ptr(),
                    s(rsa),
                    s(csa),
                    b.as_ptr(),
                    s(rsb),
                    1,
                    1.0,
                    want.as_mut_ptr(),
                    s(rsc),
                    1,
                );
                gemm_acc_512(
                    m,
                    k,
                    n,
                    a.as_ptr(),
                    s(rsa),
                    s(csa),
                    b.as_ptr(),
                    s(rsb),
                    got.as_mut_ptr(),
                    s(rsc),
                );
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            assert_eq!(bits(&got), bits(&want), "{m}x{k}x{n}");
            // The dispatched f32 gemm takes the same path.
            let mut via = c0.clone();
            <f32 as crate::nn::Scalar>::gemm(
                m, k, n, 1.0, &a, rsa, csa, &b, rsb, 1, 1.0, &mut via, rsc, 1,
            );
            assert_eq!(bits(&via), bits(&want), "dispatched {m}x{k}x{n}");
            // Sensitivity: accumulating straight into C rounds differently.
            for i in 0..m {
                for j in 0..n {
                    let mut x = c0[i * rsc + j];
                    for kk in 0..k {
                        x = a[i * rsa + kk * csa].mul_add(b[kk * rsb + j], x);
                    }
                    reordered_differs |= x.to_bits() != want[i * rsc + j].to_bits();
                }
            }
            // Padding between rows is left alone.
            for i in 0..m {
                for j in n..rsc {
                    assert_eq!(got[i * rsc + j].to_bits(), c0[i * rsc + j].to_bits());
                }
            }
        }
        assert!(
            reordered_differs,
            "the data cannot tell summation orders apart"
        );
    }
}
