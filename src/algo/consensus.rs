//! Parameter consensus over encoded messages (docs/model.md section 6): the machinery
//! of the algorithms whose agents agree on part of their parameters. Which
//! part, and how received blocks move an agent's own, is the algorithm's
//! [`Rule`] (MACACC's eq. 8 in `macacc.rs`, ConseNet's mean in `consenet.rs`).
//!
//! An agent's *consensus block* is its critic recurrent layer (weight_ih,
//! weight_hh, bias_ih, bias_hh). Each round the agent encodes its block, or
//! its quantization `Q(x)` drawn with its own RNG, as a wire message; the
//! message goes to its neighbours as bytes over [`crate::comm::Network`];
//! each receiver decodes what arrived and moves its own block. An agent
//! never sees another agent's parameters, only the bytes they sent.

use rand::Rng;
use rayon::prelude::*;
use std::ops::Range;

use super::net::ConsensusBlock;
use super::v2v::{ChannelSpec, FlowLink};
use crate::comm::channel::{ChannelError, Flow, Missing};
use crate::comm::quant::ValueSink;
use crate::comm::wire::{
    self, Coding, Frame, FramePayload, Message, Payload, PayloadRef, TensorMsg,
};
use crate::comm::{CommGraph, Delivery, Network, Quantizer};
use crate::nn::params::ParamLayout;

/// How received blocks move an agent's own block: a consensus algorithm's
/// difference. The round computes, element by element,
/// `x = apply(x, sum_j term(q_j, own, w_ij), own, scale(k))` over the `k`
/// messages that arrived (the sum starting from 0.0).
pub trait Rule: Copy + Send + Sync + std::fmt::Debug + 'static {
    /// Whether the message carries the block from before the local
    /// gradient step (true) or after it.
    fn sends_before_update(self) -> bool;
    /// One neighbour's term, from its value `q`, the agent's own sent value
    /// `own` and the link weight `w`.
    fn term(self, q: f32, own: f32, w: f32) -> f32;
    /// The scale of the finished sum after `k` messages.
    fn scale(self, k: usize) -> f32;
    /// Move the block value `x` by the finished `sum`.
    fn apply(self, x: &mut f32, sum: f32, own: f32, scale: f32);
}

/// A team's consensus settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings<R> {
    pub rule: R,
    /// The parameters the round moves.
    pub block: ConsensusBlock,
    /// `None`: full-precision f32 messages.
    pub quantizer: Option<Quantizer>,
    /// Fixed quantizer ranges, one per tensor of the block (the reference
    /// code's hand-set values); `None`: the quantizer's own range rule.
    pub ranges: Option<[f32; 4]>,
    pub coding: Coding,
}

/// Errors of a consensus round.
#[derive(Debug, thiserror::Error)]
pub enum ConsensusError {
    #[error("agent {agent}: cannot quantize its block")]
    Quantize {
        agent: usize,
        source: crate::comm::QuantError,
    },
    #[error("agent {agent}: cannot encode its message")]
    Encode {
        agent: usize,
        source: crate::comm::WireError,
    },
    #[error("agent {agent}: message from agent {from} does not decode")]
    Decode {
        agent: usize,
        from: usize,
        source: crate::comm::WireError,
    },
    #[error("the network between the agents refused a message")]
    Link(#[from] crate::comm::LinkError),
    #[error("the V2V channel of the consensus messages: {0}")]
    Channel(ChannelError),
    #[error(
        "agent {agent}: its network has no {block:?} block for the consensus round to move (a shared trunk has SharedLstm; separate trunks have ActorLstm and CriticLstm)"
    )]
    NoBlock { agent: usize, block: ConsensusBlock },
    #[error("agent {agent}: a consensus round before its block was set")]
    BlockNotSet { agent: usize },
    #[error("agent {agent}: message from agent {from} does not fit its block: {why}")]
    Mismatch {
        agent: usize,
        from: usize,
        why: &'static str,
    },
}

/// One message for [`Port::absorb`]: the delivery, and the frame it
/// decodes to when the stage has already decoded it (a message goes to
/// every neighbour of its sender, and decoding it once for all of them
/// gives the same frame each receiver would decode from the bytes).
#[derive(Debug, Clone, Copy)]
pub struct Incoming<'a> {
    pub delivery: Delivery<'a>,
    /// `delivery.bytes` decoded (`None`: the receiver decodes them).
    pub frame: Option<&'a Frame>,
}

