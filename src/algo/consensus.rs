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

use crate::comm::wire::{
    self, Coding, Frame, FramePayload, Message, Payload, PayloadRef, TensorMsg,
};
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
    /// The quantized message (unused at full precision, which is encoded
    /// straight from the block).
    out_msg: Message,
    out: Vec<u8>,
    /// A received message, decoded (full-precision values stay in the
    /// received bytes).
    in_frame: Frame,
    /// The agent's own block as it sent it (`Q(x_i)` for MACACC).
    own: Vec<f32>,
    /// The running correction.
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
                .map(|(_, shape)| TensorMsg::quantized(shape.clone(), Default::default()))
                .collect(),
        };
        Port {
            agent,
            block,
            tensors,
            out_msg,
            out: Vec::new(),
            in_frame: Frame::default(),
            own: vec![0.0; n],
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
        let Some(q) = s.quantizer else {
            // Full precision: the block's tensors go on the wire as they are.
            self.own.copy_from_slice(x);
            let tensors = &self.tensors;
            wire::encode_parts_into(
                agent as u32,
                round,
                tensors.len(),
                |ti| {
                    let (r, shape) = &tensors[ti];
                    (shape.as_slice(), PayloadRef::Full(&x[r.clone()]))
                },
                s.coding,
                &mut self.out,
            )
            .map_err(|source| ConsensusError::Encode { agent, source })?;
            return Ok(&self.out);
        };
        self.out_msg.round = round;
        for ((r, _), t) in self.tensors.iter().zip(self.out_msg.tensors.iter_mut()) {
            let xs = &x[r.clone()];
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
        wire::encode_into(&self.out_msg, s.coding, &mut self.out)
            .map_err(|source| ConsensusError::Encode { agent, source })?;
        Ok(&self.out)
    }

    /// The bytes of the last [`Port::encode`], to be handed to the
    /// network ([`crate::comm::Network::broadcast_take`]), which leaves
    /// the buffer empty.
    pub fn outbox(&mut self) -> &mut Vec<u8> {
        &mut self.out
    }

    /// Decode one delivery and check it fits the block (nothing is
    /// changed on error).
    fn receive(&mut self, d: &Delivery<'_>) -> Result<(), ConsensusError> {
        let (agent, from) = (self.agent, d.from);
        let mismatch = |why| ConsensusError::Mismatch { agent, from, why };
        wire::decode_frame_into(d.bytes, &mut self.in_frame).map_err(|source| {
            ConsensusError::Decode {
                agent,
                from,
                source,
            }
        })?;
        let tensors = self.in_frame.tensors();
        if tensors.len() != self.tensors.len() {
            return Err(mismatch("wrong number of tensors"));
        }
        for ((r, shape), t) in self.tensors.iter().zip(tensors) {
            if &t.shape != shape {
                return Err(mismatch("tensor shape differs"));
            }
            let ok = match &t.payload {
                FramePayload::Full(bytes) => {
                    d.bytes.get(bytes.clone()).map(<[u8]>::len) == Some(4 * r.len())
                }
                FramePayload::Quantized(q) => q.levels.len() == r.len(),
            };
            if !ok {
                return Err(mismatch(match t.payload {
                    FramePayload::Full(_) => "invalid full-precision payload",
                    FramePayload::Quantized(_) => "invalid quantized payload",
                }));
            }
        }
        Ok(())
    }

    /// Add the message [`Port::receive`] decoded from `bytes` into the
    /// correction, element by element as its values decode: `w (Q(x_j) -
    /// Q(x_i))` (MACACC) or `x_j` (mean). The last message of the round
    /// also moves `x` (the block) in the same pass.
    fn accumulate(&mut self, bytes: &[u8], w: f32, rule: Rule, step: Step, x: &mut [f32]) {
        for ((r, _), t) in self.tensors.iter().zip(self.in_frame.tensors()) {
            let (acc, own) = (&mut self.acc[r.clone()], &self.own[r.clone()]);
            // The caller passes the block (`x.len() == self.block.len()`).
            let Some(x) = x.get_mut(r.clone()) else {
                continue;
            };
            match &t.payload {
                FramePayload::Full(b) => {
                    // `receive` checked the range.
                    let values = wire::f32_values(bytes.get(b.clone()).unwrap_or(&[]));
                    add_into(acc, own, x, values, w, rule, step);
                }
                FramePayload::Quantized(q) => {
                    // As `QuantizedTensor::dequantize_into`.
                    let (qr, qn) = (f64::from(q.r), f64::from(q.n));
                    let values = q.levels.iter().map(|&l| (qr * f64::from(l) / qn) as f32);
                    add_into(acc, own, x, values, w, rule, step);
                }
            }
        }
    }

    /// Move the agent's block `x` (after its local step) by what arrived.
    pub fn absorb<'a>(
        &mut self,
        x: &mut [f32],
        rule: Rule,
        inbox: impl Iterator<Item = Delivery<'a>>,
    ) -> Result<(), ConsensusError> {
        // The result is that of summing into a zeroed `acc` and then
        // applying it: x += eps_c * acc (MACACC), x = (own + acc) / (k + 1)
        // (mean); the first term is added to 0.0 explicitly (as the zeroed
        // sum does) and the last one is applied as it is added.
        let mut inbox = inbox.peekable();
        let mut count = 0usize;
        while let Some(d) = inbox.next() {
            self.receive(&d)?;
            let (first, last) = (count == 0, inbox.peek().is_none());
            count += 1;
            let step = match (last, rule) {
                (false, _) => Step::Sum { first },
                (true, Rule::Macacc { eps_c }) => Step::Last {
                    first,
                    scale: eps_c,
                },
                (true, Rule::Mean) => Step::Last {
                    first,
                    scale: 1.0 / (count + 1) as f32,
                },
            };
            self.accumulate(d.bytes, d.weight, rule, step, x);
        }
        if count == 0 {
            // Nothing arrived: apply a zero correction.
            self.acc.fill(0.0);
            match rule {
                Rule::Macacc { eps_c } => {
                    for (x, &a) in x.iter_mut().zip(&self.acc) {
                        *x += eps_c * a;
                    }
                }
                Rule::Mean => {
                    let inv = 1.0 / (count + 1) as f32;
                    for ((x, &a), &own) in x.iter_mut().zip(&self.acc).zip(&self.own) {
                        *x = (own + a) * inv;
                    }
                }
            }
        }
        Ok(())
    }
}

