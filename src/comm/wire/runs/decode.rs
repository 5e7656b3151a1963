//! Decoder: the bit sections back into levels, checking every gap,
//! magnitude and the exact consumption of the payload.

use super::bits::*;
#[cfg(target_arch = "x86_64")]
use super::simd::have_fast;
use super::*;

/// Per-message scratch buffers of the decoder (reused across tensors).
#[derive(Debug, Clone, Default)]
pub(crate) struct RunDecoder {
    /// Per layer, one word per 64 levels (as [`RunEncoder::planes`]).
    planes: Vec<u64>,
}

/// Quotients are clamped to this before shifting: a valid one is below
/// `2^32 > numel` (run-length tensors have at most `u32::MAX` levels), and
/// with `k <= 31` a clamped value cannot overflow, yet still exceeds every
/// bound it is checked against.
pub(super) const QCLAMP: u64 = u32::MAX as u64;

/// Reader of `c` Rice-coded values with parameter `k`: their `k`-bit
/// fields from bit `cur` on, then their unary quotients.
pub(super) struct Gaps<'a> {
    low: Fixed<'a>,
    un: Unary<'a>,
    k: u32,
}

impl<'a> Gaps<'a> {
    #[inline(always)]
    pub(super) fn new(data: &'a [u8], cur: u64, c: u64, k: u32) -> Self {
        Self {
            low: Fixed::new(data, cur),
            un: Unary::new(data, cur + c * u64::from(k)),
            k,
        }
    }

    /// The next value: quotient and `k`-bit field (clamped, see
    /// [`QCLAMP`]).
    #[inline(always)]
    pub(super) fn next(&mut self) -> Result<u64, usize> {
        let q = self.un.next()?;
        Ok((q.min(QCLAMP) << self.k) | self.low.get(self.k, (1 << self.k) - 1))
    }

    /// Bit after the layer.
    pub(super) fn end(&self) -> u64 {
        self.un.prev
    }
}

/// Layer 1 with the nonzeros as events; each event's field is its sign,
/// then the gap's low bits.
#[inline(always)]
pub(super) fn layer1_sparse(
    data: &[u8],
    cur: &mut u64,
    l1: Layer,
    levels: &mut [i32],
) -> Result<(), usize> {
    let (c, k) = (l1.events, l1.k);
    let m = levels.len() as u64;
    let mut field = *cur;
    let mut un = Unary::new(data, *cur + c * (u64::from(k) + 1));
    let mut idx = 0u64;
    for _ in 0..c {
        let q = un.next()?;
        let f = peek(data, field);
        field += u64::from(k) + 1;
        let e = idx + ((q.min(QCLAMP) << k) | ((f >> 1) & ((1 << k) - 1)));
        if e >= m {
            return Err(usize::MAX);
        }
        levels[e as usize] = 1 - 2 * (f & 1) as i32;
        idx = e + 1;
    }
    *cur = un.prev;
    Ok(())
}

/// Toggles bits of a word array at increasing positions, keeping the
/// current word in a register.
pub(super) struct Toggler<'a> {
    out: &'a mut [u64],
    wi: usize,
    word: u64,
}

impl<'a> Toggler<'a> {
    #[inline(always)]
    pub(super) fn new(out: &'a mut [u64]) -> Self {
        let word = out.first().copied().unwrap_or(0);
        Self { out, wi: 0, word }
    }

    /// Toggle bit `pos` (`pos < 64 * out.len()`, not below earlier ones).
    #[inline(always)]
    pub(super) fn toggle(&mut self, pos: usize) {
        let w = pos / 64;
        if w != self.wi {
            self.out[self.wi] = self.word;
            self.wi = w;
            self.word = self.out[w];
        }
        self.word ^= 1 << (pos % 64);
    }

    #[inline(always)]
    pub(super) fn finish(self) {
        if let Some(o) = self.out.get_mut(self.wi) {
            *o = self.word;
        }
    }
}

