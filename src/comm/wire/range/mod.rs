//! Kind 2: adaptive binary range coding of the levels (see the format in
//! [`super`]): the binarisation of a level and its context models; the
//! coder itself is [`coder`].

mod coder;

use super::envelope::{KIND_RANGE, write_quant_head};
use super::fixed::{fixed_len, fixed_width_bits, write_fixed};
use crate::comm::quant::QuantizedTensor;
pub(super) use coder::MAX_DECISIONS_PER_BYTE;
use coder::{BitModel, RangeDecoder, RangeEncoder};

/// Magnitudes up to this many levels are coded with a full bit tree.
const TREE_MAX_BITS: u32 = 8;
/// Bits of the magnitude-class tree (classes 0..=16 occur).
const CLASS_BITS: u32 = 5;

/// Kind 2, or kind 1 when that is not larger (or the coded stream is too
/// sparse for the decoder's density bound).
pub(super) fn write_entropy_or_fixed(q: &QuantizedTensor, out: &mut Vec<u8>) {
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

pub(super) fn encode_levels(levels: &[i32], n: u32, out: &mut Vec<u8>) {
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
pub(super) fn decode_levels(data: &[u8], n: u32, levels: &mut [i32]) -> Result<(), usize> {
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
