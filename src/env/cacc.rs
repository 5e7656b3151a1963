//! The CACC platoon of docs/model.md section 1: N vehicles behind a virtual lead
//! vehicle, each controlled by the optimal velocity model (OVM) with
//! agent-chosen gains (alpha, beta). All arithmetic is f64.

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use super::{EnvError, MultiAgentEnv, check_actions};
use crate::check::{RangeError, at_least_one, finite, non_negative, positive, range_err};

/// Number of values in one vehicle's observation.
pub const OBS_DIM: usize = 5;
/// Number of discrete actions per agent.
pub const N_ACTIONS: usize = 4;
/// Action index -> OVM gains (alpha, beta) (docs/model.md section 1, "Actions").
pub const ACTION_GAINS: [(f64, f64); N_ACTIONS] = [(0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)];
/// Scale of the two speed-difference observations [m/s], and their clip.
const VDIFF: f64 = 5.0;
const VDIFF_CLIP: f64 = 2.0;
/// Slowdown: the lead vehicle's speed ramps over this many points.
const SLOWDOWN_RAMP: usize = 300;

/// The two traffic scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scenario {
    /// The leader starts far behind the virtual lead vehicle (h_0 = h* a).
    Catchup,
    /// Every vehicle starts fast (v = v* b) behind a decelerating lead.
    Slowdown,
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Scenario::Catchup => "catchup",
            Scenario::Slowdown => "slowdown",
        })
    }
}

impl FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "catchup" => Ok(Scenario::Catchup),
            "slowdown" => Ok(Scenario::Slowdown),
            _ => Err(format!("unknown scenario `{s}`: allowed catchup, slowdown")),
        }
    }
}

/// The platoon's settings: the constants of docs/model.md section 1 (defaults are
/// docs/model.md's table), the scenario and its initial-condition range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaccConfig {
    /// `catchup` or `slowdown`.
    pub scenario: Scenario,
    /// Number of vehicles N (agents); vehicle 1 is the platoon leader.
    pub vehicles: usize,
    /// Control interval dt [s].
    pub dt: f64,
    /// Episode length T [steps].
    pub episode_steps: usize,
    /// Batch length n_step; a collision ends the episode at the next multiple.
    pub n_step: usize,
    /// Collision headway h_min [m].
    pub h_min: f64,
    /// OVM stop headway h_st [m].
    pub h_st: f64,
    /// OVM full-speed headway h_go [m].
    pub h_go: f64,
    /// Maximum speed v_max [m/s].
    pub v_max: f64,
    /// Acceleration limits [m/s^2].
    pub u_min: f64,
    pub u_max: f64,
    /// Target headway h* [m] and speed v* [m/s].
    pub h_star: f64,
    pub v_star: f64,
    /// Reward weights of the speed error, the acceleration and the safety term.
    pub w_v: f64,
    pub w_u: f64,
    pub w_c: f64,
    /// Headway below which the safety term is active, h_c [m].
    pub h_c: f64,
    /// Collision penalty G per agent per step.
    pub collision_penalty: f64,
    /// Range [lo, hi) of the initial-condition factor (catchup a, slowdown b).
    pub init_range: [f64; 2],
}

impl Default for CaccConfig {
    fn default() -> Self {
        Self {
            scenario: Scenario::Catchup,
            vehicles: 8,
            dt: 0.1,
            episode_steps: 600,
            n_step: 60,
            h_min: 1.0,
            h_st: 5.0,
            h_go: 35.0,
            v_max: 30.0,
            u_min: -2.5,
            u_max: 2.5,
            h_star: 20.0,
            v_star: 15.0,
            w_v: 1.0,
            w_u: 0.1,
            w_c: 5.0,
            h_c: 10.0,
            collision_penalty: 1000.0,
            init_range: [1.5, 2.5],
        }
    }
}

/// Check an initial-condition range: finite, 0 < lo <= hi.
pub fn validate_init_range(key: &'static str, r: [f64; 2]) -> Result<(), RangeError> {
    let [lo, hi] = r;
    if lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi {
        Ok(())
    } else {
        Err(range_err(
            key,
            format!("[{lo}, {hi}]"),
            "[lo, hi] with 0 < lo <= hi < inf",
        ))
    }
}

