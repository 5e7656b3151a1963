//! Micro-benchmark of the channel (not a test: no timing assertions).
//!
//! Run with `cargo test --release --lib comm::channel::bench -- --ignored
//! --nocapture --test-threads=1`. One tick is what a platoon step asks of
//! the step channel: 8 vehicles each broadcast a 20-byte state, the tick
//! is delivered and each receiver reads its neighbours' latest messages.

use std::hint::black_box;
use std::time::Instant;

use super::*;

fn per_tick_ns(c: &ChannelConfig, ticks: u64) -> f64 {
    let graph = CommGraph::chain(8);
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let mut ch = Channel::new(c, &graph, 1, Flow::States, 0.1).unwrap();
        let start = Instant::now();
        for t in 0..ticks {
            for i in 0..8 {
                black_box(ch.broadcast(t, i, 20).unwrap());
            }
            black_box(ch.deliver(t).unwrap().len());
            for to in 0..8 {
                for slot in 0..2 {
                    black_box(ch.latest_slot(to, slot));
                }
            }
        }
        best = best.min(start.elapsed().as_nanos() as f64 / ticks as f64);
    }
    best
}

#[test]
#[ignore]
fn bench_channel() {
    let perfect = ChannelConfig::default();
    let lossy = ChannelConfig {
        loss: Loss::GilbertElliott {
            p_good_to_bad: 0.05,
            p_bad_to_good: 0.25,
            loss_good: 0.01,
            loss_bad: 0.8,
        },
        delay_steps: 1,
        jitter_steps: 1,
        max_age_steps: 2,
        medium: Medium::Queue,
        ..ChannelConfig::default()
    };
    for (name, c) in [("perfect", &perfect), ("lossy (GE, delay, queue)", &lossy)] {
        let ns = per_tick_ns(c, 100_000);
        println!(
            "channel {name}: {ns:.0} ns per tick of 8 broadcasts ({:.1} ns per message)",
            ns / 8.0
        );
    }
}
