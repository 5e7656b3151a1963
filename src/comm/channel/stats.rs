//! What the channel did, per directed link and per sender, as it goes into
//! `comm.json` (docs/channel.md, "Statistics").

use serde::{Deserialize, Serialize};

use super::config::Medium;
use super::{Clock, Flow};

/// Ages beyond this many ticks share the histogram's last bin.
pub const AGE_BINS: usize = 32;

/// Message ages at arrival (arrival tick minus send tick), in ticks.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AgeSummary {
    /// `counts[a]`: messages that arrived `a` ticks after they were sent;
    /// the last bin holds every age `>= AGE_BINS - 1`. Only as long as
    /// the oldest age seen needs.
    pub counts: Vec<u64>,
    /// Messages counted.
    pub messages: u64,
    /// Sum, mean and largest age (exact, not binned; the sum keeps
    /// merged reports exact).
    pub sum: u64,
    pub mean: f64,
    pub max: u64,
}

impl AgeSummary {
    pub(super) fn record(&mut self, age: u64) {
        let bin = (age as usize).min(AGE_BINS - 1);
        if self.counts.len() <= bin {
            self.counts.resize(bin + 1, 0);
        }
        self.counts[bin] += 1;
        self.messages += 1;
        self.sum += age;
        self.max = self.max.max(age);
        self.mean = self.sum as f64 / self.messages as f64;
    }

    fn merge(&mut self, b: &AgeSummary) {
        if self.counts.len() < b.counts.len() {
            self.counts.resize(b.counts.len(), 0);
        }
        for (x, y) in self.counts.iter_mut().zip(&b.counts) {
            *x += y;
        }
        self.messages += b.messages;
        self.sum += b.sum;
        self.max = self.max.max(b.max);
        self.mean = if self.messages == 0 {
            0.0
        } else {
            self.sum as f64 / self.messages as f64
        };
    }
}

/// One directed link `from -> to`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ChannelLinkStats {
    pub from: usize,
    pub to: usize,
    /// Messages handed to the link (a broadcast counts on each of its links).
    pub messages_sent: u64,
    /// Messages that arrived whole and were handed to the receiver.
    pub messages_delivered: u64,
    /// Messages of which at least one packet was lost.
    pub messages_lost: u64,
    /// Messages that arrived older than the maximum age (delivered under
    /// `stale = "use"`, dropped under `"drop"`).
    pub messages_late: u64,
    /// Late messages discarded (`stale = "drop"`).
    pub messages_dropped_stale: u64,
    /// Messages the medium dropped for lack of airtime (`medium = "drop"`,
    /// or still queued after `queue_ticks`).
    pub messages_dropped_medium: u64,
    /// Messages that arrived after a newer one from the same sender (the
    /// receiver keeps the newer).
    pub messages_obsolete: u64,
    /// Packets that went on air for this link, lost ones included.
    pub packets_sent: u64,
    pub packets_lost: u64,
    /// Packets of late messages.
    pub packets_late: u64,
    /// Bytes of those packets, headers included.
    pub bytes_on_air: u64,
    /// Their airtime at `rate_bps`, and its share of the elapsed time (a
    /// broadcast's airtime counts on every one of its links).
    pub airtime_seconds: f64,
    pub airtime_share: f64,
    /// Ages of the messages that arrived (delivered, late or obsolete).
    pub age: AgeSummary,
}

/// One vehicle: what it put on air and how busy its medium was.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AgentAirtime {
    pub agent: usize,
    /// Transmissions (a broadcast is one) and their packets and bytes.
    pub transmissions: u64,
    pub packets_on_air: u64,
    pub bytes_on_air: u64,
    /// Its own airtime and that airtime's share of the elapsed time.
    pub airtime_seconds: f64,
    pub airtime_share: f64,
    /// The share of time its medium was busy: the airtime of every sender
    /// within range of it (itself included) over the elapsed time.
    pub busy_share: f64,
    /// The busiest single tick: that tick's heard airtime over the tick's
    /// length (above 1: the tick's traffic does not fit in it).
    pub busiest_tick_share: f64,
}

/// The channel's statistics, as `comm.json` records them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelReport {
    pub flow: Flow,
    pub clock: Clock,
    pub tick_seconds: f64,
    /// Ticks from the first message to the last delivery.
    pub ticks: u64,
    pub rate_bps: f64,
    pub mtu_bytes: u32,
    pub header_bytes: u32,
    pub medium: Medium,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range: Option<u32>,
    /// The long-run packet loss rate the configuration implies.
    pub configured_loss: f64,
    pub per_link: Vec<ChannelLinkStats>,
    pub per_agent: Vec<AgentAirtime>,
}

impl ChannelReport {
    /// Packets sent and lost over all links.
    pub fn packets(&self) -> (u64, u64) {
        self.per_link
            .iter()
            .fold((0, 0), |(s, l), k| (s + k.packets_sent, l + k.packets_lost))
    }

    /// The sum of two reports of the same channel (a resumed run): counts
    /// add, shares are recomputed over the summed ticks.
    pub fn merged(&self, b: &ChannelReport) -> ChannelReport {
        let mut out = self.clone();
        out.ticks += b.ticks;
        let elapsed = out.ticks as f64 * out.tick_seconds;
        let share = |s: f64| if elapsed > 0.0 { s / elapsed } else { 0.0 };
        for (x, y) in out.per_link.iter_mut().zip(&b.per_link) {
            x.messages_sent += y.messages_sent;
            x.messages_delivered += y.messages_delivered;
            x.messages_lost += y.messages_lost;
            x.messages_late += y.messages_late;
            x.messages_dropped_stale += y.messages_dropped_stale;
            x.messages_dropped_medium += y.messages_dropped_medium;
            x.messages_obsolete += y.messages_obsolete;
            x.packets_sent += y.packets_sent;
            x.packets_lost += y.packets_lost;
            x.packets_late += y.packets_late;
            x.bytes_on_air += y.bytes_on_air;
            x.airtime_seconds += y.airtime_seconds;
            x.airtime_share = share(x.airtime_seconds);
            x.age.merge(&y.age);
        }
        for (x, y) in out.per_agent.iter_mut().zip(&b.per_agent) {
            // The busy time is a share of each report's elapsed time.
            let busy = x.busy_share * self.ticks as f64 * self.tick_seconds
                + y.busy_share * b.ticks as f64 * b.tick_seconds;
            x.transmissions += y.transmissions;
            x.packets_on_air += y.packets_on_air;
            x.bytes_on_air += y.bytes_on_air;
            x.airtime_seconds += y.airtime_seconds;
            x.airtime_share = share(x.airtime_seconds);
            x.busy_share = share(busy);
            x.busiest_tick_share = x.busiest_tick_share.max(y.busiest_tick_share);
        }
        out
    }
}
