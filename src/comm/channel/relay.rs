//! Per-step values (neighbour states, step messages) carried over a
//! [`Channel`]: the channel decides which messages arrive and how old they
//! are; the relay keeps the payloads (each sender's recent messages, each
//! receiver's last received one) and answers what a receiver has to use
//! when a message is missing (docs/channel.md, "What a receiver uses").

use serde::{Deserialize, Serialize};

use super::{Channel, ChannelError};

/// What a receiver reads when this step's message from a neighbour did not
/// arrive.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Missing {
    /// The last message received from that neighbour in this episode (the
    /// channel's stale rule decides how old it may be), zeros before any.
    #[default]
    Hold,
    /// Zeros: only a message that arrived in this tick is read.
    Zeros,
}

/// What a receiver has from one neighbour in the current tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View<'a, T> {
    /// The values, `None` when the receiver has nothing to use (it reads
    /// zeros).
    pub values: Option<&'a [T]>,
    /// Ticks since those values were sent (0: this tick's message).
    pub age: Option<u64>,
}

impl<T> View<'_, T> {
    /// Whether the values are this tick's message (the only ones a
    /// gradient may flow back through).
    pub fn is_current(&self) -> bool {
        self.values.is_some() && self.age == Some(0)
    }
}

/// Float messages of every agent to its neighbours over one channel.
#[derive(Debug, Clone)]
pub struct Relay<T> {
    ch: Channel,
    missing: Missing,
    /// Per receiver, its senders in neighbour order.
    senders: Vec<Vec<usize>>,
    /// Per sender, its last `history` messages, the one of tick `t` at
    /// `t % history`.
    sent: Vec<Vec<Vec<T>>>,
    history: u64,
    /// Per receiver and slot: the last received values, the tick they were
    /// sent in, and whether they arrived in the current tick.
    held: Vec<Vec<Vec<T>>>,
    held_sent: Vec<Vec<Option<u64>>>,
    arrived_now: Vec<Vec<bool>>,
    /// The tick of the current step and of the episode's first step.
    tick: u64,
    episode_start: u64,
    started: bool,
}

impl<T: Copy + Default> Relay<T> {
    /// A relay over `ch`, where receiver `i` reads the senders `senders[i]`
    /// (in that order; each must be one of its links in `ch`), each sender
    /// `j` sending `widths[j]` values a tick.
    pub fn new(ch: Channel, missing: Missing, senders: Vec<Vec<usize>>, widths: &[usize]) -> Self {
        let history = ch.max_flight_ticks() + 1;
        let held = senders
            .iter()
            .map(|s| s.iter().map(|&j| vec![T::default(); widths[j]]).collect())
            .collect();
        let held_sent = senders.iter().map(|s| vec![None; s.len()]).collect();
        let arrived_now = senders.iter().map(|s| vec![false; s.len()]).collect();
        Relay {
            sent: widths
                .iter()
                .map(|&w| vec![vec![T::default(); w]; history as usize])
                .collect(),
            history,
            held,
            held_sent,
            arrived_now,
            senders,
            ch,
            missing,
            tick: 0,
            episode_start: 0,
            started: false,
        }
    }

    /// The channel (its statistics).
    pub fn channel(&self) -> &Channel {
        &self.ch
    }

    /// Mutable access to the channel (to reset its statistics).
    pub fn channel_mut(&mut self) -> &mut Channel {
        &mut self.ch
    }

    /// Carry on over a fresh channel `ch` (a new episode's draws), from
    /// tick 0 with nothing received; returns what the old channel counted.
    pub fn restart(&mut self, ch: Channel) -> super::ChannelReport {
        let old = std::mem::replace(&mut self.ch, ch).report();
        self.started = false;
        self.tick = 0;
        self.episode_start = 0;
        for h in &mut self.held_sent {
            h.fill(None);
        }
        for a in &mut self.arrived_now {
            a.fill(false);
        }
        old
    }

    /// Episode start: nothing received yet. Messages of the previous
    /// episode still in flight are ignored when they arrive.
    pub fn begin_episode(&mut self) {
        self.episode_start = if self.started { self.tick + 1 } else { 0 };
        for h in &mut self.held_sent {
            h.fill(None);
        }
        for a in &mut self.arrived_now {
            a.fill(false);
        }
    }

    /// One tick: every sender's message (`payload(j, out)` writes sender
    /// `j`'s values into `out`, sized to its width) goes out as a
    /// broadcast of 4 bytes a value, then the tick is delivered.
    pub fn exchange(
        &mut self,
        mut payload: impl FnMut(usize, &mut [T]),
    ) -> Result<(), ChannelError> {
        self.exchange_sized(4, |j, out| payload(j, out.as_mut_slice()))
    }

    /// [`Relay::exchange`] for messages whose length can change
    /// (`payload(j, out)` may resize `out`), each value `bytes_per_value`
    /// bytes on the wire.
    pub fn exchange_sized(
        &mut self,
        bytes_per_value: usize,
        mut payload: impl FnMut(usize, &mut Vec<T>),
    ) -> Result<(), ChannelError> {
        let tick = if self.started {
            self.tick + 1
        } else {
            self.episode_start
        };
        self.started = true;
        self.tick = tick;
        let slot = (tick % self.history) as usize;
        for j in 0..self.sent.len() {
            let buf = &mut self.sent[j][slot];
            payload(j, buf);
            self.ch.broadcast(tick, j, bytes_per_value * buf.len())?;
        }
        for a in &mut self.arrived_now {
            a.fill(false);
        }
        let Relay {
            ch,
            senders,
            sent,
            held,
            held_sent,
            arrived_now,
            history,
            episode_start,
            ..
        } = self;
        for d in ch.deliver(tick)? {
            if d.sent < *episode_start || d.sent + *history <= tick {
                continue;
            }
            let Some(k) = senders[d.to].iter().position(|&j| j == d.from) else {
                continue;
            };
            let src = &sent[d.from][(d.sent % *history) as usize];
            let h = &mut held[d.to][k];
            h.clear();
            h.extend_from_slice(src);
            held_sent[d.to][k] = Some(d.sent);
            arrived_now[d.to][k] = true;
        }
        Ok(())
    }