/// Layer 1 with the zeros as events: clears their bits in `nz` (which must
/// have a bit set for every level), then gives each nonzero level its sign
/// from the sign section (bit 0 on).
#[inline(always)]
pub(super) fn layer1_dense(
    data: &[u8],
    cur: &mut u64,
    l1: Layer,
    levels: &mut [i32],
    nz: &mut [u64],
) -> Result<(), usize> {
    let m = levels.len() as u64;
    let mut gaps = Gaps::new(data, *cur, l1.events, l1.k);
    let mut zeros = Toggler::new(nz);
    let mut idx = 0u64;
    for _ in 0..l1.events {
        let e = idx + gaps.next()?;
        if e >= m {
            return Err(usize::MAX);
        }
        zeros.toggle(e as usize);
        idx = e + 1;
    }
    zeros.finish();
    *cur = gaps.end();
    let mut signs = Fixed::new(data, 0);
    for (c, &w) in levels.chunks_mut(64).zip(nz.iter()) {
        let cnt = w.count_ones();
        let lo = signs.get(cnt.min(32), low_mask(cnt.min(32) as usize));
        let hi = signs.get(
            cnt.saturating_sub(32),
            low_mask(cnt.saturating_sub(32) as usize),
        );
        let neg = deposit(lo | hi << 32, w);
        for (j, l) in c.iter_mut().enumerate() {
            // 1 for a positive level, -1 for a negative one, else 0.
            *l = ((w >> j) & 1) as i32 - 2 * ((neg >> j) & 1) as i32;
        }
    }
    Ok(())
}

/// Layer `j >= 2` over the set bits of `active`: `out` must
/// hold zeros (events are flags) or a copy of `active` (events are the
/// actives without the flag); toggles each event's bit. Only the event's
/// rank among the actives is carried from event to event (the in-word
/// select is off the dependency chain).
#[inline(always)]
pub(super) fn layer_select(
    data: &[u8],
    cur: &mut u64,
    layer: Layer,
    active: &[u64],
    out: &mut [u64],
) -> Result<(), usize> {
    let mut gaps = Gaps::new(data, *cur, layer.events, layer.k);
    // Word `wi` holds the actives of rank `base..base + cnt`.
    let (mut wi, mut base) = (0usize, 0u64);
    let (mut aw, mut ow) = match (active.first(), out.first()) {
        (Some(&a), Some(&o)) => (a, o),
        _ => (0, 0),
    };
    let mut cnt = u64::from(aw.count_ones());
    // Rank of the next candidate active.
    let mut r = 0u64;
    for _ in 0..layer.events {
        r += gaps.next()?;
        while r >= base + cnt {
            if wi + 1 >= active.len() {
                return Err(usize::MAX);
            }
            out[wi] = ow;
            wi += 1;
            base += cnt;
            (aw, ow) = (active[wi], out[wi]);
            cnt = u64::from(aw.count_ones());
        }
        ow ^= 1 << select(aw, r - base);
        r += 1;
    }
    if let Some(o) = out.get_mut(wi) {
        *o = ow;
    }
    *cur = gaps.end();
    Ok(())
}

