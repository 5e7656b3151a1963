//! Communication graph, byte-level network and communication accounting
//! (SPEC section 6: "every message is encoded to bytes exactly as it would
//! go on the wire, and the bits are counted from those bytes. Full
//! precision = 32 bits per parameter").
//!
//! Agents exchange nothing but encoded bytes through a [`Network`] built
//! from a [`CommGraph`] (neighbour lists `N_i` with weights `w_ij`, the
//! platoon chain by default). The network copies each message once into a
//! buffer that is reused from round to round (per link for a
//! [`Network::send`], per sender for a [`Network::broadcast`]), and records the
//! delivered byte count in its [`CommStats`]; receivers decode with
//! [`super::wire::decode_into`].

use super::wire::{self, WireError};
use serde::{Deserialize, Serialize, Serializer};
use thiserror::Error;

/// Errors of the graph and network.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LinkError {
    /// An agent index is not below the number of agents.
    #[error("agent {agent} out of range for {n_agents} agents")]
    AgentOutOfRange { agent: usize, n_agents: usize },
    /// An agent lists itself as a neighbour.
    #[error("agent {agent} lists itself as a neighbour")]
    SelfLoop { agent: usize },
    /// An agent lists a neighbour twice.
    #[error("agent {agent} lists neighbour {neighbour} twice")]
    DuplicateNeighbour { agent: usize, neighbour: usize },
    /// A weight is not finite.
    #[error("weight w[{agent}][{neighbour}] = {weight} is not finite")]
    BadWeight {
        agent: usize,
        neighbour: usize,
        weight: f32,
    },
    /// `to` does not listen to `from`.
    #[error("no link {from} -> {to}")]
    NoLink { from: usize, to: usize },
    /// The message header names another sender than the one handing it over.
    #[error("agent {from} handed over a message whose header names sender {claimed}")]
    SenderMismatch { from: usize, claimed: u32 },
    /// The bytes are not a well-formed message.
    #[error(transparent)]
    Wire(#[from] WireError),
}

/// Directed communication graph: agent `i` receives from its neighbours
/// `N_i` and weights neighbour `j`'s message with `w_ij` (paper eq. 8 and
/// Algorithm 2; SPEC section 6, `w_ij = 1` for neighbours).
#[derive(Debug, Clone, PartialEq)]
pub struct CommGraph {
    /// `neighbours[i] = [(j, w_ij)]`, the agents `i` receives from.
    neighbours: Vec<Vec<(usize, f32)>>,
    /// `receivers[j] = [(i, slot)]`: `j`'s message goes to `i`, into
    /// `i`'s slot number `slot` (the position of `j` in `neighbours[i]`).
    receivers: Vec<Vec<(usize, usize)>>,
}

impl CommGraph {
    /// The platoon chain: `N_i = {i-1, i+1}` within `0..n_agents`, `w = 1`.
    pub fn chain(n_agents: usize) -> Self {
        let neighbours = (0..n_agents)
            .map(|i| {
                let mut v = Vec::with_capacity(2);
                if i > 0 {
                    v.push((i - 1, 1.0));
                }
                if i + 1 < n_agents {
                    v.push((i + 1, 1.0));
                }
                v
            })
            .collect();
        Self::build(neighbours)
    }

    /// The chain closed into a ring: `N_i = {i-1, i+1} mod n`, weight `w`.
    pub fn ring(n_agents: usize, w: f32) -> Result<Self, LinkError> {
        let n = n_agents;
        Self::from_sorted_sets(n, w, |i| vec![(i + n - 1) % n, (i + 1) % n])
    }

    /// Everyone talks to everyone, weight `w`.
    pub fn complete(n_agents: usize, w: f32) -> Result<Self, LinkError> {
        Self::from_sorted_sets(n_agents, w, |i| (0..n_agents).filter(|&j| j != i).collect())
    }

    /// The graph of an environment's neighbour lists (kept in their order),
    /// weight `w` on every link.
    pub fn of_neighbours(
        n_agents: usize,
        w: f32,
        nbrs: impl Fn(usize) -> Vec<usize>,
    ) -> Result<Self, LinkError> {
        Self::from_neighbours(
            (0..n_agents)
                .map(|i| nbrs(i).into_iter().map(|j| (j, w)).collect())
                .collect(),
        )
    }

