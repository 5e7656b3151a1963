//! Speed of the traffic-signal environment against plain SUMO (issue 13's
//! target: an episode at most 1.15x plain `sumo` on the same network,
//! routes and seed). Interleaves the two, `REPEATS` times (default 3), and
//! prints each run and the medians of wall time.
//!
//! `cargo run --release --example atsc_speed [REPEATS]`

use std::time::Instant;

use macacc::env::MultiAgentEnv;
use macacc::env::atsc::{AtscConfig, AtscEnv, N_AGENTS, default_cache_dir, time_plain_sumo};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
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
    let (mut plain, mut ours) = (Vec::new(), Vec::new());
    let mut r = [0.0; N_AGENTS];
    for k in 0..repeats {
        let p = time_plain_sumo(&cfg, &cache, 12)?.as_secs_f64();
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
            "run {k}: plain sumo {p:.2} s, environment {e:.2} s ({:.3}x)",
            e / p
        );
        plain.push(p);
        ours.push(e);
    }
    let (p, e) = (median(&mut plain), median(&mut ours));
    println!(
        "median: plain sumo {p:.2} s, environment {e:.2} s, ratio {:.3}",
        e / p
    );
    Ok(())
}
