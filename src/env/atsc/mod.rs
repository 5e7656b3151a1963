//! Adaptive traffic-signal control (ATSC, docs/model.md section 9): the 5x5 grid of
//! signalised intersections in SUMO, one agent per intersection.
//!
//! [`network`] writes and builds the SUMO network (cached), [`process`]
//! runs SUMO, [`traci`] talks to it, [`simulate`] is
//! `macacc simulate --env atsc`, [`gui`] its replay in sumo-gui; `config` holds the settings, `programs`
//! the phases and signal programs, `metrics` the evaluation measures.
//! [`AtscEnv`] (in `environment`) is the [`crate::env::MultiAgentEnv`]:
//! agent `i` is intersection `nt{i+1}`, 5 actions (the phases of
//! [`PHASES`]), 12 observations (the waves of its controlled lanes), reward
//! minus the halting vehicles on them. A step is one TraCI round trip:
//! every signal runs a static program of ours (`control_programs`) in
//! which each change of phase is a yellow phase of `yellow_s` followed by
//! the new green, so SUMO itself switches from yellow to green, and the
//! step's one message carries a `setPhase` per changed signal and a 5 s
//! simulation step; its answer carries the subscribed detectors (150) and
//! the signals' phase indices and states (25). SUMO 1.15 drops the answers
//! of commands sent with a multi-second step, so the subscribed phase
//! indices confirm that every jump took effect. This simulates exactly
//! what setting the two parts' states over TraCI simulates (what the
//! reference does), with half the round trips and a quarter of the
//! commands at most.

mod config;
mod environment;
pub mod episodes;
pub mod gui;
mod metrics;
pub mod network;
pub mod process;
mod programs;
pub mod simulate;
pub mod traci;

use std::path::PathBuf;
use thiserror::Error;

use crate::check::RangeError;
use crate::env::EnvError;

pub use config::{AtscConfig, default_cache_dir};
pub use environment::AtscEnv;
pub use metrics::{EpisodeMetrics, Trip, parse_tripinfo};
pub use process::{time_plain_sumo, time_plain_sumo_with};
pub use programs::{N_ACTIONS, N_AGENTS, OBS_DIM, PHASES, replay_programs};

/// Errors of the ATSC environment (wrapped in [`EnvError::Simulator`] at
/// the trait boundary).
#[derive(Debug, Error)]
pub enum AtscError {
    #[error(
        "`{0}` was not found on PATH: the traffic-signal environment needs SUMO \
         (on Debian/Ubuntu: `apt-get install sumo`, which provides sumo and netconvert)"
    )]
    Missing(String),
    #[error(
        "`{0}` was not found on PATH: --gui replays the episode in SUMO's GUI \
         (on Debian/Ubuntu: `apt-get install sumo`, which provides sumo-gui)"
    )]
    MissingGui(String),
    #[error(
        "--gui needs an X display, but DISPLAY is not set: set it to your display \
         (e.g. DISPLAY=:0), or run on a virtual one with `xvfb-run -a macacc simulate ... --gui` \
         (on Debian/Ubuntu: `apt-get install xvfb xauth`)"
    )]
    NoDisplay,
    #[error("{0}")]
    Tool(String),
    #[error("SUMO's seed {0} is out of range: allowed 0..=2147483647 (SUMO takes a 32-bit int)")]
    Seed(u64),
    #[error(
        "SUMO exited ({status}) before accepting the TraCI connection; its log ({log}, removed with the episode's temporary directory) ended with:\n{tail}"
    )]
    Exited {
        status: String,
        log: PathBuf,
        tail: String,
    },
    // The log's tail is copied into the error because the episode's
    // temporary directory, the log with it, is gone once the error is read.
    #[error(
        "{source}; SUMO's log ({log}, removed with the episode's temporary directory) ended with:\n{tail}"
    )]
    Traci {
        source: traci::TraciError,
        log: PathBuf,
        tail: String,
    },
    #[error("SUMO's network is not the expected grid: {0}")]
    Network(String),
    #[error(transparent)]
    Config(#[from] RangeError),
}

impl From<AtscError> for EnvError {
    fn from(e: AtscError) -> Self {
        EnvError::Simulator(Box::new(e))
    }
}