    /// Neighbour sets (increasing order, no self-loops or duplicates).
    fn from_sorted_sets(
        n_agents: usize,
        w: f32,
        nbrs: impl Fn(usize) -> Vec<usize>,
    ) -> Result<Self, LinkError> {
        Self::of_neighbours(n_agents, w, |i| {
            let mut v: Vec<usize> = nbrs(i).into_iter().filter(|&j| j != i).collect();
            v.sort_unstable();
            v.dedup();
            v
        })
    }

    /// Graph from neighbour lists `neighbours[i] = [(j, w_ij)]` (any order;
    /// the order is kept for delivery). Self-loops, duplicates, indices out
    /// of range and non-finite weights are errors.
    pub fn from_neighbours(neighbours: Vec<Vec<(usize, f32)>>) -> Result<Self, LinkError> {
        let n_agents = neighbours.len();
        for (i, list) in neighbours.iter().enumerate() {
            for (k, &(j, w)) in list.iter().enumerate() {
                if j >= n_agents {
                    return Err(LinkError::AgentOutOfRange { agent: j, n_agents });
                }
                if j == i {
                    return Err(LinkError::SelfLoop { agent: i });
                }
                if list[..k].iter().any(|&(j2, _)| j2 == j) {
                    return Err(LinkError::DuplicateNeighbour {
                        agent: i,
                        neighbour: j,
                    });
                }
                if !w.is_finite() {
                    return Err(LinkError::BadWeight {
                        agent: i,
                        neighbour: j,
                        weight: w,
                    });
                }
            }
        }
        Ok(Self::build(neighbours))
    }

    fn build(neighbours: Vec<Vec<(usize, f32)>>) -> Self {
        let mut receivers = vec![Vec::new(); neighbours.len()];
        for (i, list) in neighbours.iter().enumerate() {
            for (slot, &(j, _)) in list.iter().enumerate() {
                receivers[j].push((i, slot));
            }
        }
        Self {
            neighbours,
            receivers,
        }
    }

    /// Number of agents.
    pub fn n_agents(&self) -> usize {
        self.neighbours.len()
    }

    /// `N_i` with weights: `[(j, w_ij)]` (empty if `i` is out of range).
    pub fn neighbours(&self, i: usize) -> &[(usize, f32)] {
        self.neighbours.get(i).map_or(&[], Vec::as_slice)
    }

    /// `w_ij` if `j` is in `N_i`.
    pub fn weight(&self, i: usize, j: usize) -> Option<f32> {
        self.neighbours(i)
            .iter()
            .find(|&&(k, _)| k == j)
            .map(|&(_, w)| w)
    }

    /// All directed links `(from, to)`, sorted.
    pub fn links(&self) -> Vec<(usize, usize)> {
        let mut v: Vec<(usize, usize)> = self
            .neighbours
            .iter()
            .enumerate()
            .flat_map(|(i, l)| l.iter().map(move |&(j, _)| (j, i)))
            .collect();
        v.sort_unstable();
        v
    }
}

/// Per-agent counters.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AgentStats {
    pub agent: usize,
    pub messages_sent: u64,
    pub bytes_sent: u64,
    pub parameters_sent: u64,
    pub messages_received: u64,
    pub bytes_received: u64,
}

/// Per directed link `from -> to` counters.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LinkStats {
    pub from: usize,
    pub to: usize,
    pub messages: u64,
    pub bytes: u64,
    pub parameters: u64,
}

/// Serialisable summary of [`CommStats`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommReport {
    /// `total_bits / parameters_sent` (0 when nothing was sent).
    pub bits_per_parameter: f64,
    pub total_bits: u64,
    pub total_bytes: u64,
    pub parameters_sent: u64,
    /// `32 * parameters_sent`.
    pub full_precision_bits: u64,
    /// `total_bits / full_precision_bits` (the paper's "12.5% of the bits"
    /// metric; 0 when nothing was sent).
    pub fraction_of_full_precision: f64,
    /// Deliveries (a broadcast to k neighbours counts k).
    pub messages: u64,
    pub per_agent: Vec<AgentStats>,
    pub per_link: Vec<LinkStats>,
}

