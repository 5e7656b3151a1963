//! The V2V channel model (docs/channel.md): what becomes of a message
//! between its sender and its receivers on a real radio link.
//!
//! A [`Channel`] carries message *lengths*, not bytes: the caller keeps
//! its payloads (by [`MessageId`]) and asks the channel which of them
//! arrived, and how old they are. Each message is split into packets of at
//! most `mtu_bytes`, each with a [`PACKET_HEADER_BYTES`] header; it counts
//! only when all its packets arrive. Packets are lost independently or in
//! Gilbert-Elliott bursts, on each directed link by that link's own seeded
//! generator ([`link`]); whole messages are delayed by a fixed number of
//! ticks plus uniform jitter; a shared medium ([`medium`]) gives each tick
//! `rate_bps * tick_seconds` bits of airtime to all the vehicles within
//! `range` of each other, and queues or drops what does not fit.
//!
//! Each message path ([`Flow`]) has its own channel. Time is counted in
//! *ticks* of the flow's [`Clock`]: control steps for per-step messages
//! (0.1 s on the platoon) or consensus rounds. A
//! tick's messages are [`Channel::send`] / [`Channel::broadcast`] first,
//! then [`Channel::deliver`] closes the tick and returns what arrived.
//!
//! The perfect channel (the default configuration) takes a separate path
//! that draws nothing and delivers every message in its own tick, age 0.
//!
//! Files: [`config`] (the `[channel]` table), [`link`] (per-link
//! generators and loss state), [`medium`] (airtime per tick), [`stats`]
//! (the `comm.json` section).

#[cfg(test)]
mod bench;
pub mod config;
mod link;
mod medium;
pub mod relay;
pub mod stats;
#[cfg(test)]
mod tests;

pub use config::{ChannelConfig, Loss, Medium, Stale};
pub use relay::{Missing, Relay, View};
pub use stats::{AgeSummary, AgentAirtime, ChannelLinkStats, ChannelReport};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::link::CommGraph;
use crate::check::RangeError;
use link::LinkRng;
use medium::Span;

/// The channel's own header on every packet: sender (4 bytes), message
/// sequence number (4), fragment index and fragment count (2 + 2), which a
/// receiver needs to put a message back together.
pub const FRAGMENT_HEADER_BYTES: usize = 12;

/// What the link layer adds to every packet on an 802.11p channel: the
/// 24-byte MAC header, the 8-byte LLC/SNAP header and the 4-byte frame
/// check sequence. Counted so that airtime is that of real frames.
pub const LINK_HEADER_BYTES: usize = 36;

/// Bytes every packet carries besides its payload.
pub const PACKET_HEADER_BYTES: usize = FRAGMENT_HEADER_BYTES + LINK_HEADER_BYTES;

/// Which messages a channel carries, and so what its tick is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// Per-step messages; a tick is one control step.
    Steps,
    /// Consensus messages; a tick is one consensus round.
    Rounds,
}

/// What a channel carries: each message path has its own channel, with
/// its own random streams (two paths never share a draw).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Flow {
    /// The neighbours' states in each agent's input (per step).
    States,
    /// NeurComm's, CommNet's and DIAL's step messages, and the
    /// fingerprints (per step).
    StepMessages,
    /// The gradients sent back along the links in training (per step of
    /// the batch they belong to).
    Gradients,
    /// Consensus parameter messages (per round).
    Consensus,
}

impl Flow {
    /// The flow's clock.
    pub fn clock(self) -> Clock {
        match self {
            Flow::States | Flow::StepMessages | Flow::Gradients => Clock::Steps,
            Flow::Consensus => Clock::Rounds,
        }
    }

    /// Separates the flows' link generators.
    fn stream(self) -> u64 {
        match self {
            Flow::States => 1,
            Flow::StepMessages => 2,
            Flow::Gradients => 3,
            Flow::Consensus => 4,
        }
    }
}

/// A message: its sender and the sender's running count of messages on
/// this channel (0, 1, ...), so the caller can key its payloads by it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct MessageId {
    pub from: usize,
    pub seq: u64,
}

/// A message that arrived at `to` (what [`Channel::deliver`] returns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Delivery {
    pub from: usize,
    pub to: usize,
    pub id: MessageId,
    /// The tick it was sent in.
    pub sent: u64,
    /// Ticks since it was sent, at the delivering tick.
    pub age: u64,
    /// The directed link's index in [`Channel::links`].
    link: usize,
}

