//! Encoding: the envelope, then each tensor in the chosen [`Coding`].

use super::envelope::{
    KIND_F32, MAGIC, MAX_DIMS, MAX_ELEMENTS, MAX_TENSORS, VERSION, WireError, put_f32s, put_varint,
    shape_numel,
};
use super::fixed::write_fixed;
use super::message::{Message, PayloadRef};
use super::range::write_entropy_or_fixed;
use super::runs::{RunEncoder, write_runs_or_fallback};
use serde::{Deserialize, Serialize};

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