    /// What receiver `to` has from its `slot`-th sender in this tick.
    pub fn view(&self, to: usize, slot: usize) -> View<'_, T> {
        let none = View {
            values: None,
            age: None,
        };
        let Some(sent) = self.held_sent[to][slot] else {
            return none;
        };
        let usable = match self.missing {
            Missing::Zeros => self.arrived_now[to][slot],
            // The channel applies the stale rule to what it holds.
            Missing::Hold => self.ch.latest(to, self.senders[to][slot]).is_some(),
        };
        if !usable {
            return none;
        }
        View {
            values: Some(&self.held[to][slot]),
            age: Some(self.tick - sent),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::comm::CommGraph;
    use crate::comm::channel::{ChannelConfig, Flow, Loss};

    /// Three agents on a chain; agent j sends [10 t + j] at tick t.
    fn relay(cfg: &ChannelConfig, missing: Missing) -> Relay<f64> {
        let g = CommGraph::chain(3);
        let ch = Channel::new(cfg, &g, 7, Flow::States, 0.1).unwrap();
        let senders = (0..3)
            .map(|i| g.neighbours(i).iter().map(|n| n.0).collect())
            .collect();
        Relay::new(ch, missing, senders, &[1, 1, 1])
    }

    fn step(r: &mut Relay<f64>, t: u64) {
        r.exchange(|j, out| out[0] = (10 * t + j as u64) as f64)
            .unwrap();
    }

    fn seen(r: &Relay<f64>, to: usize, slot: usize) -> Option<(f64, u64)> {
        let v = r.view(to, slot);
        v.values.map(|x| (x[0], v.age.unwrap()))
    }

    #[test]
    fn a_delay_of_one_step_shows_the_previous_message() {
        let cfg = ChannelConfig {
            delay_steps: 1,
            ..ChannelConfig::default()
        };
        let mut r = relay(&cfg, Missing::Hold);
        step(&mut r, 0);
        // Nothing has arrived in the first tick.
        assert_eq!(seen(&r, 1, 0), None);
        step(&mut r, 1);
        // Agent 1's neighbours are 0 and 2: their tick-0 values, age 1.
        assert_eq!(seen(&r, 1, 0), Some((0.0, 1)));
        assert_eq!(seen(&r, 1, 1), Some((2.0, 1)));
        step(&mut r, 2);
        assert_eq!(seen(&r, 1, 0), Some((10.0, 1)));
        assert!(!r.view(1, 0).is_current());
    }

    #[test]
    fn total_loss_leaves_nothing_and_an_episode_forgets() {
        let lost = ChannelConfig {
            loss: Loss::Independent { p: 1.0 },
            ..ChannelConfig::default()
        };
        let mut r = relay(&lost, Missing::Hold);
        for t in 0..5 {
            step(&mut r, t);
            assert_eq!(seen(&r, 0, 0), None);
        }
        let ok = ChannelConfig {
            loss: Loss::Independent { p: 0.0 },
            delay_steps: 2,
            ..ChannelConfig::default()
        };
        let mut r = relay(&ok, Missing::Hold);
        for t in 0..3 {
            step(&mut r, t);
        }
        assert_eq!(seen(&r, 0, 0), Some((1.0, 2)));
        // A new episode: the messages of the last one (ticks 1 and 2, still
        // in flight) must not show.
        r.begin_episode();
        step(&mut r, 0);
        assert_eq!(seen(&r, 0, 0), None);
        step(&mut r, 1);
        assert_eq!(seen(&r, 0, 0), None);
    }

    #[test]
    fn hold_keeps_the_last_message_and_zeros_does_not() {
        // Gilbert-Elliott with certain transitions: each link's state
        // flips every packet (one packet per message), so from a random
        // start a link delivers every other tick.
        let cfg = ChannelConfig {
            loss: Loss::GilbertElliott {
                p_good_to_bad: 1.0,
                p_bad_to_good: 1.0,
                loss_good: 0.0,
                loss_bad: 1.0,
            },
            ..ChannelConfig::default()
        };
        let mut hold = relay(&cfg, Missing::Hold);
        let mut zeros = relay(&cfg, Missing::Zeros);
        let mut arrivals = Vec::new();
        for t in 0..8u64 {
            step(&mut hold, t);
            step(&mut zeros, t);
            let now = (10 * t + 1) as f64;
            // Receiver 2 reads sender 1 (its only neighbour).
            match seen(&zeros, 2, 0) {
                Some(v) => {
                    assert_eq!(v, (now, 0));
                    assert_eq!(seen(&hold, 2, 0), Some((now, 0)));
                    arrivals.push(true);
                }
                None => {
                    // Hold shows last tick's message (it arrived then), one
                    // tick old; nothing before the first arrival.
                    let want =
                        (t > 0 && arrivals[t as usize - 1]).then(|| ((10 * (t - 1) + 1) as f64, 1));
                    assert_eq!(seen(&hold, 2, 0), want);
                    arrivals.push(false);
                }
            }
        }
        // The pattern alternates.
        for w in arrivals.windows(2) {
            assert_ne!(w[0], w[1], "{arrivals:?}");
        }
    }
}
