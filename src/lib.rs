//! macacc: fully decentralised multi-agent reinforcement learning for
//! cooperative adaptive cruise control (CACC), after the MACACC paper.
//!
//! Modules, in dependency order: [`check`] range checks of settings;
//! [`env`] the multi-agent environments (the platoon, the training
//! reward); [`nn`] the neural core; [`comm`] quantizer, wire codec, links
//! and accounting; [`algo`] the learners (the A2C core, the `Team`
//! interface, the seven algorithms); [`config`] the TOML configuration;
//! [`train`] training and run directories; [`eval`] evaluation; [`run`]
//! opening run directories; [`model`] and [`tensorfile`] safetensors
//! files; [`simulate`] trajectories as CSV; [`bench`] training speed;
//! [`io`] atomic file writes. The command line (`src/main.rs`, `src/cli/`)
//! and the Python package call the requests of [`train::request`],
//! [`eval::request`], [`simulate`] and [`bench`] (their shared spelling of
//! arguments: [`request`]); argument parsing is the binary's alone.

pub mod algo;
pub mod bench;
pub mod check;
pub mod comm;
pub mod config;
pub mod env;
pub mod eval;
pub mod io;
pub mod model;
pub mod nn;
pub mod procs;
pub mod report;
pub mod request;
pub mod run;
pub mod simulate;
pub mod sweep;
pub mod tensorboard;
pub mod tensorfile;
pub mod train;
