//! Critic consensus over encoded messages (SPEC section 6), shared by
//! MACACC / QMACACC(n) and ConseNet.
//!
//! An agent's *consensus block* is its critic recurrent layer (weight_ih,
//! weight_hh, bias_ih, bias_hh). Each round the agent encodes its block, or
//! its quantization `Q(x)` drawn with its own RNG, as a wire message; the
//! message goes to its neighbours as bytes over [`crate::comm::Network`];
//! each receiver decodes what arrived and moves its own block. An agent
//! never sees another agent's parameters, only the bytes they sent.

use rand::Rng;
use std::ops::Range;

use crate::comm::wire::{self, Coding, Message, Payload, TensorMsg};
use crate::comm::{Delivery, Quantizer};
use crate::nn::params::ParamLayout;

/// How received blocks move the agent's own block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// MACACC (paper eq. 8): `x_i += step_i + eps_c * sum_j w_ij (Q(x_j) - Q(x_i))`
    /// with all `Q(x)` taken before the local step.
    Macacc { eps_c: f32 },
    /// ConseNet: after the local step, `x_i` becomes the mean of itself and
    /// its neighbours' blocks.
    Mean,
}

impl Rule {
    /// Whether the message carries the block from before the local
    /// gradient step (MACACC) or after it (ConseNet).
    pub fn sends_before_update(self) -> bool {
        matches!(self, Rule::Macacc { .. })
    }
}

/// A team's consensus settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    pub rule: Rule,
    /// `None`: full-precision f32 messages.
    pub quantizer: Option<Quantizer>,
    pub coding: Coding,
}

/// Errors of a consensus round.
#[derive(Debug, thiserror::Error)]
pub enum ConsensusError {
    #[error("agent {agent}: cannot quantize its block: {source}")]
    Quantize {
        agent: usize,
        source: crate::comm::QuantError,
    },
    #[error("agent {agent}: cannot encode its message: {source}")]
    Encode {
        agent: usize,
        source: crate::comm::WireError,
    },
    #[error("agent {agent}: message from agent {from} does not decode: {source}")]
    Decode {
        agent: usize,
        from: usize,
        source: crate::comm::WireError,
    },
    #[error("agent {agent}: message from agent {from} does not fit its block: {why}")]
    Mismatch {
        agent: usize,
        from: usize,
        why: &'static str,
    },
}

/// One agent's side of the consensus: its message buffers.
#[derive(Debug, Clone)]
pub struct Port {
    agent: usize,
    /// The block's range in the agent's parameter vector, and each tensor's
    /// sub-range (relative to the block) and shape.
    block: Range<usize>,
    tensors: Vec<(Range<usize>, Vec<u32>)>,
    out_msg: Message,
    out: Vec<u8>,
    in_msg: Message,
    /// The agent's own block as it sent it (`Q(x_i)` for MACACC).
    own: Vec<f32>,
    /// A received block, decoded; and the running correction.
    received: Vec<f32>,
    acc: Vec<f32>,
}

impl Port {
    /// Buffers for the block `block` of a network with `layout`.
    pub fn new(agent: usize, layout: &ParamLayout, block: Range<usize>) -> Self {
        let tensors: Vec<(Range<usize>, Vec<u32>)> = layout
            .tensors()
            .iter()
            .filter(|t| block.start <= t.offset && t.offset < block.end)
            .map(|t| {
                let r = t.range();
                let shape = t.shape.iter().map(|&d| d as u32).collect();
                (r.start - block.start..r.end - block.start, shape)
            })
            .collect();
        let n = block.len();
        let out_msg = Message {
            sender: agent as u32,
            round: 0,
            tensors: tensors
                .iter()
                .map(|(r, shape)| TensorMsg::full(shape.clone(), vec![0.0; r.len()]))
                .collect(),
        };
        Port {
            agent,
            block,
            tensors,
            in_msg: out_msg.clone(),
            out_msg,
            out: Vec::new(),
            own: vec![0.0; n],
            received: vec![0.0; n],
            acc: vec![0.0; n],
        }
    }

    /// The block's range in the agent's parameters.
    pub fn block(&self) -> Range<usize> {
        self.block.clone()
    }

