//! Finite-difference proofs of the hand-derived gradients (f64), agreement of
//! the different LSTM paths.

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::categorical::{self, pg_entropy_grad};
use super::linear::{Linear, relu_backward};
use super::lstm::{LstmCell, LstmWorkspace, StepWeights};
use super::params::ParamLayout;

type Rng = Xoshiro256PlusPlus;

const FD_EPS: f64 = 1e-6;
/// Relative tolerance of analytic vs central-difference gradients.
const REL_TOL: f64 = 1e-6;
/// Absolute floor for coordinates whose gradient is (nearly) zero; central
/// differences of O(1) losses carry about 1e-10 of rounding noise.
const ABS_TOL: f64 = 1e-8;

fn rng(seed: u64) -> Rng {
    Rng::seed_from_u64(seed)
}

fn uniform(r: &mut Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|_| r.random_range(-scale..scale)).collect()
}

fn dotp(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Central difference of `f` with respect to `x[i]`.
fn central(x: &mut [f64], i: usize, f: &mut dyn FnMut(&[f64]) -> f64) -> f64 {
    let orig = x[i];
    x[i] = orig + FD_EPS;
    let lp = f(x);
    x[i] = orig - FD_EPS;
    let lm = f(x);
    x[i] = orig;
    (lp - lm) / (2.0 * FD_EPS)
}

/// Worst normalised error `|a - n| / (REL_TOL * max(|a|, |n|) + ABS_TOL)`
/// over the coordinates `idx`; <= 1 means every coordinate passes.
fn fd_worst(
    x: &mut [f64],
    analytic: &[f64],
    idx: &[usize],
    f: &mut dyn FnMut(&[f64]) -> f64,
) -> (f64, usize) {
    let mut worst = (0.0, usize::MAX);
    for &i in idx {
        let n = central(x, i, f);
        let a = analytic[i];
        let e = (a - n).abs() / (REL_TOL * a.abs().max(n.abs()) + ABS_TOL);
        if e > worst.0 {
            worst = (e, i);
        }
    }
    worst
}

fn assert_fd(
    what: &str,
    x: &mut [f64],
    analytic: &[f64],
    idx: &[usize],
    f: &mut dyn FnMut(&[f64]) -> f64,
) {
    let (e, i) = fd_worst(x, analytic, idx, f);
    if std::env::var_os("FD_VERBOSE").is_some() {
        eprintln!("{what}: worst normalised error {e:.3e}");
    }
    assert!(
        e <= 1.0,
        "{what}: gradient mismatch at {i}: analytic {} (normalised error {e})",
        analytic[i]
    );
    // Guard against vacuous checks: the checked gradient must not be all 0.
    assert!(
        idx.iter().any(|&i| analytic[i].abs() > 1e-6),
        "{what}: all-zero gradient"
    );
}

fn all(n: usize) -> Vec<usize> {
    (0..n).collect()
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= tol * (1.0 + x.abs()))
}

// ---------------------------------------------------------------- Linear

struct LinCase {
    lin: Linear,
    params: Vec<f64>,
    x: Vec<f64>,
    g: Vec<f64>,
    batch: usize,
}

fn lin_case(seed: u64, batch: usize, n_in: usize, n_out: usize) -> LinCase {
    let mut layout = ParamLayout::new();
    layout.add("pad", &[3]); // non-zero offsets
    let lin = Linear::new(&mut layout, "l", n_in, n_out);
    let mut r = rng(seed);
    LinCase {
        lin,
        params: uniform(&mut r, layout.len(), 0.7),
        x: uniform(&mut r, batch * n_in, 1.0),
        g: uniform(&mut r, batch * n_out, 1.0),
        batch,
    }
}

/// L = <G, f(X W^T + b)> with f = identity or ReLU.
fn lin_loss(c: &LinCase, p: &[f64], x: &[f64], relu: bool) -> f64 {
    let mut y = vec![0.0; c.batch * c.lin.n_out];
    if relu {
        c.lin.forward_relu(p, x, c.batch, &mut y);
    } else {
        c.lin.forward(p, x, c.batch, &mut y);
    }
    dotp(&y, &c.g)
}