impl CommReport {
    /// The sum of two reports of the same graph (a resumed run adds what
    /// it sent to the counts of the checkpoint it resumed from).
    pub fn merged(&self, b: &CommReport) -> CommReport {
        let mut out = self.clone();
        for (x, y) in out.per_agent.iter_mut().zip(&b.per_agent) {
            x.messages_sent += y.messages_sent;
            x.bytes_sent += y.bytes_sent;
            x.parameters_sent += y.parameters_sent;
            x.messages_received += y.messages_received;
            x.bytes_received += y.bytes_received;
        }
        for (x, y) in out.per_link.iter_mut().zip(&b.per_link) {
            x.messages += y.messages;
            x.bytes += y.bytes;
            x.parameters += y.parameters;
        }
        out.total_bits += b.total_bits;
        out.total_bytes += b.total_bytes;
        out.parameters_sent += b.parameters_sent;
        out.full_precision_bits += b.full_precision_bits;
        out.messages += b.messages;
        let ratio = |n: u64, d: u64| if d == 0 { 0.0 } else { n as f64 / d as f64 };
        out.bits_per_parameter = ratio(out.total_bits, out.parameters_sent);
        out.fraction_of_full_precision = ratio(out.total_bits, out.full_precision_bits);
        out
    }
}

/// Communication accounting, per sender and per directed link, from the
/// byte lengths of the encoded messages actually delivered.
/// Serialises as its [`CommReport`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CommStats {
    agents: Vec<AgentStats>,
    /// Sorted by `(from, to)`.
    links: Vec<LinkStats>,
}

impl CommStats {
    /// Empty statistics (agents and links appear when first used).
    pub fn new() -> Self {
        Self::default()
    }

    /// Statistics listing every agent and link of `graph` (with zeros).
    pub fn for_graph(graph: &CommGraph) -> Self {
        let mut s = Self::new();
        s.agents = (0..graph.n_agents())
            .map(|agent| AgentStats {
                agent,
                ..AgentStats::default()
            })
            .collect();
        s.links = graph
            .links()
            .into_iter()
            .map(|(from, to)| LinkStats {
                from,
                to,
                ..LinkStats::default()
            })
            .collect();
        s
    }

    fn agent_mut(&mut self, i: usize) -> &mut AgentStats {
        while self.agents.len() <= i {
            let agent = self.agents.len();
            self.agents.push(AgentStats {
                agent,
                ..AgentStats::default()
            });
        }
        &mut self.agents[i]
    }

    /// Record one delivery of `bytes` over `from -> to`; the parameter count
    /// is read from the message header. Returns that count.
    pub fn record(&mut self, from: usize, to: usize, bytes: &[u8]) -> Result<u64, WireError> {
        let params = wire::peek(bytes)?.parameters;
        self.record_counts(from, to, bytes.len() as u64, params);
        Ok(params)
    }

    pub(crate) fn record_counts(&mut self, from: usize, to: usize, nbytes: u64, params: u64) {
        let s = self.agent_mut(from);
        s.messages_sent += 1;
        s.bytes_sent += nbytes;
        s.parameters_sent += params;
        let r = self.agent_mut(to);
        r.messages_received += 1;
        r.bytes_received += nbytes;
        let k = match self
            .links
            .binary_search_by_key(&(from, to), |l| (l.from, l.to))
        {
            Ok(k) => k,
            Err(k) => {
                self.links.insert(
                    k,
                    LinkStats {
                        from,
                        to,
                        ..LinkStats::default()
                    },
                );
                k
            }
        };
        let l = &mut self.links[k];
        l.messages += 1;
        l.bytes += nbytes;
        l.parameters += params;
    }

    /// Zero all counters (agents and links stay listed).
    pub fn reset(&mut self) {
        for a in &mut self.agents {
            *a = AgentStats {
                agent: a.agent,
                ..AgentStats::default()
            };
        }
        for l in &mut self.links {
            *l = LinkStats {
                from: l.from,
                to: l.to,
                ..LinkStats::default()
            };
        }
    }

    /// Per-agent counters, by agent index.
    pub fn agents(&self) -> &[AgentStats] {
        &self.agents
    }

    /// Per-link counters, sorted by `(from, to)`.
    pub fn links(&self) -> &[LinkStats] {
        &self.links
    }

