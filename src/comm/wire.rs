//! Versioned binary wire format for the parameter messages of MACACC /
//! QMACACC (SPEC section 6, "Communication accounting": every message is
//! encoded to bytes exactly as it would go on the wire).
//!
//! # Format, version 1
//!
//! All integers are unsigned LEB128 varints unless noted (canonical: no
//! redundant trailing zero groups); `f32`/`u32` are little-endian.
//!
//! ```text
//! message := "MQ" version:u8(=1) sender:varint(<=u32::MAX) round:varint
//!            n_tensors:varint tensor*
//! tensor  := ndims:varint dim:varint(<=u32::MAX)*ndims kind:u8 payload
//! kind 0  (full precision, n = 0): numel * f32
//! kind 1  (quantized, fixed width): n:varint r:f32 packed
//!         packed = numel levels as (level + n) in w = ceil(log2(2n+1))
//!         bits each, LSB-first, zero-padded to a byte
//! kind 2  (quantized, entropy coded): n:varint r:f32 len:u32 coded[len]
//!         coded = adaptive binary range coding of, per level:
//!         zero? (context: previous magnitude, capped at 2), then sign,
//!         then magnitude-1 (bit tree of ceil(log2 n) bits for n <= 256;
//!         else magnitude class floor(log2 mag) by a 5-bit tree and the
//!         mantissa as raw bits)
//! kind 3  (quantized, run-length Rice coded): n:varint r:f32 L:u8
//!         (code:u8 events:varint)*L [rem_k:u8, iff L < n]
//!         len:varint data[len]
//!         L = number of binary layers, 1..=min(n, 4); per layer j,
//!         code = k << 1 | zeros (Rice parameter k <= 31; zeros: the
//!         events are the false flags) and its number of events; rem_k =
//!         Rice parameter of the remainder; numel <= u32::MAX
//!         data = the bit sections of [`super::runs`] (signs, per layer the
//!         gaps' fields then their unary quotients, the remainder),
//!         LSB-first, zero-padded to a byte
//! ```
//!
//! The level-to-value mapping is [`QuantizedTensor`]'s (`r * level / n`).
//! [`Coding::RunLength`] (kind 3, the default) and [`Coding::Entropy`]
//! (kind 2) fall back to kind 1 for a tensor whenever that is not larger,
//! so they never cost more than fixed width.
//!
//! Kind 3 came without a version bump: messages of kinds 0-2 keep their
//! exact layout, and a decoder that predates kind 3 rejects it as
//! [`WireError::UnknownKind`].
//!
//! Decoding validates every declared length against the remaining input and
//! against [`DecodeLimits`] before allocating: allocation is bounded by the
//! limits and by a constant times the input length (an entropy-coded
//! payload can declare at most `MAX_DECISIONS_PER_BYTE` levels per coded
//! byte, a bound every stream our encoder writes satisfies; a run-length
//! tensor at most `MAX_RUN_LEVELS_PER_BYTE` = 4096 levels per byte of its
//! record, shape through data, and at least one bit per declared sign,
//! field bit and unary terminator; the encoder writes kind 2 or 1 for a
//! tensor too sparse for that bound).

use super::quant::{MAX_LEVELS, QuantError, QuantizedTensor};
use super::rc::{BitModel, MAX_DECISIONS_PER_BYTE, RangeDecoder, RangeEncoder};
use super::runs::{
    Layer, MAX_RICE_K, MAX_RUN_LAYERS, MAX_RUN_LEVELS_PER_BYTE, Plan, RunDecoder, RunEncoder, Sizes,
};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Magic bytes opening every message.
pub const MAGIC: [u8; 2] = *b"MQ";
/// Current format version.
pub const VERSION: u8 = 1;
/// Most dimensions a tensor shape may have.
pub const MAX_DIMS: usize = 8;
/// Most tensors a message may hold.
pub const MAX_TENSORS: usize = 4096;
/// Most parameters (over all tensors) a message may hold by default.
pub const MAX_ELEMENTS: usize = 1 << 24;

const KIND_F32: u8 = 0;
const KIND_FIXED: u8 = 1;
const KIND_RANGE: u8 = 2;
const KIND_RUNS: u8 = 3;
/// Magnitudes up to this many levels are coded with a full bit tree.
const TREE_MAX_BITS: u32 = 8;
/// Bits of the magnitude-class tree (classes 0..=16 occur).
const CLASS_BITS: u32 = 5;

/// How quantized payloads are packed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Coding {
    /// Layered zero-run-length Golomb-Rice coding (kind 3, the default):
    /// within a few percent of the level entropy at a small fraction of the
    /// range coder's time. Fixed width when that is not larger.
    #[default]
    RunLength,
    /// Adaptive range coding of the levels (kind 2): the smallest, but
    /// slow. Fixed width when that is not larger.
    Entropy,
    /// Plain `ceil(log2(2n+1))` bits per level (for comparison).
    FixedWidth,
}