fn check_linear(seed: u64, batch: usize, n_in: usize, n_out: usize, relu: bool) {
    let c = lin_case(seed, batch, n_in, n_out);
    let mut y = vec![0.0; batch * n_out];
    c.lin.forward(&c.params, &c.x, batch, &mut y);
    let mut dy = c.g.clone();
    if relu {
        // Stay away from the kink so central differences are valid.
        assert!(
            y.iter().all(|v| v.abs() > 1e-4),
            "test input too close to the ReLU kink"
        );
        crate::nn::linear::relu_inplace(&mut y);
        relu_backward(&y, &mut dy);
    }
    let mut grads = vec![0.0; c.params.len()];
    let mut dx = vec![0.0; batch * n_in];
    c.lin
        .backward(&c.params, &mut grads, &c.x, &dy, batch, Some(&mut dx));
    assert!(
        grads[..3].iter().all(|&g| g == 0.0),
        "wrote outside its tensors"
    );
    let x = c.x.clone();
    let mut p = c.params.clone();
    let n = p.len();
    assert_fd("linear params", &mut p, &grads, &all(n)[3..], &mut |p| {
        lin_loss(&c, p, &x, relu)
    });
    let params = c.params.clone();
    let mut xm = c.x.clone();
    assert_fd("linear dX", &mut xm, &dx, &all(batch * n_in), &mut |x| {
        lin_loss(&c, &params, x, relu)
    });
    // Row path equals the batched path.
    for t in 0..batch {
        let mut yr = vec![0.0; n_out];
        c.lin
            .forward_row(&c.params, &c.x[t * n_in..(t + 1) * n_in], &mut yr);
        let mut yb = vec![0.0; batch * n_out];
        c.lin.forward(&c.params, &c.x, batch, &mut yb);
        assert!(close(&yr, &yb[t * n_out..(t + 1) * n_out], 1e-12));
    }
    // Input-gradient prefix equals the leading columns of the full dX.
    let cols = n_in / 2;
    let mut dxp = vec![0.0; batch * cols];
    c.lin.backward_input(&c.params, &dy, batch, cols, &mut dxp);
    for t in 0..batch {
        assert!(close(
            &dxp[t * cols..(t + 1) * cols],
            &dx[t * n_in..t * n_in + cols],
            1e-12
        ));
    }
}

#[test]
fn gradcheck_linear() {
    check_linear(1, 5, 7, 3, false);
    check_linear(2, 1, 15, 64, false);
    check_linear(3, 6, 9, 1, false); // value-head special case
    check_linear(4, 4, 76, 1, false);
}

#[test]
fn gradcheck_linear_relu() {
    check_linear(11, 5, 7, 6, true);
    check_linear(12, 3, 15, 64, true);
}

/// The checker itself must catch a wrong gradient (so the proofs can fail).
#[test]
fn gradcheck_detects_wrong_gradient() {
    let c = lin_case(5, 4, 6, 3);
    let mut grads = vec![0.0; c.params.len()];
    c.lin.backward_params(&mut grads, &c.x, &c.g, 4);
    let x = c.x.clone();
    let mut p = c.params.clone();
    let idx = all(p.len())[3..].to_vec();
    let (ok, _) = fd_worst(&mut p, &grads, &idx, &mut |p| lin_loss(&c, p, &x, false));
    assert!(ok <= 1.0);
    // A 1e-4 relative error in one coordinate is detected...
    let mut bad = grads.clone();
    bad[10] *= 1.0 + 1e-4;
    let (e, i) = fd_worst(&mut p, &bad, &idx, &mut |p| lin_loss(&c, p, &x, false));
    assert!(e > 1.0 && i == 10);
    // ...and so is an index mix-up (two weight-gradient entries swapped).
    let mut sw = grads.clone();
    sw.swap(3, 4);
    assert!((grads[3] - grads[4]).abs() > 1e-3);
    let (e, _) = fd_worst(&mut p, &sw, &idx, &mut |p| lin_loss(&c, p, &x, false));
    assert!(e > 1.0);
}

// ------------------------------------------------------------------ LSTM

struct LstmCase {
    cell: LstmCell,
    params: Vec<f64>,
    x: Vec<f64>,
    h0: Vec<f64>,
    c0: Vec<f64>,
    /// dL/dh_t of the outputs, [B, H].
    g: Vec<f64>,
    g_hend: Vec<f64>,
    g_cend: Vec<f64>,
    steps: usize,
}

fn lstm_case(seed: u64, steps: usize, n_in: usize, hidden: usize, scale: f64) -> LstmCase {
    let mut layout = ParamLayout::new();
    layout.add("pad", &[5]);
    let cell = LstmCell::new(&mut layout, "0.lstm_layer", n_in, hidden);
    let mut r = rng(seed);
    LstmCase {
        cell,
        params: uniform(&mut r, layout.len(), scale),
        x: uniform(&mut r, steps * n_in, 1.0),
        h0: uniform(&mut r, hidden, 0.8),
        c0: uniform(&mut r, hidden, 1.5),
        g: uniform(&mut r, steps * hidden, 1.0),
        g_hend: uniform(&mut r, hidden, 1.0),
        g_cend: uniform(&mut r, hidden, 1.0),
        steps,
    }
}