    /// Number of deliveries.
    pub fn messages(&self) -> u64 {
        self.links.iter().map(|l| l.messages).sum()
    }

    /// Bytes delivered.
    pub fn total_bytes(&self) -> u64 {
        self.links.iter().map(|l| l.bytes).sum()
    }

    /// Bits delivered (`8 * total_bytes`).
    pub fn total_bits(&self) -> u64 {
        8 * self.total_bytes()
    }

    /// Parameters delivered (summed over deliveries).
    pub fn parameters_sent(&self) -> u64 {
        self.links.iter().map(|l| l.parameters).sum()
    }

    /// Bits the same deliveries would take at 32 bits per parameter.
    pub fn full_precision_bits(&self) -> u64 {
        32 * self.parameters_sent()
    }

    /// Wire bits per delivered parameter, headers included (0 if none).
    pub fn bits_per_parameter(&self) -> f64 {
        match self.parameters_sent() {
            0 => 0.0,
            p => self.total_bits() as f64 / p as f64,
        }
    }

    /// Snapshot for serialisation.
    pub fn report(&self) -> CommReport {
        let full = self.full_precision_bits();
        CommReport {
            bits_per_parameter: self.bits_per_parameter(),
            total_bits: self.total_bits(),
            total_bytes: self.total_bytes(),
            parameters_sent: self.parameters_sent(),
            full_precision_bits: full,
            fraction_of_full_precision: if full == 0 {
                0.0
            } else {
                self.total_bits() as f64 / full as f64
            },
            messages: self.messages(),
            per_agent: self.agents.clone(),
            per_link: self.links.clone(),
        }
    }
}

impl Serialize for CommStats {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.report().serialize(serializer)
    }
}

/// One message waiting in a receiver's inbox.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Delivery<'a> {
    /// Sender `j`.
    pub from: usize,
    /// The receiver's weight `w_ij` for this sender.
    pub weight: f32,
    /// The encoded message.
    pub bytes: &'a [u8],
}

/// What a link holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Held {
    Nothing,
    /// The slot's own buffer (a [`Network::send`]).
    Own,
    /// The sender's broadcast buffer (a [`Network::broadcast`]).
    Broadcast,
}

#[derive(Debug, Clone)]
struct Slot {
    from: usize,
    weight: f32,
    buf: Vec<u8>,
    held: Held,
}

/// Byte-level network over a [`CommGraph`]: one reusable buffer per
/// directed link and one per sender for its broadcasts (a broadcast is
/// stored once and read by all its receivers); a newer delivery on a link
/// replaces an unread one (both are counted).
#[derive(Debug, Clone)]
pub struct Network {
    graph: CommGraph,
    /// `inbox[i][slot]` holds the last message from `neighbours(i)[slot]`.
    inbox: Vec<Vec<Slot>>,
    /// `sent[j]`: the last broadcast of agent `j`.
    sent: Vec<Vec<u8>>,
    stats: CommStats,
}

impl Network {
    /// Network over `graph`, with empty inboxes and zero statistics.
    pub fn new(graph: CommGraph) -> Self {
        let inbox = graph
            .neighbours
            .iter()
            .map(|l| {
                l.iter()
                    .map(|&(from, weight)| Slot {
                        from,
                        weight,
                        buf: Vec::new(),
                        held: Held::Nothing,
                    })
                    .collect()
            })
            .collect();
        let stats = CommStats::for_graph(&graph);
        Self {
            sent: vec![Vec::new(); graph.n_agents()],
            graph,
            inbox,
            stats,
        }
    }

    /// Network over the platoon chain of `n_agents`.
    pub fn chain(n_agents: usize) -> Self {
        Self::new(CommGraph::chain(n_agents))
    }

    /// The graph.
    pub fn graph(&self) -> &CommGraph {
        &self.graph
    }

    fn check_agent(&self, agent: usize) -> Result<(), LinkError> {
        let n_agents = self.graph.n_agents();
        if agent >= n_agents {
            return Err(LinkError::AgentOutOfRange { agent, n_agents });
        }
        Ok(())
    }

