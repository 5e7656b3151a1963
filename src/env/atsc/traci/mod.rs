//! A small TraCI client (SUMO's remote-control protocol): [`codec`] turns
//! the commands the traffic-signal environment sends and the answers it
//! reads into bytes and back; [`Session`] drives them over any
//! `Read + Write` stream, [`Client`] being the TCP one.
//!
//! Only what the environment needs is implemented: the version check,
//! batched traffic-light set commands sent in one message with the
//! simulation step, `getControlledLanes` / id lists, variable subscriptions
//! (read from the step answer), close.

use std::time::Duration;
use thiserror::Error;

pub mod codec;
mod session;

pub use codec::{Domain, Var};
pub use session::{Client, Session, SubId, Subscription};

/// The TraCI API version SUMO 1.15 speaks (`TRACI_VERSION` in its
/// TraCIConstants.h); SUMO 1.9 to 1.15 answer 20 as well.
pub(crate) const API_VERSION: i32 = 20;

/// What went wrong on the TraCI link.
#[derive(Debug, Error)]
pub enum TraciError {
    #[error("TraCI I/O error: {0}")]
    Io(#[from] std::io::Error),
    #[error("TraCI: SUMO did not answer within {0:?}")]
    Timeout(Duration),
    #[error("TraCI: SUMO closed the connection")]
    Closed,
    #[error("TraCI protocol violation: truncated data (needed {needed} more bytes at offset {at})")]
    Truncated { at: usize, needed: usize },
    #[error(
        "TraCI protocol violation: message length {len} outside 4..={}",
        session::MAX_MESSAGE
    )]
    MessageLength { len: usize },
    #[error("TraCI protocol violation: {0}")]
    Malformed(String),
    #[error("TraCI: SUMO answered command 0x{cmd:02x} with {kind}: {message}")]
    Status {
        cmd: u8,
        kind: &'static str,
        message: String,
    },
    #[error(
        "TraCI: SUMO speaks API version {got} ({version}); this client needs {API_VERSION} (SUMO 1.15)"
    )]
    Version { got: i32, version: String },
}
