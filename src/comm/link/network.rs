//! The byte-only network between agents: one reusable buffer per link or
//! per sender, and the statistics of what it delivered.

use super::{CommGraph, CommStats, LinkError};
use crate::comm::wire;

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
