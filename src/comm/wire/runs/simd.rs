//! The first pass's block kernels: portable versions and their AVX2
//! twins (same results), with the CPU check that picks them.

use super::bits::gather_flags;

/// True when the kernels may run compiled with AVX2, BMI1/2, LZCNT and
/// POPCNT (std caches the CPUID query: a load and a bit test each). The
/// build targets baseline x86-64; with these features the same source gets
/// 8-wide compares for the block masks and single-instruction variable
/// shifts, `tzcnt` and `blsr` in the bit writers and readers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) fn have_fast() -> bool {
    is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("bmi1")
        && is_x86_feature_detected!("bmi2")
        && is_x86_feature_detected!("lzcnt")
        && is_x86_feature_detected!("popcnt")
}

/// What the first pass finds in one block of 64 levels.
#[derive(Default)]
pub(super) struct BlockScan {
    /// Bit j: level j is nonzero / negative.
    pub(super) nz: u64,
    pub(super) neg: u64,
    /// Some level lies outside `-n..=n`.
    pub(super) bad: bool,
    /// Number of levels with `|level| >= 2, 3, 4` and sum of `|level|`
    /// (only with `counts`).
    pub(super) ge: [u32; 3],
    pub(super) sum: u32,
}

/// [`BlockScan`] of a (zero-padded) block, portable.
#[inline(always)]
pub(super) fn scan_block(block: &[i32; 64], n: u32, counts: bool) -> BlockScan {
    // `l + n` maps -n..=n to 0..=2n and everything else above 2n.
    let (ni, span) = (n as i32, 2 * n);
    let (mut fz, mut fs) = ([0u8; 64], [0u8; 64]);
    let mut bad = 0u32;
    for j in 0..64 {
        let l = block[j];
        fz[j] = u8::from(l != 0);
        fs[j] = u8::from(l < 0);
        bad |= u32::from(l.wrapping_add(ni) as u32 > span);
    }
    let mut r = BlockScan {
        nz: gather_flags(&fz),
        neg: gather_flags(&fs),
        bad: bad != 0,
        ..BlockScan::default()
    };
    if counts {
        // 64 * 65536 < 2^32: u32 counters suffice (and vectorise).
        for &l in block {
            let a = l.unsigned_abs();
            r.sum += a;
            r.ge[0] += u32::from(a >= 2);
            r.ge[1] += u32::from(a >= 3);
            r.ge[2] += u32::from(a >= 4);
        }
    }
    r
}

/// The masks of `|level| >= 2, 3, 4` of a (zero-padded) block, portable.
#[inline(always)]
pub(super) fn plane_block(block: &[i32; 64]) -> [u64; 3] {
    let mut flags = [[0u8; 64]; 3];
    for j in 0..64 {
        let a = block[j].unsigned_abs();
        flags[0][j] = u8::from(a >= 2);
        flags[1][j] = u8::from(a >= 3);
        flags[2][j] = u8::from(a >= 4);
    }
    flags.map(|f| gather_flags(&f))
}

/// AVX2 versions of [`scan_block`] and [`plane_block`] (same results):
/// compares and `movemask` instead of flag bytes and multiplies.
#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use super::BlockScan;
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2")]
    fn load(e: &[i32]) -> __m256i {
        _mm256_setr_epi32(e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7])
    }

    /// One bit per 32-bit lane.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn bits(v: __m256i) -> u64 {
        u64::from(_mm256_movemask_ps(_mm256_castsi256_ps(v)) as u8)
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn hsum(v: __m256i) -> u32 {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b01_00_11_10));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b10_11_00_01));
        _mm_cvtsi128_si32(s) as u32
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    pub(in crate::comm::wire::runs) fn scan_block(
        block: &[i32; 64],
        n: u32,
        counts: bool,
    ) -> BlockScan {
        let zero = _mm256_setzero_si256();
        let (hi, lo) = (_mm256_set1_epi32(n as i32), _mm256_set1_epi32(-(n as i32)));
        let (one, two, three) = (
            _mm256_set1_epi32(1),
            _mm256_set1_epi32(2),
            _mm256_set1_epi32(3),
        );
        let (mut bad, mut sum) = (zero, zero);
        let mut ge = [zero; 3];
        let (mut nz, mut neg) = (0u64, 0u64);
        for (j, e) in block.chunks_exact(8).enumerate() {
            let v = load(e);
            nz |= (!bits(_mm256_cmpeq_epi32(v, zero)) & 0xFF) << (8 * j);
            neg |= bits(v) << (8 * j);
            let out = _mm256_or_si256(_mm256_cmpgt_epi32(v, hi), _mm256_cmpgt_epi32(lo, v));
            bad = _mm256_or_si256(bad, out);
            if counts {
                let a = _mm256_abs_epi32(v);
                sum = _mm256_add_epi32(sum, a);
                // A true compare is -1.
                ge[0] = _mm256_sub_epi32(ge[0], _mm256_cmpgt_epi32(a, one));
                ge[1] = _mm256_sub_epi32(ge[1], _mm256_cmpgt_epi32(a, two));
                ge[2] = _mm256_sub_epi32(ge[2], _mm256_cmpgt_epi32(a, three));
            }
        }
        BlockScan {
            nz,
            neg,
            bad: _mm256_testz_si256(bad, bad) == 0,
            ge: if counts { ge.map(|g| hsum(g)) } else { [0; 3] },
            sum: if counts { hsum(sum) } else { 0 },
        }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    pub(in crate::comm::wire::runs) fn plane_block(block: &[i32; 64]) -> [u64; 3] {
        let (one, two, three) = (
            _mm256_set1_epi32(1),
            _mm256_set1_epi32(2),
            _mm256_set1_epi32(3),
        );
        let mut m = [0u64; 3];
        for (j, e) in block.chunks_exact(8).enumerate() {
            let a = _mm256_abs_epi32(load(e));
            m[0] |= bits(_mm256_cmpgt_epi32(a, one)) << (8 * j);
            m[1] |= bits(_mm256_cmpgt_epi32(a, two)) << (8 * j);
            m[2] |= bits(_mm256_cmpgt_epi32(a, three)) << (8 * j);
        }
        m
    }
}
