//! Encoder: one scanning pass for the masks and counts, then the bit
//! sections in the order of the layout.

use super::bits::*;
use super::plan::*;
use super::simd::*;
use super::*;

/// Per-message scratch buffers of the encoder (reused across tensors).
#[derive(Debug, Default)]
pub(crate) struct RunEncoder {
    /// The payload of the last [`RunEncoder::encode`].
    pub(crate) out: BitWriter,
    /// Per layer `j`, one word per 64 levels, bit set iff `|level| >= j`
    /// (layer `j` at `planes[(j - 1) * blocks..]`).
    planes: Vec<u64>,
    /// One word per 64 levels, bit set iff `level < 0`.
    neg: Vec<u64>,
    /// Quotients of layer 1 while its fields are written.
    unary: BitWriter,
    /// Remainder values.
    vals: Vec<u32>,
}

/// A block of at most 64 levels as a 64-array, zero-padded (a copy only
/// for the short last block).
#[inline(always)]
pub(super) fn as_block(c: &[i32]) -> std::borrow::Cow<'_, [i32; 64]> {
    match <&[i32; 64]>::try_from(c) {
        Ok(b) => std::borrow::Cow::Borrowed(b),
        Err(_) => {
            let mut t = [0i32; 64];
            t[..c.len()].copy_from_slice(c);
            std::borrow::Cow::Owned(t)
        }
    }
}

/// Counts and masks of one tensor, from one pass over the levels.
pub(super) struct Scan {
    /// `ge[j]` = number of levels with `|level| >= j` (`ge[0] = numel`),
    /// for `j` up to the number of planes.
    ge: [u64; MAX_RUN_LAYERS + 1],
    /// Sum of the magnitudes.
    sum: u64,
}