/// Sanity limits the decoder enforces before allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecodeLimits {
    /// Most tensors per message.
    pub max_tensors: usize,
    /// Most dimensions per tensor (at most [`MAX_DIMS`]).
    pub max_dims: usize,
    /// Most parameters per message, over all tensors.
    pub max_elements: usize,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_tensors: MAX_TENSORS,
            max_dims: MAX_DIMS,
            max_elements: MAX_ELEMENTS,
        }
    }
}

/// Wire codec errors. Decoding never panics; every malformed input maps to
/// one of these.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WireError {
    /// The input ended early.
    #[error("message truncated at offset {offset}: {needed} more bytes needed")]
    Truncated { offset: usize, needed: u64 },
    /// The input does not start with [`MAGIC`].
    #[error("bad magic bytes")]
    BadMagic,
    /// Unknown format version.
    #[error("unsupported wire version {0}")]
    UnsupportedVersion(u8),
    /// A varint is overlong, overflows u64 or is not canonical.
    #[error("malformed varint at offset {offset}")]
    BadVarint { offset: usize },
    /// A declared count exceeds a limit or its field's range.
    #[error("{what} = {value} exceeds the limit {limit}")]
    LimitExceeded {
        what: &'static str,
        value: u64,
        limit: u64,
    },
    /// Unknown payload kind byte.
    #[error("tensor {tensor}: unknown payload kind {kind}")]
    UnknownKind { tensor: usize, kind: u8 },
    /// `n` not in `1..=MAX_LEVELS`.
    #[error("tensor {tensor}: invalid number of levels n = {n}")]
    BadLevels { tensor: usize, n: u64 },
    /// `r` is negative, NaN or infinite (bit pattern shown).
    #[error("tensor {tensor}: invalid range r (bits {bits:#010x})")]
    BadRange { tensor: usize, bits: u32 },
    /// A decoded level lies outside `-n..=n`.
    #[error("tensor {tensor}: level at index {index} out of range")]
    LevelOutOfRange { tensor: usize, index: usize },
    /// The entropy-coded stream is inconsistent or not consumed exactly.
    #[error("tensor {tensor}: corrupt entropy-coded payload")]
    CorruptPayload { tensor: usize },
    /// Nonzero padding bits after a fixed-width payload.
    #[error("tensor {tensor}: nonzero padding bits")]
    NonZeroPadding { tensor: usize },
    /// Bytes left after the last tensor.
    #[error("{count} trailing bytes after the message")]
    TrailingBytes { count: usize },
    /// (encode) The shape's element count differs from the payload length.
    #[error("tensor {tensor}: shape has {numel} elements but payload has {len}")]
    ShapeMismatch {
        tensor: usize,
        numel: u64,
        len: usize,
    },
    /// (encode) The quantized payload is invalid.
    #[error("tensor {tensor}")]
    InvalidTensor {
        tensor: usize,
        #[source]
        source: QuantError,
    },
}

/// Payload of one tensor: full precision (MACACC, n = 0) or quantized
/// (QMACACC(n), n >= 1).
#[derive(Debug, Clone)]
pub enum Payload {
    /// Raw f32 values (compared bitwise by `PartialEq`, so NaN round-trips).
    Full(Vec<f32>),
    /// `(n, r, levels)` from [`super::quant::Quantizer`].
    Quantized(QuantizedTensor),
}

impl PartialEq for Payload {
    fn eq(&self, other: &Self) -> bool {
        match (self, other) {
            (Payload::Full(a), Payload::Full(b)) => {
                a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
            }
            (Payload::Quantized(a), Payload::Quantized(b)) => {
                a.n == b.n && a.r.to_bits() == b.r.to_bits() && a.levels == b.levels
            }
            _ => false,
        }
    }
}

impl Payload {
    /// Number of parameters.
    pub fn len(&self) -> usize {
        match self {
            Payload::Full(v) => v.len(),
            Payload::Quantized(q) => q.levels.len(),
        }
    }

    /// True iff there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One named-by-position tensor of a message.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorMsg {
    /// Dimensions (row-major); the product must equal the payload length.
    pub shape: Vec<u32>,
    /// The values.
    pub payload: Payload,
}

impl TensorMsg {
    /// Full-precision tensor.
    pub fn full(shape: Vec<u32>, values: Vec<f32>) -> Self {
        Self {
            shape,
            payload: Payload::Full(values),
        }
    }

    /// Quantized tensor.
    pub fn quantized(shape: Vec<u32>, q: QuantizedTensor) -> Self {
        Self {
            shape,
            payload: Payload::Quantized(q),
        }
    }
}

/// A parameter message from agent `sender` in consensus round `round`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Message {
    /// Sending agent.
    pub sender: u32,
    /// Consensus round (batch update index) `k`.
    pub round: u64,
    /// Tensors in a fixed, agreed order (e.g. weight_ih, weight_hh,
    /// bias_ih, bias_hh of `lstm_layer_c`).
    pub tensors: Vec<TensorMsg>,
}

impl Message {
    /// Total number of parameters carried.
    pub fn parameters(&self) -> u64 {
        self.tensors.iter().map(|t| t.payload.len() as u64).sum()
    }
}

