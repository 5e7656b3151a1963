//! Size and speed of the wire's coding kinds on real QMACACC(n) messages:
//! the critic LSTM block (`lstm_layer_c`, 33,280 values) of every agent of
//! a trained run, quantized with the project's quantizer. The measurement
//! behind docs/comm.md; run it on a run directory's model with
//!
//! ```text
//! MACACC_COMM_MODEL=/tmp/comm-run/model.safetensors \
//!   cargo test --release --lib wire::measure -- --ignored --nocapture
//! ```
//!
//! Every message must round-trip and no kind may exceed fixed width, so
//! the measurement also checks the codec on real weights. A unit test, so
//! that it can still force kind 2 ([`Coding::Entropy`] is test-only).

use crate::comm::quant::Quantizer;
use crate::comm::testutil::rng;
use crate::comm::wire::{self, Coding, Message, TensorMsg};
use crate::tensorfile::TensorFile;
use std::time::Instant;

const PARTS: [&str; 4] = ["weight_ih", "weight_hh", "bias_ih", "bias_hh"];
const KINDS: [Coding; 3] = [Coding::RunLength, Coding::Entropy, Coding::FixedWidth];
/// Repeated timings per (agent, n, kind): each the mean of `REPS` calls.
const RUNS: usize = 21;
const REPS: usize = 10;

/// Every agent's critic LSTM block, as (shape, values) per tensor.
fn blocks(model: &TensorFile) -> Vec<Vec<(Vec<u32>, Vec<f32>)>> {
    let mut out = Vec::new();
    for agent in 0.. {
        let name = |p: &str| format!("{agent}.lstm_layer_c.{p}");
        if !model.tensors.contains_key(&name(PARTS[0])) {
            break;
        }
        out.push(
            PARTS
                .iter()
                .map(|p| {
                    let t = &model.tensors[&name(p)];
                    let shape = t.shape.iter().map(|&d| d as u32).collect();
                    (shape, t.data.clone())
                })
                .collect(),
        );
    }
    out
}

fn quantized(block: &[(Vec<u32>, Vec<f32>)], n: u32, seed: u64) -> Message {
    let q = Quantizer::new(n).expect("n is in range");
    let mut rng = rng(seed);
    Message {
        sender: 0,
        round: 1,
        tensors: block
            .iter()
            .map(|(s, x)| TensorMsg::quantized(s.clone(), q.quantize(x, &mut rng).expect("finite")))
            .collect(),
    }
}

/// Median, and the 10th and 90th percentiles, in microseconds.
fn spread(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize] * 1e6;
    (at(0.5), at(0.1), at(0.9))
}

#[test]
#[ignore = "a measurement: needs MACACC_COMM_MODEL (a trained model.safetensors)"]
fn coding_kinds_on_trained_critic_blocks() {
    let path = std::env::var("MACACC_COMM_MODEL")
        .expect("set MACACC_COMM_MODEL to a run's model.safetensors");
    let model = TensorFile::load(std::path::Path::new(&path)).expect("a readable model");
    let blocks = blocks(&model);
    assert!(
        !blocks.is_empty(),
        "no `0.lstm_layer_c.*` tensors in {path}"
    );
    let params: usize = blocks[0].iter().map(|(_, x)| x.len()).sum();
    println!("{} agents, {params} parameters per message", blocks.len());
    println!(
        "{:>2} {:>10} {:>8} {:>8} {:>6} {:>10} {:>10} {:>10}",
        "n", "coding", "bytes", "bits/p", "vs RL", "enc us", "dec us", "enc+dec us"
    );
    println!("   (sizes: mean over agents; times: median [p10, p90] over agents x {RUNS} runs)");
    let (mut buf, mut out) = (Vec::new(), Message::default());
    for n in [1u32, 2, 4] {
        let msgs: Vec<Message> = blocks
            .iter()
            .enumerate()
            .map(|(i, b)| quantized(b, n, 100 + i as u64))
            .collect();
        let mut rl_bytes = 0.0;
        for kind in KINDS {
            let (mut bytes, mut enc, mut dec, mut both) = (0.0, vec![], vec![], vec![]);
            for m in &msgs {
                wire::encode_into(m, kind, &mut buf).expect("encodable");
                wire::decode_into(&buf, &mut out).expect("decodable");
                assert_eq!(&out, m, "{kind:?} n={n} round-trips");
                let fixed = wire::encode(m, Coding::FixedWidth)
                    .expect("encodable")
                    .len();
                assert!(
                    buf.len() <= fixed,
                    "{kind:?} n={n}: {} > {fixed}",
                    buf.len()
                );
                bytes += buf.len() as f64 / msgs.len() as f64;
                for _ in 0..RUNS {
                    let s = Instant::now();
                    for _ in 0..REPS {
                        wire::encode_into(m, kind, &mut buf).expect("encodable");
                    }
                    let e = s.elapsed().as_secs_f64() / REPS as f64;
                    let s = Instant::now();
                    for _ in 0..REPS {
                        wire::decode_into(&buf, &mut out).expect("decodable");
                    }
                    let d = s.elapsed().as_secs_f64() / REPS as f64;
                    enc.push(e);
                    dec.push(d);
                    both.push(e + d);
                }
            }
            if kind == Coding::RunLength {
                rl_bytes = bytes;
            }
            let ((e, e1, e9), (d, d1, d9), (b, b1, b9)) = (spread(enc), spread(dec), spread(both));
            println!(
                "{n:>2} {:>10} {bytes:>8.0} {:>8.4} {:>+5.1}% {e:>10.1} {d:>10.1} {b:>10.1}   \
                 [enc {e1:.1}-{e9:.1}, dec {d1:.1}-{d9:.1}, sum {b1:.1}-{b9:.1}]",
                format!("{kind:?}"),
                bytes * 8.0 / params as f64,
                100.0 * (bytes / rl_bytes - 1.0),
            );
        }
    }
}
