//! Decoding: the envelope, then each tensor record by its kind byte, into
//! a [`Message`] or a [`Frame`] (full-precision payloads left in place).

use super::envelope::{
    DecodeLimits, Header, KIND_F32, KIND_FIXED, KIND_RANGE, KIND_RUNS, MAX_DIMS, Parser, WireError,
    shape_numel,
};
use super::fixed::{fixed_len, fixed_width_bits, unpack_fixed};
use super::message::{Message, Payload, TensorMsg};
use super::range::{MAX_DECISIONS_PER_BYTE, decode_levels};
use super::runs::{self, Plan, RunDecoder, Sizes};
use crate::comm::quant::QuantizedTensor;

/// A validated tensor header and the byte range of its payload.
pub(super) struct TensorHead<'a> {
    dims: [u32; MAX_DIMS],
    ndims: usize,
    numel: usize,
    pub(super) body: Body<'a>,
}

pub(super) enum Body<'a> {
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

impl<'a> Parser<'a> {
    pub(super) fn tensor(&mut self, tensor: usize) -> Result<TensorHead<'a>, WireError> {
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
                let (plan, sizes, data) = runs::read_head(&mut self.rd, tensor, n, numel, start)?;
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

/// Fill `frame` with what [`decode_frame_into`] gives for the encoding of
/// `m`, a message whose tensors are all quantized and valid (as a
/// quantizer makes them), without coding and decoding it: the codec
/// round-trips such messages exactly (`decode(encode(m)) == m`, the wire
/// tests and fuzz targets), so a sender's own message is its receivers'
/// frame on a perfect channel. Returns false, with no tensors in the
/// frame, when a tensor is at full precision (its values stay in bytes).
pub fn frame_from_quantized(m: &super::Message, frame: &mut Frame) -> bool {
    frame.count = 0;
    if m.tensors
        .iter()
        .any(|t| !matches!(t.payload, super::Payload::Quantized(_)))
    {
        return false;
    }
    frame.sender = m.sender;
    frame.round = m.round;
    for (ti, t) in m.tensors.iter().enumerate() {
        let super::Payload::Quantized(src) = &t.payload else {
            return false;
        };
        if ti == frame.tensors.len() {
            frame.tensors.push(FrameTensor {
                shape: Vec::new(),
                payload: FramePayload::Quantized(QuantizedTensor::default()),
            });
        }
        let ft = &mut frame.tensors[ti];
        ft.shape.clear();
        ft.shape.extend_from_slice(&t.shape);
        if !matches!(ft.payload, FramePayload::Quantized(_)) {
            ft.payload = FramePayload::Quantized(QuantizedTensor::default());
        }
        if let FramePayload::Quantized(q) = &mut ft.payload {
            // Field by field: the levels buffer is reused, not reallocated.
            q.n = src.n;
            q.r = src.r;
            q.levels.clear();
            q.levels.extend_from_slice(&src.levels);
        }
    }
    frame.count = m.tensors.len();
    true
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
