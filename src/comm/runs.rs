//! Layered zero-run-length coding with Golomb-Rice codes: the payload of
//! wire kind 3, [`super::wire::Coding::RunLength`] (SPEC section 6: "fewer
//! [bits] with sparse or entropy coding, because most b are 0").
//!
//! # Model
//!
//! A tensor's `numel` levels in `-n..=n` are split into binary *layers*.
//! Layer 1 is the sequence of flags `level != 0` over all levels; layer
//! `j >= 2` is the sequence `|level| >= j` over the levels with
//! `|level| >= j - 1`, in index order. Each layer codes the positions of
//! its *events*, its rarer flag value (`zeros`: the events are the false
//! flags), as *gaps*: the number of non-events in the sequence before an
//! event since the previous event (or the start). Non-events after the last
//! event need no code. A gap `g` is Golomb-Rice coded with the layer's
//! parameter `k`: a `k`-bit *field* `g & (2^k - 1)` and the quotient
//! `g >> k` in unary. An i.i.d. Bernoulli layer has geometric gaps, for
//! which a Rice code with the right `k` is within a few percent of the
//! entropy; `k` comes from the layer's event frequency (one pass of counts
//! per tensor).
//!
//! After `L` layers (`1..=min(n, 4)`), if `L < n`, each level with
//! `|level| >= L` (in index order) carries `|level| - L`, Rice coded with
//! parameter `rem_k`. At n = 1 a tensor is layer 1 and its signs; the
//! encoder adds layers while they save more than about 1% (they matter for
//! n = 2..4, where the magnitude flags are very skewed).
//!
//! # Bit layout
//!
//! One LSB-first bit string (bit `i` is bit `i % 8` of byte `i / 8`),
//! zero-padded to whole bytes; multi-bit fields least significant bit
//! first. Its sections, back to back without padding:
//!
//! ```text
//! signs     iff layer 1's events are the zeros: one bit per nonzero level
//!           in index order, 1 = negative
//! layer j   fields: one per event, in order: the gap's k low bits; in
//!           layer 1 with the nonzeros as events, the event's sign bit
//!           (1 = negative) and then the k low bits
//!           unary:  one per event, in order: (gap >> k) zeros, then a one
//! remainder iff L < n: fields (rem_k bits each), then unary quotients,
//!           of the values |level| - L of the levels with |level| >= L
//! ```
//!
//! The counts that delimit the sections come from the header: layer `j`'s
//! sequence has `m_j` elements (`m_1 = numel`, `m_{j+1}` = its events if
//! they are the true flags, else `m_j` minus them), and there are `m_2`
//! nonzero levels and `m_{L+1}` remainder values.
//!
//! Fields live apart from the quotients so that the decoder's serial work
//! per value is a trailing-zero count and a clear-lowest-bit on a 64-bit
//! word, with the fields read at running offsets. The decoder checks that
//! every gap stays inside its layer, that every magnitude is at most `n`,
//! and that the bit string is consumed exactly, with zero padding.

/// Most binary layers before the Rice-coded remainder.
pub(crate) const MAX_RUN_LAYERS: usize = 4;
// `scan` and `more_planes` spell out the thresholds 2..=4.
const _: () = assert!(MAX_RUN_LAYERS == 4);
/// Largest Rice parameter.
pub(crate) const MAX_RICE_K: u32 = 31;
/// A run-length tensor may declare at most this many levels per byte of
/// its tensor record (shape through payload), so that decoding allocates
/// at most a constant times the input length even without an element
/// limit. The encoder falls back to another kind for sparser tensors.
pub(crate) const MAX_RUN_LEVELS_PER_BYTE: u64 = 4096;

/// Bits delivered by one unary chunk read (a `peek` has >= 57 valid bits).
const CHUNK: u64 = 56;
const CHUNK_MASK: u64 = (1 << CHUNK) - 1;

/// True when the kernels may run compiled with AVX2, BMI1/2, LZCNT and
/// POPCNT (std caches the CPUID query: a load and a bit test each). The
/// build targets baseline x86-64; with these features the same source gets
/// 8-wide compares for the block masks and single-instruction variable
/// shifts, `tzcnt` and `blsr` in the bit writers and readers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn have_fast() -> bool {
    is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("bmi1")
        && is_x86_feature_detected!("bmi2")
        && is_x86_feature_detected!("lzcnt")
        && is_x86_feature_detected!("popcnt")
}

