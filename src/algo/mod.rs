//! The learners: the A2C core and the paper's algorithms built on it, for
//! any [`MultiAgentEnv`].
//!
//! - [`a2c`]: the core every algorithm shares (loss, heads and the
//!   critic's input, rollout buffer and returns, checkpoint types);
//!   [`returns`] the discounted returns.
//! - [`team`]: the one learner interface, [`team::Team`] (and the greedy
//!   [`team::Policy`]), that the trainer drives.
//! - Independent learners ([`independent`]: agents exchange nothing per
//!   step): [`net`] one agent's actor-critic network, [`agent`] its
//!   learner, [`inputs`] what it observes; the algorithms [`ia2c`],
//!   [`fprint`], [`macacc`], [`consenet`], and [`consensus`], the
//!   parameter-message machinery of the last two.
//! - Message-passing learners ([`msgteam`]: agents exchange messages every
//!   step and are trained through them): [`msgnet`] their networks and the
//!   backward pass through the messages; the algorithms [`neurcomm`],
//!   [`commnet`], [`dial`].
//!
//! Each algorithm's file holds its whole difference from the base; the
//! only place that names every algorithm is [`build_team`].

pub mod a2c;
pub mod agent;
pub mod commnet;
pub mod consenet;
pub mod consensus;
pub mod dial;
pub mod fprint;
pub mod ia2c;
pub mod independent;
pub mod inputs;
pub mod macacc;
pub mod msgnet;
pub mod msgteam;
pub mod net;
pub mod neurcomm;
pub mod returns;
pub mod team;
pub mod trace;

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::env::MultiAgentEnv;
use independent::IndependentTeam;
use msgteam::MessageTeam;
use team::{Team, TeamSpec};

/// The algorithms of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Independent A2C with neighbour observations (shared actor-critic trunk).
    Ia2c,
    /// IA2C plus the neighbours' fingerprints (previous action probabilities).
    Fprint,
    /// MACACC / QMACACC(n): separate actor and critic, critic consensus over
    /// (quantized) messages.
    Macacc,
    /// ConseNet: own observation only, neighbourhood mean of the recurrent layer.
    /// Written `consensus` (the name run directories hold); `consenet`, the
    /// paper's name, is read as well.
    #[serde(alias = "consenet")]
    Consensus,
    /// NeurComm: neighbours' states, fingerprints and hidden states, trained
    /// through the messages.
    Neurcomm,
    /// CommNet: the mean of the neighbours' hidden states added to the input.
    Commnet,
    /// DIAL: neighbours' hidden states and the own previous greedy action.
    Dial,
}

impl Algorithm {
    /// Every algorithm, in CLI order.
    pub const ALL: [Algorithm; 7] = [
        Algorithm::Macacc,
        Algorithm::Ia2c,
        Algorithm::Fprint,
        Algorithm::Consensus,
        Algorithm::Neurcomm,
        Algorithm::Commnet,
        Algorithm::Dial,
    ];

    /// The CLI / file name.
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Ia2c => "ia2c",
            Algorithm::Fprint => "fprint",
            Algorithm::Macacc => "macacc",
            Algorithm::Consensus => "consensus",
            Algorithm::Neurcomm => "neurcomm",
            Algorithm::Commnet => "commnet",
            Algorithm::Dial => "dial",
        }
    }

    /// The paper's name (QMACACC(n) for MACACC with `quantize = n > 0`).
    pub fn paper_name(self, quantize: u32) -> String {
        match self {
            Algorithm::Macacc if quantize > 0 => format!("QMACACC({quantize})"),
            Algorithm::Macacc => "MACACC".into(),
            Algorithm::Ia2c => "IA2C".into(),
            Algorithm::Fprint => "FPrint".into(),
            Algorithm::Consensus => "ConseNet".into(),
            Algorithm::Neurcomm => "NeurComm".into(),
            Algorithm::Commnet => "CommNet".into(),
            Algorithm::Dial => "DIAL".into(),
        }
    }

    /// Whether the algorithm trains through per-step messages (its agents
    /// are not decentralised learners: one gradient-norm clip for all).
    pub fn trains_through_messages(self) -> bool {
        matches!(
            self,
            Algorithm::Neurcomm | Algorithm::Commnet | Algorithm::Dial
        )
    }
}

impl fmt::Display for Algorithm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Algorithm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        // The paper's name of ConseNet, beside the historical `consensus`.
        if s == "consenet" {
            return Ok(Algorithm::Consensus);
        }
        Algorithm::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Algorithm::ALL.iter().map(|a| a.name()).collect();
                format!(
                    "unknown algorithm `{s}`: allowed {} (ConseNet is also accepted as consenet)",
                    names.join(", ")
                )
            })
    }
}

/// What each agent of `algorithm` observes from the environment (docs/model.md
/// section 2; the message-passing algorithms get their neighbours'
/// states through their messages), for tools that build agent inputs
/// outside a team (e.g. the Python environment).
pub fn input_kind(algorithm: Algorithm) -> inputs::InputKind {
    use independent::Independent;
    match algorithm {
        Algorithm::Ia2c => ia2c::Ia2c.input(),
        Algorithm::Fprint => fprint::Fprint.input(),
        Algorithm::Macacc => macacc::Macacc.input(),
        Algorithm::Consensus => consenet::ConseNet.input(),
        Algorithm::Neurcomm | Algorithm::Commnet | Algorithm::Dial => inputs::InputKind::Own,
    }
}

/// The one constructor that names every algorithm: `algorithm`'s freshly
/// initialised team for `env`.
pub fn build_team(
    algorithm: Algorithm,
    env: &dyn MultiAgentEnv,
    spec: &TeamSpec,
) -> Result<Box<dyn Team>, String> {
    Ok(match algorithm {
        Algorithm::Ia2c => Box::new(IndependentTeam::new(ia2c::Ia2c, env, spec)),
        Algorithm::Fprint => Box::new(IndependentTeam::new(fprint::Fprint, env, spec)),
        Algorithm::Macacc => Box::new(IndependentTeam::new(macacc::Macacc, env, spec)),
        Algorithm::Consensus => Box::new(IndependentTeam::new(consenet::ConseNet, env, spec)),
        Algorithm::Neurcomm => Box::new(MessageTeam::new(neurcomm::NeurComm, env, spec)?),
        Algorithm::Commnet => Box::new(MessageTeam::new(commnet::CommNet, env, spec)?),
        Algorithm::Dial => Box::new(MessageTeam::new(dial::Dial, env, spec)?),
    })
}