impl<'a> From<Delivery<'a>> for Incoming<'a> {
    fn from(delivery: Delivery<'a>) -> Self {
        Incoming {
            delivery,
            frame: None,
        }
    }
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
    /// The agent's own block as it sent it (`Q(x_i)` when quantized).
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
    pub fn encode<G: Rng + ?Sized, R: Rule>(
        &mut self,
        x: &[f32],
        round: u64,
        s: &Settings<R>,
        rng: &mut G,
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
        if s.ranges.is_some() && self.tensors.len() != 4 {
            return Err(ConsensusError::Mismatch {
                agent,
                from: agent,
                why: "fixed per-tensor ranges need a block of 4 tensors",
            });
        }
        for (ti, ((r, _), t)) in self
            .tensors
            .iter()
            .zip(self.out_msg.tensors.iter_mut())
            .enumerate()
        {
            let xs = &x[r.clone()];
            let q = match s.ranges {
                Some(rs) => q
                    .with_range_mode(crate::comm::RangeMode::Fixed(rs[ti]))
                    .map_err(|source| ConsensusError::Quantize { agent, source })?,
                None => q,
            };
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

    /// What the last [`Port::encode`] sent of the block: `Q(x_i)`
    /// dequantized, or `x_i` at full precision.
    pub fn sent(&self) -> &[f32] {
        &self.own
    }

    /// The message of the last [`Port::encode`] when it was quantized
    /// (`None` at full precision, which is coded straight from the block).
    pub fn sent_message(&self) -> Option<&Message> {
        self.out_msg
            .tensors
            .iter()
            .all(|t| matches!(t.payload, Payload::Quantized(_)))
            .then_some(&self.out_msg)
    }

    /// The bytes of the last [`Port::encode`], to be handed to the
    /// network ([`crate::comm::Network::broadcast_take`]), which leaves
    /// the buffer empty.
    pub fn outbox(&mut self) -> &mut Vec<u8> {
        &mut self.out
    }

    /// Decode one delivery (unless it comes decoded) and check it fits
    /// the block (nothing is changed on error).
    fn receive(&mut self, m: &Incoming<'_>) -> Result<(), ConsensusError> {
        let d = &m.delivery;
        let (agent, from) = (self.agent, d.from);
        if m.frame.is_none() {
            wire::decode_frame_into(d.bytes, &mut self.in_frame).map_err(|source| {
                ConsensusError::Decode {
                    agent,
                    from,
                    source,
                }
            })?;
        }
        let frame = m.frame.unwrap_or(&self.in_frame);
        check_fits(&self.tensors, frame, d.bytes).map_err(|why| ConsensusError::Mismatch {
            agent,
            from,
            why,
        })
    }

    /// Add the message [`Port::receive`] checked into the correction,
    /// element by element as its values decode (the rule's term). The last
    /// message of the round also moves `x` (the block) in the same pass.
    fn accumulate<R: Rule>(&mut self, m: &Incoming<'_>, rule: R, step: Step, x: &mut [f32]) {
        let (bytes, w) = (m.delivery.bytes, m.delivery.weight);
        let frame = m.frame.unwrap_or(&self.in_frame);
        for ((r, _), t) in self.tensors.iter().zip(frame.tensors()) {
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
                    // The values as `QuantizedTensor::dequantize_into` has them.
                    struct Add<'a, R> {
                        acc: &'a mut [f32],
                        own: &'a [f32],
                        x: &'a mut [f32],
                        w: f32,
                        rule: R,
                        step: Step,
                    }
                    impl<R: Rule> ValueSink for Add<'_, R> {
                        #[inline(always)]
                        fn take(self, values: impl Iterator<Item = f32>) {
                            add_into(
                                self.acc, self.own, self.x, values, self.w, self.rule, self.step,
                            );
                        }
                    }
                    let sink = Add {
                        acc,
                        own,
                        x,
                        w,
                        rule,
                        step,
                    };
                    // AVX2 where the CPU has it: the same IEEE operations
                    // (no fused multiply-adds), eight lanes at a time.
                    crate::nn::simd::dispatch(|| q.with_values(sink));
                }
            }
        }
    }

    /// Move the agent's block `x` (after its local step) by what arrived.
    pub fn absorb<'a, R: Rule>(
        &mut self,
        x: &mut [f32],
        rule: R,
        inbox: impl Iterator<Item = Incoming<'a>>,
    ) -> Result<(), ConsensusError> {
        // The result is that of summing into a zeroed `acc` and then
        // applying it (e.g. x += eps_c * acc, or x = (own + acc) / (k + 1));
        // the first term is added to 0.0 explicitly (as the zeroed sum
        // does) and the last one is applied as it is added.
        let mut inbox = inbox.peekable();
        let mut count = 0usize;
        while let Some(d) = inbox.next() {
            self.receive(&d)?;
            let (first, last) = (count == 0, inbox.peek().is_none());
            count += 1;
            let step = if last {
                Step::Last {
                    first,
                    scale: rule.scale(count),
                }
            } else {
                Step::Sum { first }
            };
            self.accumulate(&d, rule, step, x);
        }
        if count == 0 {
            // Nothing arrived: apply a zero correction.
            self.acc.fill(0.0);
            let scale = rule.scale(0);
            for ((x, &a), &own) in x.iter_mut().zip(&self.acc).zip(&self.own) {
                rule.apply(x, a, own, scale);
            }
        }
        Ok(())
    }
}