/// One binary layer of a tensor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Layer {
    /// Rice parameter of the gaps, `<= MAX_RICE_K`.
    pub k: u32,
    /// The events are the false flags (else the true ones).
    pub zeros: bool,
    /// Number of events.
    pub events: u64,
}

/// The per-tensor parameters written in the header.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Plan {
    /// Number of layers `L`, `1..=min(n, MAX_RUN_LAYERS)`.
    pub layers: usize,
    /// The layers (`layer[..layers]`).
    pub layer: [Layer; MAX_RUN_LAYERS],
    /// Rice parameter of the remainder (used iff `layers < n`).
    pub rem_k: u32,
}

/// `sizes[j]` = length of layer `j + 1`'s sequence; `sizes[layers]` = the
/// number of levels with `|level| >= layers`.
pub(crate) type Sizes = [u64; MAX_RUN_LAYERS + 1];

impl Plan {
    /// Sequence lengths of the layers, or `None` if a layer declares more
    /// events than elements.
    pub(crate) fn sizes(&self, numel: u64) -> Option<Sizes> {
        let mut m = [0; MAX_RUN_LAYERS + 1];
        m[0] = numel;
        for (j, l) in self.layer[..self.layers].iter().enumerate() {
            if l.events > m[j] {
                return None;
            }
            m[j + 1] = if l.zeros { m[j] - l.events } else { l.events };
        }
        Some(m)
    }

    /// True iff a remainder section follows the layers.
    pub(crate) fn has_remainder(&self, n: u32) -> bool {
        (self.layers as u64) < u64::from(n)
    }

    /// A lower bound on the payload bits: signs, every event's low bits and
    /// unary terminator, every remainder value's low bits and terminator.
    pub(crate) fn min_bits(&self, m: &Sizes, n: u32) -> u64 {
        let mut b = m[1];
        for l in &self.layer[..self.layers] {
            b = b.saturating_add(l.events.saturating_mul(u64::from(l.k) + 1));
        }
        if self.has_remainder(n) {
            b = b.saturating_add(m[self.layers].saturating_mul(u64::from(self.rem_k) + 1));
        }
        b
    }
}

// ------------------------------------------------------------- bit writer

/// Append-only LSB-first bit string in 64-bit words.
#[derive(Debug, Default)]
pub(crate) struct BitWriter {
    words: Vec<u64>,
    /// Pending bits: `n < 64` of them.
    acc: u64,
    n: u32,
}

/// Words a [`Sink`] buffers before handing them to its writer.
const SINK_WORDS: usize = 32;

/// A writing session on a [`BitWriter`]: the accumulator and a small word
/// buffer are plain locals, so that hot loops keep them in registers and
/// on the stack instead of going through the `Vec` on every word.
struct Sink<'a> {
    w: &'a mut BitWriter,
    acc: u64,
    /// Bits pending in `acc`, `< 64`.
    n: u32,
    i: usize,
    buf: [u64; SINK_WORDS],
}

impl<'a> Sink<'a> {
    #[inline(always)]
    fn new(w: &'a mut BitWriter) -> Self {
        Self {
            acc: w.acc,
            n: w.n,
            w,
            i: 0,
            buf: [0; SINK_WORDS],
        }
    }

    #[inline(always)]
    fn emit(&mut self, word: u64) {
        self.buf[self.i % SINK_WORDS] = word;
        self.i += 1;
        if self.i == SINK_WORDS {
            self.w.words.extend_from_slice(&self.buf);
            self.i = 0;
        }
    }

    /// Append the low `w <= 64` bits of `v` (higher bits of `v` must be 0).
    #[inline(always)]
    fn put(&mut self, v: u64, w: u32) {
        debug_assert!(w <= 64 && (w == 64 || v >> w == 0));
        self.acc |= v << self.n;
        let t = self.n + w;
        if t >= 64 {
            self.emit(self.acc);
            // v >> (64 - n), also for n = 0.
            self.acc = (v >> 1) >> (63 - self.n);
            self.n = t - 64;
        } else {
            self.n = t;
        }
    }

    /// `q` zeros then a one.
    #[inline(always)]
    fn put_unary(&mut self, q: u64) {
        let t = u64::from(self.n) + q;
        if t < 63 {
            // The one lands inside the accumulator, which keeps room.
            self.acc |= 1 << t;
            self.n = t as u32 + 1;
        } else {
            self.put_unary_slow(q);
        }
    }

