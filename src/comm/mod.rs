//! Communication layer of MACACC / QMACACC (docs/model.md section 6; paper eqs. 9-11
//! and Algorithm 2).
//!
//! - [`quant`]: the unbiased stochastic quantizer `Q` (eqs. 9-11, with the
//!   paper's probabilities, not the reference code's complement; docs/model.md
//!   section 10 item 1).
//! - [`wire`]: versioned binary message format; quantized levels are
//!   run-length Golomb-Rice coded (the default: about 1 bit/parameter at
//!   n = 1, a few nanoseconds per parameter) or fixed-width packed;
//!   an adaptive binary range coder (kind 2) remains only as the
//!   run-length coder's fallback for extremely sparse tensors (see
//!   docs/comm.md for the measurement that retired it as a setting).
//! - [`channel`]: the V2V channel model (docs/channel.md): packet loss,
//!   latency and a shared medium between sender and receivers; perfect
//!   by default.
//! - [`link`]: communication graph, a byte-only [`link::Network`] between
//!   agents, and [`link::CommStats`] accounting counted from encoded bytes.
//!
//! A cargo-fuzz target for the decoder lives in `src/comm/fuzz/` (its own
//! workspace; run with `cargo +nightly fuzz run decode --fuzz-dir src/comm/fuzz`).

pub mod channel;
pub mod link;
pub mod quant;
pub mod step;
pub mod wire;

#[cfg(test)]
mod testutil;

pub use link::{CommGraph, CommReport, CommStats, Delivery, LinkError, Network};
pub use quant::{QuantError, QuantRule, QuantizedTensor, Quantizer, RangeMode};
pub use step::{LinkTraffic, StepTraffic};
pub use wire::{Coding, DecodeLimits, Message, Payload, TensorMsg, WireError};
