//! macacc: fully decentralised multi-agent reinforcement learning for
//! cooperative adaptive cruise control (CACC), after the MACACC paper.
//!
//! Layout: [`env`] the multi-agent environments and their inputs/rewards,
//! [`config`] the TOML configuration, [`simulate`] trajectories from given
//! actions, [`io`] atomic file writes.

pub mod algo;
pub mod comm;
pub mod config;
pub mod env;
pub mod eval;
pub mod io;
pub mod model;
pub mod nn;
pub mod report;
pub mod run;
pub mod simulate;
pub mod tensorboard;
pub mod tensorfile;
pub mod train;