/// The newest message a receiver holds from one sender.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Received {
    pub id: MessageId,
    pub sent: u64,
    /// Ticks since it was sent, at the last delivered tick.
    pub age: u64,
}

/// Errors of building and using a channel.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ChannelError {
    #[error(transparent)]
    Config(#[from] RangeError),
    #[error("the channel's tick length is {0} s: allowed a finite number of seconds > 0")]
    BadTick(f64),
    #[error(
        "a tick of {tick_seconds} s at channel.rate_bps = {rate_bps} carries {budget_bits} bits, less than one packet of channel.mtu_bytes = {mtu_bytes} ({} bits): raise channel.rate_bps, lower channel.mtu_bytes, or set channel.medium = \"unlimited\"",
        8 * *mtu_bytes as u64
    )]
    TickTooShort {
        tick_seconds: f64,
        rate_bps: f64,
        budget_bits: u64,
        mtu_bytes: u32,
    },
    #[error("agent {agent} out of range for {n_agents} agents")]
    AgentOutOfRange { agent: usize, n_agents: usize },
    #[error("no link {from} -> {to}: {to} does not listen to {from}")]
    NoLink { from: usize, to: usize },
    #[error(
        "a message sent in tick {tick}, but ticks up to {delivered} were already delivered: send a tick's messages before delivering it, ticks in increasing order"
    )]
    TickClosed { tick: u64, delivered: u64 },
}

/// A message still going on air.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Transmission {
    id: MessageId,
    sent: u64,
    len: u64,
    packets: u64,
    /// Packets already on air.
    aired: u64,
    /// `(link, packets lost so far)` per receiver.
    rx: Vec<(usize, u64)>,
}

/// A message wholly on air, on its way to one receiver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct InFlight {
    link: usize,
    id: MessageId,
    sent: u64,
    arrival: u64,
    packets: u64,
}

/// The V2V channel between the agents of one communication graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Channel {
    cfg: ChannelConfig,
    flow: Flow,
    clock: Clock,
    tick_seconds: f64,
    perfect: bool,
    delay: u64,
    jitter: u32,
    max_age: u64,
    /// Airtime of one tick, in bits at `rate_bps`.
    budget_bits: u64,
    payload_per_packet: u64,
    n_agents: usize,
    /// Directed links `(from, to)`, sorted; a link's index is its id.
    links: Vec<(usize, usize)>,
    /// Per sender, its links (by receiver).
    out_links: Vec<Vec<usize>>,
    /// Per receiver, its links in the graph's neighbour order.
    in_links: Vec<Vec<usize>>,
    rngs: Vec<LinkRng>,
    /// Per sender, its next message's sequence number.
    seq: Vec<u64>,
    /// The last delivered tick.
    delivered: Option<u64>,
    first_tick: Option<u64>,
    pending: Vec<Transmission>,
    in_flight: Vec<InFlight>,
    held: Vec<Option<Received>>,
    /// Perfect path: this tick's messages, delivered by the next `deliver`.
    staged: Vec<Delivery>,
    out: Vec<Delivery>,
    span: Span,
    /// Mixes the medium's per-tick access order.
    order_seed: u64,
    link_stats: Vec<ChannelLinkStats>,
    agent_stats: Vec<AgentAirtime>,
}

