//! The per-tensor plan of the header (layers, polarities, Rice
//! parameters) and the cost model that chooses it.

use super::*;

/// One binary layer of a tensor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Layer {
    /// Rice parameter of the gaps, `<= MAX_RICE_K`.
    pub k: u32,
    /// The events are the false flags (else the true ones).
    pub zeros: bool,
    /// Number of events.
    pub events: u64,
}

/// The per-tensor parameters written in the header.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Plan {
    /// Number of layers `L`, `1..=min(n, MAX_RUN_LAYERS)`.
    pub layers: usize,
    /// The layers (`layer[..layers]`).
    pub layer: [Layer; MAX_RUN_LAYERS],
    /// Rice parameter of the remainder (used iff `layers < n`).
    pub rem_k: u32,
}

/// `sizes[j]` = length of layer `j + 1`'s sequence; `sizes[layers]` = the
/// number of levels with `|level| >= layers`.
pub(crate) type Sizes = [u64; MAX_RUN_LAYERS + 1];

impl Plan {
    /// Sequence lengths of the layers, or `None` if a layer declares more
    /// events than elements.
    pub(crate) fn sizes(&self, numel: u64) -> Option<Sizes> {
        let mut m = [0; MAX_RUN_LAYERS + 1];
        m[0] = numel;
        for (j, l) in self.layer[..self.layers].iter().enumerate() {
            if l.events > m[j] {
                return None;
            }
            m[j + 1] = if l.zeros { m[j] - l.events } else { l.events };
        }
        Some(m)
    }

    /// True iff a remainder section follows the layers.
    pub(crate) fn has_remainder(&self, n: u32) -> bool {
        (self.layers as u64) < u64::from(n)
    }

    /// A lower bound on the payload bits: signs, every event's low bits and
    /// unary terminator, every remainder value's low bits and terminator.
    pub(crate) fn min_bits(&self, m: &Sizes, n: u32) -> u64 {
        let mut b = m[1];
        for l in &self.layer[..self.layers] {
            b = b.saturating_add(l.events.saturating_mul(u64::from(l.k) + 1));
        }
        if self.has_remainder(n) {
            b = b.saturating_add(m[self.layers].saturating_mul(u64::from(self.rem_k) + 1));
        }
        b
    }
}

/// Expected Rice code length (bits per value) with parameter `k` for a
/// geometric source `P(v) = (1 - t) t^v`, minimised over `k`:
/// `k + 1 + E[v >> k]` with `E[v >> k] = t^(2^k) / (1 - t^(2^k))`.
pub(super) fn best_k(t: f64) -> (u32, f64) {
    // t is in [0, 1): 0 (or NaN from an empty count) means no repeats.
    if t.is_nan() || t <= 0.0 {
        return (0, 1.0);
    }
    let mut best = (0, f64::INFINITY);
    let mut tk = t;
    for k in 0..=MAX_RICE_K {
        let cost = f64::from(k) + 1.0 + tk / (1.0 - tk);
        if cost < best.1 {
            best = (k, cost);
        }
        tk *= tk;
    }
    best
}

/// Rice parameter and estimated bits of a binary layer with `events`
/// events (the rarer flags) in `m` elements.
pub(super) fn layer_cost(m: u64, events: u64) -> (u32, f64) {
    if events == 0 {
        return (0, 0.0);
    }
    let (k, per) = best_k(1.0 - events as f64 / m as f64);
    (k, per * events as f64)
}

/// Estimated bits of Rice coding `count` values of sum `sum` (geometric
/// model with that mean).
pub(super) fn remainder_cost(count: u64, sum: u64) -> f64 {
    if count == 0 {
        return 0.0;
    }
    let mean = sum as f64 / count as f64;
    best_k(mean / (1.0 + mean)).1 * count as f64
}

/// The Rice parameter for `vals`: the best of a few around the geometric
/// estimate from their mean.
#[inline(always)]
pub(super) fn best_rice(vals: &[u32]) -> u32 {
    let count = vals.len() as u64;
    if count == 0 {
        return 0;
    }
    let sum: u64 = vals.iter().map(|&x| u64::from(x)).sum();
    let mean = sum as f64 / count as f64;
    let k0 = best_k(mean / (1.0 + mean)).0;
    let cost = |k: u32| -> u64 {
        vals.iter().map(|&x| u64::from(x >> k)).sum::<u64>() + count * (u64::from(k) + 1)
    };
    let (mut k, mut c) = (k0, cost(k0));
    for cand in [k0.saturating_sub(1), (k0 + 1).min(MAX_RICE_K)] {
        let cc = cost(cand);
        if cc < c {
            (k, c) = (cand, cc);
        }
    }
    k
}

/// Choose the number of layers (by estimated size), the layers' polarity
/// and Rice parameters from the counts `ge` (see [`Scan`]) and the sum of
/// the magnitudes.
pub(super) fn choose_plan(ge: &[u64; MAX_RUN_LAYERS + 1], sum: u64, n: u32) -> Plan {
    let lmax = (n as usize).min(MAX_RUN_LAYERS);
    // Estimated bits with l layers, cost[l - 1].
    let mut cost = [0.0f64; MAX_RUN_LAYERS];
    let mut layers_cost = 0.0;
    let mut below = 0u64; // sum of ge[1..=l]
    for l in 1..=lmax {
        below += ge[l];
        if l >= 2 {
            let (m, e) = (ge[l - 1], ge[l]);
            layers_cost += layer_cost(m, e.min(m - e)).1;
        }
        let rem = if l < n as usize {
            remainder_cost(ge[l], sum - below)
        } else {
            0.0
        };
        cost[l - 1] = layers_cost + rem;
    }
    // Every layer costs decoding time: take the fewest layers within 1%
    // of the smallest estimate.
    let min = cost[..lmax].iter().copied().fold(f64::INFINITY, f64::min);
    let layers = (1..=lmax).find(|&l| cost[l - 1] <= min * 1.01).unwrap_or(1);
    let mut plan = Plan {
        layers,
        ..Plan::default()
    };
    for (j, layer) in plan.layer[..plan.layers].iter_mut().enumerate() {
        let (m, e) = (ge[j], ge[j + 1]);
        let zeros = 2 * e > m;
        let events = if zeros { m - e } else { e };
        *layer = Layer {
            k: layer_cost(m, events).0,
            zeros,
            events,
        };
    }
    plan
}