    /// Encode the agent's block `x` for round `round` (quantized with the
    /// agent's own `rng` when the settings say so). Returns the bytes to
    /// send; remembers what was sent as the agent's own `Q(x_i)`.
    pub fn encode<R: Rng + ?Sized>(
        &mut self,
        x: &[f32],
        round: u64,
        s: &Settings,
        rng: &mut R,
    ) -> Result<&[u8], ConsensusError> {
        let agent = self.agent;
        self.out_msg.round = round;
        for ((r, _), t) in self.tensors.iter().zip(self.out_msg.tensors.iter_mut()) {
            let xs = &x[r.clone()];
            match s.quantizer {
                None => match &mut t.payload {
                    Payload::Full(v) => v.copy_from_slice(xs),
                    p => *p = Payload::Full(xs.to_vec()),
                },
                Some(q) => {
                    if !matches!(t.payload, Payload::Quantized(_)) {
                        t.payload = Payload::Quantized(Default::default());
                    }
                    if let Payload::Quantized(qt) = &mut t.payload {
                        q.quantize_into(xs, rng, qt)
                            .map_err(|source| ConsensusError::Quantize { agent, source })?;
                        qt.dequantize_into(&mut self.own[r.clone()])
                            .map_err(|source| ConsensusError::Quantize { agent, source })?;
                    }
                }
            }
        }
        if s.quantizer.is_none() {
            self.own.copy_from_slice(x);
        }
        wire::encode_into(&self.out_msg, s.coding, &mut self.out)
            .map_err(|source| ConsensusError::Encode { agent, source })?;
        Ok(&self.out)
    }

    /// The bytes of the last [`Port::encode`].
    pub fn last_message(&self) -> &[u8] {
        &self.out
    }

    /// Decode one delivery into `self.received`.
    fn receive(&mut self, d: &Delivery<'_>) -> Result<(), ConsensusError> {
        let (agent, from) = (self.agent, d.from);
        wire::decode_into(d.bytes, &mut self.in_msg).map_err(|source| ConsensusError::Decode {
            agent,
            from,
            source,
        })?;
        if self.in_msg.tensors.len() != self.tensors.len() {
            return Err(ConsensusError::Mismatch {
                agent,
                from,
                why: "wrong number of tensors",
            });
        }
        for ((r, shape), t) in self.tensors.iter().zip(&self.in_msg.tensors) {
            if &t.shape != shape {
                return Err(ConsensusError::Mismatch {
                    agent,
                    from,
                    why: "tensor shape differs",
                });
            }
            let dst = &mut self.received[r.clone()];
            match &t.payload {
                Payload::Full(v) => dst.copy_from_slice(v),
                Payload::Quantized(q) => {
                    q.dequantize_into(dst)
                        .map_err(|_| ConsensusError::Mismatch {
                            agent,
                            from,
                            why: "invalid quantized payload",
                        })?
                }
            }
        }
        Ok(())
    }

    /// Move the agent's block `x` (after its local step) by what arrived.
    pub fn absorb<'a>(
        &mut self,
        x: &mut [f32],
        rule: Rule,
        inbox: impl Iterator<Item = Delivery<'a>>,
    ) -> Result<(), ConsensusError> {
        self.acc.fill(0.0);
        let mut count = 0usize;
        for d in inbox {
            self.receive(&d)?;
            match rule {
                // sum_j w_ij (Q(x_j) - Q(x_i))
                Rule::Macacc { .. } => {
                    for ((a, &q), &own) in self.acc.iter_mut().zip(&self.received).zip(&self.own) {
                        *a += d.weight * (q - own);
                    }
                }
                Rule::Mean => {
                    for (a, &q) in self.acc.iter_mut().zip(&self.received) {
                        *a += q;
                    }
                }
            }
            count += 1;
        }
        match rule {
            Rule::Macacc { eps_c } => {
                for (x, &a) in x.iter_mut().zip(&self.acc) {
                    *x += eps_c * a;
                }
            }
            Rule::Mean => {
                // The mean over itself and its neighbours, from the
                // post-update values every agent sent.
                let inv = 1.0 / (count + 1) as f32;
                for ((x, &a), &own) in x.iter_mut().zip(&self.acc).zip(&self.own) {
                    *x = (own + a) * inv;
                }
            }
        }
        Ok(())
    }
}
