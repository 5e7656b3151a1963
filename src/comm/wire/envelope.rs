//! The message envelope: magic, version, sender, round and the tensor
//! records' shapes and quantized heads; the limits the decoder enforces,
//! the error type, and the byte reader every kind's parser uses.

use crate::comm::quant::{MAX_LEVELS, QuantError, QuantizedTensor};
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

pub(super) const KIND_F32: u8 = 0;
pub(super) const KIND_FIXED: u8 = 1;
pub(super) const KIND_RANGE: u8 = 2;
pub(super) const KIND_RUNS: u8 = 3;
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

pub(super) fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Append `v` as little-endian f32s (through a small stack block, so the
/// output is written once, without zeroing it first).
pub(super) fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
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

/// Element count of a shape: 0 if any dimension is 0, else the product
/// saturated at `u64::MAX` (decoder and encoder agree on this rule).
pub(super) fn shape_numel(dims: &[u32]) -> u64 {
    if dims.contains(&0) {
        return 0;
    }
    dims.iter()
        .fold(1u64, |acc, &d| acc.saturating_mul(u64::from(d)))
}

pub(super) fn write_quant_head(kind: u8, q: &QuantizedTensor, out: &mut Vec<u8>) {
    out.push(kind);
    put_varint(out, u64::from(q.n));
    out.extend_from_slice(&q.r.to_le_bytes());
}

pub(super) fn varint_len(v: u64) -> u64 {
    u64::from((64 - (v | 1).leading_zeros()).div_ceil(7))
}

/// A cursor over the message bytes; every read is bounds-checked.
pub(super) struct Reader<'a> {
    buf: &'a [u8],
    pub(super) pos: usize,
}

impl<'a> Reader<'a> {
    pub(super) fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    pub(super) fn take(&mut self, n: u64) -> Result<&'a [u8], WireError> {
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

    pub(super) fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }

    pub(super) fn array4(&mut self) -> Result<[u8; 4], WireError> {
        let s = self.take(4)?;
        Ok([s[0], s[1], s[2], s[3]])
    }

    pub(super) fn varint(&mut self) -> Result<u64, WireError> {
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

    pub(super) fn varint_max(&mut self, what: &'static str, limit: u64) -> Result<u64, WireError> {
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

/// The message header, read, and the tensors' running element count.
pub(super) struct Parser<'a> {
    pub(super) rd: Reader<'a>,
    pub(super) limits: DecodeLimits,
    pub(super) total: u64,
}

impl<'a> Parser<'a> {
    pub(super) fn header(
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

    pub(super) fn quant_head(&mut self, tensor: usize) -> Result<(u32, f32), WireError> {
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

    pub(super) fn finish(&self) -> Result<(), WireError> {
        match self.rd.remaining() {
            0 => Ok(()),
            count => Err(WireError::TrailingBytes { count }),
        }
    }
}

/// The little-endian f32 values of `bytes` (a trailing partial value is
/// ignored).
pub fn f32_values(bytes: &[u8]) -> impl ExactSizeIterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}