impl CaccConfig {
    /// Reject out-of-range values, naming the key.
    pub fn validate(&self) -> Result<(), RangeError> {
        at_least_one("env.vehicles", self.vehicles as u64)?;
        if self.vehicles > MAX_VEHICLES {
            return Err(range_err(
                "env.vehicles",
                self.vehicles,
                "an integer in 1..=4096",
            ));
        }
        positive("env.dt", self.dt)?;
        at_least_one("env.episode_steps", self.episode_steps as u64)?;
        if self.episode_steps > MAX_EPISODE_STEPS {
            return Err(range_err(
                "env.episode_steps",
                self.episode_steps,
                "an integer in 1..=10000000",
            ));
        }
        at_least_one("env.n_step", self.n_step as u64)?;
        non_negative("env.h_min", self.h_min)?;
        non_negative("env.h_st", self.h_st)?;
        finite("env.h_go", self.h_go)?;
        if self.h_go <= self.h_st {
            return Err(range_err("env.h_go", self.h_go, "a number > env.h_st"));
        }
        positive("env.v_max", self.v_max)?;
        finite("env.u_min", self.u_min)?;
        finite("env.u_max", self.u_max)?;
        if self.u_min >= self.u_max {
            return Err(range_err("env.u_min", self.u_min, "a number < env.u_max"));
        }
        if self.u_max <= 0.0 {
            // u_max normalises the acceleration observation.
            return Err(range_err("env.u_max", self.u_max, "a number > 0"));
        }
        positive("env.h_star", self.h_star)?;
        if self.h_min >= self.h_star {
            // The platoon starts at h*: every step would be a collision.
            return Err(range_err("env.h_min", self.h_min, "a number < env.h_star"));
        }
        positive("env.v_star", self.v_star)?;
        non_negative("env.w_v", self.w_v)?;
        non_negative("env.w_u", self.w_u)?;
        non_negative("env.w_c", self.w_c)?;
        finite("env.h_c", self.h_c)?;
        non_negative("env.collision_penalty", self.collision_penalty)?;
        validate_init_range("env.init_range", self.init_range)
    }
}

/// The largest platoon accepted (memory grows linearly, ~5 MB per agent).
pub const MAX_VEHICLES: usize = 4096;
/// The longest episode accepted.
pub const MAX_EPISODE_STEPS: usize = 10_000_000;

/// OVM desired speed of docs/model.md section 1:
/// `vh(h) = 0` for `h <= h_st`, a raised-cosine ramp up to `v_max` on
/// `(h_st, h_go)`, `v_max` from `h_go` on.
pub fn ovm_speed(h: f64, h_st: f64, h_go: f64, v_max: f64) -> f64 {
    if h <= h_st {
        0.0
    } else if h < h_go {
        v_max / 2.0 * (1.0 - (std::f64::consts::PI * (h - h_st) / (h_go - h_st)).cos())
    } else {
        v_max
    }
}

/// The platoon environment.
#[derive(Debug, Clone)]
pub struct CaccEnv {
    cfg: CaccConfig,
    n: usize,
    /// Headways, speeds and applied accelerations at the current step.
    h: Vec<f64>,
    v: Vec<f64>,
    u: Vec<f64>,
    /// Scratch for the simultaneous update.
    v_next: Vec<f64>,
    /// Virtual lead vehicle's speed profile, T+1 entries.
    v0: Vec<f64>,
    t: usize,
    collided: bool,
    done: bool,
    train_mode: bool,
    init_factor: f64,
    neighbors: Vec<Vec<usize>>,
}

impl CaccEnv {
    /// A platoon for a validated configuration. Call [`MultiAgentEnv::reset`]
    /// or [`CaccEnv::reset_with_factor`] before stepping.
    pub fn new(cfg: &CaccConfig) -> Self {
        let n = cfg.vehicles;
        // Undirected chain: i-1 and i+1 where they exist, increasing order.
        let neighbors = (0..n)
            .map(|i| {
                let mut nb = Vec::with_capacity(2);
                if i > 0 {
                    nb.push(i - 1);
                }
                if i + 1 < n {
                    nb.push(i + 1);
                }
                nb
            })
            .collect();
        let mut env = Self {
            cfg: cfg.clone(),
            n,
            h: vec![0.0; n],
            v: vec![0.0; n],
            u: vec![0.0; n],
            v_next: vec![0.0; n],
            v0: vec![0.0; cfg.episode_steps + 1],
            t: 0,
            collided: false,
            done: false,
            train_mode: true,
            init_factor: 0.0,
            neighbors,
        };
        env.reset_with_factor(cfg.init_range[0]);
        env
    }

    /// The environment's configuration.
    pub fn config(&self) -> &CaccConfig {
        &self.cfg
    }

    /// Draw the initial-condition factor for `seed`: uniform on the
    /// configured `init_range` from an RNG owned by this draw.
    pub fn draw_init_factor(&self, seed: u64) -> f64 {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let [lo, hi] = self.cfg.init_range;
        let u: f64 = rng.random();
        lo + (hi - lo) * u
    }