/// L = sum_t <G_t, h_t> + <g_h, h_B> + <g_c, c_B>.
fn lstm_loss(c: &LstmCase, p: &[f64], x: &[f64], h0: &[f64], c0: &[f64]) -> f64 {
    let mut ws = LstmWorkspace::new(&c.cell, c.steps);
    c.cell.forward_seq(p, x, c.steps, h0, c0, &mut ws);
    dotp(ws.outputs(), &c.g) + dotp(ws.final_h(), &c.g_hend) + dotp(ws.final_c(), &c.g_cend)
}

fn lstm_analytic(c: &LstmCase) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut ws = LstmWorkspace::new(&c.cell, c.steps + 3);
    c.cell
        .forward_seq(&c.params, &c.x, c.steps, &c.h0, &c.c0, &mut ws);
    let mut grads = vec![0.0; c.params.len()];
    let mut dx = vec![0.0; c.steps * c.cell.n_in];
    c.cell.backward_seq(
        &c.params,
        &mut grads,
        &mut ws,
        &c.g,
        Some(&c.g_hend),
        Some(&c.g_cend),
        Some(&mut dx),
    );
    (grads, dx, ws.dh0().to_vec(), ws.dc0().to_vec())
}

#[test]
fn gradcheck_lstm_sequence() {
    // Small sizes: every coordinate of every tensor, the inputs and the
    // initial state, over 7 steps of recurrence.
    let c = lstm_case(21, 7, 5, 6, 0.6);
    let (grads, dx, dh0, dc0) = lstm_analytic(&c);
    assert!(grads[..5].iter().all(|&g| g == 0.0));
    let (x, h0, c0) = (c.x.clone(), c.h0.clone(), c.c0.clone());
    let mut p = c.params.clone();
    let n = p.len();
    assert_fd("lstm params", &mut p, &grads, &all(n)[5..], &mut |p| {
        lstm_loss(&c, p, &x, &h0, &c0)
    });
    let params = c.params.clone();
    let mut xm = c.x.clone();
    let nx = xm.len();
    assert_fd("lstm dX", &mut xm, &dx, &all(nx), &mut |x| {
        lstm_loss(&c, &params, x, &h0, &c0)
    });
    let mut hm = c.h0.clone();
    assert_fd("lstm dh0", &mut hm, &dh0, &all(6), &mut |h| {
        lstm_loss(&c, &params, &x, h, &c0)
    });
    let mut cm = c.c0.clone();
    assert_fd("lstm dc0", &mut cm, &dc0, &all(6), &mut |cc| {
        lstm_loss(&c, &params, &x, &h0, cc)
    });
}

#[test]
fn gradcheck_lstm_sequence_full_size() {
    // docs/model.md's sizes (64 -> 64), 9 steps, a random subset of each tensor.
    let c = lstm_case(22, 9, 64, 64, 0.15);
    let (grads, dx, _, _) = lstm_analytic(&c);
    let (x, h0, c0) = (c.x.clone(), c.h0.clone(), c.c0.clone());
    let mut p = c.params.clone();
    let mut r = rng(99);
    let cell = c.cell;
    for (name, range) in [
        ("weight_ih", cell.w_ih..cell.w_hh),
        ("weight_hh", cell.w_hh..cell.b_ih),
        ("bias_ih", cell.b_ih..cell.b_hh),
        ("bias_hh", cell.b_hh..cell.param_range().end),
    ] {
        let idx: Vec<usize> = (0..24).map(|_| r.random_range(range.clone())).collect();
        assert_fd(name, &mut p, &grads, &idx, &mut |p| {
            lstm_loss(&c, p, &x, &h0, &c0)
        });
    }
    let params = c.params.clone();
    let mut xm = c.x.clone();
    let idx: Vec<usize> = (0..40).map(|_| r.random_range(0..xm.len())).collect();
    assert_fd("lstm dX", &mut xm, &dx, &idx, &mut |x| {
        lstm_loss(&c, &params, x, &h0, &c0)
    });
}

