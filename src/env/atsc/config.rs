//! Settings of the traffic-signal environment and where its networks
//! are cached.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

use crate::check::{RangeError, range_err};

/// Settings of the traffic-signal environment (docs/model.md section 9 defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AtscConfig {
    /// Intersections per side (only the paper's 5 is built).
    pub grid: usize,
    /// Control interval [s] (one agent step).
    pub control_interval_s: u32,
    /// Yellow time at the start of a step that turns a green link red [s].
    pub yellow_s: u32,
    /// Episode length [steps] (720 = 3600 s).
    pub episode_steps: usize,
    /// Training batch length n_step (docs/model.md section 9: 120); used by the
    /// learner, not by the simulation.
    pub n_step: usize,
    /// Wave normalisation (vehicles per lane divided by this).
    pub norm_wave: f64,
    /// Clip of the normalised wave.
    pub clip_wave: f64,
    /// Peak of flow group 1 [veh/h].
    pub peak_flow1: f64,
    /// Peak of flow group 2 [veh/h].
    pub peak_flow2: f64,
    /// SUMO's `--time-to-teleport` [s].
    pub time_to_teleport_s: i64,
    /// The SUMO binary (a name on PATH or a path).
    pub sumo: String,
    /// The netconvert binary.
    pub netconvert: String,
    /// Seconds to wait for SUMO to accept the TraCI connection.
    pub connect_timeout_s: f64,
    /// Seconds any TraCI read may wait.
    pub read_timeout_s: f64,
    /// Start attempts with a fresh port when SUMO finds its port taken.
    pub port_attempts: usize,
    /// Where built networks are cached; absent = the caller's choice (the
    /// run directory or `$XDG_CACHE_HOME/macacc/atsc`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cache_dir: Option<PathBuf>,
}

impl Default for AtscConfig {
    fn default() -> Self {
        Self {
            grid: 5,
            control_interval_s: 5,
            yellow_s: 2,
            episode_steps: 720,
            n_step: 120,
            norm_wave: 5.0,
            clip_wave: 2.0,
            peak_flow1: 1100.0,
            peak_flow2: 925.0,
            time_to_teleport_s: 600,
            sumo: "sumo".into(),
            netconvert: "netconvert".into(),
            connect_timeout_s: 30.0,
            read_timeout_s: 120.0,
            port_attempts: 5,
            cache_dir: None,
        }
    }
}

fn range(key: &'static str, value: impl std::fmt::Display, allowed: &'static str) -> RangeError {
    range_err(key, value, allowed)
}

impl AtscConfig {
    /// Reject out-of-range values, naming the key and the allowed range.
    pub fn validate(&self) -> Result<(), RangeError> {
        if self.grid != 5 {
            return Err(range("atsc.grid", self.grid, "5 (the paper's 5x5 grid)"));
        }
        if !(1..=3600).contains(&self.control_interval_s) {
            return Err(range(
                "atsc.control_interval_s",
                self.control_interval_s,
                "an integer in 1..=3600",
            ));
        }
        if self.yellow_s >= self.control_interval_s {
            return Err(range(
                "atsc.yellow_s",
                self.yellow_s,
                "an integer in 0..control_interval_s",
            ));
        }
        if self.episode_steps == 0
            || self.episode_steps as u64 * u64::from(self.control_interval_s) > 1_000_000_000
        {
            return Err(range(
                "atsc.episode_steps",
                self.episode_steps,
                "an integer >= 1 (episode up to 1e9 s)",
            ));
        }
        for (k, v) in [
            ("atsc.norm_wave", self.norm_wave),
            ("atsc.clip_wave", self.clip_wave),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(range(k, v, "a finite number > 0"));
            }
        }
        for (k, v) in [
            ("atsc.peak_flow1", self.peak_flow1),
            ("atsc.peak_flow2", self.peak_flow2),
        ] {
            if !(v.is_finite() && (0.0..=1e6).contains(&v)) {
                return Err(range(k, v, "a number in 0..=1e6 [veh/h]"));
            }
        }
        if self.time_to_teleport_s < -1 || self.time_to_teleport_s > i64::from(i32::MAX) {
            return Err(range(
                "atsc.time_to_teleport_s",
                self.time_to_teleport_s,
                "-1 (never) or an integer in 0..=2147483647",
            ));
        }
        for (k, v) in [
            ("atsc.connect_timeout_s", self.connect_timeout_s),
            ("atsc.read_timeout_s", self.read_timeout_s),
        ] {
            if !(v.is_finite() && (0.01..=86_400.0).contains(&v)) {
                return Err(range(k, v, "seconds in 0.01..=86400"));
            }
        }
        if !(1..=100).contains(&self.port_attempts) {
            return Err(range(
                "atsc.port_attempts",
                self.port_attempts,
                "an integer in 1..=100",
            ));
        }
        if self.sumo.is_empty() {
            return Err(range("atsc.sumo", "\"\"", "a binary name or path"));
        }
        if self.netconvert.is_empty() {
            return Err(range("atsc.netconvert", "\"\"", "a binary name or path"));
        }
        Ok(())
    }

    /// Simulated seconds of one episode.
    pub fn episode_s(&self) -> u64 {
        self.episode_steps as u64 * u64::from(self.control_interval_s)
    }
}

/// The default network cache: `$XDG_CACHE_HOME/macacc/atsc`, else
/// `~/.cache/macacc/atsc`, else the temporary directory.
pub fn default_cache_dir() -> PathBuf {
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").filter(|x| !x.is_empty()) {
        return PathBuf::from(x).join("macacc/atsc");
    }
    if let Some(h) = std::env::var_os("HOME").filter(|x| !x.is_empty()) {
        return PathBuf::from(h).join(".cache/macacc/atsc");
    }
    std::env::temp_dir().join("macacc-atsc-cache")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation_names_the_key() {
        assert!(AtscConfig::default().validate().is_ok());
        let c = AtscConfig {
            yellow_s: 5,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("atsc.yellow_s") && e.contains("0..control_interval_s"),
            "{e}"
        );
        let c = AtscConfig {
            grid: 4,
            ..Default::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("atsc.grid"));
        let t: Result<AtscConfig, _> = toml::from_str("episode_step = 3");
        assert!(t.unwrap_err().to_string().contains("episode_step"));
        let t: AtscConfig = toml::from_str("episode_steps = 12").unwrap();
        assert_eq!(t.episode_steps, 12);
        assert_eq!(t.episode_s(), 60);
    }
}