    /// Start an episode from an explicit factor: catchup a (h_0 = h* a) or
    /// slowdown b (all v = v* b). The caller checks that it is finite and > 0.
    pub fn reset_with_factor(&mut self, factor: f64) {
        let c = &self.cfg;
        self.init_factor = factor;
        self.t = 0;
        self.collided = false;
        self.done = false;
        self.h.fill(c.h_star);
        self.u.fill(0.0);
        match c.scenario {
            Scenario::Catchup => {
                self.v.fill(c.v_star);
                self.h[0] = c.h_star * factor;
                self.v0.fill(c.v_star);
            }
            Scenario::Slowdown => {
                let v_init = c.v_star * factor;
                self.v.fill(v_init);
                self.v0.fill(c.v_star);
                // numpy.linspace(v_init, v*, 300): k*step + start, last = stop.
                let ramp = SLOWDOWN_RAMP.min(self.v0.len());
                let step = (c.v_star - v_init) / (SLOWDOWN_RAMP - 1) as f64;
                for (k, v0) in self.v0[..ramp].iter_mut().enumerate() {
                    *v0 = k as f64 * step + v_init;
                }
                if ramp == SLOWDOWN_RAMP {
                    self.v0[SLOWDOWN_RAMP - 1] = c.v_star;
                }
            }
        }
    }

    /// The factor of the current episode's initial condition.
    pub fn init_factor(&self) -> f64 {
        self.init_factor
    }
    /// Current headways h_i [m] (vehicle 0 is the platoon leader).
    pub fn headways(&self) -> &[f64] {
        &self.h
    }
    /// Current speeds v_i [m/s].
    pub fn speeds(&self) -> &[f64] {
        &self.v
    }
    /// Accelerations applied in the last step (0 at t = 0; frozen after a
    /// collision) [m/s^2].
    pub fn accelerations(&self) -> &[f64] {
        &self.u
    }
    /// The virtual lead vehicle's speed profile v0[0..=T].
    pub fn lead_profile(&self) -> &[f64] {
        &self.v0
    }

    /// Speed of the vehicle that `i` follows, at the current step.
    fn v_lead(&self, i: usize) -> f64 {
        if i == 0 {
            self.v0[self.t]
        } else {
            self.v[i - 1]
        }
    }

    fn vh(&self, h: f64) -> f64 {
        ovm_speed(h, self.cfg.h_st, self.cfg.h_go, self.cfg.v_max)
    }

    /// Reward vector after a collision-free step (docs/model.md section 1):
    /// `-(h-h*)^2 - w_v (v-v*)^2 - w_u u^2 [- w_c min(h-h_c, 0)^2]`.
    fn write_rewards(&self, rewards: &mut [f64]) {
        let c = &self.cfg;
        for (i, out) in rewards.iter_mut().enumerate().take(self.n) {
            let dh = self.h[i] - c.h_star;
            let dv = self.v[i] - c.v_star;
            // Grouped as the reference groups them, so results agree to the bit.
            let mut r = -(dh * dh) - c.w_v * (dv * dv) - c.w_u * (self.u[i] * self.u[i]);
            if self.train_mode {
                let s = (self.h[i] - c.h_c).min(0.0);
                r -= c.w_c * (s * s);
            }
            *out = r;
        }
    }
}