impl Channel {
    /// The channel of `cfg` for `flow` over `graph`'s links, its
    /// generators derived from the run's `seed`, the flow and each link;
    /// `tick_seconds` is the length of the flow's tick (the control
    /// period, or the time between consensus rounds).
    pub fn new(
        cfg: &ChannelConfig,
        graph: &CommGraph,
        seed: u64,
        flow: Flow,
        tick_seconds: f64,
    ) -> Result<Self, ChannelError> {
        cfg.validate()?;
        let clock = flow.clock();
        if !(tick_seconds.is_finite() && tick_seconds > 0.0) {
            return Err(ChannelError::BadTick(tick_seconds));
        }
        // A tiny relative margin keeps e.g. 6e6 * 0.1 from flooring to
        // one bit less than intended.
        let budget_bits = (cfg.rate_bps * tick_seconds * (1.0 + 1e-12)).floor() as u64;
        if cfg.medium != Medium::Unlimited && budget_bits < 8 * cfg.mtu_bytes as u64 {
            return Err(ChannelError::TickTooShort {
                tick_seconds,
                rate_bps: cfg.rate_bps,
                budget_bits,
                mtu_bytes: cfg.mtu_bytes,
            });
        }
        let n_agents = graph.n_agents();
        let links = graph.links();
        let index = |from: usize, to: usize| links.binary_search(&(from, to)).ok();
        let mut out_links = vec![Vec::new(); n_agents];
        for (k, &(from, _)) in links.iter().enumerate() {
            out_links[from].push(k);
        }
        let in_links = (0..n_agents)
            .map(|to| {
                graph
                    .neighbours(to)
                    .iter()
                    .filter_map(|&(from, _)| index(from, to))
                    .collect()
            })
            .collect();
        let (delay, jitter, max_age) = match clock {
            Clock::Steps => (cfg.delay_steps, cfg.jitter_steps, cfg.max_age_steps),
            Clock::Rounds => (cfg.delay_rounds, cfg.jitter_rounds, cfg.max_age_rounds),
        };
        let perfect =
            cfg.loss.is_lossless() && delay == 0 && jitter == 0 && cfg.medium == Medium::Unlimited;
        Ok(Self {
            cfg: cfg.clone(),
            flow,
            clock,
            tick_seconds,
            perfect,
            delay: delay as u64,
            jitter,
            max_age: max_age as u64,
            budget_bits,
            payload_per_packet: (cfg.mtu_bytes as usize - PACKET_HEADER_BYTES) as u64,
            n_agents,
            rngs: links
                .iter()
                .map(|&(f, t)| LinkRng::new(link::link_seed(seed, flow.stream(), f, t)))
                .collect(),
            link_stats: links
                .iter()
                .map(|&(from, to)| ChannelLinkStats {
                    from,
                    to,
                    ..ChannelLinkStats::default()
                })
                .collect(),
            agent_stats: (0..n_agents)
                .map(|agent| AgentAirtime {
                    agent,
                    ..AgentAirtime::default()
                })
                .collect(),
            held: vec![None; links.len()],
            links,
            out_links,
            in_links,
            seq: vec![0; n_agents],
            delivered: None,
            first_tick: None,
            pending: Vec::new(),
            in_flight: Vec::new(),
            staged: Vec::new(),
            out: Vec::new(),
            span: Span::new(n_agents, cfg.range),
            order_seed: link::mix64(seed ^ flow.stream().rotate_left(17) ^ 0x6d65_6469_756d),
        })
    }

    /// Whether this channel takes the perfect path (nothing lost or late,
    /// no airtime limit): no draws, every message delivered in its tick.
    pub fn is_perfect(&self) -> bool {
        self.perfect
    }

    /// The settings.
    pub fn config(&self) -> &ChannelConfig {
        &self.cfg
    }

    /// The flow and its clock.
    pub fn flow(&self) -> Flow {
        self.flow
    }

    pub fn clock(&self) -> Clock {
        self.clock
    }

    /// Directed links `(from, to)`, sorted.
    pub fn links(&self) -> &[(usize, usize)] {
        &self.links
    }

    /// Packets of a message of `len` bytes (an empty message is one
    /// header-only packet).
    pub fn packets(&self, len: usize) -> u64 {
        (len as u64).div_ceil(self.payload_per_packet).max(1)
    }

    /// Bytes on air of a message of `len` bytes, headers included.
    pub fn bytes_on_air(&self, len: usize) -> u64 {
        len as u64 + self.packets(len) * PACKET_HEADER_BYTES as u64
    }

    /// The most ticks between sending a message and its arrival: the
    /// fixed delay, the jitter and (queueing medium) the queue's limit. A
    /// sender keeps a payload this long for a receiver to read it.
    pub fn max_flight_ticks(&self) -> u64 {
        let queue = match self.cfg.medium {
            Medium::Queue => self.cfg.queue_ticks as u64,
            Medium::Unlimited | Medium::Drop => 0,
        };
        self.delay + self.jitter as u64 + queue
    }

    fn check_agent(&self, agent: usize) -> Result<(), ChannelError> {
        if agent >= self.n_agents {
            return Err(ChannelError::AgentOutOfRange {
                agent,
                n_agents: self.n_agents,
            });
        }
        Ok(())
    }

    fn check_tick(&self, tick: u64) -> Result<(), ChannelError> {
        match self.delivered {
            Some(d) if tick <= d => Err(ChannelError::TickClosed { tick, delivered: d }),
            _ => Ok(()),
        }
    }

