//! Versioned binary wire format for the parameter messages of MACACC /
//! QMACACC (docs/model.md section 6, "Communication accounting": every message is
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
//!         data = the bit sections of [`runs`] (signs, per layer the
//!         gaps' fields then their unary quotients, the remainder),
//!         LSB-first, zero-padded to a byte
//! ```
//!
//! The level-to-value mapping is [`QuantizedTensor`]'s (`r * level / n`).
//! [`Coding::RunLength`] (kind 3, the default) falls back to kind 1 for a
//! tensor whenever that is not larger, so it never costs more than fixed
//! width, and to kind 2 (which itself falls back to kind 1) for a tensor
//! too sparse for kind 3's density bound (below). Kind 2 is no longer a
//! setting of its own: measured on trained messages it saved 6-8% over
//! kind 3 at 7-26 times the encode+decode time (docs/comm.md); the
//! encoder writes it only as that fallback, and the decoder reads it.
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
//!
//! Layout: [`envelope`] (header, framing, limits, errors), [`message`]
//! (the in-memory message), one module per payload kind ([`fixed`],
//! [`range`], [`runs`]), and the entry points in [`encode`] and
//! [`decode`].

mod decode;
mod encode;
mod envelope;
mod fixed;
mod message;
mod range;
mod runs;

pub use decode::{
    Frame, FramePayload, FrameTensor, decode, decode_frame_into, decode_into, decode_with_limits,
    frame_from_quantized, peek,
};
pub use encode::{Coding, encode, encode_into, encode_parts_into};
pub use envelope::{
    DecodeLimits, Header, MAGIC, MAX_DIMS, MAX_ELEMENTS, MAX_TENSORS, VERSION, WireError,
    f32_values,
};
pub use fixed::fixed_width_bits;
pub use message::{Message, Payload, PayloadRef, TensorMsg};

// What the codec tests reach besides the public API.
#[cfg(test)]
use {
    crate::comm::quant::{MAX_LEVELS, QuantizedTensor},
    decode::Body,
    envelope::{KIND_F32, KIND_FIXED, KIND_RANGE, KIND_RUNS, Parser, put_varint},
    runs::{Layer, MAX_RUN_LAYERS, Plan},
};

#[cfg(test)]
mod measure;
#[cfg(test)]
mod tests;