/// Whether a decoded message fits the block's tensors (`bytes`: the
/// message, where full-precision payloads stay).
fn check_fits(
    tensors: &[(Range<usize>, Vec<u32>)],
    frame: &Frame,
    bytes: &[u8],
) -> Result<(), &'static str> {
    let got = frame.tensors();
    if got.len() != tensors.len() {
        return Err("wrong number of tensors");
    }
    for ((r, shape), t) in tensors.iter().zip(got) {
        if &t.shape != shape {
            return Err("tensor shape differs");
        }
        match &t.payload {
            FramePayload::Full(b) => {
                if bytes.get(b.clone()).map(<[u8]>::len) != Some(4 * r.len()) {
                    return Err("invalid full-precision payload");
                }
            }
            FramePayload::Quantized(q) => {
                if q.levels.len() != r.len() {
                    return Err("invalid quantized payload");
                }
            }
        }
    }
    Ok(())
}

/// Where a message stands in the round's sum (see [`Port::absorb`]).
#[derive(Debug, Clone, Copy)]
enum Step {
    /// Add into the correction (the first term into 0.0).
    Sum { first: bool },
    /// The last term: move the block by the finished sum (`scale`: the
    /// rule's scale for the messages received).
    Last { first: bool, scale: f32 },
}

/// One neighbour's term of the correction (`rule.term`), added as `step` says.
#[inline]
fn add_into<R: Rule>(
    acc: &mut [f32],
    own: &[f32],
    x: &mut [f32],
    values: impl Iterator<Item = f32>,
    w: f32,
    rule: R,
    step: Step,
) {
    let it = acc.iter_mut().zip(own).zip(values);
    match step {
        Step::Sum { first: true } => it.for_each(|((a, &o), q)| *a = 0.0 + rule.term(q, o, w)),
        Step::Sum { first: false } => it.for_each(|((a, &o), q)| *a += rule.term(q, o, w)),
        Step::Last { first: true, scale } => it
            .zip(x)
            .for_each(|(((_, &o), q), x)| rule.apply(x, 0.0 + rule.term(q, o, w), o, scale)),
        Step::Last {
            first: false,
            scale,
        } => it
            .zip(x)
            .for_each(|(((a, &o), q), x)| rule.apply(x, *a + rule.term(q, o, w), o, scale)),
    }
}

/// An agent's side of a consensus round.
pub trait Member: Send {
    /// The agent's index.
    fn id(&self) -> usize;
    /// Encode this round's message (see [`Port::encode`]).
    fn send<R: Rule>(&mut self, round: u64, s: &Settings<R>) -> Result<(), ConsensusError>;
    /// The encoded bytes of the last [`Member::send`], for the network to take.
    fn outbox(&mut self) -> Option<&mut Vec<u8>>;
    /// The quantized message the last [`Member::send`] coded, if it keeps
    /// it ([`Port::sent_message`]); `None` makes its receivers decode the bytes.
    fn sent_message(&self) -> Option<&Message> {
        None
    }
    /// Move the agent's block by what arrived (see [`Port::absorb`]).
    fn absorb<'a, R: Rule>(
        &mut self,
        rule: R,
        inbox: impl Iterator<Item = Incoming<'a>>,
    ) -> Result<(), ConsensusError>;
}

