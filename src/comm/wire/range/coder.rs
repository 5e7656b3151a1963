//! Adaptive binary range coder (LZMA-style carry-propagating coder with
//! count-based adaptive bit models), used by wire kind 2 ([`super`]) to
//! entropy-code quantization levels (docs/model.md section 6, "fewer [bits] with
//! sparse or entropy coding, because most b are 0").
//!
//! Encoder and decoder are exact mirrors: the range evolves identically on
//! both sides, so a valid stream of `L` bytes is consumed exactly; the
//! decoder never reads outside its slice (bytes past the end read as zero
//! and set an overrun flag that [`RangeDecoder::finish`] reports).

/// Precision of the probabilities used for coding (bits).
const CODE_BITS: u32 = 12;
/// Smallest and largest coding probability of a zero bit (out of 2^12).
/// The clamp bounds the cost of every binary decision from below by
/// `-log2(PMAX / 4096) ~= 0.0113` bits, hence at most ~708 decisions per
/// coded byte (see [`MAX_DECISIONS_PER_BYTE`]).
const PMIN: u32 = 32;
const PMAX: u32 = (1 << CODE_BITS) - 32;
/// Upper bound on the number of binary decisions a well-formed stream can
/// carry per coded byte (a safe round-up of `8 / 0.0113`).
pub(crate) const MAX_DECISIONS_PER_BYTE: usize = 1024;
/// After this many updates a model becomes an exponential moving average
/// with window ~`ADAPT_LIMIT + 2`; before, it is the exact running mean
/// (a Krichevsky-Trofimov-like start, so early symbols adapt fast).
const ADAPT_LIMIT: u32 = 254;
const TOP: u32 = 1 << 24;

/// `RECIP[c] = round(2^16 / (c + 2))`.
static RECIP: [u32; ADAPT_LIMIT as usize + 1] = {
    let mut t = [0u32; ADAPT_LIMIT as usize + 1];
    let mut c = 0;
    while c <= ADAPT_LIMIT as usize {
        t[c] = (65536 + (c as u32 + 2) / 2) / (c as u32 + 2);
        c += 1;
    }
    t
};

/// Adaptive estimate of P(bit = 0).
#[derive(Debug, Clone, Copy)]
pub(crate) struct BitModel {
    /// P(bit = 0) in units of 2^-16.
    p: u32,
    /// Number of updates so far, saturating at `ADAPT_LIMIT`.
    count: u32,
}

impl Default for BitModel {
    fn default() -> Self {
        Self {
            p: 1 << 15,
            count: 0,
        }
    }
}

impl BitModel {
    #[inline]
    fn coding_prob(&self) -> u32 {
        (self.p >> (16 - CODE_BITS)).clamp(PMIN, PMAX)
    }

    #[inline]
    fn update(&mut self, bit: bool) {
        let r = RECIP[self.count as usize];
        if bit {
            self.p -= (self.p * r) >> 16;
        } else {
            self.p += ((65536 - self.p) * r) >> 16;
        }
        if self.count < ADAPT_LIMIT {
            self.count += 1;
        }
    }
}

/// Range encoder appending to a byte vector.
pub(crate) struct RangeEncoder<'a> {
    out: &'a mut Vec<u8>,
    low: u64,
    range: u32,
    cache: u8,
    cache_size: u64,
    /// The first byte an LZMA-style encoder emits is always 0; we drop it
    /// (and the decoder starts with 4 bytes instead of 5).
    first: bool,
}

impl<'a> RangeEncoder<'a> {
    pub(crate) fn new(out: &'a mut Vec<u8>) -> Self {
        Self {
            out,
            low: 0,
            range: u32::MAX,
            cache: 0,
            cache_size: 1,
            first: true,
        }
    }

    #[inline]
    fn emit(&mut self, byte: u8) {
        if self.first {
            debug_assert_eq!(byte, 0);
            self.first = false;
        } else {
            self.out.push(byte);
        }
    }

    #[inline]
    fn shift_low(&mut self) {
        if (self.low as u32) < 0xFF00_0000 || (self.low >> 32) != 0 {
            let carry = (self.low >> 32) as u8;
            let mut temp = self.cache;
            loop {
                self.emit(temp.wrapping_add(carry));
                temp = 0xFF;
                self.cache_size -= 1;
                if self.cache_size == 0 {
                    break;
                }
            }
            self.cache = ((self.low >> 24) & 0xFF) as u8;
        }
        self.cache_size += 1;
        self.low = (self.low & 0x00FF_FFFF) << 8;
    }

    #[inline]
    fn normalize(&mut self) {
        while self.range < TOP {
            self.range <<= 8;
            self.shift_low();
        }
    }

    /// Code one bit with an adaptive model.
    #[inline]
    pub(crate) fn encode(&mut self, model: &mut BitModel, bit: bool) {
        let bound = (self.range >> CODE_BITS) * model.coding_prob();
        if bit {
            self.low += u64::from(bound);
            self.range -= bound;
        } else {
            self.range = bound;
        }
        model.update(bit);
        self.normalize();
    }

    /// Code the low `nbits` bits of `value` (MSB first) with probability 1/2.
    #[inline]
    pub(crate) fn encode_direct(&mut self, value: u32, nbits: u32) {
        for i in (0..nbits).rev() {
            self.range >>= 1;
            if (value >> i) & 1 == 1 {
                self.low += u64::from(self.range);
            }
            self.normalize();
        }
    }

    /// Flush the coder state; all bytes are then in the output vector.
    pub(crate) fn finish(mut self) {
        for _ in 0..5 {
            self.shift_low();
        }
    }
}