/// One pass over the levels: the masks of the nonzero and of the negative
/// levels (`planes[..blocks]`, `neg`), the counts `ge[..=counts]` and the
/// sum of the magnitudes, and a range check (`None` if a level lies outside
/// `-n..=n`). `FAST`: use [`avx2`] (the caller has checked the CPU).
#[inline(always)]
pub(super) fn scan<const FAST: bool>(
    levels: &[i32],
    n: u32,
    counts: usize,
    planes: &mut Vec<u64>,
    neg: &mut Vec<u64>,
) -> Option<Scan> {
    let blocks = levels.len().div_ceil(64);
    planes.clear();
    planes.resize(blocks, 0);
    neg.clear();
    neg.resize(blocks, 0);
    let mut bad = false;
    let mut ge = [0u64; MAX_RUN_LAYERS + 1];
    let mut sum = 0u64;
    for (b, c) in levels.chunks(64).enumerate() {
        let block: &[i32; 64] = &as_block(c);
        #[cfg(target_arch = "x86_64")]
        let r = if FAST {
            // SAFETY: FAST is set only on CPUs with AVX2 (`have_fast`).
            unsafe { avx2::scan_block(block, n, counts > 1) }
        } else {
            scan_block(block, n, counts > 1)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let r = scan_block(block, n, counts > 1);
        bad |= r.bad;
        for (t, &g) in r.ge.iter().enumerate() {
            ge[t + 2] += u64::from(g);
        }
        sum += u64::from(r.sum);
        planes[b] = r.nz;
        neg[b] = r.neg;
    }
    if bad {
        return None;
    }
    ge[0] = levels.len() as u64;
    ge[1] = planes.iter().map(|w| u64::from(w.count_ones())).sum();
    for g in &mut ge[counts + 1..] {
        *g = 0;
    }
    if counts <= 1 {
        sum = ge[1];
    }
    Some(Scan { ge, sum })
}

/// Append the masks of layers `2..=layers` (`|level| >= j`) to `planes`.
#[inline(always)]
pub(super) fn more_planes<const FAST: bool>(levels: &[i32], layers: usize, planes: &mut Vec<u64>) {
    let blocks = levels.len().div_ceil(64);
    planes.resize(layers * blocks, 0);
    for (b, c) in levels.chunks(64).enumerate() {
        let block: &[i32; 64] = &as_block(c);
        #[cfg(target_arch = "x86_64")]
        let m = if FAST {
            // SAFETY: FAST is set only on CPUs with AVX2 (`have_fast`).
            unsafe { avx2::plane_block(block) }
        } else {
            plane_block(block)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let m = plane_block(block);
        for j in 2..=layers {
            planes[(j - 1) * blocks + b] = m[j - 2];
        }
    }
}

/// Rice-code the gap before each event (the set bits of `masks`, one mask
/// per 64 elements) with parameter `k` into `out`: all fields, then all
/// quotients (gathered in `unary` on the way). With `signs`, each field
/// starts with the event's bit in the matching sign mask.
#[inline(always)]
pub(super) fn encode_events(
    masks: impl Iterator<Item = u64>,
    signs: Option<&[u64]>,
    k: u32,
    out: &mut BitWriter,
    unary: &mut BitWriter,
) {
    unary.clear();
    let (mut fs, mut us) = (Sink::new(out), Sink::new(unary));
    let kmask = (1u64 << k) - 1;
    let mut next = 0u64;
    if let Some(signs) = signs {
        for ((b, mut ev), &neg) in masks.enumerate().zip(signs) {
            let base = 64 * b as u64;
            while ev != 0 {
                let t = ev.trailing_zeros();
                ev &= ev - 1;
                let g = base + u64::from(t) - next;
                next += g + 1;
                fs.put(((neg >> t) & 1) | (g & kmask) << 1, k + 1);
                us.put_unary(g >> k);
            }
        }
    } else {
        for (b, mut ev) in masks.enumerate() {
            let base = 64 * b as u64;
            while ev != 0 {
                let g = base + u64::from(ev.trailing_zeros()) - next;
                ev &= ev - 1;
                next += g + 1;
                fs.put(g & kmask, k);
                us.put_unary(g >> k);
            }
        }
    }
    us.finish();
    fs.finish();
    out.append(unary);
}

/// Layer `j >= 2`: the sequence is the set bits of `active` (layer `j - 1`)
/// and the flags those of `flag` (a subset); the events are the flags
/// (or, with `zeros`, the actives without the flag), and each gap counts
/// the non-event actives before an event (a rank difference). Fields
/// first, then quotients, as in [`encode_events`].
#[inline(always)]
pub(super) fn encode_ranked(
    active: &[u64],
    flag: &[u64],
    zeros: bool,
    k: u32,
    out: &mut BitWriter,
) {
    let kmask = (1u64 << k) - 1;
    let mut s = Sink::new(out);
    let (mut cum, mut next) = (0u64, 0u64);
    for (&a, &f) in active.iter().zip(flag) {
        let mut ev = if zeros { a & !f } else { f };
        while ev != 0 {
            let t = ev.trailing_zeros();
            ev &= ev - 1;
            let r = cum + u64::from((a & low_mask(t as usize)).count_ones());
            s.put((r - next) & kmask, k);
            next = r + 1;
        }
        cum += u64::from(a.count_ones());
    }
    (cum, next) = (0, 0);
    for (&a, &f) in active.iter().zip(flag) {
        let mut ev = if zeros { a & !f } else { f };
        while ev != 0 {
            let t = ev.trailing_zeros();
            ev &= ev - 1;
            let r = cum + u64::from((a & low_mask(t as usize)).count_ones());
            s.put_unary((r - next) >> k);
            next = r + 1;
        }
        cum += u64::from(a.count_ones());
    }
    s.finish();
}

/// Rice-code `xs` with parameter `k`: all fields, then all quotients.
#[inline(always)]
pub(super) fn write_rice(out: &mut BitWriter, xs: &[u32], k: u32) {
    let mask = (1u64 << k) - 1;
    let mut s = Sink::new(out);
    if k > 0 {
        for &x in xs {
            s.put(u64::from(x) & mask, k);
        }
    }
    for &x in xs {
        s.put_unary(u64::from(x) >> k);
    }
    s.finish();
}

/// The sign bits of the nonzero levels, in order, from the layer-1 masks.
#[inline(always)]
pub(super) fn write_signs(nz: &[u64], neg: &[u64], out: &mut BitWriter) {
    let mut s = Sink::new(out);
    for (&m, &g) in nz.iter().zip(neg) {
        if m == !0 {
            s.put(g, 64);
        } else {
            let (v, nv) = compress(g, m);
            s.put(v, nv);
        }
    }
    s.finish();
}

impl RunEncoder {
    /// Encode levels into `self.out` and return the plan the header must
    /// carry, or `None` if a level lies outside `-n..=n` (`n` must be in
    /// `1..=MAX_LEVELS`).
    pub(crate) fn encode(&mut self, levels: &[i32], n: u32) -> Option<Plan> {
        #[cfg(target_arch = "x86_64")]
        if have_fast() {
            // SAFETY: the CPU supports the features `encode_fast` enables.
            return unsafe { self.encode_fast(levels, n) };
        }
        self.encode_impl::<false>(levels, n)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
    pub(super) fn encode_fast(&mut self, levels: &[i32], n: u32) -> Option<Plan> {
        self.encode_impl::<true>(levels, n)
    }

    /// `FAST`: the CPU has the features of [`have_fast`].
    #[inline(always)]
    pub(super) fn encode_impl<const FAST: bool>(&mut self, levels: &[i32], n: u32) -> Option<Plan> {
        let counts = (n as usize).min(MAX_RUN_LAYERS);
        let sc = scan::<FAST>(levels, n, counts, &mut self.planes, &mut self.neg)?;
        let mut plan = choose_plan(&sc.ge, sc.sum, n);
        if plan.layers >= 2 {
            more_planes::<FAST>(levels, plan.layers, &mut self.planes);
        }
        let blocks = levels.len().div_ceil(64);
        let plane = |j: usize| &self.planes[(j - 1) * blocks..j * blocks];
        self.out.clear();
        let l1 = plan.layer[0];
        if l1.zeros {
            write_signs(plane(1), &self.neg, &mut self.out);
            let tail = levels.len() % 64;
            let zeros = plane(1).iter().enumerate().map(|(b, &m)| {
                !m & if b + 1 == blocks && tail != 0 {
                    low_mask(tail)
                } else {
                    !0
                }
            });
            encode_events(zeros, None, l1.k, &mut self.out, &mut self.unary);
        } else {
            let nonzeros = plane(1).iter().copied();
            encode_events(
                nonzeros,
                Some(&self.neg),
                l1.k,
                &mut self.out,
                &mut self.unary,
            );
        }
        for j in 2..=plan.layers {
            let layer = plan.layer[j - 1];
            encode_ranked(plane(j - 1), plane(j), layer.zeros, layer.k, &mut self.out);
        }
        if plan.has_remainder(n) {
            let base = plan.layers as u32;
            let count = sc.ge[plan.layers] as usize;
            // Branch-free compaction of |level| - L over |level| >= L.
            let mut vals = std::mem::take(&mut self.vals);
            vals.clear();
            vals.resize(count + 1, 0);
            let mut j = 0usize;
            for &l in levels {
                let a = l.unsigned_abs();
                vals[j.min(count)] = a.wrapping_sub(base);
                j += usize::from(a >= base);
            }
            vals.truncate(count);
            plan.rem_k = best_rice(&vals);
            write_rice(&mut self.out, &vals, plan.rem_k);
            self.vals = vals;
        }
        Some(plan)
    }
}