    #[inline(always)]
    fn put_unary_slow(&mut self, mut q: u64) {
        while q >= 63 {
            self.put(0, 63);
            q -= 63;
        }
        self.put(1 << q, q as u32 + 1);
    }

    /// Hand everything back to the writer.
    #[inline(always)]
    fn finish(self) {
        self.w.words.extend_from_slice(&self.buf[..self.i]);
        self.w.acc = self.acc;
        self.w.n = self.n;
    }
}

impl BitWriter {
    fn clear(&mut self) {
        self.words.clear();
        self.acc = 0;
        self.n = 0;
    }

    /// Append the low `w <= 64` bits of `v`.
    #[cfg(test)]
    fn put(&mut self, v: u64, w: u32) {
        let mut s = Sink::new(self);
        s.put(v, w);
        s.finish();
    }

    /// `q` zeros then a one.
    #[cfg(test)]
    fn put_unary(&mut self, q: u64) {
        let mut s = Sink::new(self);
        s.put_unary(q);
        s.finish();
    }

    /// Append another bit string.
    #[inline(always)]
    fn append(&mut self, other: &BitWriter) {
        let mut s = Sink::new(self);
        for &w in &other.words {
            s.put(w, 64);
        }
        if other.n > 0 {
            s.put(other.acc, other.n);
        }
        s.finish();
    }

    /// Number of bits written.
    pub(crate) fn bits(&self) -> u64 {
        64 * self.words.len() as u64 + u64::from(self.n)
    }

