//! The channel's settings, the `[channel]` table (docs/channel.md). The
//! default is the perfect channel: nothing lost, nothing late, no airtime
//! limit, so a configuration without the table keeps today's results.

use serde::{Deserialize, Serialize};

use super::PACKET_HEADER_BYTES;
use crate::check::{RangeError, positive, range_err, unit_interval};

/// Largest `mtu_bytes` accepted (a 16-bit length field).
pub const MAX_MTU_BYTES: u32 = 65_535;

/// Largest delay, jitter, age or queue setting accepted, in ticks: far
/// beyond any use, and small enough that tick arithmetic cannot overflow.
pub const MAX_TICKS: u32 = 1_000_000;

/// How packets are lost, independently on each directed link.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum Loss {
    /// Every packet arrives.
    #[default]
    None,
    /// Each packet is lost with probability `p`, independently.
    Independent { p: f64 },
    /// Gilbert-Elliott: a two-state Markov chain per link, stepped once per
    /// packet; a packet is lost with `loss_good` or `loss_bad` by the
    /// link's state, then the state moves (good to bad with
    /// `p_good_to_bad`, bad to good with `p_bad_to_good`).
    GilbertElliott {
        p_good_to_bad: f64,
        p_bad_to_good: f64,
        loss_good: f64,
        loss_bad: f64,
    },
}

impl Loss {
    /// The long-run packet loss rate (the chain's stationary average).
    pub fn stationary_loss(&self) -> f64 {
        match *self {
            Loss::None => 0.0,
            Loss::Independent { p } => p,
            Loss::GilbertElliott {
                p_good_to_bad,
                p_bad_to_good,
                loss_good,
                loss_bad,
            } => {
                let bad = stationary_bad(p_good_to_bad, p_bad_to_good);
                (1.0 - bad) * loss_good + bad * loss_bad
            }
        }
    }

    /// Whether no packet can be lost.
    pub fn is_lossless(&self) -> bool {
        match *self {
            Loss::None => true,
            Loss::Independent { p } => p == 0.0,
            Loss::GilbertElliott {
                p_good_to_bad,
                loss_good,
                loss_bad,
                ..
            } => {
                // The chain starts from its stationary law: it is never
                // in the bad state when it cannot enter it.
                loss_good == 0.0 && (loss_bad == 0.0 || p_good_to_bad == 0.0)
            }
        }
    }
}

/// The stationary probability of the bad state (0 when the chain never
/// leaves the good state it starts in).
pub fn stationary_bad(p_good_to_bad: f64, p_bad_to_good: f64) -> f64 {
    let s = p_good_to_bad + p_bad_to_good;
    if s == 0.0 { 0.0 } else { p_good_to_bad / s }
}

/// What a receiver does with a message older than the configured maximum
/// age.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stale {
    /// Use it, and report its age (counted late).
    #[default]
    Use,
    /// Discard it: a late arrival is dropped, and a held message is no
    /// longer returned once it is older than the maximum age.
    Drop,
}

/// What the shared medium does with packets that do not fit in a tick's
/// airtime.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Medium {
    /// No limit: airtime is counted, never enforced.
    #[default]
    Unlimited,
    /// Wait for a later tick (at most `queue_ticks` after sending).
    Queue,
    /// Drop the message whose packet does not fit.
    Drop,
}

/// The `[channel]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChannelConfig {
    /// Largest packet on air, the per-packet header included.
    pub mtu_bytes: u32,
    /// Packet loss.
    pub loss: Loss,
    /// Fixed delay and the most extra (uniform) delay of per-step
    /// messages, in control steps.
    pub delay_steps: u32,
    pub jitter_steps: u32,
    /// The same for consensus messages, in consensus rounds.
    pub delay_rounds: u32,
    pub jitter_rounds: u32,
    /// What happens to a message older than its maximum age.
    pub stale: Stale,
    /// The oldest a message may be and still count as on time, in steps
    /// and in rounds (0: only a message of the current tick is on time).
    pub max_age_steps: u32,
    pub max_age_rounds: u32,
    /// The radio's data rate, the capacity of the shared medium: a
    /// packet's airtime is its bits over this rate.
    pub rate_bps: f64,
    /// Vehicles within this many platoon positions of a sender hear it and
    /// share its airtime; absent: every vehicle shares one medium.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range: Option<u32>,
    /// Whether the airtime of a tick is enforced, and how.
    pub medium: Medium,
    /// With `medium = "queue"`: a message not fully on air this many ticks
    /// after it was sent is dropped.
    pub queue_ticks: u32,
    /// What a receiver reads of a neighbour whose per-step message did not
    /// arrive: the last one it received (`"hold"`) or zeros (`"zeros"`).
    pub missing: super::relay::Missing,
    /// Whether each agent's input also holds the age of every neighbour's
    /// state it reads (a network input per neighbour; changes the network,
    /// so a run evaluates with the setting it trained with).
    pub age_input: bool,
}

