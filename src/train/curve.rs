//! The training curve, `train.csv`: one row per training episode.

use anyhow::{Result, bail};

use crate::io::push_f64;

/// The header of `train.csv`.
pub const CURVE_HEADER: &str = "step,episode,seed,reward,test_collided,train_reward,train_collided";

/// One row of `train.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeRow {
    /// Training steps after this episode.
    pub step: u64,
    /// 1-based episode number.
    pub episode: u64,
    /// Environment seed of the episode's initial condition.
    pub seed: u64,
    /// The curve: the greedy test episode's mean per-step global test-mode
    /// reward (docs/model.md section 7), or, for runs without test episodes (ATSC,
    /// docs/model.md section 9), the training episode's.
    pub reward: f64,
    pub test_collided: bool,
    /// The training episode's own mean per-step global (training-mode) reward.
    pub train_reward: f64,
    pub train_collided: bool,
}

impl EpisodeRow {
    fn push_csv(&self, s: &mut String) {
        use std::fmt::Write;
        let _ = write!(s, "{},{},{},", self.step, self.episode, self.seed);
        push_f64(s, self.reward);
        let _ = write!(s, ",{},", self.test_collided as u8);
        push_f64(s, self.train_reward);
        let _ = writeln!(s, ",{}", self.train_collided as u8);
    }
}

/// `train.csv` text of `rows`.
pub fn curve_csv(rows: &[EpisodeRow]) -> String {
    let mut s = String::with_capacity(64 * (rows.len() + 1));
    s.push_str(CURVE_HEADER);
    s.push('\n');
    rows.iter().for_each(|r| r.push_csv(&mut s));
    s
}

/// Parse `train.csv` text (as [`curve_csv`] writes it).
pub fn parse_curve(text: &str) -> Result<Vec<EpisodeRow>> {
    let mut lines = text.lines();
    if lines.next() != Some(CURVE_HEADER) {
        bail!("the stored training curve has an unexpected header");
    }
    lines
        .enumerate()
        .map(|(k, l)| {
            let f: Vec<&str> = l.split(',').collect();
            let bad = || anyhow::anyhow!("the stored training curve is corrupt at row {}", k + 1);
            if f.len() != 7 {
                return Err(bad());
            }
            Ok(EpisodeRow {
                step: f[0].parse().map_err(|_| bad())?,
                episode: f[1].parse().map_err(|_| bad())?,
                seed: f[2].parse().map_err(|_| bad())?,
                reward: f[3].parse().map_err(|_| bad())?,
                test_collided: f[4] == "1",
                train_reward: f[5].parse().map_err(|_| bad())?,
                train_collided: f[6] == "1",
            })
        })
        .collect()
}
