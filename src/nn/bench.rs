//! Micro-benchmark of the hot paths (not a test: no timing assertions).
//!
//! Run with `cargo test --release nn::bench -- --ignored --nocapture`.
//! Reports the median of several runs, and the projected single-core cost of
//! the IA2C workload of SPEC section 5 (1M steps x 8 agents, 60-step batches).

use std::hint::black_box;
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::ia2c::{A2cCoefs, Ia2cBatch, Ia2cNet, Ia2cWorkspace};
use super::lstm::{LstmCell, LstmWorkspace};
use super::params::ParamLayout;

/// Median over `runs` of the time per call (ns) of `iters` calls of `f`.
fn median_ns(runs: usize, iters: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..iters.div_ceil(10) {
        f();
    }
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            for _ in 0..iters {
                f();
            }
            s.elapsed().as_nanos() as f64 / iters as f64
        })
        .collect();
    t.sort_by(f64::total_cmp);
    if std::env::var_os("BENCH_MIN").is_some() {
        t[0]
    } else {
        t[runs / 2]
    }
}

#[test]
#[ignore = "benchmark; run explicitly with --ignored --nocapture in release mode"]
fn bench_nn() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
    let runs = 9;

    // Single LSTM step 64 -> 64.
    let mut layout = ParamLayout::new();
    let cell = LstmCell::new(&mut layout, "lstm", 64, 64);
    let mut p = layout.zeros::<f32>();
    cell.init(&mut p, &mut rng);
    let x: Vec<f32> = (0..64).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (mut h, mut c, mut gates) = (vec![0.0f32; 64], vec![0.0f32; 64], vec![0.0f32; 256]);
    let lstm_step = median_ns(runs, 200_000, || {
        cell.step(black_box(&p), black_box(&x), &mut h, &mut c, &mut gates);
    });

    // LSTM sequence forward + backward alone, 60 steps.
    let xs: Vec<f32> = (0..60 * 64).map(|_| rng.random_range(-1.0..1.0)).collect();
    let dh: Vec<f32> = (0..60 * 64).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut ws = LstmWorkspace::new(&cell, 60);
    let mut g = layout.zeros::<f32>();
    let mut dx = vec![0.0f32; 60 * 64];
    let z = vec![0.0f32; 64];
    let lstm_seq = median_ns(runs, 2_000, || {
        cell.forward_seq(black_box(&p), &xs, 60, &z, &z, &mut ws);
        cell.backward_seq(&p, &mut g, &mut ws, &dh, None, None, Some(&mut dx));
    });

    // IA2C agent (15 inputs, 2 neighbours).
    let net = Ia2cNet::new("0.", 15, 4, 2, 64, 64);
    let mut params = net.layout.zeros::<f32>();
    net.init(&mut params, &mut rng);
    let mut aws = Ia2cWorkspace::<f32>::new(&net, 60);
    let obs: Vec<f32> = (0..60 * 15).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (mut h, mut c) = (vec![0.0f32; 64], vec![0.0f32; 64]);
    let mut logits = [0.0f32; 4];
    let mut k = 0;
    let rollout = median_ns(runs, 200_000, || {
        let o = &obs[(k % 60) * 15..(k % 60 + 1) * 15];
        net.actor_step(black_box(&params), o, &mut h, &mut c, &mut aws, &mut logits);
        black_box(net.value(&params, &h, &[k % 4, 3 - k % 4], &mut aws));
        k += 1;
    });
    if std::env::var_os("BENCH_DETAIL").is_some() {
        let mut y64 = vec![0.0f32; 64];
        let fc = median_ns(runs, 200_000, || {
            net.fc
                .forward_row_relu(black_box(&params), &obs[..15], &mut y64)
        });
        let act = median_ns(runs, 200_000, || {
            net.actor.forward_row(black_box(&params), &h, &mut logits)
        });
        let val = median_ns(runs, 200_000, || {
            black_box(net.value(black_box(&params), &h, &[1, 2], &mut aws));
        });
        eprintln!("  fc row {fc:.0} ns, actor row {act:.0} ns, value {val:.0} ns");
    }
    let actions: Vec<usize> = (0..60).map(|t| t % 4).collect();
    let nbr: Vec<usize> = (0..120).map(|t| (t * 7) % 4).collect();
    let ret: Vec<f32> = (0..60).map(|t| (t as f32 * 0.1).sin()).collect();
    let adv: Vec<f32> = (0..60).map(|t| (t as f32 * 0.3).cos()).collect();
    let batch = Ia2cBatch {
        obs: &obs,
        actions: &actions,
        nbr_actions: &nbr,
        returns: &ret,
        advantages: &adv,
        h0: &z,
        c0: &z,
    };
    let mut grads = net.layout.zeros::<f32>();
    let train = median_ns(runs, 2_000, || {
        grads.fill(0.0);
        black_box(net.loss_backward(
            black_box(&params),
            &mut grads,
            &batch,
            A2cCoefs::default(),
            &mut aws,
        ));
    });
    let mut opt = super::optim::RmsProp::<f32>::new(params.len(), Default::default());
    let optim = median_ns(runs, 2_000, || {
        super::optim::clip_grad_norm(&mut grads, 40.0);
        opt.step(&mut params, black_box(&grads));
    });

    let agent_steps = 1e6 * 8.0;
    let total_s = agent_steps * rollout * 1e-9 + agent_steps / 60.0 * (train + optim) * 1e-9;
    eprintln!("nn micro-benchmark (f32, median of {runs} runs):");
    eprintln!("  LSTM step 64->64 (rollout)             {lstm_step:9.0} ns");
    eprintln!("  IA2C rollout step (fc+LSTM+actor+value) {rollout:9.0} ns");
    eprintln!(
        "  LSTM 60-step seq forward+backward      {:9.1} us",
        lstm_seq / 1e3
    );
    eprintln!(
        "  IA2C 60-step batch loss fwd+bwd        {:9.1} us",
        train / 1e3
    );
    eprintln!(
        "  clip + RMSprop step ({} params)      {:9.1} us",
        params.len(),
        optim / 1e3
    );
    eprintln!("  projected 1M steps x 8 agents, 1 core: {total_s:.1} s");
}