impl RunDecoder {
    /// Decode `levels.len() = m[0]` levels of a tensor with `n` levels and
    /// header `plan` (already checked by [`Plan::sizes`] and against
    /// [`Plan::min_bits`]) from the payload `data`. `Err(index)` for a
    /// level out of range, `Err(usize::MAX)` for a corrupt payload.
    pub(crate) fn decode(
        &mut self,
        plan: &Plan,
        m: &Sizes,
        n: u32,
        data: &[u8],
        levels: &mut [i32],
    ) -> Result<(), usize> {
        #[cfg(target_arch = "x86_64")]
        if have_fast() {
            // SAFETY: the CPU supports the features `decode_fast` enables.
            return unsafe { self.decode_fast(plan, m, n, data, levels) };
        }
        self.decode_impl(plan, m, n, data, levels)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
    pub(super) fn decode_fast(
        &mut self,
        plan: &Plan,
        m: &Sizes,
        n: u32,
        data: &[u8],
        levels: &mut [i32],
    ) -> Result<(), usize> {
        self.decode_impl(plan, m, n, data, levels)
    }

    #[inline(always)]
    pub(super) fn decode_impl(
        &mut self,
        plan: &Plan,
        m: &Sizes,
        n: u32,
        data: &[u8],
        levels: &mut [i32],
    ) -> Result<(), usize> {
        debug_assert_eq!(levels.len() as u64, m[0]);
        let l1 = plan.layer[0];
        let layers = plan.layers;
        let blocks = levels.len().div_ceil(64);
        // Plane 1 (the nonzero levels) is needed by the dense layer 1 and
        // for n > 1; the other planes for layers 2 on.
        let need = if n > 1 { layers } else { usize::from(l1.zeros) };
        self.planes.clear();
        self.planes.resize(need * blocks, 0);
        // The sign section exists iff layer 1's events are the zeros.
        let mut cur = if l1.zeros { m[1] } else { 0 };
        if l1.zeros {
            let nz = &mut self.planes[..blocks];
            nz.fill(!0);
            if let Some(last) = nz.last_mut() {
                *last = low_mask(levels.len() - 64 * (blocks - 1));
            }
            layer1_dense(data, &mut cur, l1, levels, nz)?;
        } else {
            layer1_sparse(data, &mut cur, l1, levels)?;
            if n > 1 {
                for (w, c) in self.planes.iter_mut().zip(levels.chunks(64)) {
                    *w = block_mask(c, |l| l != 0);
                }
            }
        }
        if n > 1 {
            for j in 2..=layers {
                let layer = plan.layer[j - 1];
                let (done, rest) = self.planes.split_at_mut((j - 1) * blocks);
                let (active, out) = (&done[(j - 2) * blocks..], &mut rest[..blocks]);
                if layer.zeros {
                    out.copy_from_slice(active);
                }
                layer_select(data, &mut cur, layer, active, out)?;
            }
            if layers >= 2 {
                add_planes(&self.planes[blocks..], layers - 1, blocks, levels);
            }
            if plan.has_remainder(n) {
                let last = &self.planes[(layers - 1) * blocks..];
                remainder(
                    data,
                    &mut cur,
                    m[layers],
                    n - layers as u32,
                    plan.rem_k,
                    last,
                    levels,
                )?;
            }
        }
        // Exact consumption with zero padding.
        let end = 8 * data.len() as u64;
        if cur > end || end - cur >= 8 || peek(data, cur) & low_mask((end - cur) as usize) != 0 {
            return Err(usize::MAX);
        }
        Ok(())
    }
}

/// Add to each level's magnitude the number of the `np` planes (at
/// `planes[j * blocks..]`) that have its bit set.
#[inline(always)]
pub(super) fn add_planes(planes: &[u64], np: usize, blocks: usize, levels: &mut [i32]) {
    for (b, c) in levels.chunks_mut(64).enumerate() {
        let mut add = [0i32; 64];
        for j in 0..np {
            let w = planes[j * blocks + b];
            // Bit i of w into lane i (vectorises).
            for (i, a) in add.iter_mut().enumerate() {
                *a += ((w >> i) & 1) as i32;
            }
        }
        for (l, &a) in c.iter_mut().zip(&add) {
            // +a for positive levels, -a for negative ones.
            let s = *l >> 31;
            *l += (a ^ s) - s;
        }
    }
}

/// The remainder: one Rice-coded value `v <= vmax` per set bit of `last`
/// (`count` of them), added to that level's magnitude.
#[inline(always)]
pub(super) fn remainder(
    data: &[u8],
    cur: &mut u64,
    count: u64,
    vmax: u32,
    k: u32,
    last: &[u64],
    levels: &mut [i32],
) -> Result<(), usize> {
    let mut gaps = Gaps::new(data, *cur, count, k);
    for (b, &w) in last.iter().enumerate() {
        let mut x = w;
        while x != 0 {
            let pos = 64 * b + x.trailing_zeros() as usize;
            x &= x - 1;
            // The clamp makes out-of-range quotients fail here.
            let v = gaps.next()?;
            if v > u64::from(vmax) {
                return Err(pos);
            }
            let l = &mut levels[pos];
            let s = *l >> 31;
            *l += (v as i32 ^ s) - s;
        }
    }
    *cur = gaps.end();
    Ok(())
}
