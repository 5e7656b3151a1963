//! Test helpers: Gaussian and orthogonal tensors shaped like the critic's
//! `lstm_layer_c` (docs/model.md section 6: weight_ih [256,64], weight_hh [256,64],
//! bias_ih [256], bias_hh [256] = 33,280 parameters).

use super::quant::Quantizer;
use super::wire::{Message, TensorMsg};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Shapes of the LSTM critic layer at the default sizes.
pub(crate) const LSTM_SHAPES: [&[u32]; 4] = [&[256, 64], &[256, 64], &[256], &[256]];
/// Its parameter count.
pub(crate) const LSTM_PARAMS: usize = 33_280;

pub(crate) fn rng(seed: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed)
}

/// Standard normal by Box-Muller.
pub(crate) fn normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1 = ((rng.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    let u2 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

pub(crate) fn gaussian<R: Rng + ?Sized>(rng: &mut R, len: usize, std: f64) -> Vec<f32> {
    (0..len).map(|_| (normal(rng) * std) as f32).collect()
}

/// A [rows, cols] (rows >= cols) matrix with orthonormal columns, row-major,
/// as PyTorch's `orthogonal_` (gain 1) gives for a tall weight.
pub(crate) fn orthogonal<R: Rng + ?Sized>(rng: &mut R, rows: usize, cols: usize) -> Vec<f32> {
    // Modified Gram-Schmidt on Gaussian columns, in f64.
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(cols);
    for _ in 0..cols {
        let mut v: Vec<f64> = (0..rows).map(|_| normal(rng)).collect();
        for u in &q {
            let d: f64 = u.iter().zip(&v).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(x, a)| *x -= d * a);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
        q.push(v);
    }
    let mut m = vec![0.0f32; rows * cols];
    for (c, col) in q.iter().enumerate() {
        for (r, &x) in col.iter().enumerate() {
            m[r * cols + c] = x as f32;
        }
    }
    m
}

/// LSTM-layer tensors: Gaussian weights (std 1/16, like an orthogonal
/// [256,64] column) and Gaussian biases, or orthogonal weights when `ortho`.
pub(crate) fn lstm_tensors(seed: u64, ortho: bool) -> Vec<Vec<f32>> {
    let mut rng = rng(seed);
    LSTM_SHAPES
        .iter()
        .map(|s| {
            let len: usize = s.iter().map(|&d| d as usize).product();
            if s.len() == 2 && ortho {
                orthogonal(&mut rng, s[0] as usize, s[1] as usize)
            } else {
                gaussian(&mut rng, len, 1.0 / 16.0)
            }
        })
        .collect()
}

/// A QMACACC(n) message of the LSTM layer (n = 0: full precision).
pub(crate) fn lstm_message(tensors: &[Vec<f32>], n: u32, seed: u64) -> Message {
    let mut rng = rng(seed);
    let tensors = tensors
        .iter()
        .zip(LSTM_SHAPES)
        .map(|(x, s)| {
            if n == 0 {
                TensorMsg::full(s.to_vec(), x.clone())
            } else {
                let q = Quantizer::new(n).unwrap().quantize(x, &mut rng).unwrap();
                TensorMsg::quantized(s.to_vec(), q)
            }
        })
        .collect();
    Message {
        sender: 3,
        round: 12_345,
        tensors,
    }
}