#[test]
#[ignore = "benchmark"]
fn bench_kernels() {
    use super::kernels::{matvec_acc, matvec_t_acc, sigmoid_slice, tanh_slice};
    let w: Vec<f32> = (0..256 * 64).map(|i| ((i % 17) as f32) * 0.01).collect();
    let x: Vec<f32> = (0..64).map(|i| i as f32 * 0.01).collect();
    let mut y = vec![0.0f32; 256];
    let mv = median_ns(9, 200_000, || {
        matvec_acc(black_box(&w), black_box(&x), &mut y)
    });
    let mut z = vec![0.0f32; 64];
    let mvt = median_ns(9, 200_000, || {
        matvec_t_acc(black_box(&w), black_box(&y[..256]), &mut z)
    });
    let mut g = vec![0.5f32; 256];
    let sg = median_ns(9, 200_000, || sigmoid_slice(black_box(&mut g)));
    let th = median_ns(9, 200_000, || tanh_slice(black_box(&mut g)));
    for rows in [64usize, 128, 160, 256, 512] {
        let w: Vec<f32> = (0..rows * 64).map(|i| ((i % 17) as f32) * 0.01).collect();
        let mut y = vec![0.0f32; rows];
        let t = median_ns(9, 100_000, || {
            matvec_acc(black_box(&w), black_box(&x), &mut y)
        });
        let mut z = vec![0.0f32; 64];
        let tt = median_ns(9, 100_000, || {
            matvec_t_acc(black_box(&w), black_box(&y), &mut z)
        });
        eprintln!(
            "  {rows}x64: matvec {t:.0} ns ({:.1} B/ns), matvec_t {tt:.0} ns",
            (rows * 64 * 4) as f64 / t
        );
    }
    {
        use crate::nn::Scalar;
        let a: Vec<f32> = (0..60 * 64).map(|i| (i % 7) as f32).collect();
        let mut c = vec![0.0f32; 60 * 256];
        let g1 = median_ns(9, 5_000, || {
            f32::gemm(
                60,
                64,
                256,
                1.0,
                black_box(&a),
                64,
                1,
                &w,
                1,
                64,
                1.0,
                &mut c,
                256,
                1,
            )
        });
        let mut dw = vec![0.0f32; 256 * 64];
        let g2 = median_ns(9, 5_000, || {
            f32::gemm(
                256,
                60,
                64,
                1.0,
                black_box(&c),
                1,
                256,
                &a,
                64,
                1,
                1.0,
                &mut dw,
                64,
                1,
            )
        });
        let mut dx = vec![0.0f32; 60 * 64];
        let g3 = median_ns(9, 5_000, || {
            f32::gemm(
                60,
                256,
                64,
                1.0,
                black_box(&c),
                256,
                1,
                &w,
                64,
                1,
                1.0,
                &mut dx,
                64,
                1,
            )
        });
        eprintln!(
            "  gemm XW^T {:.1} us, dG^T X {:.1} us, dG W {:.1} us",
            g1 / 1e3,
            g2 / 1e3,
            g3 / 1e3
        );
    }
    eprintln!(
        "matvec 256x64 {mv:.0} ns, matvec_t {mvt:.0} ns, sigmoid x256 {sg:.0} ns, tanh x256 {th:.0} ns"
    );
}
