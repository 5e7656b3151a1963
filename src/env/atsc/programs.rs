//! The signal programs: the five phases an agent chooses from, the
//! yellow part of a change, the programs the environment's SUMO runs
//! ([`control_programs`]) and those that replay an episode in plain SUMO
//! ([`replay_programs`]).

use super::AtscError;
use super::config::AtscConfig;
use super::network;

/// The five phases (signal states of the 12 links: N r/s/l, E, S, W).
pub const PHASES: [&str; 5] = [
    "GGgrrrGGgrrr",
    "rrrGrGrrrGrG",
    "rrrGGrrrrGGr",
    "rrrGGGrrrrrr",
    "rrrrrrrrrGGG",
];
/// Actions per agent.
pub const N_ACTIONS: usize = PHASES.len();
/// Observation length per agent (signal links of an intersection).
pub const OBS_DIM: usize = 12;
/// Agents (intersections).
pub const N_AGENTS: usize = network::N * network::N;

/// The first part of a step from phase `prev` to `next`: the links that
/// turn from green to red show yellow and those turning red to green stay
/// red; no such link (or the same phase) means the new phase directly.
fn yellow_state(prev: &str, next: &str) -> String {
    let turns_red = prev
        .bytes()
        .zip(next.bytes())
        .any(|(p, n)| matches!(p, b'G' | b'g') && n == b'r');
    if prev == next || !turns_red {
        return next.to_string();
    }
    prev.bytes()
        .zip(next.bytes())
        .map(|(p, n)| match (p, n) {
            (b'G' | b'g', b'r') => 'y',
            (b'r', b'G' | b'g') => 'r',
            (_, n) => n as char,
        })
        .collect()
}

/// The environment's signal programs (a SUMO additional file, program
/// `macacc` of every signal) and the phase index a change of phase jumps
/// to, `jump[prev * 5 + a]`. Phases 0..5 are [`PHASES`]; every change
/// from `prev` to `a` in which a green link turns red gets its own yellow
/// phase ([`yellow_state`], `yellow_s` long) followed by a copy of phase
/// `a`, so that SUMO switches from yellow to green by itself, at the same
/// second at which the reference's second TraCI command would. Green
/// phases last longer than an episode: a held phase is simply not touched.
pub fn control_programs(cfg: &AtscConfig) -> (String, Vec<i32>) {
    use std::fmt::Write as _;
    let hold = cfg.episode_s() + u64::from(cfg.control_interval_s);
    let mut phases: Vec<(u64, String)> = PHASES.iter().map(|p| (hold, p.to_string())).collect();
    let mut jump = vec![0; N_ACTIONS * N_ACTIONS];
    for p in 0..N_ACTIONS {
        for a in 0..N_ACTIONS {
            let y = yellow_state(PHASES[p], PHASES[a]);
            jump[p * N_ACTIONS + a] = if y != PHASES[a] && cfg.yellow_s > 0 {
                phases.push((u64::from(cfg.yellow_s), y));
                phases.push((hold, PHASES[a].to_string()));
                (phases.len() - 2) as i32
            } else {
                a as i32
            };
        }
    }
    let mut s = String::from("<additional>\n");
    for i in 0..N_AGENTS {
        let _ = writeln!(
            s,
            "  <tlLogic id=\"nt{}\" programID=\"macacc\" offset=\"0\" type=\"static\">",
            i + 1
        );
        for (d, state) in &phases {
            let _ = writeln!(s, "    <phase duration=\"{d}\" state=\"{state}\"/>");
        }
        s.push_str("  </tlLogic>\n");
    }
    s.push_str("</additional>\n");
    (s, jump)
}

