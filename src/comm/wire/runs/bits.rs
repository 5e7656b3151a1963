//! Bit strings of the run-length payload: the LSB-first writer, the
//! readers (peek, unary and fixed-width fields) and the word tricks the
//! coder shares (flag gathering, software pext / pdep / select).

/// Bits delivered by one unary chunk read (a `peek` has >= 57 valid bits).
pub(super) const CHUNK: u64 = 56;
pub(super) const CHUNK_MASK: u64 = (1 << CHUNK) - 1;

/// Append-only LSB-first bit string in 64-bit words.
#[derive(Debug, Default)]
pub(crate) struct BitWriter {
    words: Vec<u64>,
    /// Pending bits: `n < 64` of them.
    acc: u64,
    n: u32,
}

/// Words a [`Sink`] buffers before handing them to its writer.
pub(super) const SINK_WORDS: usize = 32;

/// A writing session on a [`BitWriter`]: the accumulator and a small word
/// buffer are plain locals, so that hot loops keep them in registers and
/// on the stack instead of going through the `Vec` on every word.
pub(super) struct Sink<'a> {
    w: &'a mut BitWriter,
    acc: u64,
    /// Bits pending in `acc`, `< 64`.
    n: u32,
    i: usize,
    buf: [u64; SINK_WORDS],
}

impl<'a> Sink<'a> {
    #[inline(always)]
    pub(super) fn new(w: &'a mut BitWriter) -> Self {
        Self {
            acc: w.acc,
            n: w.n,
            w,
            i: 0,
            buf: [0; SINK_WORDS],
        }
    }

    #[inline(always)]
    pub(super) fn emit(&mut self, word: u64) {
        self.buf[self.i % SINK_WORDS] = word;
        self.i += 1;
        if self.i == SINK_WORDS {
            self.w.words.extend_from_slice(&self.buf);
            self.i = 0;
        }
    }