/// The consensus stage of a team: settings, the byte-level network between
/// the agents, the round counter, and the V2V channel the messages cross
/// when it is not perfect.
#[derive(Debug, Clone)]
pub struct Consensus<R> {
    pub settings: Settings<R>,
    pub network: Network,
    pub round: u64,
    /// Which messages arrive, and when: a receiver sums only the messages
    /// that arrived in this round (docs/channel.md).
    pub link: Option<FlowLink<u8>>,
    /// Each agent's quantized message of this round decoded once for all
    /// its receivers (perfect channel only; see [`Consensus::exchange`]).
    frames: Frames,
}

/// The round's decoded messages, by sender.
#[derive(Debug, Clone, Default)]
struct Frames {
    frames: Vec<Frame>,
    /// `valid[j]`: `frames[j]` holds agent j's current message.
    valid: Vec<bool>,
}

impl Frames {
    fn get(&self, j: usize) -> Option<&Frame> {
        self.frames
            .get(j)
            .filter(|_| self.valid.get(j) == Some(&true))
    }

    fn invalidate(&mut self, j: usize) {
        if let Some(v) = self.valid.get_mut(j) {
            *v = false;
        }
    }
}

impl<R: Rule> Consensus<R> {
    /// A stage over `graph`.
    pub fn new(settings: Settings<R>, graph: CommGraph) -> Self {
        Consensus {
            settings,
            network: Network::new(graph),
            round: 0,
            link: None,
            frames: Frames::default(),
        }
    }

    /// A stage over `graph` whose messages cross the channel `spec`.
    pub fn with_channel(
        settings: Settings<R>,
        graph: CommGraph,
        spec: &ChannelSpec,
        run_seed: u64,
    ) -> Result<Self, ChannelError> {
        let n = graph.n_agents();
        let senders: Vec<Vec<usize>> = (0..n)
            .map(|i| graph.neighbours(i).iter().map(|&(j, _)| j).collect())
            .collect();
        // Only a message of this round's delivery counts (no hold).
        let link = FlowLink::new(
            spec,
            &senders,
            &vec![0; n],
            Flow::Consensus,
            run_seed,
            Missing::Zeros,
        )?;
        let mut c = Self::new(settings, graph);
        c.link = Some(link);
        Ok(c)
    }

    /// Every agent encodes its block; the network carries the bytes.
    pub fn exchange<M: Member>(&mut self, agents: &mut [M]) -> Result<(), ConsensusError> {
        let (round, settings) = (self.round, self.settings);
        agents
            .par_iter_mut()
            .map(|a| a.send(round, &settings))
            .collect::<Result<Vec<()>, _>>()?;
        self.decode_once(agents);
        self.network.clear();
        if let Some(link) = &mut self.link {
            // The channel decides who gets which round's message; the
            // relay keeps each sender's recent messages for late arrivals.
            link.relay
                .exchange_sized(1, |j, out| {
                    out.clear();
                    if let Some(buf) = agents.get_mut(j).and_then(|a| a.outbox()) {
                        out.extend_from_slice(buf);
                    }
                })
                .map_err(ConsensusError::Channel)?;
        }
        // The encoded bytes move into the network (no copy of the ~200 KB
        // full-precision blocks on this sequential path).
        for a in agents.iter_mut() {
            let id = a.id();
            if let Some(buf) = a.outbox() {
                self.network.broadcast_take(id, buf)?;
            }
        }
        self.round += 1;
        Ok(())
    }

    /// Each agent's quantized message as its receivers decode it, once,
    /// in parallel, for all of them: on a perfect channel every neighbour
    /// gets exactly these bytes. Where the sender keeps the message it
    /// coded, that is the frame (the codec round-trips it exactly, so the
    /// run-length decoding, most of a receiver's work, is skipped; the
    /// bytes are still coded and counted); else the bytes are decoded.
    /// Full-precision messages decode to their headers and are left to the
    /// receivers, as is a message that does not decode (they then report
    /// the error).
    fn decode_once<M: Member>(&mut self, agents: &mut [M]) {
        let f = &mut self.frames;
        let by_id = agents.iter().enumerate().all(|(k, a)| a.id() == k);
        if self.link.is_some() || self.settings.quantizer.is_none() || !by_id {
            f.valid.clear();
            return;
        }
        f.frames.resize_with(agents.len(), Frame::default);
        f.valid.resize(agents.len(), false);
        agents
            .par_iter_mut()
            .zip(f.frames.par_iter_mut())
            .zip(f.valid.par_iter_mut())
            .for_each(|((a, frame), ok)| {
                *ok = match a.sent_message() {
                    Some(m) => wire::frame_from_quantized(m, frame),
                    None => false,
                } || a
                    .outbox()
                    .is_some_and(|bytes| wire::decode_frame_into(bytes, frame).is_ok());
            });
    }

