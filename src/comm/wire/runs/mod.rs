//! Layered zero-run-length coding with Golomb-Rice codes: the payload of
//! wire kind 3, [`super::Coding::RunLength`] (docs/model.md section 6: "fewer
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

mod bits;
mod decode;
mod encode;
mod plan;
mod simd;
#[cfg(test)]
mod tests;

pub(crate) use decode::RunDecoder;
pub(crate) use encode::RunEncoder;
pub(crate) use plan::{Layer, Plan, Sizes};

use super::envelope::{KIND_RUNS, Reader, WireError, put_varint, write_quant_head};
use super::fixed::{fixed_record_len, write_fixed};
use super::range::write_entropy_or_fixed;
use crate::comm::quant::QuantizedTensor;

/// Kind 3, or kind 1 when that is not larger; a tensor too sparse for the
/// run-length density bound goes to [`write_entropy_or_fixed`]. `q` must
/// pass [`QuantizedTensor::validate_params`]; returns false (writing
/// nothing) if a level lies outside `-n..=n`.
pub(super) fn write_runs_or_fallback(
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

/// The kind-3 header after `n` and `r`, and the payload; `start` is the
/// offset of the tensor record.
pub(super) fn read_head<'a>(
    rd: &mut Reader<'a>,
    tensor: usize,
    n: u32,
    numel: usize,
    start: usize,
) -> Result<(Plan, Sizes, &'a [u8]), WireError> {
    let corrupt = WireError::CorruptPayload { tensor };
    let layers = usize::from(rd.u8()?);
    if layers == 0 || layers > MAX_RUN_LAYERS.min(n as usize) {
        return Err(corrupt);
    }
    let mut plan = Plan {
        layers,
        ..Plan::default()
    };
    for l in &mut plan.layer[..layers] {
        let code = rd.u8()?;
        let k = u32::from(code >> 1);
        if k > MAX_RICE_K {
            return Err(corrupt);
        }
        *l = Layer {
            k,
            zeros: code & 1 == 1,
            events: rd.varint()?,
        };
    }
    if plan.has_remainder(n) {
        plan.rem_k = u32::from(rd.u8()?);
        if plan.rem_k > MAX_RICE_K {
            return Err(corrupt);
        }
    }
    let len = rd.varint()?;
    let data = rd.take(len)?;
    let record = (rd.pos - start) as u64;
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
