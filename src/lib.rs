//! macacc: fully decentralised multi-agent reinforcement learning for
//! cooperative adaptive cruise control (CACC), after the MACACC paper.
//!
//! Layout: [`env`] the multi-agent environments and their inputs/rewards,
//! [`config`] the TOML configuration, [`simulate`] trajectories from given
//! actions, [`io`] atomic file writes.

pub mod config;
pub mod env;
pub mod io;
pub mod simulate;