    fn next_id(&mut self, from: usize) -> MessageId {
        let seq = self.seq[from];
        self.seq[from] += 1;
        MessageId { from, seq }
    }

    /// Send a message of `len` bytes from `from` to `to` in tick `tick`
    /// (`to` must listen to `from`).
    pub fn send(
        &mut self,
        tick: u64,
        from: usize,
        to: usize,
        len: usize,
    ) -> Result<MessageId, ChannelError> {
        self.check_agent(from)?;
        self.check_agent(to)?;
        self.check_tick(tick)?;
        let link = self
            .links
            .binary_search(&(from, to))
            .map_err(|_| ChannelError::NoLink { from, to })?;
        let id = self.next_id(from);
        self.transmit(tick, id, len, std::slice::from_ref(&link));
        Ok(id)
    }

    /// Send one message of `len` bytes from `from` to everyone who listens
    /// to it, in tick `tick`: it goes on air once, and each receiver
    /// loses its packets on its own link.
    pub fn broadcast(
        &mut self,
        tick: u64,
        from: usize,
        len: usize,
    ) -> Result<MessageId, ChannelError> {
        self.check_agent(from)?;
        self.check_tick(tick)?;
        let id = self.next_id(from);
        let links = std::mem::take(&mut self.out_links[from]);
        self.transmit(tick, id, len, &links);
        self.out_links[from] = links;
        Ok(id)
    }

    fn transmit(&mut self, tick: u64, id: MessageId, len: usize, links: &[usize]) {
        self.first_tick = Some(self.first_tick.map_or(tick, |f| f.min(tick)));
        let packets = self.packets(len);
        let bytes = self.bytes_on_air(len);
        let a = &mut self.agent_stats[id.from];
        a.transmissions += 1;
        for &l in links {
            self.link_stats[l].messages_sent += 1;
        }
        if self.perfect {
            self.span.open(tick);
            self.span.add(id.from, 8 * bytes);
            a.packets_on_air += packets;
            a.bytes_on_air += bytes;
            for &l in links {
                let s = &mut self.link_stats[l];
                s.packets_sent += packets;
                s.bytes_on_air += bytes;
                self.staged.push(Delivery {
                    from: id.from,
                    to: self.links[l].1,
                    id,
                    sent: tick,
                    age: 0,
                    link: l,
                });
            }
            return;
        }
        self.pending.push(Transmission {
            id,
            sent: tick,
            len: len as u64,
            packets,
            aired: 0,
            rx: links.iter().map(|&l| (l, 0)).collect(),
        });
    }

    /// Close every tick up to `now`: put on air what fits, and hand over
    /// what arrived. Returns this call's arrivals, sorted by receiver,
    /// sender and message; each receiver's newest message from each sender
    /// is also kept for [`Channel::latest`].
    pub fn deliver(&mut self, now: u64) -> Result<&[Delivery], ChannelError> {
        if let Some(d) = self.delivered
            && now < d
        {
            return Err(ChannelError::TickClosed {
                tick: now,
                delivered: d,
            });
        }
        self.out.clear();
        if self.perfect {
            self.span.close();
            if self.staged.iter().all(|d| d.sent <= now) {
                std::mem::swap(&mut self.out, &mut self.staged);
            } else {
                // Messages of later ticks wait for their tick.
                let staged = std::mem::take(&mut self.staged);
                let (due, later): (Vec<_>, Vec<_>) =
                    staged.into_iter().partition(|d| d.sent <= now);
                (self.out, self.staged) = (due, later);
            }
            if !self.out.is_sorted_by_key(order_key) {
                self.out.sort_unstable_by_key(order_key);
            }
            for d in &mut self.out {
                d.age = now - d.sent;
                let s = &mut self.link_stats[d.link];
                s.messages_delivered += 1;
                s.age.record(0);
                if !self.held[d.link].is_some_and(|h| newer(&h, d.sent, d.id.seq)) {
                    self.held[d.link] = Some(Received {
                        id: d.id,
                        sent: d.sent,
                        age: 0,
                    });
                }
            }
        } else {
            let start = self.delivered.map_or(0, |d| d + 1);
            let mut t = start;
            while t <= now {
                let Some(first) = self.pending.iter().map(|p| p.sent).min() else {
                    break;
                };
                t = t.max(first);
                if t > now {
                    break;
                }
                self.air_tick(t);
                t += 1;
            }
            self.arrivals(now);
        }
        self.delivered = Some(now);
        for h in self.held.iter_mut().flatten() {
            h.age = now - h.sent;
        }
        Ok(&self.out)
    }