/// Where a message stands in the round's sum (see [`Port::absorb`]).
#[derive(Debug, Clone, Copy)]
enum Step {
    /// Add into the correction (the first term into 0.0).
    Sum { first: bool },
    /// The last term: move the block by the finished sum (`scale`: eps_c
    /// for MACACC, 1 / (k + 1) for the mean).
    Last { first: bool, scale: f32 },
}

/// One neighbour's term of the correction, `w (q - own)` (MACACC,
/// `sum_j w_ij (Q(x_j) - Q(x_i))`) or `q` (mean), added as `step` says.
#[inline]
fn add_into(
    acc: &mut [f32],
    own: &[f32],
    x: &mut [f32],
    values: impl Iterator<Item = f32>,
    w: f32,
    rule: Rule,
    step: Step,
) {
    #[inline(always)]
    fn each(
        acc: &mut [f32],
        own: &[f32],
        x: &mut [f32],
        values: impl Iterator<Item = f32>,
        term: impl Fn(f32, f32) -> f32,
        step: Step,
        apply: impl Fn(&mut f32, f32, f32),
    ) {
        let it = acc.iter_mut().zip(own).zip(values);
        match step {
            Step::Sum { first: true } => it.for_each(|((a, &o), q)| *a = 0.0 + term(q, o)),
            Step::Sum { first: false } => it.for_each(|((a, &o), q)| *a += term(q, o)),
            Step::Last { first: true, .. } => it
                .zip(x)
                .for_each(|(((_, &o), q), x)| apply(x, 0.0 + term(q, o), o)),
            Step::Last { first: false, .. } => it
                .zip(x)
                .for_each(|(((a, &o), q), x)| apply(x, *a + term(q, o), o)),
        }
    }
    let scale = match step {
        Step::Last { scale, .. } => scale,
        Step::Sum { .. } => 0.0,
    };
    match rule {
        Rule::Macacc { .. } => each(
            acc,
            own,
            x,
            values,
            |q, o| w * (q - o),
            step,
            |x, a, _| *x += scale * a,
        ),
        Rule::Mean => each(
            acc,
            own,
            x,
            values,
            |q, _| q,
            step,
            |x, a, o| *x = (o + a) * scale,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::comm::Network;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Three agents on a chain, each with a 3-parameter block.
    fn ports() -> (ParamLayout, Vec<Port>) {
        let mut layout = ParamLayout::new();
        layout.add("x.weight_ih", &[2, 1]);
        layout.add("x.bias_ih", &[1]);
        let ports = (0..3).map(|i| Port::new(i, &layout, 0..3)).collect();
        (layout, ports)
    }

    fn round(blocks: &mut [Vec<f32>], s: &Settings, rngs: &mut [Xoshiro256PlusPlus]) {
        let (_, mut ports) = ports();
        let mut net = Network::chain(3);
        for (i, p) in ports.iter_mut().enumerate() {
            let bytes = p.encode(&blocks[i], 7, s, &mut rngs[i]).unwrap().to_vec();
            net.broadcast(i, &bytes).unwrap();
        }
        for (i, p) in ports.iter_mut().enumerate() {
            p.absorb(&mut blocks[i], s.rule, net.inbox(i).unwrap())
                .unwrap();
        }
    }

    fn blocks() -> Vec<Vec<f32>> {
        vec![
            vec![1.0, 1.0, -1.0],
            vec![2.0, 0.0, 0.5],
            vec![4.0, 1.0, 1.0],
        ]
    }

    fn rngs() -> Vec<Xoshiro256PlusPlus> {
        (0..3).map(Xoshiro256PlusPlus::seed_from_u64).collect()
    }

    #[test]
    fn macacc_full_precision_by_hand() {
        let s = Settings {
            rule: Rule::Macacc { eps_c: 0.1 },
            quantizer: None,
            coding: Coding::default(),
        };
        let mut b = blocks();
        round(&mut b, &s, &mut rngs());
        // x_i + 0.1 * sum_j (x_j - x_i) over chain neighbours.
        let want = [
            [1.0 + 0.1 * 1.0, 1.0 - 0.1, -1.0 + 0.1 * 1.5],
            [
                2.0 + 0.1 * (-1.0 + 2.0),
                0.1 * (1.0 + 1.0),
                0.5 + 0.1 * (-1.5 + 0.5),
            ],
            [4.0 - 0.1 * 2.0, 1.0 - 0.1, 1.0 - 0.1 * 0.5],
        ];
        for (got, want) in b.iter().zip(want) {
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn consenet_mean_by_hand() {
        let s = Settings {
            rule: Rule::Mean,
            quantizer: None,
            coding: Coding::default(),
        };
        let mut b = blocks();
        round(&mut b, &s, &mut rngs());
        let want = [
            [1.5, 0.5, -0.25],
            [7.0 / 3.0, 2.0 / 3.0, 0.5 / 3.0],
            [3.0, 0.5, 0.75],
        ];
        for (got, want) in b.iter().zip(want) {
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn quantized_round_is_unbiased() {
        // E[x + eps sum (Q(x_j) - Q(x_i))] = the full-precision round.
        let full = Settings {
            rule: Rule::Macacc { eps_c: 0.5 },
            quantizer: None,
            coding: Coding::default(),
        };
        let mut exact = blocks();
        round(&mut exact, &full, &mut rngs());
        let q = Settings {
            quantizer: Some(Quantizer::new(1).unwrap()),
            ..full
        };
        let draws = 4000;
        let mut mean = vec![vec![0.0f64; 3]; 3];
        let mut r = rngs();
        for _ in 0..draws {
            let mut b = blocks();
            round(&mut b, &q, &mut r);
            for (m, x) in mean.iter_mut().zip(&b) {
                for (m, &x) in m.iter_mut().zip(x) {
                    *m += x as f64 / draws as f64;
                }
            }
        }
        // Per coordinate at most 3 quantized terms of variance <= r^2/4 each
        // (r <= 4), times eps: sd of the mean <= 0.5 * 2 * sqrt(3) / sqrt(draws).
        let bound = 5.0 * 0.5 * 2.0 * 3f64.sqrt() / (draws as f64).sqrt();
        for (m, e) in mean.iter().zip(&exact) {
            for (m, &e) in m.iter().zip(e) {
                assert!((m - e as f64).abs() < bound, "{m} vs {e} (bound {bound})");
            }
        }
    }

    #[test]
    fn bad_messages_are_errors() {
        let s = Settings {
            rule: Rule::Mean,
            quantizer: None,
            coding: Coding::default(),
        };
        let (_, mut ps) = ports();
        let mut x = vec![1.0f32; 3];
        let good = ps[0].encode(&x, 0, &s, &mut rngs()[0]).unwrap().to_vec();
        // Truncated bytes.
        let e = ps[1].absorb(&mut x, s.rule, std::iter::once(d(&good[..good.len() - 1])));
        assert!(matches!(e, Err(ConsensusError::Decode { .. })));
        // A block of another shape.
        let mut other = ParamLayout::new();
        other.add("y.weight_ih", &[3]);
        let mut p = Port::new(0, &other, 0..3);
        let wrong = p.encode(&x, 0, &s, &mut rngs()[0]).unwrap().to_vec();
        let e = ps[1].absorb(&mut x, s.rule, std::iter::once(d(&wrong)));
        assert!(matches!(e, Err(ConsensusError::Mismatch { .. })));
    }

    #[test]
    fn nothing_received_moves_nothing() {
        let (_, mut ps) = ports();
        for rule in [Rule::Macacc { eps_c: 0.5 }, Rule::Mean] {
            let s = Settings {
                rule,
                quantizer: None,
                coding: Coding::default(),
            };
            let mut x = vec![1.0f32, -2.0, 0.25];
            let sent = x.clone();
            ps[0].encode(&sent, 0, &s, &mut rngs()[0]).unwrap();
            x[0] = 3.0;
            ps[0].absorb(&mut x, rule, std::iter::empty()).unwrap();
            let want = if rule == Rule::Mean {
                sent
            } else {
                vec![3.0, -2.0, 0.25]
            };
            assert_eq!(x, want);
        }
    }

    fn d(bytes: &[u8]) -> Delivery<'_> {
        Delivery {
            from: 0,
            weight: 1.0,
            bytes,
        }
    }
}