impl MultiAgentEnv for CaccEnv {
    fn n_agents(&self) -> usize {
        self.n
    }
    fn n_actions(&self, _: usize) -> usize {
        N_ACTIONS
    }
    fn obs_dim(&self, _: usize) -> usize {
        OBS_DIM
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        &self.neighbors[i]
    }
    fn distance(&self, i: usize, j: usize) -> usize {
        i.abs_diff(j)
    }
    fn episode_steps(&self) -> usize {
        self.cfg.episode_steps
    }
    fn t(&self) -> usize {
        self.t
    }

    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let f = self.draw_init_factor(seed);
        self.reset_with_factor(f);
        Ok(())
    }

    fn set_train_mode(&mut self, train: bool) {
        self.train_mode = train;
    }

    fn collided(&self) -> bool {
        self.collided
    }

    /// Step t -> t+1, all vehicles simultaneously from the state at t.
    fn step(&mut self, actions: &[usize], rewards: &mut [f64]) -> Result<bool, EnvError> {
        check_actions(self, actions)?;
        if self.done {
            return Err(EnvError::EpisodeOver);
        }
        let c = &self.cfg;
        if !self.collided {
            // 1-3: OVM command, clipped acceleration, clipped speed.
            for i in 0..self.n {
                let (alpha, beta) = ACTION_GAINS[actions[i]];
                let v = self.v[i];
                let u_cmd = alpha * (self.vh(self.h[i]) - v) + beta * (self.v_lead(i) - v);
                let v_next = (v + u_cmd.clamp(c.u_min, c.u_max) * c.dt).clamp(0.0, c.v_max);
                self.v_next[i] = v_next;
                self.u[i] = (v_next - v) / c.dt;
            }
            // 4: trapezoid headway update with the leader's old and new speed.
            for i in 0..self.n {
                let (v_lead, v_lead_next) = if i == 0 {
                    (self.v0[self.t], self.v0[self.t + 1])
                } else {
                    (self.v[i - 1], self.v_next[i - 1])
                };
                self.h[i] += 0.5 * c.dt * (v_lead + v_lead_next - self.v[i] - self.v_next[i]);
            }
            self.v.copy_from_slice(&self.v_next);
            self.collided = self.h.iter().any(|&h| h < c.h_min);
        }
        if self.collided {
            // Collision: -G for everyone; dynamics stay frozen from here on.
            rewards.fill(-c.collision_penalty);
        } else {
            self.write_rewards(rewards);
        }
        self.t += 1;
        let batch_end = self.t.is_multiple_of(c.n_step);
        self.done = (self.collided && batch_end) || self.t >= c.episode_steps;
        Ok(self.done)
    }

    /// `[(v-v*)/v*, clip((v_lead-v)/5, ±2), clip((vh(h)-v)/5, ±2),
    ///   (h + (v_lead-v) dt - h*)/h*, u/u_max]` (docs/model.md section 1).
    fn observe(&self, j: usize, out: &mut [f64]) {
        let c = &self.cfg;
        let (h, v) = (self.h[j], self.v[j]);
        let v_lead = self.v_lead(j);
        out[0] = (v - c.v_star) / c.v_star;
        out[1] = ((v_lead - v) / VDIFF).clamp(-VDIFF_CLIP, VDIFF_CLIP);
        out[2] = ((self.vh(h) - v) / VDIFF).clamp(-VDIFF_CLIP, VDIFF_CLIP);
        out[3] = (h + (v_lead - v) * c.dt - c.h_star) / c.h_star;
        out[4] = self.u[j] / c.u_max;
    }
}

/// Everything of a [`CaccEnv`] that changes during an episode (the lead
/// vehicle's profile follows from `init_factor`): what a copy of a
/// mid-episode env needs to continue it bit for bit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaccState {
    pub h: Vec<f64>,
    pub v: Vec<f64>,
    pub u: Vec<f64>,
    pub t: usize,
    pub collided: bool,
    pub done: bool,
    pub init_factor: f64,
}

/// A [`CaccState`] that does not fit the env it is restored into.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid platoon state: {0}")]
pub struct StateError(String);

impl CaccEnv {
    /// The current dynamic state (see [`CaccEnv::restore`]).
    pub fn snapshot(&self) -> CaccState {
        CaccState {
            h: self.h.clone(),
            v: self.v.clone(),
            u: self.u.clone(),
            t: self.t,
            collided: self.collided,
            done: self.done,
            init_factor: self.init_factor,
        }
    }

    /// Continue from `s` (taken from an env of the same configuration):
    /// the lead profile is rebuilt from its factor, the rest copied. On an
    /// error the env is unchanged.
    pub fn restore(&mut self, s: &CaccState) -> Result<(), StateError> {
        let n = self.n;
        for (name, x) in [("h", &s.h), ("v", &s.v), ("u", &s.u)] {
            if x.len() != n {
                return Err(StateError(format!(
                    "`{name}` has {} values: expected {n} (one per vehicle)",
                    x.len()
                )));
            }
            if let Some(bad) = x.iter().find(|x| !x.is_finite()) {
                return Err(StateError(format!(
                    "`{name}` holds {bad}: allowed finite numbers"
                )));
            }
        }
        if s.t > self.cfg.episode_steps {
            return Err(StateError(format!(
                "`t` = {} is out of range: allowed 0..={}",
                s.t, self.cfg.episode_steps
            )));
        }
        if !(s.init_factor.is_finite() && s.init_factor > 0.0) {
            return Err(StateError(format!(
                "`init_factor` = {} is out of range: allowed a finite number > 0",
                s.init_factor
            )));
        }
        self.reset_with_factor(s.init_factor);
        self.h.copy_from_slice(&s.h);
        self.v.copy_from_slice(&s.v);
        self.u.copy_from_slice(&s.u);
        self.t = s.t;
        self.collided = s.collided;
        self.done = s.done;
        Ok(())
    }
}

impl CaccEnv {
    /// Put the platoon in an arbitrary state (tests only).
    #[cfg(test)]
    pub(crate) fn set_state(&mut self, h: &[f64], v: &[f64]) {
        self.h.copy_from_slice(h);
        self.v.copy_from_slice(v);
    }
}

#[cfg(test)]
mod tests;
