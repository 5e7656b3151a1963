//! `macacc simulate --env atsc` (through [`crate::simulate::run`]): run the grid on a given action sequence
//! and record rewards and observations as CSV:
//! `step, r_1..r_25, o_1_1..o_1_12, ..., o_25_1..o_25_12`; row 0 is the
//! observation right after reset (rewards 0), row t the rewards of step t
//! and the observation after it.

use anyhow::{Context, Result, bail};
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use super::{AtscEnv, N_ACTIONS, N_AGENTS, OBS_DIM, gui};
use crate::env::MultiAgentEnv;
use crate::io::push_f64;

/// Parse an actions file: one line per 5 s control step, 25 comma-separated
/// phases in 0..=4 (agents nt1..nt25). Errors name the (1-based) line.
/// Trailing blank lines are ignored.
pub fn parse_actions(text: &str) -> Result<Vec<[usize; N_AGENTS]>> {
    let lines: Vec<&str> = text.lines().collect();
    let Some(last) = lines.iter().rposition(|l| !l.trim().is_empty()) else {
        bail!(
            "the actions file has no action lines (expected {N_AGENTS} comma-separated phases per line)"
        );
    };
    let mut out = Vec::with_capacity(last + 1);
    for (k, line) in lines[..=last].iter().enumerate() {
        let lineno = k + 1;
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != N_AGENTS || fields.iter().any(|f| f.is_empty()) {
            let got = if line.trim().is_empty() {
                0
            } else {
                fields.len()
            };
            bail!(
                "actions line {lineno}: expected {N_AGENTS} comma-separated phases (one per intersection nt1..nt25), got {got}"
            );
        }
        let mut row = [0; N_AGENTS];
        for (i, f) in fields.iter().enumerate() {
            match f.parse::<usize>() {
                Ok(a) if a < N_ACTIONS => row[i] = a,
                _ => bail!(
                    "actions line {lineno}, intersection nt{}: `{f}` is not a phase: allowed integers 0..={}",
                    i + 1,
                    N_ACTIONS - 1
                ),
            }
        }
        out.push(row);
    }
    Ok(out)
}

fn push_row(s: &mut String, t: usize, r: &[f64], env: &AtscEnv, o: &mut [f64]) {
    let _ = write!(s, "{t}");
    for x in r {
        s.push(',');
        push_f64(s, *x);
    }
    for i in 0..N_AGENTS {
        env.observe(i, o);
        for x in o.iter() {
            s.push(',');
            push_f64(s, *x);
        }
    }
    s.push('\n');
}

/// What happens around the steps of a recorded episode (the GUI replay).
#[derive(Debug, Clone, Default)]
pub struct Replay {
    /// A pause after every step but the last, to watch the GUI.
    pub delay: Duration,
    /// Ask sumo-gui for a screenshot to this file, taken while the last
    /// step is drawn (needs [`AtscEnv::set_gui`]).
    pub screenshot: Option<PathBuf>,
}

/// A recorded episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// The CSV text (see the module documentation).
    pub csv: String,
    /// Per step 1..=T, the rewards of the 25 intersections (the CSV's
    /// `r_i` columns of rows 1..=T).
    pub rewards: Vec<[f64; N_AGENTS]>,
}

impl Recorded {
    /// Steps simulated.
    pub fn steps(&self) -> usize {
        self.rewards.len()
    }
}

fn header() -> String {
    let mut s = String::from("step");
    for i in 1..=N_AGENTS {
        let _ = write!(s, ",r_{i}");
    }
    for i in 1..=N_AGENTS {
        for k in 1..=OBS_DIM {
            let _ = write!(s, ",o_{i}_{k}");
        }
    }
    s.push('\n');
    s
}

/// Run `steps` steps from a reset with `seed`, `choose` filling each
/// step's 25 phases (it sees the environment after the previous step and
/// the step's 0-based index); the CSV and the rewards. `replay` adds the
/// GUI's pauses and screenshot.
pub fn record(
    env: &mut AtscEnv,
    seed: u64,
    steps: usize,
    replay: &Replay,
    mut choose: impl FnMut(&AtscEnv, usize, &mut [usize]) -> Result<()>,
) -> Result<Recorded> {
    if steps > env.episode_steps() {
        bail!(
            "{steps} steps were asked for, but an episode has {} steps",
            env.episode_steps()
        );
    }
    // sumo-gui writes the screenshot itself, in place: into a temporary
    // directory, moved to the target once whole, so the target is never
    // half a file (nor an earlier run's taken for this one's).
    let shot = match &replay.screenshot {
        Some(p) => Some(gui::TemporaryShot::new(p)?),
        None => None,
    };
    let mut s = header();
    env.reset(seed)?;
    let mut r = [0.0; N_AGENTS];
    let mut o = [0.0; OBS_DIM];
    let mut a = [0; N_AGENTS];
    let mut rewards = Vec::with_capacity(steps);
    push_row(&mut s, 0, &r, env, &mut o);
    for t in 0..steps {
        choose(env, t, &mut a)?;
        if t + 1 == steps
            && let Some(p) = shot.as_ref().map(|s| &s.file)
        {
            env.screenshot(p).with_context(|| {
                format!("cannot ask sumo-gui for the screenshot {}", p.display())
            })?;
        }
        env.step(&a, &mut r)
            .with_context(|| format!("at step {} (actions line {})", t + 1, t + 1))?;
        push_row(&mut s, t + 1, &r, env, &mut o);
        rewards.push(r);
        if t + 1 < steps && !replay.delay.is_zero() {
            std::thread::sleep(replay.delay);
        }
    }
    env.finish_episode()?;
    if let (Some(t), Some(p)) = (shot, &replay.screenshot) {
        // The GUI has closed: whatever it was going to write is written
        // or about to be (its drawing thread may lag its TraCI answers).
        t.finish(p)?;
    }
    Ok(Recorded { csv: s, rewards })
}