    /// Validate a message handed over by `from`; returns its parameter count.
    fn admit(&self, from: usize, bytes: &[u8]) -> Result<u64, LinkError> {
        self.check_agent(from)?;
        let h = wire::peek(bytes)?;
        if h.sender as usize != from {
            return Err(LinkError::SenderMismatch {
                from,
                claimed: h.sender,
            });
        }
        Ok(h.parameters)
    }

    /// Deliver `bytes` from `from` to `to` (`from` must be in `N_to`).
    pub fn send(&mut self, from: usize, to: usize, bytes: &[u8]) -> Result<(), LinkError> {
        self.check_agent(to)?;
        let params = self.admit(from, bytes)?;
        let slot = self.graph.neighbours[to]
            .iter()
            .position(|&(j, _)| j == from)
            .ok_or(LinkError::NoLink { from, to })?;
        let s = &mut self.inbox[to][slot];
        s.buf.clear();
        s.buf.extend_from_slice(bytes);
        s.held = Held::Own;
        self.stats
            .record_counts(from, to, bytes.len() as u64, params);
        Ok(())
    }

    /// Deliver `bytes` from `from` to every agent that listens to it
    /// (Algorithm 2: "send to all neighboring agents"). Returns the number
    /// of deliveries.
    pub fn broadcast(&mut self, from: usize, bytes: &[u8]) -> Result<usize, LinkError> {
        let params = self.admit(from, bytes)?;
        if !self.graph.receivers[from].is_empty() {
            let buf = &mut self.sent[from];
            buf.clear();
            buf.extend_from_slice(bytes);
        }
        Ok(self.mark_broadcast(from, bytes.len() as u64, params))
    }

    /// Point every receiver of `from` at its stored broadcast and count
    /// the deliveries; returns the number of receivers.
    fn mark_broadcast(&mut self, from: usize, nbytes: u64, params: u64) -> usize {
        let receivers = &self.graph.receivers[from];
        for &(to, slot) in receivers {
            self.inbox[to][slot].held = Held::Broadcast;
            self.stats.record_counts(from, to, nbytes, params);
        }
        receivers.len()
    }

    /// [`Network::broadcast`] of the bytes in `buf`, handed over instead
    /// of copied: the network keeps them and `buf` comes back empty (with
    /// the capacity of the sender's previous broadcast, for the next
    /// encode). On error nothing changes.
    pub fn broadcast_take(&mut self, from: usize, buf: &mut Vec<u8>) -> Result<usize, LinkError> {
        let params = self.admit(from, buf)?;
        let nbytes = buf.len() as u64;
        if !self.graph.receivers[from].is_empty() {
            std::mem::swap(&mut self.sent[from], buf);
        }
        buf.clear();
        Ok(self.mark_broadcast(from, nbytes, params))
    }