    /// The newest message `to` holds from `from`, with its age at the last
    /// delivered tick; under `stale = "drop"` none once it is older than
    /// the maximum age.
    pub fn latest(&self, to: usize, from: usize) -> Option<Received> {
        let l = self.links.binary_search(&(from, to)).ok()?;
        self.fresh(self.held[l])
    }

    /// [`Channel::latest`] by the position of the sender in the graph's
    /// neighbour list of `to` (the order a receiver reads its inbox in).
    pub fn latest_slot(&self, to: usize, slot: usize) -> Option<Received> {
        let l = *self.in_links.get(to)?.get(slot)?;
        self.fresh(self.held[l])
    }

    fn fresh(&self, h: Option<Received>) -> Option<Received> {
        h.filter(|h| self.cfg.stale == Stale::Use || h.age <= self.max_age)
    }

    /// Messages sent and not yet wholly on air.
    pub fn queued(&self) -> usize {
        self.pending.len()
    }

    /// Messages wholly on air that have not arrived yet.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// One tick of the medium: expire what waited too long, then put
    /// packets on air in the tick's access order while they fit.
    fn air_tick(&mut self, t: u64) {
        let mut pending = std::mem::take(&mut self.pending);
        let enforce = self.cfg.medium != Medium::Unlimited;
        if self.cfg.medium == Medium::Queue {
            let limit = self.cfg.queue_ticks as u64;
            pending.retain(|tx| {
                let keep = t <= tx.sent + limit;
                if !keep {
                    for &(l, _) in &tx.rx {
                        self.link_stats[l].messages_dropped_medium += 1;
                    }
                }
                keep
            });
        }
        let mut order: Vec<usize> = (0..pending.len())
            .filter(|&k| pending[k].sent <= t)
            .collect();
        if enforce {
            // Medium access: older messages first, then senders in an
            // order drawn afresh each tick (a stand-in for random backoff,
            // fair to every position), a sender's messages in its order.
            let prio = |from: usize| {
                link::mix64(self.order_seed ^ t.wrapping_mul(0x9E37_79B9) ^ from as u64)
            };
            order.sort_unstable_by_key(|&k| {
                let tx = &pending[k];
                (tx.sent, prio(tx.id.from), tx.id.from, tx.id.seq)
            });
        }
        self.span.open(t);
        let mut blocked = vec![false; self.n_agents];
        let mut done = vec![false; pending.len()];
        for k in order {
            let tx = &mut pending[k];
            let from = tx.id.from;
            if blocked[from] {
                continue;
            }
            while tx.aired < tx.packets {
                let payload = if tx.aired + 1 < tx.packets {
                    self.payload_per_packet
                } else {
                    tx.len - self.payload_per_packet * (tx.packets - 1)
                };
                let bits = 8 * (payload + PACKET_HEADER_BYTES as u64);
                if enforce && !self.span.fits(from, bits, self.budget_bits) {
                    match self.cfg.medium {
                        Medium::Drop => {
                            for &(l, _) in &tx.rx {
                                self.link_stats[l].messages_dropped_medium += 1;
                            }
                            done[k] = true;
                        }
                        Medium::Queue | Medium::Unlimited => blocked[from] = true,
                    }
                    break;
                }
                self.span.add(from, bits);
                let a = &mut self.agent_stats[from];
                a.packets_on_air += 1;
                a.bytes_on_air += bits / 8;
                for (l, lost) in &mut tx.rx {
                    let s = &mut self.link_stats[*l];
                    s.packets_sent += 1;
                    s.bytes_on_air += bits / 8;
                    if self.rngs[*l].packet_lost(&self.cfg.loss) {
                        s.packets_lost += 1;
                        *lost += 1;
                    }
                }
                tx.aired += 1;
            }
            if tx.aired == tx.packets {
                done[k] = true;
                for &(l, lost) in &tx.rx {
                    if lost > 0 {
                        self.link_stats[l].messages_lost += 1;
                        continue;
                    }
                    let arrival = t + self.delay + self.rngs[l].jitter(self.jitter) as u64;
                    self.in_flight.push(InFlight {
                        link: l,
                        id: tx.id,
                        sent: tx.sent,
                        arrival,
                        packets: tx.packets,
                    });
                }
            }
        }
        self.span.close();
        let mut k = 0;
        pending.retain(|_| {
            k += 1;
            !done[k - 1]
        });
        self.pending = pending;
    }

