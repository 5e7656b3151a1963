//! Micro-benchmark of the hot paths (not a test: no timing assertions).
//!
//! Run with `cargo test --release nn::bench -- --ignored --nocapture
//! --test-threads=1` (`BENCH_MIN=1` reports the fastest run instead of the
//! median, which is steadier on a shared machine). `bench_nn` reports the
//! hot paths of the trainer and the projected single-core cost of the IA2C
//! workload of docs/model.md section 5 (1M steps x 8 agents, 60-step batches);
//! `bench_kernels` the matrix-vector kernels, activations and gemms.

use std::hint::black_box;
use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::lstm::{LstmCell, LstmWorkspace, StepWeights};
use super::params::ParamLayout;

/// Median (or minimum, with `BENCH_MIN`) over `runs` of the time per call
/// (ns) of `iters` calls of `f`.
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
    let mut sw = StepWeights::new(&cell);
    let lstm_step = median_ns(runs, 200_000, || {
        cell.step(
            black_box(&p),
            &mut sw,
            black_box(&x),
            &mut h,
            &mut c,
            &mut gates,
        );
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

    let mut params = p.clone();
    let mut grads = g.clone();
    let mut opt = super::optim::RmsProp::<f32>::new(params.len(), Default::default());
    let optim = median_ns(runs, 2_000, || {
        super::optim::clip_grad_norm(&mut grads, 40.0);
        opt.step(&mut params, black_box(&grads));
    });

    let stat = if std::env::var_os("BENCH_MIN").is_some() {
        "min"
    } else {
        "median"
    };
    eprintln!("nn micro-benchmark (f32, {stat} of {runs} runs):");
    eprintln!("  LSTM step 64->64 (rollout)                    {lstm_step:8.0} ns");
    eprintln!(
        "  LSTM 60-step forward_seq + backward_seq       {:8.1} us",
        lstm_seq / 1e3
    );
    eprintln!(
        "  clip + RMSprop ({} params)                 {:8.1} us",
        params.len(),
        optim / 1e3
    );
}

#[test]
#[ignore = "benchmark; run explicitly with --ignored --nocapture in release mode"]
fn bench_kernels() {
    use super::Scalar;
    use super::kernels::{matvec_acc, matvec_t_acc, sigmoid_slice, tanh_slice};
    let x: Vec<f32> = (0..64).map(|i| i as f32 * 0.01).collect();
    eprintln!("nn kernels (f32):");
    for rows in [64usize, 256] {
        let w: Vec<f32> = (0..rows * 64).map(|i| ((i % 17) as f32) * 0.01).collect();
        let mut y = vec![0.0f32; rows];
        let t = median_ns(9, 100_000, || {
            matvec_acc(black_box(&w), black_box(&x), &mut y)
        });
        let mut z = vec![0.0f32; 64];
        let tt = median_ns(9, 100_000, || {
            matvec_t_acc(black_box(&w), black_box(&y), &mut z)
        });
        eprintln!("  {rows}x64 weights: W x {t:.0} ns, W^T v {tt:.0} ns");
    }
    // NeurComm's per-step message gradient: the last 64 of 192 columns of
    // W_ih (256 rows), and W_m^T (64 x 128).
    let w_ih: Vec<f32> = (0..256 * 192).map(|i| ((i % 17) as f32) * 0.01).collect();
    let dg: Vec<f32> = (0..256).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut ds = vec![0.0f32; 64];
    let tc = median_ns(9, 100_000, || {
        super::matvec_t_acc_cols(black_box(&w_ih), 192, 128, black_box(&dg), &mut ds)
    });
    let w_m: Vec<f32> = (0..64 * 128).map(|i| ((i % 13) as f32) * 0.01).collect();
    let mut dm = vec![0.0f32; 128];
    let tm = median_ns(9, 100_000, || {
        super::matvec_t_acc_cols(black_box(&w_m), 128, 0, black_box(&dg[..64]), &mut dm)
    });
    eprintln!("  W_ih[:, 128..192]^T v {tc:.0} ns, W_m^T v (64x128) {tm:.0} ns");
    let mut g = vec![0.5f32; 256];
    let sg = median_ns(9, 100_000, || sigmoid_slice(black_box(&mut g)));
    let th = median_ns(9, 100_000, || tanh_slice(black_box(&mut g)));
    eprintln!("  sigmoid x256 {sg:.0} ns, tanh x256 {th:.0} ns");
    // The LSTM's three [60 x 64 x 256]-sized gemms, accumulating into C
    // (beta 1) as training does: the dispatched f32 gemm (the no-pack
    // AVX-512 kernel where it applies), then matrixmultiply itself.
    let a: Vec<f32> = (0..60 * 64).map(|i| (i % 7) as f32 * 0.1).collect();
    let w: Vec<f32> = (0..256 * 64).map(|i| ((i % 17) as f32) * 0.01).collect();
    let mut c = vec![0.0f32; 60 * 256];
    let mut dw = vec![0.0f32; 256 * 64];
    let mut dx = vec![0.0f32; 60 * 64];
    type Gemm = unsafe fn(
        usize,
        usize,
        usize,
        f32,
        *const f32,
        isize,
        isize,
        *const f32,
        isize,
        isize,
        f32,
        *mut f32,
        isize,
        isize,
    );
    let paths: [(&str, Gemm); 2] = [
        ("dispatched", <f32 as Scalar>::gemm_unchecked),
        ("matrixmultiply", matrixmultiply::sgemm),
    ];
    for (name, gemm) in paths {
        // SAFETY (all three): the shapes and strides fit the buffers.
        let g1 = median_ns(9, 2_000, || unsafe {
            gemm(
                60,
                64,
                256,
                1.0,
                black_box(a.as_ptr()),
                64,
                1,
                w.as_ptr(),
                1,
                64,
                1.0,
                c.as_mut_ptr(),
                256,
                1,
            )
        });
        let g2 = median_ns(9, 2_000, || unsafe {
            gemm(
                256,
                60,
                64,
                1.0,
                black_box(c.as_ptr()),
                1,
                256,
                a.as_ptr(),
                64,
                1,
                1.0,
                dw.as_mut_ptr(),
                64,
                1,
            )
        });
        let g3 = median_ns(9, 2_000, || unsafe {
            gemm(
                60,
                256,
                64,
                1.0,
                black_box(c.as_ptr()),
                256,
                1,
                w.as_ptr(),
                64,
                1,
                1.0,
                dx.as_mut_ptr(),
                64,
                1,
            )
        });
        eprintln!(
            "  {name}: gemm X W^T {:.1} us, dG^T X {:.1} us, dG W {:.1} us",
            g1 / 1e3,
            g2 / 1e3,
            g3 / 1e3
        );
    }
}

#[test]
#[ignore = "benchmark; run explicitly with --ignored --nocapture in release mode"]
fn bench_lstm_step_many_agents() {
    // The trainer steps 8 agents' cells (and 8 test copies) round-robin: the
    // weights no longer stay in L1/L2 between uses.
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(6);
    for agents in [1usize, 8, 16] {
        let mut layout = ParamLayout::new();
        let cell = LstmCell::new(&mut layout, "lstm", 64, 64);
        let ps: Vec<Vec<f32>> = (0..agents)
            .map(|_| {
                let mut p = layout.zeros::<f32>();
                cell.init(&mut p, &mut rng);
                p
            })
            .collect();
        let x: Vec<f32> = (0..64).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (mut h, mut c, mut gates) = (vec![0.0f32; 64], vec![0.0f32; 64], vec![0.0f32; 256]);
        let mut sws: Vec<StepWeights<f32>> = ps.iter().map(|_| StepWeights::new(&cell)).collect();
        let t = median_ns(9, 20_000, || {
            for (p, sw) in ps.iter().zip(&mut sws) {
                cell.step(black_box(p), sw, black_box(&x), &mut h, &mut c, &mut gates);
            }
        }) / agents as f64;
        eprintln!("  LSTM step 64->64, {agents} agents round-robin: {t:.0} ns per step");
    }
}

#[test]
#[ignore = "benchmark; run explicitly with --ignored --nocapture in release mode"]
fn bench_cols_kernel() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    for zero_frac in [0.0f32, 0.5] {
        let agents = 8;
        let ws: Vec<Vec<f32>> = (0..agents)
            .map(|_| {
                (0..256 * 128)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect()
            })
            .collect();
        let x: Vec<f32> = (0..128)
            .map(|j| {
                if j < 64 && rng.random::<f32>() < zero_frac {
                    0.0
                } else {
                    rng.random_range(-1.0..1.0)
                }
            })
            .collect();
        let mut y = vec![0.0f32; 256];
        let rows = median_ns(9, 20_000, || {
            for w in &ws {
                super::kernels::matvec_acc(black_box(&w[..]), black_box(&x), &mut y);
            }
        }) / agents as f64;
        let cols = median_ns(9, 20_000, || {
            for w in &ws {
                unsafe { super::simd::matvec_cols_acc(black_box(&w[..]), black_box(&x), &mut y) };
            }
        }) / agents as f64;
        eprintln!("  256x128, zero {zero_frac}: rows {rows:.0} ns, cols {cols:.0} ns");
    }
}

#[test]
#[ignore = "benchmark; run explicitly with --ignored --nocapture in release mode"]
fn bench_step_weights_refresh() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
    let mut layout = ParamLayout::new();
    let cell = LstmCell::new(&mut layout, "lstm", 64, 64);
    let mut p = layout.zeros::<f32>();
    cell.init(&mut p, &mut rng);
    let mut sw = StepWeights::new(&cell);
    let t = median_ns(9, 2_000, || {
        cell.refresh_step_weights(black_box(&p), &mut sw)
    });
    eprintln!("  refresh 64->64 step weights: {t:.0} ns");
}
