//! The in-memory message: tensors with full-precision or quantized
//! payloads, owned or borrowed.

use crate::comm::quant::QuantizedTensor;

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
