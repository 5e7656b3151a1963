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
//! Each algorithm's file holds its whole difference from the base and its
//! [`Describe`] (names, settings family); the only place that names every
//! algorithm is the one `algorithms!` line each has below.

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
pub mod v2v;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

use crate::env::MultiAgentEnv;
use independent::IndependentTeam;
use msgteam::MessageTeam;
use team::{Team, TeamSpec};

/// What each algorithm's own file says about it, beyond its mechanics:
/// its names and the family of the reference code's settings it takes.
pub trait Describe {
    /// The CLI and file name (`train.algorithm`).
    const NAME: &'static str;
    /// Other names read as this algorithm (never written).
    const ALIASES: &'static [&'static str] = &[];
    /// The paper's name.
    const PAPER_NAME: &'static str;
    /// The reference code's reward settings it takes (docs/model.md
    /// section 3).
    const REWARD: RewardFamily;
    /// Whether its consensus round takes the step size `eps_c` (eq. 8).
    const STEP_SIZE: bool = false;
    /// The paper's name of a run with `quantize` levels (QMACACC(n)).
    fn paper_name(_quantize: u32) -> String {
        Self::PAPER_NAME.into()
    }
}

/// Which of the reference code's reward settings an algorithm takes: the
/// configuration maps a family and an experiment to the spatial discount
/// `coop_gamma` and the reward scale (docs/model.md sections 3 and 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RewardFamily {
    /// Independent learners with the neighbours' observations (IA2C).
    Independent,
    /// Independent learners with fingerprints (FPrint).
    Fingerprint,
    /// Learners that agree through a consensus round (MACACC, ConseNet).
    Consensus,
    /// Learners trained through per-step messages (NeurComm, CommNet,
    /// DIAL).
    Communicating,
}

/// Declares [`Algorithm`] from one line per algorithm: its variant, the
/// type in its own file, and its kind of team (`independent`: an
/// [`independent::Independent`]; `message`: a [`msgnet::MessageAlgo`]).
/// Adding an algorithm is its file, one line here, and its digest.
macro_rules! algorithms {
    ($($variant:ident => $ty:path, $kind:ident;)+) => {
        /// The algorithms of the paper.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Algorithm {
            $(#[doc = concat!("See [`", stringify!($ty), "`].")] $variant,)+
        }

        impl Algorithm {
            /// Every algorithm, in CLI order.
            pub const ALL: &'static [Algorithm] = &[$(Algorithm::$variant,)+];

            /// The CLI / file name.
            pub fn name(self) -> &'static str {
                match self { $(Algorithm::$variant => <$ty as Describe>::NAME,)+ }
            }

            /// Names also read as this algorithm.
            pub fn aliases(self) -> &'static [&'static str] {
                match self { $(Algorithm::$variant => <$ty as Describe>::ALIASES,)+ }
            }

            /// The paper's name (QMACACC(n) for MACACC with `quantize = n > 0`).
            pub fn paper_name(self, quantize: u32) -> String {
                match self { $(Algorithm::$variant => <$ty as Describe>::paper_name(quantize),)+ }
            }

            /// The reference code's reward settings it takes.
            pub fn reward_family(self) -> RewardFamily {
                match self { $(Algorithm::$variant => <$ty as Describe>::REWARD,)+ }
            }

            /// Whether its consensus takes the step size `eps_c`.
            pub fn has_step_size(self) -> bool {
                match self { $(Algorithm::$variant => <$ty as Describe>::STEP_SIZE,)+ }
            }

            /// Whether the algorithm trains through per-step messages (its
            /// agents are not decentralised learners: one gradient-norm
            /// clip for all).
            pub fn trains_through_messages(self) -> bool {
                match self { $(Algorithm::$variant => algorithms!(@through $kind),)+ }
            }

            /// What each agent observes from the environment (docs/model.md
            /// section 2; the message-passing algorithms get their
            /// neighbours' states through their messages), for tools that
            /// build agent inputs outside a team (e.g. the Python
            /// environment).
            pub fn input_kind(self) -> inputs::InputKind {
                match self { $(Algorithm::$variant => algorithms!(@input $kind, $ty),)+ }
            }

            /// A freshly initialised team of this algorithm for `env`.
            pub fn build_team(
                self,
                env: &dyn MultiAgentEnv,
                spec: &TeamSpec,
            ) -> Result<Box<dyn Team>, String> {
                Ok(match self { $(Algorithm::$variant => algorithms!(@team $kind, $ty, env, spec),)+ })
            }
        }
    };
    (@through independent) => { false };
    (@through message) => { true };
    (@input independent, $ty:path) => { independent::Independent::input($ty) };
    (@input message, $ty:path) => { inputs::InputKind::Own };
    (@team independent, $ty:path, $env:ident, $spec:ident) => {
        Box::new(IndependentTeam::new($ty, $env, $spec)?)
    };
    (@team message, $ty:path, $env:ident, $spec:ident) => {
        Box::new(MessageTeam::new($ty, $env, $spec)?)
    };
}

algorithms! {
    Macacc => macacc::Macacc, independent;
    Ia2c => ia2c::Ia2c, independent;
    Fprint => fprint::Fprint, independent;
    Consensus => consenet::ConseNet, independent;
    Neurcomm => neurcomm::NeurComm, message;
    Commnet => commnet::CommNet, message;
    Dial => dial::Dial, message;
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
            .iter()
            .copied()
            .find(|a| a.name() == s || a.aliases().contains(&s))
            .ok_or_else(|| {
                let names: Vec<String> = Algorithm::ALL
                    .iter()
                    .map(|a| match a.aliases() {
                        [] => a.name().to_string(),
                        al => format!("{} (also {})", a.name(), al.join(", ")),
                    })
                    .collect();
                format!("unknown algorithm `{s}`: allowed {}", names.join(", "))
            })
    }
}

impl Serialize for Algorithm {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Algorithm {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// What each agent of `algorithm` observes (see [`Algorithm::input_kind`]).
pub fn input_kind(algorithm: Algorithm) -> inputs::InputKind {
    algorithm.input_kind()
}

/// `algorithm`'s freshly initialised team for `env` (see
/// [`Algorithm::build_team`]).
pub fn build_team(
    algorithm: Algorithm,
    env: &dyn MultiAgentEnv,
    spec: &TeamSpec,
) -> Result<Box<dyn Team>, String> {
    algorithm.build_team(env, spec)
}