    /// Append the bit string, zero-padded to whole bytes, to `out`.
    pub(crate) fn write_bytes(&self, out: &mut Vec<u8>) {
        out.reserve(self.bits().div_ceil(8) as usize);
        for w in &self.words {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out.extend_from_slice(&self.acc.to_le_bytes()[..self.n.div_ceil(8) as usize]);
    }
}

// ---------------------------------------------------------------- encoder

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

/// Expected Rice code length (bits per value) with parameter `k` for a
/// geometric source `P(v) = (1 - t) t^v`, minimised over `k`:
/// `k + 1 + E[v >> k]` with `E[v >> k] = t^(2^k) / (1 - t^(2^k))`.
fn best_k(t: f64) -> (u32, f64) {
    // t is in [0, 1): 0 (or NaN from an empty count) means no repeats.
    if t.is_nan() || t <= 0.0 {
        return (0, 1.0);
    }
    let mut best = (0, f64::INFINITY);
    let mut tk = t;
    for k in 0..=MAX_RICE_K {
        let cost = f64::from(k) + 1.0 + tk / (1.0 - tk);
        if cost < best.1 {
            best = (k, cost);
        }
        tk *= tk;
    }
    best
}

/// Rice parameter and estimated bits of a binary layer with `events`
/// events (the rarer flags) in `m` elements.
fn layer_cost(m: u64, events: u64) -> (u32, f64) {
    if events == 0 {
        return (0, 0.0);
    }
    let (k, per) = best_k(1.0 - events as f64 / m as f64);
    (k, per * events as f64)
}

/// Estimated bits of Rice coding `count` values of sum `sum` (geometric
/// model with that mean).
fn remainder_cost(count: u64, sum: u64) -> f64 {
    if count == 0 {
        return 0.0;
    }
    let mean = sum as f64 / count as f64;
    best_k(mean / (1.0 + mean)).1 * count as f64
}

/// Low `len` bits set (`len <= 64`).
#[inline(always)]
fn low_mask(len: usize) -> u64 {
    if len >= 64 { !0 } else { (1u64 << len) - 1 }
}

/// Gathers bit 0 of each byte of a word into the top byte (byte `j` to
/// bit `56 + j`; the partial products land on distinct bits, no carries).
const GATHER: u64 = 0x0102_0408_1020_4080;

/// Bit `j` set iff `flags[j] == 1` (each flag 0 or 1).
#[inline(always)]
fn gather_flags(flags: &[u8; 64]) -> u64 {
    let mut m = 0u64;
    for (i, w) in flags.chunks_exact(8).enumerate() {
        let w = u64::from_le_bytes(w.try_into().expect("8 bytes"));
        m |= (w.wrapping_mul(GATHER) >> 56) << (8 * i);
    }
    m
}

/// Bit `j` set iff `f(x[j])`, for a block of at most 64 elements.
#[inline(always)]
fn block_mask<T: Copy>(x: &[T], f: impl Fn(T) -> bool) -> u64 {
    if let Ok(b) = <&[T; 64]>::try_from(x) {
        // One flag byte per element (vectorises), then 8 multiplies.
        let mut flags = [0u8; 64];
        for (d, &v) in flags.iter_mut().zip(b) {
            *d = u8::from(f(v));
        }
        gather_flags(&flags)
    } else {
        let mut m = 0u64;
        for (j, &v) in x.iter().enumerate() {
            m |= u64::from(f(v)) << j;
        }
        m
    }
}

/// A block of at most 64 levels as a 64-array, zero-padded (a copy only
/// for the short last block).
#[inline(always)]
fn as_block(c: &[i32]) -> std::borrow::Cow<'_, [i32; 64]> {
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
struct Scan {
    /// `ge[j]` = number of levels with `|level| >= j` (`ge[0] = numel`),
    /// for `j` up to the number of planes.
    ge: [u64; MAX_RUN_LAYERS + 1],
    /// Sum of the magnitudes.
    sum: u64,
}

/// What the first pass finds in one block of 64 levels.
#[derive(Default)]
struct BlockScan {
    /// Bit j: level j is nonzero / negative.
    nz: u64,
    neg: u64,
    /// Some level lies outside `-n..=n`.
    bad: bool,
    /// Number of levels with `|level| >= 2, 3, 4` and sum of `|level|`
    /// (only with `counts`).
    ge: [u32; 3],
    sum: u32,
}

/// [`BlockScan`] of a (zero-padded) block, portable.
#[inline(always)]
fn scan_block(block: &[i32; 64], n: u32, counts: bool) -> BlockScan {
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
fn plane_block(block: &[i32; 64]) -> [u64; 3] {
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
mod avx2 {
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
    pub(super) fn scan_block(block: &[i32; 64], n: u32, counts: bool) -> BlockScan {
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
    pub(super) fn plane_block(block: &[i32; 64]) -> [u64; 3] {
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

/// One pass over the levels: the masks of the nonzero and of the negative
/// levels (`planes[..blocks]`, `neg`), the counts `ge[..=counts]` and the
/// sum of the magnitudes, and a range check (`None` if a level lies outside
/// `-n..=n`). `FAST`: use [`avx2`] (the caller has checked the CPU).
#[inline(always)]
fn scan<const FAST: bool>(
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
fn more_planes<const FAST: bool>(levels: &[i32], layers: usize, planes: &mut Vec<u64>) {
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
fn encode_events(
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
fn encode_ranked(active: &[u64], flag: &[u64], zeros: bool, k: u32, out: &mut BitWriter) {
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
fn write_rice(out: &mut BitWriter, xs: &[u32], k: u32) {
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

/// `EXTRACT4[mask * 16 + src]`: the bits of the nibble `src` at the set
/// bits of the nibble `mask`, packed (a 4-bit `pext`).
static EXTRACT4: [u8; 256] = {
    let mut t = [0u8; 256];
    let mut m = 0;
    while m < 16 {
        let mut src = 0;
        while src < 16 {
            let (mut r, mut k, mut i) = (0, 0, 0);
            while i < 4 {
                if m >> i & 1 == 1 {
                    r |= ((src >> i) & 1) << k;
                    k += 1;
                }
                i += 1;
            }
            t[m * 16 + src] = r as u8;
            src += 1;
        }
        m += 1;
    }
    t
};

/// The bits of `v` at the set bits of `sel`, packed (a software `pext`, a
/// nibble at a time, without branches), and their number.
#[inline(always)]
fn compress(v: u64, sel: u64) -> (u64, u32) {
    let (mut s, mut ns) = (0u64, 0u32);
    for i in 0..16 {
        let m = (sel >> (4 * i)) & 0xF;
        let x = (v >> (4 * i)) & 0xF;
        s |= u64::from(EXTRACT4[(m * 16 + x) as usize]) << ns;
        ns += m.count_ones();
    }
    (s, ns)
}

/// The sign bits of the nonzero levels, in order, from the layer-1 masks.
#[inline(always)]
fn write_signs(nz: &[u64], neg: &[u64], out: &mut BitWriter) {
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
    fn encode_fast(&mut self, levels: &[i32], n: u32) -> Option<Plan> {
        self.encode_impl::<true>(levels, n)
    }

    /// `FAST`: the CPU has the features of [`have_fast`].
    #[inline(always)]
    fn encode_impl<const FAST: bool>(&mut self, levels: &[i32], n: u32) -> Option<Plan> {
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

/// The Rice parameter for `vals`: the best of a few around the geometric
/// estimate from their mean.
#[inline(always)]
fn best_rice(vals: &[u32]) -> u32 {
    let count = vals.len() as u64;
    if count == 0 {
        return 0;
    }
    let sum: u64 = vals.iter().map(|&x| u64::from(x)).sum();
    let mean = sum as f64 / count as f64;
    let k0 = best_k(mean / (1.0 + mean)).0;
    let cost = |k: u32| -> u64 {
        vals.iter().map(|&x| u64::from(x >> k)).sum::<u64>() + count * (u64::from(k) + 1)
    };
    let (mut k, mut c) = (k0, cost(k0));
    for cand in [k0.saturating_sub(1), (k0 + 1).min(MAX_RICE_K)] {
        let cc = cost(cand);
        if cc < c {
            (k, c) = (cand, cc);
        }
    }
    k
}

/// Choose the number of layers (by estimated size), the layers' polarity
/// and Rice parameters from the counts `ge` (see [`Scan`]) and the sum of
/// the magnitudes.
fn choose_plan(ge: &[u64; MAX_RUN_LAYERS + 1], sum: u64, n: u32) -> Plan {
    let lmax = (n as usize).min(MAX_RUN_LAYERS);
    // Estimated bits with l layers, cost[l - 1].
    let mut cost = [0.0f64; MAX_RUN_LAYERS];
    let mut layers_cost = 0.0;
    let mut below = 0u64; // sum of ge[1..=l]
    for l in 1..=lmax {
        below += ge[l];
        if l >= 2 {
            let (m, e) = (ge[l - 1], ge[l]);
            layers_cost += layer_cost(m, e.min(m - e)).1;
        }
        let rem = if l < n as usize {
            remainder_cost(ge[l], sum - below)
        } else {
            0.0
        };
        cost[l - 1] = layers_cost + rem;
    }
    // Every layer costs decoding time: take the fewest layers within 1%
    // of the smallest estimate.
    let min = cost[..lmax].iter().copied().fold(f64::INFINITY, f64::min);
    let layers = (1..=lmax).find(|&l| cost[l - 1] <= min * 1.01).unwrap_or(1);
    let mut plan = Plan {
        layers,
        ..Plan::default()
    };
    for (j, layer) in plan.layer[..plan.layers].iter_mut().enumerate() {
        let (m, e) = (ge[j], ge[j + 1]);
        let zeros = 2 * e > m;
        let events = if zeros { m - e } else { e };
        *layer = Layer {
            k: layer_cost(m, events).0,
            zeros,
            events,
        };
    }
    plan
}

// ---------------------------------------------------------------- decoder

/// Per-message scratch buffers of the decoder (reused across tensors).
#[derive(Debug, Clone, Default)]
pub(crate) struct RunDecoder {
    /// Per layer, one word per 64 levels (as [`RunEncoder::planes`]).
    planes: Vec<u64>,
}

/// The 64 bits starting at bit `pos` (at least 57 of them meaningful);
/// bits past the end of `data` read as zero.
#[inline(always)]
fn peek(data: &[u8], pos: u64) -> u64 {
    let b = (pos >> 3) as usize;
    let w = match data.get(b..b + 8) {
        Some(s) => u64::from_le_bytes(s.try_into().expect("8 bytes")),
        None => peek_tail(data, b),
    };
    w >> (pos & 7)
}

#[cold]
fn peek_tail(data: &[u8], b: usize) -> u64 {
    let mut buf = [0u8; 8];
    if b < data.len() {
        let s = &data[b..];
        buf[..s.len()].copy_from_slice(s);
    }
    u64::from_le_bytes(buf)
}

/// Iterator over the ones of a unary section: yields each quotient (the
/// zeros before a one).
struct Unary<'a> {
    data: &'a [u8],
    base: u64,
    word: u64,
    /// Bit after the last one returned (section start initially).
    prev: u64,
}

impl<'a> Unary<'a> {
    #[inline(always)]
    fn new(data: &'a [u8], start: u64) -> Self {
        Self {
            data,
            base: start,
            word: peek(data, start) & CHUNK_MASK,
            prev: start,
        }
    }

    #[inline(always)]
    fn next(&mut self) -> Result<u64, usize> {
        while self.word == 0 {
            self.base += CHUNK;
            if self.base >= 8 * self.data.len() as u64 {
                return Err(usize::MAX);
            }
            self.word = peek(self.data, self.base) & CHUNK_MASK;
        }
        let pos = self.base + u64::from(self.word.trailing_zeros());
        self.word &= self.word - 1;
        let q = pos - self.prev;
        self.prev = pos + 1;
        Ok(q)
    }
}

/// Sequential reader of fixed-width fields (width <= 32).
struct Fixed<'a> {
    data: &'a [u8],
    /// Position of the next field.
    pos: u64,
    buf: u64,
    /// Valid bits left in `buf`.
    avail: u32,
}

impl<'a> Fixed<'a> {
    #[inline(always)]
    fn new(data: &'a [u8], pos: u64) -> Self {
        Self {
            data,
            pos,
            buf: 0,
            avail: 0,
        }
    }

    /// The next `w`-bit field (`mask = 2^w - 1`).
    #[inline(always)]
    fn get(&mut self, w: u32, mask: u64) -> u64 {
        if self.avail < w {
            self.buf = peek(self.data, self.pos);
            self.avail = CHUNK as u32;
        }
        let v = self.buf & mask;
        self.buf >>= w;
        self.avail -= w;
        self.pos += u64::from(w);
        v
    }
}

/// `SELECT_IN_BYTE[r * 256 + b]` = position of the `r`-th set bit of byte
/// `b` (8 if there is none).
static SELECT_IN_BYTE: [u8; 2048] = {
    let mut t = [8u8; 2048];
    let mut b = 0;
    while b < 256 {
        let (mut r, mut i) = (0, 0);
        while i < 8 {
            if b >> i & 1 == 1 {
                t[r * 256 + b] = i as u8;
                r += 1;
            }
            i += 1;
        }
        b += 1;
    }
    t
};

/// The position of the `g`-th set bit of `x` (`g < x.count_ones()`),
/// without branches: byte-wise popcount prefix sums find the byte, a table
/// the bit (broadword select, as in Vigna's rank/select structures).
#[inline(always)]
fn select(x: u64, g: u64) -> u32 {
    const ONES4: u64 = 0x1111_1111_1111_1111;
    const ONES8: u64 = 0x0101_0101_0101_0101;
    let mut s = x - ((x & (0xA * ONES4)) >> 1);
    s = (s & (0x3 * ONES4)) + ((s >> 2) & (0x3 * ONES4));
    s = (s + (s >> 4)) & (0xF * ONES8);
    // Byte i of `sums`: set bits in bytes 0..=i.
    let sums = s.wrapping_mul(ONES8);
    // High bit of byte i set iff sums_i <= g: the bytes before the target.
    let before = ((g * ONES8) | (0x80 * ONES8)).wrapping_sub(sums) & (0x80 * ONES8);
    let place = before.count_ones() * 8;
    let rank = g - (((sums << 8) >> place) & 0xFF);
    let byte = (x >> place) & 0xFF;
    place + u32::from(SELECT_IN_BYTE[(rank as usize & 7) * 256 + byte as usize])
}

/// Quotients are clamped to this before shifting: a valid one is below
/// `2^32 > numel` (run-length tensors have at most `u32::MAX` levels), and
/// with `k <= 31` a clamped value cannot overflow, yet still exceeds every
/// bound it is checked against.
const QCLAMP: u64 = u32::MAX as u64;

/// Reader of `c` Rice-coded values with parameter `k`: their `k`-bit
/// fields from bit `cur` on, then their unary quotients.
struct Gaps<'a> {
    low: Fixed<'a>,
    un: Unary<'a>,
    k: u32,
}

impl<'a> Gaps<'a> {
    #[inline(always)]
    fn new(data: &'a [u8], cur: u64, c: u64, k: u32) -> Self {
        Self {
            low: Fixed::new(data, cur),
            un: Unary::new(data, cur + c * u64::from(k)),
            k,
        }
    }

    /// The next value: quotient and `k`-bit field (clamped, see
    /// [`QCLAMP`]).
    #[inline(always)]
    fn next(&mut self) -> Result<u64, usize> {
        let q = self.un.next()?;
        Ok((q.min(QCLAMP) << self.k) | self.low.get(self.k, (1 << self.k) - 1))
    }

    /// Bit after the layer.
    fn end(&self) -> u64 {
        self.un.prev
    }
}

/// Layer 1 with the nonzeros as events; each event's field is its sign,
/// then the gap's low bits.
#[inline(always)]
fn layer1_sparse(data: &[u8], cur: &mut u64, l1: Layer, levels: &mut [i32]) -> Result<(), usize> {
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

/// `DEPOSIT4[mask * 16 + src]`: the low bits of `src` placed at the set
/// bits of the nibble `mask` (a 4-bit `pdep`).
static DEPOSIT4: [u8; 256] = {
    let mut t = [0u8; 256];
    let mut m = 0;
    while m < 16 {
        let mut src = 0;
        while src < 16 {
            let (mut r, mut k, mut i) = (0, 0, 0);
            while i < 4 {
                if m >> i & 1 == 1 {
                    r |= ((src >> k) & 1) << i;
                    k += 1;
                }
                i += 1;
            }
            t[m * 16 + src] = r as u8;
            src += 1;
        }
        m += 1;
    }
    t
};

/// The low bits of `src` placed at the set bits of `mask`, in order (a
/// software `pdep`, a nibble at a time, without branches).
#[inline(always)]
fn deposit(mut src: u64, mask: u64) -> u64 {
    let mut r = 0u64;
    for i in 0..16 {
        let m = (mask >> (4 * i)) & 0xF;
        r |= u64::from(DEPOSIT4[(m * 16 + (src & 0xF)) as usize]) << (4 * i);
        src >>= m.count_ones();
    }
    r
}

/// Toggles bits of a word array at increasing positions, keeping the
/// current word in a register.
struct Toggler<'a> {
    out: &'a mut [u64],
    wi: usize,
    word: u64,
}

impl<'a> Toggler<'a> {
    #[inline(always)]
    fn new(out: &'a mut [u64]) -> Self {
        let word = out.first().copied().unwrap_or(0);
        Self { out, wi: 0, word }
    }

    /// Toggle bit `pos` (`pos < 64 * out.len()`, not below earlier ones).
    #[inline(always)]
    fn toggle(&mut self, pos: usize) {
        let w = pos / 64;
        if w != self.wi {
            self.out[self.wi] = self.word;
            self.wi = w;
            self.word = self.out[w];
        }
        self.word ^= 1 << (pos % 64);
    }

    #[inline(always)]
    fn finish(self) {
        if let Some(o) = self.out.get_mut(self.wi) {
            *o = self.word;
        }
    }
}

/// Layer 1 with the zeros as events: clears their bits in `nz` (which must
/// have a bit set for every level), then gives each nonzero level its sign
/// from the sign section (bit 0 on).
#[inline(always)]
fn layer1_dense(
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
fn layer_select(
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
    fn decode_fast(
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
    fn decode_impl(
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
fn add_planes(planes: &[u64], np: usize, blocks: usize, levels: &mut [i32]) {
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
fn remainder(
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rice_parameter_matches_the_geometric_optimum() {
        // Known optima (Gallager & van Voorhis): k grows like log2 of the
        // mean once the source is skewed.
        assert_eq!(best_k(0.0).0, 0);
        assert_eq!(best_k(0.5).0, 0);
        assert_eq!(best_k(0.76).0, 1);
        assert_eq!(best_k(0.8).0, 2);
        assert_eq!(best_k(0.999).0, 9);
        assert!(best_k(1.0 - 1e-12).0 <= MAX_RICE_K);
        // Within 3% of the entropy per event for p = 0.2 (H(p)/p = 3.61).
        let (_, bits) = best_k(0.8);
        assert!(bits > 3.61 && bits < 3.72, "{bits}");
    }

    #[test]
    fn select_finds_the_gth_set_bit() {
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        for i in 0..5000u32 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let w = match i % 4 {
                0 => x,
                1 => x & (x >> 3),
                2 => x | (x << 5),
                _ => 1u64.rotate_left(i),
            };
            let mut y = w;
            for g in 0..u64::from(w.count_ones()) {
                assert_eq!(select(w, g), y.trailing_zeros(), "{w:#x} {g}");
                y &= y - 1;
            }
        }
        assert_eq!(select(!0, 63), 63);
        assert_eq!(select(1 << 63, 0), 63);
    }

    /// The run-time dispatched path (AVX2/BMI2 build when the CPU has it)
    /// and the portable build of the same code agree bit for bit.
    #[test]
    fn portable_and_dispatched_paths_agree() {
        let mut x = 0x853C_49E6_748F_EA9Bu64;
        let mut rnd = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for case in 0..400u64 {
            let n = [1u32, 2, 3, 4, 8, 40, 65_536][(case % 7) as usize];
            let len = (rnd() % 3000) as usize;
            let zero = (case % 5) as f64 / 4.0;
            let levels: Vec<i32> = (0..len)
                .map(|_| {
                    if (rnd() >> 11) as f64 / (1u64 << 53) as f64 <= zero {
                        return 0;
                    }
                    let mut m = 1;
                    while m < n && rnd() % 3 != 0 {
                        m += 1;
                    }
                    if rnd() % 2 == 0 {
                        m as i32
                    } else {
                        -(m as i32)
                    }
                })
                .collect();
            let (mut a, mut b) = (RunEncoder::default(), RunEncoder::default());
            let plan = a.encode(&levels, n).unwrap();
            assert_eq!(b.encode_impl::<false>(&levels, n), Some(plan));
            let (mut da, mut db) = (Vec::new(), Vec::new());
            a.out.write_bytes(&mut da);
            b.out.write_bytes(&mut db);
            assert_eq!(da, db, "case {case}");
            let sizes = plan.sizes(len as u64).unwrap();
            let mut out = vec![0; len];
            RunDecoder::default()
                .decode_impl(&plan, &sizes, n, &da, &mut out)
                .unwrap();
            assert_eq!(out, levels);
            // Out-of-range levels are caught by both.
            let mut bad = levels.clone();
            bad.push(n as i32 + 1);
            assert_eq!(a.encode(&bad, n), None);
            assert_eq!(b.encode_impl::<false>(&bad, n), None);
        }
    }

    #[test]
    fn software_pext_and_pdep_match_the_definition() {
        let mut x = 0x2545_F491_4F6C_DD1Du64;
        for i in 0..4000u32 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let v = x.rotate_left(i);
            let sel = match i % 4 {
                0 => x,
                1 => x & x.rotate_left(7),
                2 => !0,
                _ => 0,
            };
            let (mut want, mut k) = (0u64, 0);
            for b in 0..64 {
                if sel >> b & 1 == 1 {
                    want |= (v >> b & 1) << k;
                    k += 1;
                }
            }
            assert_eq!(compress(v, sel), (want, k));
            // pdep is the inverse on the selected bits.
            assert_eq!(deposit(want, sel), v & sel);
        }
    }

    #[test]
    fn bit_writer_and_peek_agree() {
        let mut w = BitWriter::default();
        let mut expect = Vec::new();
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        for i in 0..2000u32 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let width = if i % 97 == 0 { 64 } else { (x % 58) as u32 };
            let v = x & low_mask(width as usize);
            if i % 5 == 0 {
                let q = x % 200;
                w.put_unary(q);
                expect.push((0, q + 1, true));
            } else {
                w.put(v, width);
                expect.push((v, u64::from(width), false));
            }
        }
        let mut bytes = Vec::new();
        w.write_bytes(&mut bytes);
        assert_eq!(bytes.len() as u64, w.bits().div_ceil(8));
        let mut pos = 0u64;
        for (v, width, unary) in expect {
            if unary {
                let mut u = Unary::new(&bytes, pos);
                assert_eq!(u.next(), Ok(width - 1));
                assert_eq!(u.prev, pos + width);
            } else if width <= 57 {
                assert_eq!(peek(&bytes, pos) & low_mask(width as usize), v);
            } else {
                let lo = peek(&bytes, pos) & low_mask(32);
                let hi = peek(&bytes, pos + 32) & low_mask(32);
                assert_eq!(lo | hi << 32, v);
            }
            pos += width;
        }
        assert_eq!(pos, w.bits());
        // Past the end: zeros, and the unary reader stops.
        assert_eq!(peek(&bytes, 8 * bytes.len() as u64 + 3), 0);
        assert_eq!(
            Unary::new(&bytes[..0], 0).next(),
            Err(usize::MAX),
            "empty unary section"
        );
    }
}