    /// Move one agent's block by what it received.
    pub fn absorb<M: Member>(&self, agent: &mut M) -> Result<(), ConsensusError> {
        let id = agent.id();
        let Some(link) = &self.link else {
            let frames = &self.frames;
            let inbox = self.network.inbox(id)?.map(|d| Incoming {
                frame: frames.get(d.from),
                delivery: d,
            });
            return agent.absorb(self.settings.rule, inbox);
        };
        let nbrs = self.network.graph().neighbours(id);
        let inbox = nbrs.iter().enumerate().filter_map(|(k, &(from, weight))| {
            link.relay.view(id, k).values.map(|bytes| {
                Incoming::from(Delivery {
                    from,
                    weight,
                    bytes,
                })
            })
        });
        agent.absorb(self.settings.rule, inbox)
    }

    /// After [`Consensus::absorb`], send the agent's new block again in the
    /// same round, replacing its message for the agents that have not
    /// absorbed yet (the reference's sequential in-place consensus; both
    /// messages are counted).
    pub fn resend<M: Member>(&mut self, agent: &mut M) -> Result<(), ConsensusError> {
        let round = self.round.saturating_sub(1);
        agent.send(round, &self.settings)?;
        let id = agent.id();
        // Its receivers decode the new message themselves.
        self.frames.invalidate(id);
        if let Some(buf) = agent.outbox() {
            self.network.broadcast_take(id, buf)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::consenet::Mean;
    use crate::algo::macacc::Eq8;
    use crate::comm::{CommGraph, Network};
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

    fn round<R: Rule>(blocks: &mut [Vec<f32>], s: &Settings<R>, rngs: &mut [Xoshiro256PlusPlus]) {
        let (_, mut ports) = ports();
        let mut net = Network::chain(3);
        for (i, p) in ports.iter_mut().enumerate() {
            let bytes = p.encode(&blocks[i], 7, s, &mut rngs[i]).unwrap().to_vec();
            net.broadcast(i, &bytes).unwrap();
        }
        for (i, p) in ports.iter_mut().enumerate() {
            let inbox = net.inbox(i).unwrap().map(Incoming::from);
            p.absorb(&mut blocks[i], s.rule, inbox).unwrap();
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
            rule: Eq8 { eps_c: 0.1 },
            block: ConsensusBlock::SharedLstm,
            quantizer: None,
            ranges: None,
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
            rule: Mean,
            block: ConsensusBlock::SharedLstm,
            quantizer: None,
            ranges: None,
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
            rule: Eq8 { eps_c: 0.5 },
            block: ConsensusBlock::SharedLstm,
            quantizer: None,
            ranges: None,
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
            rule: Mean,
            block: ConsensusBlock::SharedLstm,
            quantizer: None,
            ranges: None,
            coding: Coding::default(),
        };
        let (_, mut ps) = ports();
        let mut x = vec![1.0f32; 3];
        let good = ps[0].encode(&x, 0, &s, &mut rngs()[0]).unwrap().to_vec();
        // Truncated bytes.
        let e = ps[1].absorb(
            &mut x,
            s.rule,
            std::iter::once(d(&good[..good.len() - 1]).into()),
        );
        assert!(matches!(e, Err(ConsensusError::Decode { .. })));
        // A block of another shape.
        let mut other = ParamLayout::new();
        other.add("y.weight_ih", &[3]);
        let mut p = Port::new(0, &other, 0..3);
        let wrong = p.encode(&x, 0, &s, &mut rngs()[0]).unwrap().to_vec();
        let e = ps[1].absorb(&mut x, s.rule, std::iter::once(d(&wrong).into()));
        assert!(matches!(e, Err(ConsensusError::Mismatch { .. })));
    }

    #[test]
    fn nothing_received_moves_nothing() {
        let (_, mut ps) = ports();
        fn nothing<R: Rule>(ps: &mut [Port], rule: R) -> (Vec<f32>, Vec<f32>) {
            let s = Settings {
                rule,
                block: ConsensusBlock::SharedLstm,
                quantizer: None,
                ranges: None,
                coding: Coding::default(),
            };
            let mut x = vec![1.0f32, -2.0, 0.25];
            let sent = x.clone();
            ps[0].encode(&sent, 0, &s, &mut rngs()[0]).unwrap();
            x[0] = 3.0;
            ps[0].absorb(&mut x, rule, std::iter::empty()).unwrap();
            (x, sent)
        }
        let (x, _) = nothing(&mut ps, Eq8 { eps_c: 0.5 });
        assert_eq!(x, vec![3.0, -2.0, 0.25]);
        let (x, sent) = nothing(&mut ps, Mean);
        assert_eq!(x, sent);
    }

    /// A stand-in agent: a port, its block and its RNG.
    struct Member3 {
        id: usize,
        port: Port,
        x: Vec<f32>,
        rng: Xoshiro256PlusPlus,
    }

    impl Member for Member3 {
        fn id(&self) -> usize {
            self.id
        }
        fn send<R: Rule>(&mut self, round: u64, s: &Settings<R>) -> Result<(), ConsensusError> {
            self.port
                .encode(&self.x, round, s, &mut self.rng)
                .map(|_| ())
        }
        fn outbox(&mut self) -> Option<&mut Vec<u8>> {
            Some(self.port.outbox())
        }
        fn absorb<'a, R: Rule>(
            &mut self,
            rule: R,
            inbox: impl Iterator<Item = Incoming<'a>>,
        ) -> Result<(), ConsensusError> {
            self.port.absorb(&mut self.x, rule, inbox)
        }
    }

    fn members(blocks: Vec<Vec<f32>>) -> Vec<Member3> {
        let (_, ports) = ports();
        ports
            .into_iter()
            .zip(blocks)
            .zip(rngs())
            .enumerate()
            .map(|(id, ((port, x), rng))| Member3 { id, port, x, rng })
            .collect()
    }

    fn quantized(n: u32) -> Settings<Eq8> {
        Settings {
            rule: Eq8 { eps_c: 0.5 },
            block: ConsensusBlock::SharedLstm,
            quantizer: Some(Quantizer::new(n).unwrap()),
            ranges: None,
            coding: Coding::default(),
        }
    }

    #[test]
    fn messages_decoded_once_give_what_each_receiver_decodes() {
        for n in [1, 2, 4] {
            let s = quantized(n);
            let mut want = blocks();
            round(&mut want, &s, &mut rngs());
            let mut c = Consensus::new(s, CommGraph::chain(3));
            let mut ms = members(blocks());
            c.exchange(&mut ms).unwrap();
            // The stage decoded every message (the path under test).
            assert_eq!(c.frames.valid, vec![true; 3]);
            for m in &mut ms {
                c.absorb(m).unwrap();
            }
            for (m, w) in ms.iter().zip(&want) {
                let (got, w): (Vec<u32>, Vec<u32>) = (
                    m.x.iter().map(|v| v.to_bits()).collect(),
                    w.iter().map(|v| v.to_bits()).collect(),
                );
                assert_eq!(got, w, "n = {n}");
            }
        }
    }

    #[test]
    fn a_resent_message_replaces_the_decoded_one() {
        // Blocks whose entries all have one magnitude quantize to
        // themselves (level +-n with certainty), so the sums are exact.
        let s = quantized(1);
        let mut c = Consensus::new(s, CommGraph::chain(3));
        let mut ms = members(vec![vec![1.0; 3], vec![3.0; 3], vec![5.0; 3]]);
        c.exchange(&mut ms).unwrap();
        // Agent 0: 1 + 0.5 * (3 - 1) = 2, sent again.
        c.absorb(&mut ms[0]).unwrap();
        assert_eq!(ms[0].x, vec![2.0; 3]);
        c.resend(&mut ms[0]).unwrap();
        assert!(c.frames.get(0).is_none());
        // Agent 1 sums the new message: 3 + 0.5 * ((2 - 3) + (5 - 3)) =
        // 3.5 (the first one would give 3).
        c.absorb(&mut ms[1]).unwrap();
        assert_eq!(ms[1].x, vec![3.5; 3]);
    }

    fn d(bytes: &[u8]) -> Delivery<'_> {
        Delivery {
            from: 0,
            weight: 1.0,
            bytes,
        }
    }
}