/// Range decoder over a byte slice.
pub(crate) struct RangeDecoder<'a> {
    data: &'a [u8],
    pos: usize,
    range: u32,
    code: u32,
    /// Set when the decoder needed a byte past the end, or its state became
    /// impossible for any valid stream (`code >= range`).
    bad: bool,
}

impl<'a> RangeDecoder<'a> {
    pub(crate) fn new(data: &'a [u8]) -> Self {
        let mut d = Self {
            data,
            pos: 0,
            range: u32::MAX,
            code: 0,
            bad: false,
        };
        for _ in 0..4 {
            d.code = (d.code << 8) | u32::from(d.next_byte());
        }
        if d.code == u32::MAX {
            d.bad = true;
        }
        d
    }

    #[inline]
    fn next_byte(&mut self) -> u8 {
        match self.data.get(self.pos) {
            Some(&b) => {
                self.pos += 1;
                b
            }
            None => {
                self.bad = true;
                0
            }
        }
    }

    #[inline]
    fn normalize(&mut self) {
        while self.range < TOP {
            self.range <<= 8;
            self.code = (self.code << 8) | u32::from(self.next_byte());
        }
    }

    /// Decode one bit with an adaptive model (mirror of [`RangeEncoder::encode`]).
    #[inline]
    pub(crate) fn decode(&mut self, model: &mut BitModel) -> bool {
        let bound = (self.range >> CODE_BITS) * model.coding_prob();
        let bit = if self.code < bound {
            self.range = bound;
            false
        } else {
            self.code -= bound;
            self.range -= bound;
            if self.code >= self.range {
                self.bad = true;
            }
            true
        };
        model.update(bit);
        self.normalize();
        bit
    }

    /// Decode `nbits` equiprobable bits, MSB first.
    #[inline]
    pub(crate) fn decode_direct(&mut self, nbits: u32) -> u32 {
        let mut v = 0u32;
        for _ in 0..nbits {
            self.range >>= 1;
            let bit = self.code >= self.range;
            if bit {
                self.code -= self.range;
                if self.code >= self.range {
                    self.bad = true;
                }
            }
            v = (v << 1) | u32::from(bit);
            self.normalize();
        }
        v
    }

    /// True once the decoder has read past its slice or seen an impossible
    /// state; the stream is then certainly invalid.
    #[inline]
    pub(crate) fn failed(&self) -> bool {
        self.bad
    }

    /// True iff the whole slice was consumed exactly and no impossible state
    /// was seen.
    pub(crate) fn finish(&self) -> bool {
        !self.bad && self.pos == self.data.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn roundtrip(bits: &[(bool, bool)]) -> usize {
        // (bit, direct?)
        let mut out = Vec::new();
        let mut enc = RangeEncoder::new(&mut out);
        let mut m = [BitModel::default(); 2];
        for (i, &(b, direct)) in bits.iter().enumerate() {
            if direct {
                enc.encode_direct(u32::from(b), 1);
            } else {
                enc.encode(&mut m[i % 2], b);
            }
        }
        enc.finish();
        let mut dec = RangeDecoder::new(&out);
        let mut m = [BitModel::default(); 2];
        for (i, &(b, direct)) in bits.iter().enumerate() {
            let got = if direct {
                dec.decode_direct(1) == 1
            } else {
                dec.decode(&mut m[i % 2])
            };
            assert_eq!(got, b, "bit {i}");
        }
        assert!(dec.finish(), "stream not consumed exactly");
        out.len()
    }

    #[test]
    fn empty_stream_roundtrips() {
        assert_eq!(roundtrip(&[]), 4);
    }

    #[test]
    fn random_streams_roundtrip_and_consume_exactly() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        for p in [0.0, 0.001, 0.1, 0.5, 0.9, 1.0] {
            for len in [1usize, 2, 10, 1000, 20_000] {
                let bits: Vec<(bool, bool)> = (0..len)
                    .map(|_| {
                        let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
                        (u < p, rng.next_u32() % 7 == 0)
                    })
                    .collect();
                roundtrip(&bits);
            }
        }
    }

    #[test]
    fn carry_propagation_long_runs() {
        // Long runs of the likely symbol followed by unlikely ones exercise
        // the 0xFF pending-byte / carry path.
        let mut bits = Vec::new();
        for k in 0..200 {
            for _ in 0..(k * 37 % 500) {
                bits.push((false, false));
            }
            bits.push((true, false));
            bits.push((k % 3 == 0, true));
        }
        roundtrip(&bits);
    }

    #[test]
    fn compresses_near_entropy() {
        // Bernoulli(0.2): entropy 0.7219 bits/symbol.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let n = 100_000;
        let mut out = Vec::new();
        let mut enc = RangeEncoder::new(&mut out);
        let mut m = BitModel::default();
        for _ in 0..n {
            enc.encode(&mut m, rng.next_u32() % 5 == 0);
        }
        enc.finish();
        let bps = out.len() as f64 * 8.0 / n as f64;
        assert!(bps < 0.7219 * 1.02, "{bps}");
    }

    #[test]
    fn decision_density_bound_holds() {
        // The cheapest possible stream: one symbol repeated forever.
        for n in [10usize, 1000, 100_000] {
            let mut out = Vec::new();
            let mut enc = RangeEncoder::new(&mut out);
            let mut m = BitModel::default();
            for _ in 0..n {
                enc.encode(&mut m, false);
            }
            enc.finish();
            assert!(
                n <= MAX_DECISIONS_PER_BYTE * out.len(),
                "{n} in {}",
                out.len()
            );
        }
    }
}
