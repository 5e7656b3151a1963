//! Communication accounting counted from encoded bytes: per agent, per
//! link, and the report written into a run's results.

use super::CommGraph;
use crate::comm::wire::{self, WireError};
use serde::{Deserialize, Serialize, Serializer};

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
