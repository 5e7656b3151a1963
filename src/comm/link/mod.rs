//! Communication graph, byte-level network and communication accounting
//! (docs/model.md section 6: "every message is encoded to bytes exactly as it would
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
//!
//! Files: [`graph`] (who listens to whom, with weights), [`stats`] (byte
//! and parameter counts per agent and link, and their report), [`network`]
//! (the byte-only delivery between agents).

mod graph;
mod network;
mod stats;
#[cfg(test)]
mod tests;

pub use graph::CommGraph;
pub use network::{Delivery, Network};
pub use stats::{AgentStats, CommReport, CommStats, LinkStats};

use super::wire::WireError;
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