    /// Append the low `w <= 64` bits of `v` (higher bits of `v` must be 0).
    #[inline(always)]
    pub(super) fn put(&mut self, v: u64, w: u32) {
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
    pub(super) fn put_unary(&mut self, q: u64) {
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
    pub(super) fn put_unary_slow(&mut self, mut q: u64) {
        while q >= 63 {
            self.put(0, 63);
            q -= 63;
        }
        self.put(1 << q, q as u32 + 1);
    }

    /// Hand everything back to the writer.
    #[inline(always)]
    pub(super) fn finish(self) {
        self.w.words.extend_from_slice(&self.buf[..self.i]);
        self.w.acc = self.acc;
        self.w.n = self.n;
    }
}

impl BitWriter {
    pub(super) fn clear(&mut self) {
        self.words.clear();
        self.acc = 0;
        self.n = 0;
    }

    /// Append the low `w <= 64` bits of `v`.
    #[cfg(test)]
    pub(super) fn put(&mut self, v: u64, w: u32) {
        let mut s = Sink::new(self);
        s.put(v, w);
        s.finish();
    }

    /// `q` zeros then a one.
    #[cfg(test)]
    pub(super) fn put_unary(&mut self, q: u64) {
        let mut s = Sink::new(self);
        s.put_unary(q);
        s.finish();
    }

    /// Append another bit string.
    #[inline(always)]
    pub(super) fn append(&mut self, other: &BitWriter) {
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

/// Low `len` bits set (`len <= 64`).
#[inline(always)]
pub(super) fn low_mask(len: usize) -> u64 {
    if len >= 64 { !0 } else { (1u64 << len) - 1 }
}

/// Gathers bit 0 of each byte of a word into the top byte (byte `j` to
/// bit `56 + j`; the partial products land on distinct bits, no carries).
pub(super) const GATHER: u64 = 0x0102_0408_1020_4080;

/// Bit `j` set iff `flags[j] == 1` (each flag 0 or 1).
#[inline(always)]
pub(super) fn gather_flags(flags: &[u8; 64]) -> u64 {
    let mut m = 0u64;
    for (i, w) in flags.chunks_exact(8).enumerate() {
        let w = u64::from_le_bytes(w.try_into().expect("8 bytes"));
        m |= (w.wrapping_mul(GATHER) >> 56) << (8 * i);
    }
    m
}

/// Bit `j` set iff `f(x[j])`, for a block of at most 64 elements.
#[inline(always)]
pub(super) fn block_mask<T: Copy>(x: &[T], f: impl Fn(T) -> bool) -> u64 {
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

/// `EXTRACT4[mask * 16 + src]`: the bits of the nibble `src` at the set
/// bits of the nibble `mask`, packed (a 4-bit `pext`).
pub(super) static EXTRACT4: [u8; 256] = {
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
pub(super) fn compress(v: u64, sel: u64) -> (u64, u32) {
    let (mut s, mut ns) = (0u64, 0u32);
    for i in 0..16 {
        let m = (sel >> (4 * i)) & 0xF;
        let x = (v >> (4 * i)) & 0xF;
        s |= u64::from(EXTRACT4[(m * 16 + x) as usize]) << ns;
        ns += m.count_ones();
    }
    (s, ns)
}

/// The 64 bits starting at bit `pos` (at least 57 of them meaningful);
/// bits past the end of `data` read as zero.
#[inline(always)]
pub(super) fn peek(data: &[u8], pos: u64) -> u64 {
    let b = (pos >> 3) as usize;
    let w = match data.get(b..b + 8) {
        Some(s) => u64::from_le_bytes(s.try_into().expect("8 bytes")),
        None => peek_tail(data, b),
    };
    w >> (pos & 7)
}

#[cold]
pub(super) fn peek_tail(data: &[u8], b: usize) -> u64 {
    let mut buf = [0u8; 8];
    if b < data.len() {
        let s = &data[b..];
        buf[..s.len()].copy_from_slice(s);
    }
    u64::from_le_bytes(buf)
}

/// Iterator over the ones of a unary section: yields each quotient (the
/// zeros before a one).
pub(super) struct Unary<'a> {
    data: &'a [u8],
    base: u64,
    word: u64,
    /// Bit after the last one returned (section start initially).
    pub(super) prev: u64,
}

impl<'a> Unary<'a> {
    #[inline(always)]
    pub(super) fn new(data: &'a [u8], start: u64) -> Self {
        Self {
            data,
            base: start,
            word: peek(data, start) & CHUNK_MASK,
            prev: start,
        }
    }

    #[inline(always)]
    pub(super) fn next(&mut self) -> Result<u64, usize> {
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
pub(super) struct Fixed<'a> {
    data: &'a [u8],
    /// Position of the next field.
    pos: u64,
    buf: u64,
    /// Valid bits left in `buf`.
    avail: u32,
}

impl<'a> Fixed<'a> {
    #[inline(always)]
    pub(super) fn new(data: &'a [u8], pos: u64) -> Self {
        Self {
            data,
            pos,
            buf: 0,
            avail: 0,
        }
    }

    /// The next `w`-bit field (`mask = 2^w - 1`).
    #[inline(always)]
    pub(super) fn get(&mut self, w: u32, mask: u64) -> u64 {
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
pub(super) static SELECT_IN_BYTE: [u8; 2048] = {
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
pub(super) fn select(x: u64, g: u64) -> u32 {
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

/// `DEPOSIT4[mask * 16 + src]`: the low bits of `src` placed at the set
/// bits of the nibble `mask` (a 4-bit `pdep`).
pub(super) static DEPOSIT4: [u8; 256] = {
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
pub(super) fn deposit(mut src: u64, mask: u64) -> u64 {
    let mut r = 0u64;
    for i in 0..16 {
        let m = (mask >> (4 * i)) & 0xF;
        r |= u64::from(DEPOSIT4[(m * 16 + (src & 0xF)) as usize]) << (4 * i);
        src >>= m.count_ones();
    }
    r
}