    /// Unread messages of agent `to`, in `N_to` order.
    pub fn inbox(&self, to: usize) -> Result<impl Iterator<Item = Delivery<'_>>, LinkError> {
        self.check_agent(to)?;
        Ok(self.inbox[to].iter().filter_map(|s| {
            self.held(s).map(|bytes| Delivery {
                from: s.from,
                weight: s.weight,
                bytes,
            })
        }))
    }

    /// The bytes a slot holds, if any.
    fn held<'a>(&'a self, s: &'a Slot) -> Option<&'a [u8]> {
        match s.held {
            Held::Nothing => None,
            Held::Own => Some(&s.buf),
            Held::Broadcast => self.sent.get(s.from).map(Vec::as_slice),
        }
    }

    /// The unread message from `from` to `to`, if any.
    pub fn recv(&self, to: usize, from: usize) -> Option<&[u8]> {
        self.inbox
            .get(to)?
            .iter()
            .find(|s| s.from == from && s.held != Held::Nothing)
            .and_then(|s| self.held(s))
    }

    /// Empty every inbox (buffers are kept for reuse).
    pub fn clear(&mut self) {
        for s in self.inbox.iter_mut().flatten() {
            s.held = Held::Nothing;
        }
    }

    /// The accounting so far.
    pub fn stats(&self) -> &CommStats {
        &self.stats
    }

    /// Zero the accounting.
    pub fn reset_stats(&mut self) {
        self.stats.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::comm::quant::{QuantizedTensor, Quantizer};
    use crate::comm::testutil::{LSTM_PARAMS, lstm_message, lstm_tensors, rng};
    use crate::comm::wire::{
        Coding, Message, Payload, TensorMsg, decode_into, encode, encode_into,
    };

    #[test]
    fn chain_graph() {
        let g = CommGraph::chain(4);
        assert_eq!(g.n_agents(), 4);
        assert_eq!(g.neighbours(0), &[(1, 1.0)]);
        assert_eq!(g.neighbours(2), &[(1, 1.0), (3, 1.0)]);
        assert_eq!(g.neighbours(9), &[]);
        assert_eq!(
            g.links(),
            vec![(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]
        );
        assert_eq!(g.weight(1, 2), Some(1.0));
        assert_eq!(g.weight(0, 2), None);
        assert!(CommGraph::chain(1).links().is_empty());
        assert_eq!(CommGraph::chain(8).links().len(), 14);
        assert_eq!(CommGraph::chain(0).n_agents(), 0);
    }

    #[test]
    fn graph_validation() {
        use LinkError::*;
        let e = |v: Vec<Vec<(usize, f32)>>| CommGraph::from_neighbours(v).unwrap_err();
        assert!(matches!(e(vec![vec![(0, 1.0)]]), SelfLoop { agent: 0 }));
        assert!(matches!(
            e(vec![vec![(1, 1.0)]]),
            AgentOutOfRange { agent: 1, .. }
        ));
        assert!(matches!(
            e(vec![vec![(1, 1.0), (1, 2.0)], vec![]]),
            DuplicateNeighbour { .. }
        ));
        assert!(matches!(
            e(vec![vec![(1, f32::NAN)], vec![]]),
            BadWeight { .. }
        ));
        // A directed graph: 1 listens to 0 only.
        let g = CommGraph::from_neighbours(vec![vec![], vec![(0, 0.5)]]).unwrap();
        assert_eq!(g.links(), vec![(0, 1)]);
    }

    fn small_msg(sender: u32, round: u64) -> Vec<u8> {
        let m = Message {
            sender,
            round,
            tensors: vec![TensorMsg::quantized(
                vec![3],
                QuantizedTensor {
                    n: 1,
                    r: 0.5,
                    levels: vec![1, 0, -1],
                },
            )],
        };
        encode(&m, Coding::Entropy).unwrap()
    }

    #[test]
    fn network_delivers_and_counts_bytes() {
        let mut net = Network::chain(3);
        let b1 = small_msg(1, 0);
        assert_eq!(net.broadcast(1, &b1).unwrap(), 2);
        let b0 = small_msg(0, 0);
        net.send(0, 1, &b0).unwrap();
        assert_eq!(net.recv(0, 1), Some(b1.as_slice()));
        assert_eq!(net.recv(2, 1), Some(b1.as_slice()));
        assert_eq!(net.recv(1, 2), None);
        let got: Vec<(usize, f32, Vec<u8>)> = net
            .inbox(1)
            .unwrap()
            .map(|d| (d.from, d.weight, d.bytes.to_vec()))
            .collect();
        assert_eq!(got, vec![(0, 1.0, b0.clone())]);

        let s = net.stats();
        assert_eq!(s.messages(), 3);
        let bytes = 2 * b1.len() as u64 + b0.len() as u64;
        assert_eq!(s.total_bytes(), bytes);
        assert_eq!(s.total_bits(), 8 * bytes);
        assert_eq!(s.parameters_sent(), 9);
        assert_eq!(s.full_precision_bits(), 9 * 32);
        assert!((s.bits_per_parameter() - 8.0 * bytes as f64 / 9.0).abs() < 1e-12);
        assert_eq!(s.agents()[1].messages_sent, 2);
        assert_eq!(s.agents()[1].bytes_sent, 2 * b1.len() as u64);
        assert_eq!(s.agents()[1].messages_received, 1);
        assert_eq!(s.agents()[2].bytes_received, b1.len() as u64);
        let l = s.links().iter().find(|l| (l.from, l.to) == (1, 2)).unwrap();
        assert_eq!((l.messages, l.bytes, l.parameters), (1, b1.len() as u64, 3));
        // Unused links are listed with zeros.
        assert_eq!(s.links().len(), 4);

        net.clear();
        assert_eq!(net.inbox(1).unwrap().count(), 0);
        assert_eq!(net.recv(0, 1), None);
        net.reset_stats();
        assert_eq!(net.stats().messages(), 0);
        assert_eq!(net.stats().links().len(), 4);
    }

    #[test]
    fn handed_over_broadcasts_deliver_what_copies_do() {
        let (mut copied, mut taken) = (Network::chain(3), Network::chain(3));
        for round in 0..3 {
            for from in 0..3u32 {
                let bytes = small_msg(from, round);
                copied.broadcast(from as usize, &bytes).unwrap();
                let mut buf = bytes.clone();
                let n = taken.broadcast_take(from as usize, &mut buf).unwrap();
                assert_eq!(n, if from == 1 { 2 } else { 1 });
                assert!(buf.is_empty());
            }
            for to in 0..3 {
                let a: Vec<_> = copied
                    .inbox(to)
                    .unwrap()
                    .map(|d| (d.from, d.bytes.to_vec()))
                    .collect();
                let b: Vec<_> = taken
                    .inbox(to)
                    .unwrap()
                    .map(|d| (d.from, d.bytes.to_vec()))
                    .collect();
                assert_eq!(a, b);
                assert!(!a.is_empty());
            }
        }
        assert_eq!(copied.stats().total_bytes(), taken.stats().total_bytes());
        assert_eq!(copied.stats().messages(), 12);
        assert_eq!(taken.stats().messages(), 12);
        // A rejected handover keeps the bytes with the caller.
        let mut wrong = small_msg(0, 9);
        assert!(taken.broadcast_take(1, &mut wrong).is_err());
        assert_eq!(wrong, small_msg(0, 9));
        assert_eq!(taken.stats().messages(), 12);
    }

    #[test]
    fn network_rejects_bad_handovers() {
        let mut net = Network::chain(3);
        let b0 = small_msg(0, 0);
        assert_eq!(
            net.send(0, 2, &b0),
            Err(LinkError::NoLink { from: 0, to: 2 })
        );
        assert_eq!(
            net.send(1, 0, &b0),
            Err(LinkError::SenderMismatch {
                from: 1,
                claimed: 0
            })
        );
        assert!(matches!(net.send(0, 1, &b0[..4]), Err(LinkError::Wire(_))));
        assert!(matches!(
            net.broadcast(5, &b0),
            Err(LinkError::AgentOutOfRange { .. })
        ));
        assert!(matches!(
            net.send(0, 7, &b0),
            Err(LinkError::AgentOutOfRange { .. })
        ));
        assert!(net.inbox(3).is_err());
        assert_eq!(net.stats().messages(), 0);
    }

    #[test]
    fn newest_delivery_wins_between_send_and_broadcast() {
        let mut net = Network::chain(3);
        let (a, b, c) = (small_msg(1, 1), small_msg(1, 2), small_msg(1, 3));
        net.broadcast(1, &a).unwrap();
        net.send(1, 0, &b).unwrap();
        assert_eq!(net.recv(0, 1), Some(b.as_slice()));
        assert_eq!(net.recv(2, 1), Some(a.as_slice()));
        net.broadcast(1, &c).unwrap();
        assert_eq!(net.recv(0, 1), Some(c.as_slice()));
        assert_eq!(net.recv(2, 1), Some(c.as_slice()));
        net.send(1, 2, &a).unwrap();
        let got: Vec<Vec<u8>> = (0..3)
            .flat_map(|i| {
                net.inbox(i)
                    .unwrap()
                    .map(|d| d.bytes.to_vec())
                    .collect::<Vec<_>>()
            })
            .collect();
        assert_eq!(got, vec![c.clone(), a.clone()]);
        assert_eq!(net.stats().messages(), 6);
    }

    #[test]
    fn buffers_are_reused() {
        let mut net = Network::chain(2);
        let b = small_msg(0, 1);
        net.send(0, 1, &b).unwrap();
        let p = net.recv(1, 0).unwrap().as_ptr();
        for round in 2..10 {
            net.clear();
            net.send(0, 1, &small_msg(0, round)).unwrap();
            assert_eq!(net.recv(1, 0).unwrap().as_ptr(), p);
        }
    }

    #[test]
    fn report_json_shape() {
        let mut s = CommStats::new();
        let b = small_msg(2, 0);
        assert_eq!(s.record(2, 5, &b).unwrap(), 3);
        assert!(s.record(2, 5, &b[1..]).is_err());
        let v: serde_json::Value = serde_json::to_value(&s).unwrap();
        for k in [
            "bits_per_parameter",
            "total_bits",
            "total_bytes",
            "parameters_sent",
            "full_precision_bits",
            "messages",
            "per_agent",
            "per_link",
        ] {
            assert!(v.get(k).is_some(), "missing {k}");
        }
        assert_eq!(v["total_bytes"], b.len() as u64);
        assert_eq!(v["messages"], 1);
        assert_eq!(v["per_link"][0]["from"], 2);
        assert_eq!(v["per_link"][0]["to"], 5);
        assert_eq!(v["per_link"][0]["bytes"], b.len() as u64);
        assert_eq!(v["per_agent"].as_array().unwrap().len(), 6);
        let back: CommReport = serde_json::from_value(v).unwrap();
        assert_eq!(back, s.report());
        // Empty statistics serialise without NaN.
        let e = serde_json::to_string(&CommStats::new()).unwrap();
        assert!(e.contains("\"bits_per_parameter\":0.0"), "{e}");
    }

    /// One QMACACC(1) round on a chain of 4 through bytes only, checked
    /// against the consensus term computed from the quantized tensors.
    #[test]
    fn qmacacc_round_through_the_network() {
        let n_agents = 4;
        let eps = 1e-3f32;
        let mut net = Network::chain(n_agents);
        let params: Vec<Vec<Vec<f32>>> = (0..n_agents)
            .map(|i| lstm_tensors(i as u64, false))
            .collect();
        let q = Quantizer::new(1).unwrap();
        let mut rngs: Vec<_> = (0..n_agents).map(|i| rng(1000 + i as u64)).collect();
        let mut own: Vec<Message> = Vec::new();
        let mut buf = Vec::new();
        for i in 0..n_agents {
            let mut m = lstm_message(&params[i], 1, 0);
            m.sender = i as u32;
            for (t, x) in m.tensors.iter_mut().zip(&params[i]) {
                if let Payload::Quantized(qt) = &mut t.payload {
                    q.quantize_into(x, &mut rngs[i], qt).unwrap();
                }
            }
            encode_into(&m, Coding::Entropy, &mut buf).unwrap();
            net.broadcast(i, &buf).unwrap();
            own.push(m);
        }
        let mut rx = Message::default();
        for i in 0..n_agents {
            // Receiver side: eps * sum_j w_ij (Q(x_j) - Q(x_i)), tensor 0 only.
            let mut acc = vec![0.0f32; 256 * 64];
            let mut deliveries = 0;
            for d in net.inbox(i).unwrap() {
                decode_into(d.bytes, &mut rx).unwrap();
                assert_eq!(rx, own[d.from]);
                let (Payload::Quantized(qj), Payload::Quantized(qi)) =
                    (&rx.tensors[0].payload, &own[i].tensors[0].payload)
                else {
                    panic!("quantized payload expected");
                };
                qj.add_scaled_to(eps * d.weight, &mut acc).unwrap();
                qi.add_scaled_to(-eps * d.weight, &mut acc).unwrap();
                deliveries += 1;
            }
            assert_eq!(deliveries, net.graph().neighbours(i).len());
            let Payload::Quantized(qi) = &own[i].tensors[0].payload else {
                unreachable!()
            };
            let xi = qi.dequantize();
            for (k, a) in acc.iter().enumerate() {
                let mut expect = 0.0f32;
                for &(j, w) in net.graph().neighbours(i) {
                    let Payload::Quantized(qj) = &own[j].tensors[0].payload else {
                        unreachable!()
                    };
                    expect += eps * w * (qj.dequantize_level(qj.levels[k]) - xi[k]);
                }
                assert!((a - expect).abs() <= 1e-6, "agent {i} k {k}");
            }
        }
        let s = net.stats();
        assert_eq!(s.messages(), 6);
        assert_eq!(s.parameters_sent(), 6 * LSTM_PARAMS as u64);
        assert!(s.bits_per_parameter() < 1.6, "{}", s.bits_per_parameter());
        let r = s.report();
        assert!(r.fraction_of_full_precision < 0.05);
    }
}