#[test]
fn lstm_stepwise_matches_sequence() {
    let c = lstm_case(23, 8, 5, 6, 0.6);
    let (hs, ni) = (6, 5);
    let (grads_seq, dx_seq, dh0_seq, dc0_seq) = lstm_analytic(&c);

    // Forward one cached step at a time: same outputs as the gemm path.
    let mut ws_seq = LstmWorkspace::new(&c.cell, c.steps);
    c.cell
        .forward_seq(&c.params, &c.x, c.steps, &c.h0, &c.c0, &mut ws_seq);
    let mut ws = LstmWorkspace::new(&c.cell, c.steps);
    let mut sw = StepWeights::new(&c.cell);
    c.cell.begin(&mut ws, &c.h0, &c.c0);
    for t in 0..c.steps {
        assert_eq!(
            c.cell
                .forward_step_cached(&c.params, &mut sw, &mut ws, &c.x[t * ni..(t + 1) * ni]),
            t
        );
    }
    assert!(close(ws.outputs(), ws_seq.outputs(), 1e-13));
    assert!(close(ws.final_c(), ws_seq.final_c(), 1e-13));

    // Rollout steps: same states again.
    let (mut h, mut cc) = (c.h0.clone(), c.c0.clone());
    let mut gates = vec![0.0; 4 * hs];
    for t in 0..c.steps {
        c.cell.step(
            &c.params,
            &mut sw,
            &c.x[t * ni..(t + 1) * ni],
            &mut h,
            &mut cc,
            &mut gates,
        );
        assert!(close(&h, ws_seq.h(t), 1e-13) && close(&cc, ws_seq.c(t), 1e-13));
    }

    // Backward one step at a time.
    let mut grads = vec![0.0; c.params.len()];
    let mut dx = vec![0.0; c.steps * ni];
    let mut dh_next = c.g_hend.clone();
    let mut dc_next = c.g_cend.clone();
    for t in (0..c.steps).rev() {
        let dh: Vec<f64> = (0..hs).map(|j| c.g[t * hs + j] + dh_next[j]).collect();
        let mut dh_prev = vec![0.0; hs];
        let mut dc_prev = vec![0.0; hs];
        c.cell.backward_step(
            &c.params,
            &mut ws,
            t,
            &dh,
            &dc_next,
            &mut dh_prev,
            &mut dc_prev,
            Some(&mut dx[t * ni..(t + 1) * ni]),
        );
        dh_next = dh_prev;
        dc_next = dc_prev;
    }
    c.cell.backward_finish(&mut grads, &ws);
    assert!(close(&grads, &grads_seq, 1e-12));
    assert!(close(&dx, &dx_seq, 1e-12));
    assert!(close(&dh_next, &dh0_seq, 1e-12));
    assert!(close(&dc_next, &dc0_seq, 1e-12));
    assert!(close(ws.dgates(), ws_seq_dgates(&c).as_slice(), 1e-12));
}

fn ws_seq_dgates(c: &LstmCase) -> Vec<f64> {
    let mut ws = LstmWorkspace::new(&c.cell, c.steps);
    c.cell
        .forward_seq(&c.params, &c.x, c.steps, &c.h0, &c.c0, &mut ws);
    let mut grads = vec![0.0; c.params.len()];
    c.cell.backward_seq(
        &c.params,
        &mut grads,
        &mut ws,
        &c.g,
        Some(&c.g_hend),
        Some(&c.g_cend),
        None,
    );
    ws.dgates().to_vec()
}

#[test]
fn lstm_workspace_reuse_and_accumulation() {
    // A reused workspace (longer batch first) gives the same result, and
    // gradients accumulate: two backward passes give twice the gradient.
    let c = lstm_case(24, 5, 4, 3, 0.5);
    let (g1, dx1, _, _) = lstm_analytic(&c);
    let mut ws = LstmWorkspace::new(&c.cell, 12);
    let long = lstm_case(25, 12, 4, 3, 0.5);
    c.cell
        .forward_seq(&long.params, &long.x, 12, &long.h0, &long.c0, &mut ws);
    let mut grads = vec![0.0; c.params.len()];
    let mut dx = vec![0.0; 5 * 4];
    for _ in 0..2 {
        c.cell
            .forward_seq(&c.params, &c.x, 5, &c.h0, &c.c0, &mut ws);
        c.cell.backward_seq(
            &c.params,
            &mut grads,
            &mut ws,
            &c.g,
            Some(&c.g_hend),
            Some(&c.g_cend),
            Some(&mut dx),
        );
    }
    let g2: Vec<f64> = g1.iter().map(|v| 2.0 * v).collect();
    let dx2: Vec<f64> = dx1.iter().map(|v| 2.0 * v).collect();
    assert!(close(&grads, &g2, 1e-12) && close(&dx, &dx2, 1e-12));
    assert_eq!(ws.steps(), 5);
    assert_eq!(ws.inputs(), &c.x[..]);
}

// ----------------------------------------------------------- Categorical

#[test]
fn gradcheck_categorical_loss() {
    let mut r = rng(31);
    for case in 0..20 {
        let n = 2 + case % 5;
        let mut z = uniform(&mut r, n, 3.0);
        let a = r.random_range(0..n);
        let adv = r.random_range(-2.0..2.0);
        let (cpg, cent) = (r.random_range(0.1..1.0), r.random_range(0.0..0.2));
        let mut dz = vec![0.0; n];
        let (lp, h) = pg_entropy_grad(&z, a, adv, cpg, cent, &mut dz);
        assert!((lp - categorical::log_prob(&z, a)).abs() < 1e-14);
        assert!((h - categorical::entropy(&z)).abs() < 1e-14);
        let mut f = |z: &[f64]| {
            cpg * (-categorical::log_prob(z, a) * adv) + cent * (-categorical::entropy(z))
        };
        assert_fd("categorical", &mut z, &dz, &all(n), &mut f);
    }
}
