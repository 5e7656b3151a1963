//! The shared medium's airtime within one tick: every packet occupies the
//! medium of each vehicle within `range` platoon positions of its sender
//! (itself included), and a vehicle's medium carries at most one tick of
//! airtime per tick. Vehicle positions are agent indices (the platoon's
//! order).

use serde::{Deserialize, Serialize};
use std::ops::Range;

/// Airtime, in bits at the channel's rate, heard by each vehicle in the
/// open tick, and the busiest tick so far.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Span {
    n: usize,
    range: Option<u32>,
    open: Option<u64>,
    load: Vec<u64>,
    busiest: Vec<u64>,
}

impl Span {
    pub(super) fn new(n: usize, range: Option<u32>) -> Self {
        Self {
            n,
            range,
            open: None,
            load: vec![0; n],
            busiest: vec![0; n],
        }
    }

    /// The vehicles that hear `sender`.
    pub(super) fn range(&self, sender: usize) -> Range<usize> {
        match self.range {
            None => 0..self.n,
            Some(r) => {
                let r = r as usize;
                sender.saturating_sub(r)..(sender.saturating_add(r) + 1).min(self.n)
            }
        }
    }

    /// Make `t` the open tick (closing another one).
    pub(super) fn open(&mut self, t: u64) {
        if self.open != Some(t) {
            self.close();
            self.open = Some(t);
        }
    }

    /// Whether `bits` more from `sender` fit in every medium it reaches.
    pub(super) fn fits(&self, sender: usize, bits: u64, budget: u64) -> bool {
        self.load[self.range(sender)]
            .iter()
            .all(|&l| l + bits <= budget)
    }

    /// `bits` on air from `sender` in the open tick.
    pub(super) fn add(&mut self, sender: usize, bits: u64) {
        let r = self.range(sender);
        for l in &mut self.load[r] {
            *l += bits;
        }
    }

    /// Fold the open tick into the busiest ticks.
    pub(super) fn close(&mut self) {
        if self.open.take().is_some() {
            for (b, l) in self.busiest.iter_mut().zip(&mut self.load) {
                *b = (*b).max(*l);
                *l = 0;
            }
        }
    }

    /// The most bits `vehicle` heard in one closed tick.
    pub(super) fn busiest(&self, vehicle: usize) -> u64 {
        self.busiest.get(vehicle).copied().unwrap_or(0)
    }

    pub(super) fn reset(&mut self) {
        self.busiest.fill(0);
    }
}
