//! Kind 1: quantized levels packed at a fixed `ceil(log2(2n+1))` bits
//! each; also the fallback of the compressing kinds.

use super::envelope::{KIND_FIXED, WireError, varint_len, write_quant_head};
use crate::comm::quant::QuantizedTensor;

/// `ceil(log2(2n+1))`: bits per level in fixed-width packing.
pub fn fixed_width_bits(n: u32) -> u32 {
    32 - (2 * n).leading_zeros()
}

pub(super) fn fixed_len(numel: usize, w: u32) -> u64 {
    (numel as u64).saturating_mul(u64::from(w)).div_ceil(8)
}

pub(super) fn write_fixed(q: &QuantizedTensor, out: &mut Vec<u8>) {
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

/// Bytes of a fixed-width payload record (kind byte through data).
pub(super) fn fixed_record_len(q: &QuantizedTensor) -> u64 {
    1 + varint_len(u64::from(q.n)) + 4 + fixed_len(q.levels.len(), fixed_width_bits(q.n))
}

pub(super) fn unpack_fixed(
    tensor: usize,
    data: &[u8],
    n: u32,
    levels: &mut [i32],
) -> Result<(), WireError> {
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