/// Run `actions` from a reset with `seed`; the CSV text. An actions file
/// longer than an episode is an error.
pub fn run(env: &mut AtscEnv, seed: u64, actions: &[[usize; N_AGENTS]]) -> Result<String> {
    run_replay(env, seed, actions, &Replay::default()).map(|r| r.csv)
}

/// [`run`] with the GUI's pauses and screenshot; the whole record.
pub fn run_replay(
    env: &mut AtscEnv,
    seed: u64,
    actions: &[[usize; N_AGENTS]],
    replay: &Replay,
) -> Result<Recorded> {
    if actions.len() > env.episode_steps() {
        bail!(
            "the actions file has {} lines but an episode has {} steps",
            actions.len(),
            env.episode_steps()
        );
    }
    record(env, seed, actions.len(), replay, |_, t, a| {
        a.copy_from_slice(&actions[t]);
        Ok(())
    })
}

/// The queue heatmap's numbers: `queue[i][t - 1]` is intersection
/// `nt{i+1}`'s halting vehicles at the end of step `t` (minus its reward:
/// the halting count summed over its 12 signal links' lanes), `time_s[t - 1]`
/// the step's end time `t * interval_s`. Row 0 of the CSV (the reset,
/// rewards 0 by convention) is no measurement and is left out.
#[derive(Debug, Clone, PartialEq)]
pub struct QueueMatrix {
    pub time_s: Vec<f64>,
    pub queue: Vec<Vec<f64>>,
}

impl QueueMatrix {
    /// From the rewards of steps 1..=T, steps `interval_s` seconds long.
    pub fn from_rewards(rewards: &[[f64; N_AGENTS]], interval_s: f64) -> Self {
        let time_s = (1..=rewards.len()).map(|t| t as f64 * interval_s).collect();
        // 0 - r, not -r: an empty queue is 0, not -0.
        let queue = (0..N_AGENTS)
            .map(|i| rewards.iter().map(|r| 0.0 - r[i]).collect())
            .collect();
        Self { time_s, queue }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_parse_with_line_numbers() {
        let ok = format!(
            "{}\n{}\n\n",
            vec!["0"; 25].join(","),
            vec!["4"; 25].join(", ")
        );
        let a = parse_actions(&ok).unwrap();
        assert_eq!(a.len(), 2);
        assert_eq!(a[1], [4; 25]);
        let short = format!("{}\n{}\n", vec!["0"; 25].join(","), vec!["1"; 24].join(","));
        let e = parse_actions(&short).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("got 24"), "{e}");
        let mut bad = vec!["0"; 25];
        bad[6] = "5";
        let e = parse_actions(&bad.join(",")).unwrap_err().to_string();
        assert!(
            e.contains("line 1") && e.contains("nt7") && e.contains("0..=4"),
            "{e}"
        );
        assert!(parse_actions("\n\n").is_err());
    }

    #[test]
    fn the_queue_matrix_is_minus_the_rewards_by_intersection_and_time() {
        let mut r1 = [0.0; N_AGENTS];
        let mut r2 = [0.0; N_AGENTS];
        r1[0] = -3.0;
        r2[0] = -1.0;
        r2[24] = -7.0;
        let m = QueueMatrix::from_rewards(&[r1, r2], 5.0);
        assert_eq!(m.time_s, vec![5.0, 10.0]);
        assert_eq!(m.queue.len(), 25);
        assert_eq!(m.queue[0], vec![3.0, 1.0]);
        assert_eq!(m.queue[24], vec![0.0, 7.0]);
        assert_eq!(m.queue[12], vec![0.0, 0.0]);
        // No negative zeros: an empty queue is drawn (and compared) as 0.
        assert!(m.queue[12][0].is_sign_positive());
    }
}