/// What [`peek`] reads without decoding payloads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Format version.
    pub version: u8,
    /// Sending agent.
    pub sender: u32,
    /// Consensus round.
    pub round: u64,
    /// Number of tensors.
    pub tensors: usize,
    /// Total number of parameters.
    pub parameters: u64,
}

// ---------------------------------------------------------------- encoding

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Append `v` as little-endian f32s (through a small stack block, so the
/// output is written once, without zeroing it first).
fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
    const BLOCK: usize = 64;
    out.reserve(4 * v.len());
    let mut blocks = v.chunks_exact(BLOCK);
    let mut buf = [0u8; 4 * BLOCK];
    for b in &mut blocks {
        for (c, x) in buf.chunks_exact_mut(4).zip(b) {
            c.copy_from_slice(&x.to_le_bytes());
        }
        out.extend_from_slice(&buf);
    }
    for x in blocks.remainder() {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// `ceil(log2(2n+1))`: bits per level in fixed-width packing.
pub fn fixed_width_bits(n: u32) -> u32 {
    32 - (2 * n).leading_zeros()
}

/// Element count of a shape: 0 if any dimension is 0, else the product
/// saturated at `u64::MAX` (decoder and encoder agree on this rule).
fn shape_numel(dims: &[u32]) -> u64 {
    if dims.contains(&0) {
        return 0;
    }
    dims.iter()
        .fold(1u64, |acc, &d| acc.saturating_mul(u64::from(d)))
}

fn fixed_len(numel: usize, w: u32) -> u64 {
    (numel as u64).saturating_mul(u64::from(w)).div_ceil(8)
}

/// Encode `msg` into `out` (cleared first; its capacity is reused).
/// Returns the number of bytes written.
pub fn encode_into(msg: &Message, coding: Coding, out: &mut Vec<u8>) -> Result<usize, WireError> {
    encode_parts_into(
        msg.sender,
        msg.round,
        msg.tensors.len(),
        |ti| {
            let t = &msg.tensors[ti];
            (t.shape.as_slice(), t.payload.as_ref())
        },
        coding,
        out,
    )
}

/// Allocating wrapper of [`encode_into`].
pub fn encode(msg: &Message, coding: Coding) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::new();
    encode_into(msg, coding, &mut out)?;
    Ok(out)
}

/// A tensor's payload, borrowed (see [`encode_parts_into`]).
#[derive(Debug, Clone, Copy)]
pub enum PayloadRef<'a> {
    /// Raw f32 values.
    Full(&'a [f32]),
    /// Quantized levels.
    Quantized(&'a QuantizedTensor),
}

impl PayloadRef<'_> {
    /// Number of parameters.
    pub fn len(&self) -> usize {
        match self {
            PayloadRef::Full(v) => v.len(),
            PayloadRef::Quantized(q) => q.levels.len(),
        }
    }

    /// True iff there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Payload {
    /// The payload, borrowed.
    pub fn as_ref(&self) -> PayloadRef<'_> {
        match self {
            Payload::Full(v) => PayloadRef::Full(v),
            Payload::Quantized(q) => PayloadRef::Quantized(q),
        }
    }
}

/// [`encode_into`] of the message from `sender` in round `round` whose
/// `count` tensors are `tensor(0..count)` (shape and payload, borrowed):
/// the same bytes as encoding the owned [`Message`], without building it.
pub fn encode_parts_into<'a>(
    sender: u32,
    round: u64,
    count: usize,
    tensor: impl FnMut(usize) -> (&'a [u32], PayloadRef<'a>),
    coding: Coding,
    out: &mut Vec<u8>,
) -> Result<usize, WireError> {
    out.clear();
    let res = encode_body(sender, round, count, tensor, coding, out);
    if res.is_err() {
        out.clear();
    }
    res.map(|()| out.len())
}

