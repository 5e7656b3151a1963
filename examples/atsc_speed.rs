//! Speed of the traffic-signal environment against plain SUMO (issue 13's
//! target: an episode at most 1.15x plain `sumo` on the same network,
//! routes and seed). Interleaves three runs, `REPEATS` times (default 3):
//! plain `sumo` with the network's own static programs, plain `sumo` with a
//! static program equal to the environment's action pattern (the same
//! signal timings: phases 0, 1, 2 for 30 s each with the 2 s yellows), and
//! an environment episode with that pattern; prints the medians.
//!
//! `cargo run --release --example atsc_speed [REPEATS]`

use std::fmt::Write as _;
use std::time::Instant;

use macacc::env::MultiAgentEnv;
use macacc::env::atsc::{AtscConfig, AtscEnv, N_AGENTS, default_cache_dir, time_plain_sumo};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A static program per signal equal to the pattern below: phase 0 for the
/// first 30 s, then (yellow 2 s, next phase 28 s) over phases 1, 2, 0, ...
fn pattern_programs() -> String {
    use macacc::env::atsc::PHASES;
    fn yellow(from: &str, to: &str) -> String {
        from.bytes()
            .zip(to.bytes())
            .map(|(p, n)| match (p, n) {
                (b'G' | b'g', b'r') => 'y',
                (b'r', b'G' | b'g') => 'r',
                (_, n) => n as char,
            })
            .collect()
    }
    let mut s = String::from("<additional>\n");
    for k in 1..=N_AGENTS {
        let _ = writeln!(
            s,
            "  <tlLogic id=\"nt{k}\" programID=\"pattern\" offset=\"0\" type=\"static\">"
        );
        let _ = writeln!(s, "    <phase duration=\"30\" state=\"{}\"/>", PHASES[0]);
        let mut cur = 0;
        for _ in 0..(3600 / 30) {
            let next = (cur + 1) % 3;
            let _ = writeln!(
                s,
                "    <phase duration=\"2\" state=\"{}\"/>",
                yellow(PHASES[cur], PHASES[next])
            );
            let _ = writeln!(s, "    <phase duration=\"28\" state=\"{}\"/>", PHASES[next]);
            cur = next;
        }
        s.push_str("  </tlLogic>\n");
    }
    s.push_str("</additional>\n");
    s
}

fn main() -> anyhow::Result<()> {
    let repeats: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(3);
    let cfg = AtscConfig::default();
    let cache = default_cache_dir();
    let mut env = AtscEnv::new(&cfg, &cache)?;
    let (mut plain, mut same, mut ours): (Vec<f64>, Vec<f64>, Vec<f64>) = Default::default();
    let dir = std::env::temp_dir().join(format!("atsc-speed-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let tll = dir.join("pattern.tll.xml");
    std::fs::write(&tll, pattern_programs())?;
    let net = env.network().dir.clone();
    let plain_pattern = || -> anyhow::Result<f64> {
        let start = Instant::now();
        let st = std::process::Command::new("sumo")
            .arg("-c")
            .arg(net.join("exp.sumocfg"))
            .args([
                "--seed",
                "12",
                "--no-step-log",
                "True",
                "--time-to-teleport",
                "600",
            ])
            .args([
                "--no-warnings",
                "True",
                "--duration-log.disable",
                "True",
                "--end",
                "3600",
            ])
            .arg("--additional-files")
            .arg(format!(
                "{},{}",
                net.join("exp.add.xml").display(),
                tll.display()
            ))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()?;
        anyhow::ensure!(st.success(), "sumo with the pattern program failed: {st}");
        Ok(start.elapsed().as_secs_f64())
    };
    let mut r = [0.0; N_AGENTS];
    for k in 0..repeats {
        let p = time_plain_sumo(&cfg, &cache, 12)?.as_secs_f64();
        let q = plain_pattern()?;
        let start = Instant::now();
        env.reset(12)?;
        // Phases 0, 1, 2 for 30 s each, as the static program cycles.
        let mut t = 0;
        while !env.step(&[(t / 6) % 3; N_AGENTS], &mut r)? {
            t += 1;
        }
        env.finish_episode()?;
        let e = start.elapsed().as_secs_f64();
        println!(
            "run {k}: plain sumo {p:.2} s, with the pattern's timings {q:.2} s, environment {e:.2} s ({:.3}x the latter)",
            e / q
        );
        plain.push(p);
        same.push(q);
        ours.push(e);
    }
    let (p, q, e) = (median(&mut plain), median(&mut same), median(&mut ours));
    println!(
        "median: plain sumo {p:.2} s, with the same timings {q:.2} s, environment {e:.2} s, ratio {:.3}",
        e / q
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
