//! One directed link's randomness: its own generator, seeded from the run
//! seed, the channel's clock and the link's endpoints, and its
//! Gilbert-Elliott state. A link draws only for its own packets, in the
//! order they go on air, so nothing depends on the order in which links
//! (or threads) are processed.

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use super::config::{Loss, stationary_bad};

/// SplitMix64's finaliser: a bijective mix of 64 bits.
pub(super) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Separates the channel's seeds from every other use of the run seed.
const DOMAIN: u64 = 0x6368_616e_6e65_6c31; // "channel1"

/// The seed of link `from -> to` of the channel with clock id `clock`.
pub(super) fn link_seed(run_seed: u64, clock: u64, from: usize, to: usize) -> u64 {
    let base = mix64(mix64(run_seed ^ DOMAIN) ^ clock);
    mix64(base ^ (((from as u64) << 32) | to as u64))
}

/// A uniform number in [0, 1) from 53 random bits.
fn unit(rng: &mut Xoshiro256PlusPlus) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A Bernoulli draw; certain outcomes draw nothing.
fn bernoulli(rng: &mut Xoshiro256PlusPlus, p: f64) -> bool {
    if p <= 0.0 {
        false
    } else if p >= 1.0 {
        true
    } else {
        unit(rng) < p
    }
}

/// One directed link's generator and loss state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct LinkRng {
    rng: Xoshiro256PlusPlus,
    /// Gilbert-Elliott: `Some(true)` in the bad state; `None` until the
    /// first packet, whose state is drawn from the stationary law.
    bad: Option<bool>,
}

impl LinkRng {
    pub(super) fn new(seed: u64) -> Self {
        Self {
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            bad: None,
        }
    }

    /// Whether the next packet on this link is lost.
    pub(super) fn packet_lost(&mut self, loss: &Loss) -> bool {
        match *loss {
            Loss::None => false,
            Loss::Independent { p } => bernoulli(&mut self.rng, p),
            Loss::GilbertElliott {
                p_good_to_bad,
                p_bad_to_good,
                loss_good,
                loss_bad,
            } => {
                let bad = match self.bad {
                    Some(b) => b,
                    None => bernoulli(&mut self.rng, stationary_bad(p_good_to_bad, p_bad_to_good)),
                };
                let lost = bernoulli(&mut self.rng, if bad { loss_bad } else { loss_good });
                let next = if bad {
                    !bernoulli(&mut self.rng, p_bad_to_good)
                } else {
                    bernoulli(&mut self.rng, p_good_to_bad)
                };
                self.bad = Some(next);
                lost
            }
        }
    }

    /// A uniform integer in `0..=max` (0 draws nothing). Lemire's
    /// multiply-shift: its bias is below `max / 2^64`, far under anything
    /// a run can observe.
    pub(super) fn jitter(&mut self, max: u32) -> u32 {
        if max == 0 {
            return 0;
        }
        ((self.rng.next_u64() as u128 * (max as u128 + 1)) >> 64) as u32
    }
}