fn encode_body<'a>(
    sender: u32,
    round: u64,
    count: usize,
    mut tensor: impl FnMut(usize) -> (&'a [u32], PayloadRef<'a>),
    coding: Coding,
    out: &mut Vec<u8>,
) -> Result<(), WireError> {
    if count > MAX_TENSORS {
        return Err(WireError::LimitExceeded {
            what: "tensor count",
            value: count as u64,
            limit: MAX_TENSORS as u64,
        });
    }
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    let mut runs = RunEncoder::default();
    put_varint(out, u64::from(sender));
    put_varint(out, round);
    put_varint(out, count as u64);
    let mut total: u64 = 0;
    for ti in 0..count {
        let (shape, payload) = tensor(ti);
        if shape.len() > MAX_DIMS {
            return Err(WireError::LimitExceeded {
                what: "tensor dimensions",
                value: shape.len() as u64,
                limit: MAX_DIMS as u64,
            });
        }
        let numel = shape_numel(shape);
        let len = payload.len();
        if numel != len as u64 {
            return Err(WireError::ShapeMismatch {
                tensor: ti,
                numel,
                len,
            });
        }
        total += numel;
        if total > MAX_ELEMENTS as u64 {
            return Err(WireError::LimitExceeded {
                what: "message elements",
                value: total,
                limit: MAX_ELEMENTS as u64,
            });
        }
        let record_start = out.len();
        put_varint(out, shape.len() as u64);
        for &d in shape {
            put_varint(out, u64::from(d));
        }
        match payload {
            PayloadRef::Full(v) => {
                out.push(KIND_F32);
                put_f32s(out, v);
            }
            PayloadRef::Quantized(q) => {
                let invalid = |source| WireError::InvalidTensor { tensor: ti, source };
                match coding {
                    Coding::FixedWidth => {
                        q.validate().map_err(invalid)?;
                        write_fixed(q, out);
                    }
                    Coding::Entropy => {
                        q.validate().map_err(invalid)?;
                        write_entropy_or_fixed(q, out);
                    }
                    Coding::RunLength => {
                        // The run-length encoder checks the levels itself,
                        // in its first pass; `validate` then names the
                        // offending level (the two checks agree, but the
                        // range coder would be correct either way).
                        q.validate_params().map_err(invalid)?;
                        if !write_runs_or_fallback(q, record_start, &mut runs, out) {
                            q.validate().map_err(invalid)?;
                            write_entropy_or_fixed(q, out);
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

fn write_quant_head(kind: u8, q: &QuantizedTensor, out: &mut Vec<u8>) {
    out.push(kind);
    put_varint(out, u64::from(q.n));
    out.extend_from_slice(&q.r.to_le_bytes());
}

fn write_fixed(q: &QuantizedTensor, out: &mut Vec<u8>) {
    write_quant_head(KIND_FIXED, q, out);
    let w = fixed_width_bits(q.n);
    let n = q.n as i32;
    out.reserve(fixed_len(q.levels.len(), w) as usize);
    let mut acc: u64 = 0;
    let mut nacc: u32 = 0;
    for &l in &q.levels {
        acc |= u64::from((l + n) as u32) << nacc;
        nacc += w;
        while nacc >= 8 {
            out.push(acc as u8);
            acc >>= 8;
            nacc -= 8;
        }
    }
    if nacc > 0 {
        out.push(acc as u8);
    }
}

fn write_entropy_or_fixed(q: &QuantizedTensor, out: &mut Vec<u8>) {
    let start = out.len();
    write_quant_head(KIND_RANGE, q, out);
    let len_pos = out.len();
    out.extend_from_slice(&[0; 4]);
    let data_start = out.len();
    encode_levels(&q.levels, q.n, out);
    let coded = out.len() - data_start;
    let fixed = fixed_len(q.levels.len(), fixed_width_bits(q.n));
    let fits_density = q.levels.len() <= MAX_DECISIONS_PER_BYTE.saturating_mul(coded);
    if coded as u64 + 4 >= fixed || coded > u32::MAX as usize || !fits_density {
        out.truncate(start);
        write_fixed(q, out);
    } else {
        out[len_pos..data_start].copy_from_slice(&(coded as u32).to_le_bytes());
    }
}

fn varint_len(v: u64) -> u64 {
    u64::from((64 - (v | 1).leading_zeros()).div_ceil(7))
}

/// Bytes of a fixed-width payload record (kind byte through data).
fn fixed_record_len(q: &QuantizedTensor) -> u64 {
    1 + varint_len(u64::from(q.n)) + 4 + fixed_len(q.levels.len(), fixed_width_bits(q.n))
}

/// Kind 3, or kind 1 when that is not larger; a tensor too sparse for the
/// run-length density bound goes to [`write_entropy_or_fixed`]. `q` must
/// pass [`QuantizedTensor::validate_params`]; returns false (writing
/// nothing) if a level lies outside `-n..=n`.
fn write_runs_or_fallback(
    q: &QuantizedTensor,
    record_start: usize,
    enc: &mut RunEncoder,
    out: &mut Vec<u8>,
) -> bool {
    let start = out.len();
    let Some(plan) = enc.encode(&q.levels, q.n) else {
        return false;
    };
    write_quant_head(KIND_RUNS, q, out);
    out.push(plan.layers as u8);
    for l in &plan.layer[..plan.layers] {
        out.push(((l.k << 1) | u32::from(l.zeros)) as u8);
        put_varint(out, l.events);
    }
    if plan.has_remainder(q.n) {
        out.push(plan.rem_k as u8);
    }
    let len = enc.out.bits().div_ceil(8);
    put_varint(out, len);
    let record = (out.len() - record_start) as u64 + len;
    if q.levels.len() as u64 > MAX_RUN_LEVELS_PER_BYTE * record {
        out.truncate(start);
        write_entropy_or_fixed(q, out);
    } else if (out.len() - start) as u64 + len >= fixed_record_len(q) {
        out.truncate(start);
        write_fixed(q, out);
    } else {
        enc.out.write_bytes(out);
    }
    true
}

/// How magnitudes (given nonzero) are binarised for the range coder.
#[derive(Clone, Copy)]
enum MagCoding {
    /// n = 1: the magnitude is always 1.
    None,
    /// Bit tree over `mag - 1` with this many bits.
    Tree(u32),
    /// Class `floor(log2 mag)` by a 5-bit tree, then raw mantissa bits.
    Class,
}

fn mag_coding(n: u32) -> MagCoding {
    let bits = 32 - (n - 1).leading_zeros();
    match bits {
        0 => MagCoding::None,
        b if b <= TREE_MAX_BITS => MagCoding::Tree(b),
        _ => MagCoding::Class,
    }
}

/// The adaptive models of one tensor's level stream.
struct LevelModels {
    zero: [BitModel; 3],
    sign: BitModel,
    tree: [BitModel; 1 << TREE_MAX_BITS],
}

impl LevelModels {
    fn new() -> Self {
        Self {
            zero: [BitModel::default(); 3],
            sign: BitModel::default(),
            tree: [BitModel::default(); 1 << TREE_MAX_BITS],
        }
    }
}

fn encode_tree(enc: &mut RangeEncoder<'_>, models: &mut [BitModel], v: u32, bits: u32) {
    let mut node = 1usize;
    for i in (0..bits).rev() {
        let bit = (v >> i) & 1 == 1;
        enc.encode(&mut models[node], bit);
        node = 2 * node + usize::from(bit);
    }
}

fn decode_tree(dec: &mut RangeDecoder<'_>, models: &mut [BitModel], bits: u32) -> u32 {
    let mut node = 1usize;
    for _ in 0..bits {
        let bit = dec.decode(&mut models[node]);
        node = 2 * node + usize::from(bit);
    }
    (node - (1usize << bits)) as u32
}

fn encode_levels(levels: &[i32], n: u32, out: &mut Vec<u8>) {
    let mc = mag_coding(n);
    let mut m = LevelModels::new();
    let mut enc = RangeEncoder::new(out);
    let mut prev = 0usize;
    for &l in levels {
        let mag = l.unsigned_abs();
        enc.encode(&mut m.zero[prev], mag != 0);
        if mag != 0 {
            enc.encode(&mut m.sign, l < 0);
            match mc {
                MagCoding::None => {}
                MagCoding::Tree(bits) => encode_tree(&mut enc, &mut m.tree, mag - 1, bits),
                MagCoding::Class => {
                    let c = 31 - mag.leading_zeros();
                    encode_tree(&mut enc, &mut m.tree, c, CLASS_BITS);
                    enc.encode_direct(mag & ((1 << c) - 1), c);
                }
            }
        }
        prev = (mag as usize).min(2);
    }
    enc.finish();
}

/// Decode `levels.len()` levels; `Err(index)` for an out-of-range level,
/// `Err(usize::MAX)` for a stream that is not consumed exactly.
fn decode_levels(data: &[u8], n: u32, levels: &mut [i32]) -> Result<(), usize> {
    let mc = mag_coding(n);
    let mut m = LevelModels::new();
    let mut dec = RangeDecoder::new(data);
    let mut prev = 0usize;
    for (i, l) in levels.iter_mut().enumerate() {
        let mag = if dec.decode(&mut m.zero[prev]) {
            let neg = dec.decode(&mut m.sign);
            let mag = match mc {
                MagCoding::None => 1,
                MagCoding::Tree(bits) => decode_tree(&mut dec, &mut m.tree, bits) + 1,
                MagCoding::Class => {
                    let c = decode_tree(&mut dec, &mut m.tree, CLASS_BITS);
                    if c > 16 {
                        return Err(i);
                    }
                    (1 << c) | dec.decode_direct(c)
                }
            };
            if mag > n {
                return Err(i);
            }
            *l = if neg { -(mag as i32) } else { mag as i32 };
            mag
        } else {
            *l = 0;
            0
        };
        prev = (mag as usize).min(2);
        if dec.failed() {
            // Overran the payload or reached an impossible state: give up
            // early instead of decoding garbage up to the declared count.
            return Err(usize::MAX);
        }
    }
    if dec.finish() {
        Ok(())
    } else {
        Err(usize::MAX)
    }
}

// ---------------------------------------------------------------- decoding

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], WireError> {
        let rem = self.remaining();
        if n > rem as u64 {
            return Err(WireError::Truncated {
                offset: self.buf.len(),
                needed: n - rem as u64,
            });
        }
        let s = &self.buf[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }

    fn array4(&mut self) -> Result<[u8; 4], WireError> {
        let s = self.take(4)?;
        Ok([s[0], s[1], s[2], s[3]])
    }

    fn varint(&mut self) -> Result<u64, WireError> {
        let offset = self.pos;
        let mut v: u64 = 0;
        for i in 0..10 {
            let b = self.u8()?;
            let shift = 7 * i;
            if i == 9 && b > 1 {
                return Err(WireError::BadVarint { offset });
            }
            v |= u64::from(b & 0x7F) << shift;
            if b & 0x80 == 0 {
                if b == 0 && i > 0 {
                    return Err(WireError::BadVarint { offset });
                }
                return Ok(v);
            }
        }
        Err(WireError::BadVarint { offset })
    }

    fn varint_max(&mut self, what: &'static str, limit: u64) -> Result<u64, WireError> {
        let v = self.varint()?;
        if v > limit {
            return Err(WireError::LimitExceeded {
                what,
                value: v,
                limit,
            });
        }
        Ok(v)
    }
}

/// A validated tensor header and the byte range of its payload.
struct TensorHead<'a> {
    dims: [u32; MAX_DIMS],
    ndims: usize,
    numel: usize,
    body: Body<'a>,
}

enum Body<'a> {
    /// The payload bytes and their offset in the message.
    F32(&'a [u8], usize),
    Fixed {
        n: u32,
        r: f32,
        data: &'a [u8],
    },
    Range {
        n: u32,
        r: f32,
        data: &'a [u8],
    },
    Runs {
        n: u32,
        r: f32,
        plan: Plan,
        sizes: Sizes,
        data: &'a [u8],
    },
}

struct Parser<'a> {
    rd: Reader<'a>,
    limits: DecodeLimits,
    total: u64,
}

impl<'a> Parser<'a> {
    fn header(
        bytes: &'a [u8],
        limits: &DecodeLimits,
    ) -> Result<(Self, u8, u32, u64, usize), WireError> {
        let mut rd = Reader { buf: bytes, pos: 0 };
        let magic = rd.take(2).map_err(|_| {
            if bytes.is_empty() || bytes[0] == MAGIC[0] {
                WireError::Truncated {
                    offset: bytes.len(),
                    needed: (2 - bytes.len()) as u64,
                }
            } else {
                WireError::BadMagic
            }
        })?;
        if magic != MAGIC {
            return Err(WireError::BadMagic);
        }
        let version = rd.u8()?;
        if version != VERSION {
            return Err(WireError::UnsupportedVersion(version));
        }
        let sender = rd.varint_max("sender", u64::from(u32::MAX))? as u32;
        let round = rd.varint()?;
        let max_t = limits.max_tensors.min(MAX_TENSORS) as u64;
        let count = rd.varint_max("tensor count", max_t)?;
        // Every tensor takes at least 2 bytes (ndims, kind).
        if count > (rd.remaining() / 2) as u64 {
            return Err(WireError::Truncated {
                offset: bytes.len(),
                needed: 2 * count - rd.remaining() as u64,
            });
        }
        let limits = DecodeLimits {
            max_tensors: max_t as usize,
            max_dims: limits.max_dims.min(MAX_DIMS),
            max_elements: limits.max_elements,
        };
        Ok((
            Self {
                rd,
                limits,
                total: 0,
            },
            version,
            sender,
            round,
            count as usize,
        ))
    }

    fn quant_head(&mut self, tensor: usize) -> Result<(u32, f32), WireError> {
        let n = self.rd.varint()?;
        if n == 0 || n > u64::from(MAX_LEVELS) {
            return Err(WireError::BadLevels { tensor, n });
        }
        let bits = u32::from_le_bytes(self.rd.array4()?);
        let r = f32::from_bits(bits);
        if !(r >= 0.0 && r.is_finite()) {
            return Err(WireError::BadRange { tensor, bits });
        }
        Ok((n as u32, r))
    }

    /// The kind-3 header after `n` and `r`, and the payload; `start` is the
    /// offset of the tensor record.
    fn runs_head(
        &mut self,
        tensor: usize,
        n: u32,
        numel: usize,
        start: usize,
    ) -> Result<(Plan, Sizes, &'a [u8]), WireError> {
        let corrupt = WireError::CorruptPayload { tensor };
        let layers = usize::from(self.rd.u8()?);
        if layers == 0 || layers > MAX_RUN_LAYERS.min(n as usize) {
            return Err(corrupt);
        }
        let mut plan = Plan {
            layers,
            ..Plan::default()
        };
        for l in &mut plan.layer[..layers] {
            let code = self.rd.u8()?;
            let k = u32::from(code >> 1);
            if k > MAX_RICE_K {
                return Err(corrupt);
            }
            *l = Layer {
                k,
                zeros: code & 1 == 1,
                events: self.rd.varint()?,
            };
        }
        if plan.has_remainder(n) {
            plan.rem_k = u32::from(self.rd.u8()?);
            if plan.rem_k > MAX_RICE_K {
                return Err(corrupt);
            }
        }
        let len = self.rd.varint()?;
        let data = self.rd.take(len)?;
        let record = (self.rd.pos - start) as u64;
        if numel as u64 > MAX_RUN_LEVELS_PER_BYTE.saturating_mul(record)
            || numel as u64 > u64::from(u32::MAX)
        {
            return Err(corrupt);
        }
        let sizes = plan.sizes(numel as u64).ok_or(corrupt.clone())?;
        if plan.min_bits(&sizes, n) > 8 * len {
            return Err(corrupt);
        }
        Ok((plan, sizes, data))
    }

    fn tensor(&mut self, tensor: usize) -> Result<TensorHead<'a>, WireError> {
        let start = self.rd.pos;
        let ndims =
            self.rd
                .varint_max("tensor dimensions", self.limits.max_dims as u64)? as usize;
        let mut dims = [0u32; MAX_DIMS];
        for d in dims.iter_mut().take(ndims) {
            *d = self.rd.varint_max("dimension", u64::from(u32::MAX))? as u32;
        }
        let numel = shape_numel(&dims[..ndims]);
        let total = self.total.saturating_add(numel);
        if total > self.limits.max_elements as u64 {
            return Err(WireError::LimitExceeded {
                what: "message elements",
                value: total,
                limit: self.limits.max_elements as u64,
            });
        }
        self.total = total;
        let numel = numel as usize;
        let kind = self.rd.u8()?;
        let body = match kind {
            KIND_F32 => {
                let offset = self.rd.pos;
                Body::F32(self.rd.take((numel as u64).saturating_mul(4))?, offset)
            }
            KIND_FIXED => {
                let (n, r) = self.quant_head(tensor)?;
                let data = self.rd.take(fixed_len(numel, fixed_width_bits(n)))?;
                Body::Fixed { n, r, data }
            }
            KIND_RANGE => {
                let (n, r) = self.quant_head(tensor)?;
                let len = u32::from_le_bytes(self.rd.array4()?);
                let data = self.rd.take(u64::from(len))?;
                if numel as u64 > MAX_DECISIONS_PER_BYTE as u64 * u64::from(len) {
                    return Err(WireError::CorruptPayload { tensor });
                }
                Body::Range { n, r, data }
            }
            KIND_RUNS => {
                let (n, r) = self.quant_head(tensor)?;
                let (plan, sizes, data) = self.runs_head(tensor, n, numel, start)?;
                Body::Runs {
                    n,
                    r,
                    plan,
                    sizes,
                    data,
                }
            }
            kind => return Err(WireError::UnknownKind { tensor, kind }),
        };
        Ok(TensorHead {
            dims,
            ndims,
            numel,
            body,
        })
    }

    fn finish(&self) -> Result<(), WireError> {
        match self.rd.remaining() {
            0 => Ok(()),
            count => Err(WireError::TrailingBytes { count }),
        }
    }
}

/// Read the header and walk all tensor headers (validating structure and
/// lengths, not payload contents) without allocating.
pub fn peek(bytes: &[u8]) -> Result<Header, WireError> {
    let (mut p, version, sender, round, count) = Parser::header(bytes, &DecodeLimits::default())?;
    for ti in 0..count {
        p.tensor(ti)?;
    }
    p.finish()?;
    Ok(Header {
        version,
        sender,
        round,
        tensors: count,
        parameters: p.total,
    })
}

/// Decode a message (allocating).
pub fn decode(bytes: &[u8]) -> Result<Message, WireError> {
    let mut m = Message::default();
    decode_into(bytes, &mut m)?;
    Ok(m)
}

/// Decode into `msg`, reusing its buffers; on error `msg` holds unspecified
/// (but valid) contents.
pub fn decode_into(bytes: &[u8], msg: &mut Message) -> Result<(), WireError> {
    decode_with_limits(bytes, &DecodeLimits::default(), msg)
}

/// [`decode_into`] with explicit limits.
pub fn decode_with_limits(
    bytes: &[u8],
    limits: &DecodeLimits,
    msg: &mut Message,
) -> Result<(), WireError> {
    let (mut p, _, sender, round, count) = Parser::header(bytes, limits)?;
    msg.sender = sender;
    msg.round = round;
    msg.tensors.truncate(count);
    // `count` is bounded by the input length (2 bytes per tensor).
    msg.tensors.reserve(count - msg.tensors.len());
    let mut runs = RunDecoder::default();
    for ti in 0..count {
        let head = p.tensor(ti)?;
        if ti == msg.tensors.len() {
            msg.tensors.push(TensorMsg::full(Vec::new(), Vec::new()));
        }
        let t = &mut msg.tensors[ti];
        t.shape.clear();
        t.shape.extend_from_slice(&head.dims[..head.ndims]);
        fill_payload(ti, &head, &mut runs, &mut t.payload)?;
    }
    p.finish()
}

fn fill_payload(
    tensor: usize,
    head: &TensorHead<'_>,
    runs: &mut RunDecoder,
    payload: &mut Payload,
) -> Result<(), WireError> {
    match head.body {
        Body::F32(data, _) => {
            if !matches!(payload, Payload::Full(_)) {
                *payload = Payload::Full(Vec::new());
            }
            let Payload::Full(v) = payload else {
                unreachable!("payload was just set to Full")
            };
            v.clear();
            v.extend(
                data.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
            Ok(())
        }
        _ => {
            if !matches!(payload, Payload::Quantized(_)) {
                *payload = Payload::Quantized(QuantizedTensor::default());
            }
            let Payload::Quantized(q) = payload else {
                unreachable!("payload was just set to Quantized")
            };
            fill_quantized(tensor, head, runs, q)
        }
    }
}

/// Decode a quantized body into `q` (reusing its buffer).
fn fill_quantized(
    tensor: usize,
    head: &TensorHead<'_>,
    runs: &mut RunDecoder,
    q: &mut QuantizedTensor,
) -> Result<(), WireError> {
    let (n, r) = match head.body {
        Body::Fixed { n, r, .. } | Body::Range { n, r, .. } | Body::Runs { n, r, .. } => (n, r),
        Body::F32(..) => unreachable!("only called for quantized bodies"),
    };
    q.n = n;
    q.r = r;
    q.levels.clear();
    q.levels.resize(head.numel, 0);
    let res = match &head.body {
        Body::Fixed { data, .. } => return unpack_fixed(tensor, data, n, &mut q.levels),
        Body::Range { data, .. } => decode_levels(data, n, &mut q.levels),
        Body::Runs {
            plan, sizes, data, ..
        } => runs.decode(plan, sizes, n, data, &mut q.levels),
        Body::F32(..) => unreachable!("handled above"),
    };
    res.map_err(|index| {
        if index == usize::MAX {
            WireError::CorruptPayload { tensor }
        } else {
            WireError::LevelOutOfRange { tensor, index }
        }
    })
}

/// A decoded message whose full-precision payloads stay in the message
/// bytes (see [`decode_frame_into`]): decoding it copies no f32 values.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Sending agent.
    pub sender: u32,
    /// Consensus round.
    pub round: u64,
    /// Number of valid entries of `tensors` (the rest are kept for reuse).
    count: usize,
    tensors: Vec<FrameTensor>,
    runs: RunDecoder,
}

/// One tensor of a [`Frame`].
#[derive(Debug, Clone)]
pub struct FrameTensor {
    /// Dimensions (row-major).
    pub shape: Vec<u32>,
    /// The values.
    pub payload: FramePayload,
}

/// The payload of a [`FrameTensor`].
#[derive(Debug, Clone)]
pub enum FramePayload {
    /// Full precision: the byte range (in the decoded message) of the
    /// little-endian f32 values, a multiple of 4 bytes long.
    Full(std::ops::Range<usize>),
    /// Quantized levels, decoded and validated.
    Quantized(QuantizedTensor),
}

impl Frame {
    /// The tensors of the last successful [`decode_frame_into`].
    pub fn tensors(&self) -> &[FrameTensor] {
        &self.tensors[..self.count.min(self.tensors.len())]
    }
}

/// [`decode_into`] into a [`Frame`], reusing its buffers: the same checks
/// and errors, but full-precision payloads are left in `bytes` (read them
/// with [`f32_values`]). On error the frame holds no tensors.
pub fn decode_frame_into(bytes: &[u8], frame: &mut Frame) -> Result<(), WireError> {
    frame.count = 0;
    let (mut p, _, sender, round, count) = Parser::header(bytes, &DecodeLimits::default())?;
    frame.sender = sender;
    frame.round = round;
    // `count` is bounded by the input length (2 bytes per tensor).
    frame
        .tensors
        .reserve(count.saturating_sub(frame.tensors.len()));
    for ti in 0..count {
        let head = p.tensor(ti)?;
        if ti == frame.tensors.len() {
            frame.tensors.push(FrameTensor {
                shape: Vec::new(),
                payload: FramePayload::Full(0..0),
            });
        }
        let t = &mut frame.tensors[ti];
        t.shape.clear();
        t.shape.extend_from_slice(&head.dims[..head.ndims]);
        match head.body {
            Body::F32(data, offset) => t.payload = FramePayload::Full(offset..offset + data.len()),
            _ => {
                if !matches!(t.payload, FramePayload::Quantized(_)) {
                    t.payload = FramePayload::Quantized(QuantizedTensor::default());
                }
                let FramePayload::Quantized(q) = &mut t.payload else {
                    unreachable!("payload was just set to Quantized")
                };
                fill_quantized(ti, &head, &mut frame.runs, q)?;
            }
        }
    }
    p.finish()?;
    frame.count = count;
    Ok(())
}

/// The little-endian f32 values of `bytes` (a trailing partial value is
/// ignored).
pub fn f32_values(bytes: &[u8]) -> impl ExactSizeIterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

fn unpack_fixed(tensor: usize, data: &[u8], n: u32, levels: &mut [i32]) -> Result<(), WireError> {
    let w = fixed_width_bits(n);
    let mask = (1u64 << w) - 1;
    let mut acc: u64 = 0;
    let mut nacc: u32 = 0;
    let mut bytes = data.iter();
    for (index, l) in levels.iter_mut().enumerate() {
        while nacc < w {
            // The caller sized `data` to exactly ceil(len * w / 8) bytes.
            let b = bytes.next().copied().unwrap_or(0);
            acc |= u64::from(b) << nacc;
            nacc += 8;
        }
        let u = (acc & mask) as u32;
        acc >>= w;
        nacc -= w;
        if u > 2 * n {
            return Err(WireError::LevelOutOfRange { tensor, index });
        }
        *l = u as i32 - n as i32;
    }
    if acc != 0 || bytes.next().is_some() {
        return Err(WireError::NonZeroPadding { tensor });
    }
    Ok(())
}

#[cfg(test)]
mod tests;