impl Default for ChannelConfig {
    fn default() -> Self {
        Self {
            mtu_bytes: 1500,
            loss: Loss::None,
            delay_steps: 0,
            jitter_steps: 0,
            delay_rounds: 0,
            jitter_rounds: 0,
            stale: Stale::Use,
            max_age_steps: 0,
            max_age_rounds: 0,
            rate_bps: 6e6,
            range: None,
            medium: Medium::Unlimited,
            queue_ticks: 10,
            missing: super::relay::Missing::Hold,
            age_input: false,
        }
    }
}

impl ChannelConfig {
    /// The channel's short description (a column's header).
    pub fn describe(&self) -> String {
        let c = self;
        let mut parts = Vec::new();
        match c.loss {
            Loss::None => {}
            Loss::Independent { p } => parts.push(format!("{:.0}% loss", 100.0 * p)),
            Loss::GilbertElliott { .. } => parts.push(format!(
                "{:.0}% burst loss",
                100.0 * c.loss.stationary_loss()
            )),
        }
        if c.delay_steps > 0 || c.delay_rounds > 0 {
            parts.push(format!(
                "delay {} steps / {} rounds",
                c.delay_steps, c.delay_rounds
            ));
        }
        if c.medium != Medium::Unlimited {
            parts.push(format!("{} Mbit/s {:?}", c.rate_bps / 1e6, c.medium).to_lowercase());
        }
        if parts.is_empty() {
            "lossless".into()
        } else {
            parts.join(", ")
        }
    }

    /// Whether this is the default configuration (not written to a run's
    /// `config.toml`, so files keep their form).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Reject out-of-range values, naming the key and what is allowed.
    pub fn validate(&self) -> Result<(), RangeError> {
        let min_mtu = PACKET_HEADER_BYTES as u32 + 1;
        if !(min_mtu..=MAX_MTU_BYTES).contains(&self.mtu_bytes) {
            return Err(range_err(
                "channel.mtu_bytes",
                self.mtu_bytes,
                "an integer in 49..=65535 (the 48-byte packet header plus at least one payload byte)",
            ));
        }
        match self.loss {
            Loss::None => {}
            Loss::Independent { p } => unit_interval("channel.loss.p", p)?,
            Loss::GilbertElliott {
                p_good_to_bad,
                p_bad_to_good,
                loss_good,
                loss_bad,
            } => {
                unit_interval("channel.loss.p_good_to_bad", p_good_to_bad)?;
                unit_interval("channel.loss.p_bad_to_good", p_bad_to_good)?;
                unit_interval("channel.loss.loss_good", loss_good)?;
                unit_interval("channel.loss.loss_bad", loss_bad)?;
            }
        }
        for (key, v) in [
            ("channel.delay_steps", self.delay_steps),
            ("channel.jitter_steps", self.jitter_steps),
            ("channel.delay_rounds", self.delay_rounds),
            ("channel.jitter_rounds", self.jitter_rounds),
            ("channel.max_age_steps", self.max_age_steps),
            ("channel.max_age_rounds", self.max_age_rounds),
            ("channel.queue_ticks", self.queue_ticks),
        ] {
            if v > MAX_TICKS {
                return Err(range_err(key, v, "an integer in 0..=1000000"));
            }
        }
        positive("channel.rate_bps", self.rate_bps)?;
        if self.range == Some(0) {
            return Err(range_err(
                "channel.range",
                0,
                "an integer >= 1 (platoon positions), or absent for one medium shared by every vehicle",
            ));
        }
        Ok(())
    }
}
