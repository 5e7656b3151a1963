//! `macacc simulate --env atsc` (through [`crate::simulate::run`]): run the grid on a given action sequence
//! and record rewards and observations as CSV:
//! `step, r_1..r_25, o_1_1..o_1_12, ..., o_25_1..o_25_12`; row 0 is the
//! observation right after reset (rewards 0), row t the rewards of step t
//! and the observation after it.

use anyhow::{Context, Result, bail};
use std::fmt::Write as _;

use super::{AtscEnv, N_ACTIONS, N_AGENTS, OBS_DIM};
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

/// Run `actions` from a reset with `seed`; the CSV text. Stops early at the
/// episode's end if the file is longer (an error names the line).
pub fn run(env: &mut AtscEnv, seed: u64, actions: &[[usize; N_AGENTS]]) -> Result<String> {
    if actions.len() > env.episode_steps() {
        bail!(
            "the actions file has {} lines but an episode has {} steps",
            actions.len(),
            env.episode_steps()
        );
    }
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
    env.reset(seed)?;
    let mut r = [0.0; N_AGENTS];
    let mut o = [0.0; OBS_DIM];
    push_row(&mut s, 0, &r, env, &mut o);
    for (t, a) in actions.iter().enumerate() {
        env.step(a, &mut r)
            .with_context(|| format!("at step {} (actions line {})", t + 1, t + 1))?;
        push_row(&mut s, t + 1, &r, env, &mut o);
    }
    env.finish_episode()?;
    Ok(s)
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
}
