//! macacc: fully decentralised multi-agent reinforcement learning for
//! cooperative adaptive cruise control (CACC), after the MACACC paper.
//!
//! Layout: [`env`] the multi-agent environments, [`nn`] the small
//! hand-derived neural core, [`algo`] A2C and the algorithms built on it,
//! [`comm`] quantizer, wire codec and link accounting, [`config`] the TOML
//! configuration.

pub mod config;
pub mod env;
