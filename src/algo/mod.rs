//! The A2C core (SPEC section 5) and the algorithms built on it.
//!
//! [`net`] is one agent's actor-critic network, [`agent`] the decentralised
//! learner that owns it (rollout buffer, update, optimizer, RNG), [`returns`]
//! the discounted returns, [`team`] the greedy joint policy. Every algorithm
//! is that base A2C agent plus its own difference: [`ia2c`] (neighbour
//! observations, shared trunk), [`fprint`] (neighbours' fingerprints through a
//! second encoder), [`macacc`] (separate critic, critic consensus over
//! quantized messages), [`consenet`] (neighbourhood mean of the recurrent
//! layer); [`consensus`] is the message machinery the last two share.

pub mod agent;
pub mod commnet;
pub mod consenet;
pub mod consensus;
pub mod dial;
pub mod fprint;
pub mod ia2c;
pub mod macacc;
pub mod msgnet;
pub mod msgteam;
pub mod net;
pub mod neurcomm;
pub mod returns;
pub mod team;

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::env::MultiAgentEnv;
use crate::env::cacc::Scenario;
use crate::env::obs::{InputKind, input_dim};
use crate::nn::ParamLayout;
use msgnet::{MsgKind, MsgNet};
use net::{AgentNet, NetShape};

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

    /// The message architecture of the communicating baselines.
    pub fn msg_kind(self) -> Option<MsgKind> {
        match self {
            Algorithm::Neurcomm => Some(MsgKind::NeurComm),
            Algorithm::Commnet => Some(MsgKind::CommNet),
            Algorithm::Dial => Some(MsgKind::Dial),
            _ => None,
        }
    }

    /// What each agent observes (SPEC section 2).
    pub fn input_kind(self) -> InputKind {
        match self {
            Algorithm::Ia2c | Algorithm::Macacc => InputKind::WithNeighbours,
            Algorithm::Fprint => InputKind::WithFingerprints,
            Algorithm::Consensus => InputKind::Own,
            // Their neighbours' states arrive in the step messages.
            Algorithm::Neurcomm | Algorithm::Commnet | Algorithm::Dial => InputKind::Own,
        }
    }

    /// The reference's spatial reward discount gamma_c (SPEC section 3).
    pub fn reference_coop_gamma(self, scenario: Scenario) -> f64 {
        match (self, scenario) {
            (Algorithm::Ia2c, Scenario::Catchup) => 1.0,
            (Algorithm::Ia2c, Scenario::Slowdown) => 0.0,
            (Algorithm::Fprint, Scenario::Catchup) => 1.0,
            (Algorithm::Fprint, Scenario::Slowdown) => 0.9,
            (Algorithm::Macacc | Algorithm::Consensus, _) => 0.0,
            (Algorithm::Neurcomm | Algorithm::Commnet | Algorithm::Dial, _) => 1.0,
        }
    }

    /// The consensus rule of the algorithm, if it has one (SPEC section 6).
    pub fn consensus_rule(self, eps_c: f64) -> Option<consensus::Rule> {
        match self {
            Algorithm::Macacc => Some(consensus::Rule::Macacc {
                eps_c: eps_c as f32,
            }),
            Algorithm::Consensus => Some(consensus::Rule::Mean),
            _ => None,
        }
    }

    /// The reference's reward normalisation (SPEC section 3).
    pub fn reference_reward_norm(self) -> f64 {
        if self.msg_kind().is_some() {
            5000.0
        } else {
            800.0
        }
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
        Algorithm::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Algorithm::ALL.iter().map(|a| a.name()).collect();
                format!("unknown algorithm `{s}`: allowed {}", names.join(", "))
            })
    }
}

/// Agent `i`'s network for `algorithm` in `env`, with hidden sizes
/// `n_fc`, `n_lstm` (SPEC section 4).
pub fn agent_net(
    algorithm: Algorithm,
    env: &impl MultiAgentEnv,
    i: usize,
    n_fc: usize,
    n_lstm: usize,
) -> AgentNet {
    let n_nbr = env.neighbors(i).len();
    let n_a = env.n_actions(i);
    let kind = algorithm.input_kind();
    let (names, n_fp) = match algorithm {
        Algorithm::Ia2c => (ia2c::layer_names(i), 0),
        Algorithm::Fprint => (fprint::layer_names(i, n_nbr > 0), n_nbr * n_a),
        Algorithm::Macacc => (macacc::layer_names(i), 0),
        Algorithm::Consensus => (consenet::layer_names(i), 0),
        // Not an independent learner: see [`team_nets`].
        Algorithm::Neurcomm | Algorithm::Commnet | Algorithm::Dial => (consenet::layer_names(i), 0),
    };
    let shape = NetShape {
        n_in: input_dim(env, i, kind),
        n_fp,
        n_a,
        n_nbr,
        n_fc,
        n_lstm,
    };
    AgentNet::new(shape, &names)
}

/// Every agent's network.
pub fn agent_nets(
    algorithm: Algorithm,
    env: &impl MultiAgentEnv,
    n_fc: usize,
    n_lstm: usize,
) -> Vec<AgentNet> {
    (0..env.n_agents())
        .map(|i| agent_net(algorithm, env, i, n_fc, n_lstm))
        .collect()
}

/// Every agent's network of a team: independent learners' actor-critics,
/// or the message-passing networks of NeurComm, CommNet and DIAL.
#[derive(Debug, Clone)]
pub enum TeamNets {
    Independent(Vec<AgentNet>),
    Message(Vec<MsgNet>),
}

impl TeamNets {
    /// Every agent's parameter layout.
    pub fn layouts(&self) -> Vec<&ParamLayout> {
        match self {
            TeamNets::Independent(n) => n.iter().map(AgentNet::layout).collect(),
            TeamNets::Message(n) => n.iter().map(MsgNet::layout).collect(),
        }
    }
}

/// The networks of `algorithm`'s team in `env` (SPEC section 4).
pub fn team_nets(
    algorithm: Algorithm,
    env: &impl MultiAgentEnv,
    n_fc: usize,
    n_lstm: usize,
) -> TeamNets {
    match algorithm.msg_kind() {
        Some(kind) => TeamNets::Message(msgteam::msg_nets(kind, env, n_fc, n_lstm)),
        None => TeamNets::Independent(agent_nets(algorithm, env, n_fc, n_lstm)),
    }
}

/// The greedy team of `nets` with `params` (one vector per agent).
pub fn greedy_team(
    algorithm: Algorithm,
    env: &impl MultiAgentEnv,
    nets: TeamNets,
    params: Vec<Vec<f32>>,
) -> team::GreedyTeam {
    match nets {
        TeamNets::Independent(n) => team::GreedyTeam::new(env, algorithm.input_kind(), n, params),
        TeamNets::Message(n) => team::GreedyTeam::message(msgteam::MsgGreedy::new(n, params, env)),
    }
}