/// Static signal programs (a SUMO additional file) that replay `actions`,
/// one joint action per control step from the reset on, with the
/// environment's timings: each step shows its yellow part (when a green
/// link turns red, [`yellow_state`]) for `yellow_s`, then the phase, as
/// [`AtscEnv`]'s step runs them, but with no TraCI at all. Plain `sumo` with these
/// programs simulates what the environment's episode simulated, so it is
/// the baseline of the speed target with the same signal timings.
pub fn replay_programs(cfg: &AtscConfig, actions: &[Vec<usize>]) -> Result<String, AtscError> {
    use std::fmt::Write as _;
    let (dt, yellow) = (cfg.control_interval_s, cfg.yellow_s);
    let mut s = String::from("<additional>\n");
    for i in 0..N_AGENTS {
        let _ = writeln!(
            s,
            "  <tlLogic id=\"nt{}\" programID=\"replay\" offset=\"0\" type=\"static\">",
            i + 1
        );
        let mut prev = 0;
        for (t, joint) in actions.iter().enumerate() {
            let a = match joint.get(i) {
                Some(&a) if a < N_ACTIONS && joint.len() == N_AGENTS => a,
                _ => {
                    return Err(AtscError::Tool(format!(
                        "replay: step {t} is not a joint action of {N_AGENTS} phases in 0..{N_ACTIONS}"
                    )));
                }
            };
            let y = yellow_state(PHASES[prev], PHASES[a]);
            if y != PHASES[a] && yellow > 0 {
                let _ = writeln!(s, "    <phase duration=\"{yellow}\" state=\"{y}\"/>");
                let _ = writeln!(
                    s,
                    "    <phase duration=\"{}\" state=\"{}\"/>",
                    dt - yellow,
                    PHASES[a]
                );
            } else {
                let _ = writeln!(s, "    <phase duration=\"{dt}\" state=\"{}\"/>", PHASES[a]);
            }
            prev = a;
        }
        if actions.is_empty() {
            let _ = writeln!(s, "    <phase duration=\"{dt}\" state=\"{}\"/>", PHASES[0]);
        }
        s.push_str("  </tlLogic>\n");
    }
    s.push_str("</additional>\n");
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yellow_only_when_a_green_link_turns_red() {
        // Same phase: no yellow.
        assert_eq!(yellow_state(PHASES[0], PHASES[0]), PHASES[0]);
        // Phase 0 -> 1: N/S links 0,1,2 and 6,7,8 turn red (yellow); E/W
        // links 3,5,9,11 turn green (stay red during the yellow).
        assert_eq!(yellow_state(PHASES[0], PHASES[1]), "yyyrrryyyrrr");
        // 1 -> 3 (rrrGrGrrrGrG -> rrrGGGrrrrrr): links 9, 11 turn red,
        // link 4 turns green, link 3 and 5 stay green.
        assert_eq!(yellow_state(PHASES[1], PHASES[3]), "rrrGrGrrryry");
        // Every change between two different phases turns a link red.
        for (p, from) in PHASES.iter().enumerate() {
            for (a, to) in PHASES.iter().enumerate() {
                assert_eq!(yellow_state(from, to).contains('y'), p != a);
            }
        }
    }

    /// (duration, state) of every phase of signal `id`'s program.
    fn program_of(xml: &str, id: &str) -> Vec<(u64, String)> {
        let head = format!("<tlLogic id=\"{id}\" programID=\"macacc\"");
        let start = xml.find(&head).unwrap();
        let body = &xml[start..start + xml[start..].find("</tlLogic>").unwrap()];
        body.lines()
            .filter(|l| l.trim_start().starts_with("<phase "))
            .map(|l| {
                let attr = |k: &str| {
                    let i = l.find(&format!("{k}=\"")).unwrap() + k.len() + 2;
                    l[i..i + l[i..].find('"').unwrap()].to_string()
                };
                (attr("duration").parse().unwrap(), attr("state"))
            })
            .collect()
    }

    #[test]
    fn control_programs_put_each_change_behind_its_yellow() {
        let cfg = AtscConfig::default();
        let (xml, jump) = control_programs(&cfg);
        let hold = 3600 + 5;
        let prog = program_of(&xml, "nt1");
        // The 5 phases, then a yellow + green pair for each of the 20
        // changes (every change turns a link red).
        assert_eq!(prog.len(), 5 + 2 * 20);
        for (a, p) in PHASES.iter().enumerate() {
            assert_eq!(prog[a], (hold, p.to_string()));
            assert_eq!(jump[a * N_ACTIONS + a], a as i32);
        }
        // 0 -> 1 by hand: N/S links yellow for 2 s, then phase 1.
        let j = jump[1] as usize;
        assert_eq!(prog[j], (2, "yyyrrryyyrrr".to_string()));
        assert_eq!(prog[j + 1], (hold, PHASES[1].to_string()));
        let mut seen = std::collections::BTreeSet::new();
        for p in 0..N_ACTIONS {
            for a in (0..N_ACTIONS).filter(|&a| a != p) {
                let j = jump[p * N_ACTIONS + a] as usize;
                assert!(seen.insert(j), "two changes share phase {j}");
                assert_eq!(prog[j], (2, yellow_state(PHASES[p], PHASES[a])));
                assert_eq!(prog[j + 1], (hold, PHASES[a].to_string()));
            }
        }
        // Every signal runs the same program.
        assert_eq!(xml.matches("<tlLogic ").count(), N_AGENTS);
        assert_eq!(program_of(&xml, "nt25"), prog);
        // No yellow: the five phases, and a change jumps to its phase.
        let (xml, jump) = control_programs(&AtscConfig {
            yellow_s: 0,
            ..Default::default()
        });
        assert_eq!(program_of(&xml, "nt7").len(), 5);
        assert!((0..25).all(|k| jump[k] == (k % N_ACTIONS) as i32));
    }
}