    /// Hand over the messages that arrived by `now`, in arrival order on
    /// each link (so how often `deliver` is called changes nothing).
    fn arrivals(&mut self, now: u64) {
        let mut ready: Vec<InFlight> = Vec::new();
        self.in_flight.retain(|f| {
            let due = f.arrival <= now;
            if due {
                ready.push(*f);
            }
            !due
        });
        ready.sort_unstable_by_key(|f| (f.link, f.arrival, f.id.seq));
        for f in ready {
            let s = &mut self.link_stats[f.link];
            let age = f.arrival - f.sent;
            s.age.record(age);
            if age > self.max_age {
                s.messages_late += 1;
                s.packets_late += f.packets;
                if self.cfg.stale == Stale::Drop {
                    s.messages_dropped_stale += 1;
                    continue;
                }
            }
            if self.held[f.link].is_some_and(|h| newer(&h, f.sent, f.id.seq)) {
                s.messages_obsolete += 1;
                continue;
            }
            s.messages_delivered += 1;
            self.held[f.link] = Some(Received {
                id: f.id,
                sent: f.sent,
                age: now - f.sent,
            });
            let (from, to) = self.links[f.link];
            self.out.push(Delivery {
                from,
                to,
                id: f.id,
                sent: f.sent,
                age: now - f.sent,
                link: f.link,
            });
        }
        self.out.sort_unstable_by_key(order_key);
    }

    /// The statistics so far.
    pub fn report(&self) -> ChannelReport {
        let ticks = match (self.first_tick, self.delivered) {
            (Some(f), Some(d)) if d >= f => d - f + 1,
            _ => 0,
        };
        let elapsed = ticks as f64 * self.tick_seconds;
        let airtime = |bytes: u64| 8.0 * bytes as f64 / self.cfg.rate_bps;
        let share = |s: f64| if elapsed > 0.0 { s / elapsed } else { 0.0 };
        let per_link = self
            .link_stats
            .iter()
            .map(|s| {
                let a = airtime(s.bytes_on_air);
                ChannelLinkStats {
                    airtime_seconds: a,
                    airtime_share: share(a),
                    ..s.clone()
                }
            })
            .collect();
        let tick_bits = self.cfg.rate_bps * self.tick_seconds;
        let per_agent = self
            .agent_stats
            .iter()
            .map(|s| {
                let a = airtime(s.bytes_on_air);
                let heard: u64 = self
                    .span
                    .range(s.agent)
                    .map(|u| self.agent_stats[u].bytes_on_air)
                    .sum();
                AgentAirtime {
                    airtime_seconds: a,
                    airtime_share: share(a),
                    busy_share: share(airtime(heard)),
                    busiest_tick_share: self.span.busiest(s.agent) as f64 / tick_bits,
                    ..s.clone()
                }
            })
            .collect();
        ChannelReport {
            flow: self.flow,
            clock: self.clock,
            tick_seconds: self.tick_seconds,
            ticks,
            rate_bps: self.cfg.rate_bps,
            mtu_bytes: self.cfg.mtu_bytes,
            header_bytes: PACKET_HEADER_BYTES as u32,
            medium: self.cfg.medium,
            range: self.cfg.range,
            configured_loss: self.cfg.loss.stationary_loss(),
            per_link,
            per_agent,
        }
    }

    /// Zero the statistics (what is queued or in flight stays; the
    /// elapsed time restarts at the next message).
    pub fn reset_stats(&mut self) {
        for s in &mut self.link_stats {
            *s = ChannelLinkStats {
                from: s.from,
                to: s.to,
                ..ChannelLinkStats::default()
            };
        }
        for a in &mut self.agent_stats {
            *a = AgentAirtime {
                agent: a.agent,
                ..AgentAirtime::default()
            };
        }
        self.span.reset();
        self.first_tick = None;
    }
}

/// Whether the held message `h` is newer than one sent in tick `sent`
/// as message `seq` (later tick first, then later message).
fn newer(h: &Received, sent: u64, seq: u64) -> bool {
    (h.sent, h.id.seq) > (sent, seq)
}

fn order_key(d: &Delivery) -> (usize, usize, u64) {
    (d.to, d.from, d.id.seq)
}

/// One seed from two (a run's and an episode's), for a channel whose
/// draws start afresh every episode.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    link::mix64(link::mix64(a ^ 0x6368_616e_6e65_6c00) ^ b)
}
