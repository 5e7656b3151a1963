//! Finite-difference proofs of the agent network's gradients (f64), and the
//! agreement of the rollout (one step at a time) and training (batched)
//! passes.

use super::*;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn names(fp: bool, separate: bool) -> NetDesign {
    NetDesign {
        encoder: if fp {
            EncoderDesign::Split {
                state: "0.fc_x_layer".into(),
                fingerprints: "0.fc_p_layer".into(),
            }
        } else {
            EncoderDesign::Single {
                fc: "0.fc_layer".into(),
            }
        },
        trunk: if separate {
            TrunkDesign::Separate {
                actor_lstm: "0.lstm_layer".into(),
                critic_fc: "0.fc_layer_c".into(),
                critic_lstm: "0.lstm_layer_c".into(),
            }
        } else {
            TrunkDesign::Shared {
                lstm: "0.lstm_layer".into(),
            }
        },
        actor_head: "0.actor_head".into(),
        critic_head: "0.critic_head".into(),
    }
}

struct Case {
    net: AgentNet,
    params: Vec<f64>,
    obs: Vec<f64>,
    actions: Vec<usize>,
    nbr: Vec<usize>,
    returns: Vec<f64>,
    adv: Vec<f64>,
    start: RecState<f64>,
}

fn case(fp: bool, separate: bool, seed: u64) -> Case {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let n_nbr = 2;
    let n_fp = if fp { 4 * n_nbr } else { 0 };
    let shape = NetShape {
        n_in: 15 + n_fp,
        n_fp,
        n_a: 4,
        n_nbr,
        n_fc: 8,
        n_lstm: 6,
    };
    let net = AgentNet::new(shape, &names(fp, separate), &[4, 4]);
    let mut params = net.layout().zeros::<f64>();
    net.init(&mut params, &mut rng);
    // Non-zero biases so that every term is exercised.
    for p in params.iter_mut() {
        *p += 0.1 * (rng.random::<f64>() - 0.5);
    }
    let b = 7;
    let mut u = |s: f64| s * (2.0 * rng.random::<f64>() - 1.0);
    let obs = (0..b * shape.n_in).map(|_| u(1.5)).collect();
    let returns = (0..b).map(|_| u(2.0)).collect();
    let adv = (0..b).map(|_| u(1.0)).collect();
    let mut start = net.new_state::<f64>();
    for v in [&mut start.h, &mut start.c, &mut start.h_c, &mut start.c_c] {
        v.iter_mut().for_each(|x| *x = u(0.5));
    }
    let actions = (0..b).map(|t| (t * 3 + 1) % 4).collect();
    let nbr = (0..b * n_nbr).map(|k| (k * 5 + 2) % 4).collect();
    Case {
        net,
        params,
        obs,
        actions,
        nbr,
        returns,
        adv,
        start,
    }
}

fn batch(c: &Case) -> Batch<'_, f64> {
    Batch {
        obs: &c.obs,
        actions: &c.actions,
        nbr_actions: &c.nbr,
        returns: &c.returns,
        advantages: &c.adv,
        start: &c.start,
    }
}

fn check_gradients(fp: bool, separate: bool) {
    let c = case(fp, separate, 11 + fp as u64 + 2 * separate as u64);
    let coefs = A2cCoefs::default();
    let mut ws = c.net.workspace::<f64>(16);
    let mut grads = vec![0.0; c.params.len()];
    c.net
        .loss_backward(&c.params, &mut grads, &batch(&c), coefs, &mut ws);
    let mut p = c.params.clone();
    let mut loss_at = |p: &[f64]| c.net.forward_loss(p, &batch(&c), coefs, &mut ws).loss;
    let eps = 1e-6;
    let mut checked = 0;
    for spec in c.net.layout().tensors() {
        let r = spec.range();
        // Every coordinate of small tensors, a spread of the large ones.
        let stride = (r.len() / 40).max(1);
        for k in r.clone().step_by(stride) {
            let orig = p[k];
            p[k] = orig + eps;
            let lp = loss_at(&p);
            p[k] = orig - eps;
            let lm = loss_at(&p);
            p[k] = orig;
            let fd = (lp - lm) / (2.0 * eps);
            let an = grads[k];
            assert!(
                (fd - an).abs() <= 1e-7 + 1e-5 * an.abs().max(fd.abs()),
                "{}[{}]: finite difference {fd}, analytic {an}",
                spec.name,
                k - r.start
            );
            checked += 1;
        }
    }
    assert!(checked > 200);
}

#[test]
fn gradients_shared_trunk_ia2c() {
    check_gradients(false, false);
}

#[test]
fn gradients_split_encoder_fprint() {
    check_gradients(true, false);
}

#[test]
fn gradients_separate_critic_macacc() {
    check_gradients(false, true);
}

#[test]
fn rollout_steps_agree_with_the_batch_pass() {
    for (fp, sep) in [(false, false), (true, false), (false, true)] {
        let c = case(fp, sep, 5);
        let mut ws = c.net.workspace::<f64>(16);
        c.net
            .forward_loss(&c.params, &batch(&c), A2cCoefs::default(), &mut ws);
        let mut st = c.start.clone();
        let s = *c.net.shape();
        let mut probs = vec![0.0; s.n_a];
        let mut logits_probs = vec![0.0; s.n_a];
        for t in 0..c.actions.len() {
            let x = &c.obs[t * s.n_in..(t + 1) * s.n_in];
            c.net.act(&c.params, x, &mut st, &mut ws, &mut probs);
            let v = c
                .net
                .value(&c.params, x, &c.nbr[t * 2..t * 2 + 2], &mut st, &mut ws);
            softmax(&ws.logits[t * s.n_a..(t + 1) * s.n_a], &mut logits_probs);
            for (a, b) in probs.iter().zip(&logits_probs) {
                assert!((a - b).abs() < 1e-12);
            }
            assert!(
                (v - ws.values[t]).abs() < 1e-12,
                "t = {t}: {v} vs {}",
                ws.values[t]
            );
        }
    }
}

#[test]
fn names_and_shapes_are_the_reference_state_dict() {
    let c = case(true, false, 1);
    let got: Vec<(String, Vec<usize>)> = c
        .net
        .layout()
        .tensors()
        .iter()
        .map(|t| (t.name.clone(), t.shape.clone()))
        .collect();
    let want: Vec<(&str, Vec<usize>)> = vec![
        ("0.fc_x_layer.weight", vec![8, 15]),
        ("0.fc_x_layer.bias", vec![8]),
        ("0.fc_p_layer.weight", vec![8, 8]),
        ("0.fc_p_layer.bias", vec![8]),
        ("0.lstm_layer.weight_ih", vec![24, 16]),
        ("0.lstm_layer.weight_hh", vec![24, 6]),
        ("0.lstm_layer.bias_ih", vec![24]),
        ("0.lstm_layer.bias_hh", vec![24]),
        ("0.actor_head.weight", vec![4, 6]),
        ("0.actor_head.bias", vec![4]),
        ("0.critic_head.weight", vec![1, 14]),
        ("0.critic_head.bias", vec![1]),
    ];
    assert_eq!(got.len(), want.len());
    for ((gn, gs), (wn, ws)) in got.iter().zip(&want) {
        assert_eq!((gn.as_str(), gs), (*wn, ws));
    }
}

/// The recorded rollout (one step at a time, then backward only) gives the
/// re-run's values, loss and gradients.
#[test]
fn recorded_rollout_matches_the_rerun() {
    for (fp, sep) in [(false, false), (true, false), (false, true)] {
        let c = case(fp, sep, 21);
        let s = *c.net.shape();
        let coefs = A2cCoefs::default();
        let mut ws = c.net.workspace::<f64>(16);
        let mut g_rerun = vec![0.0; c.params.len()];
        let l_rerun = c
            .net
            .loss_backward(&c.params, &mut g_rerun, &batch(&c), coefs, &mut ws);
        let mut wr = c.net.workspace::<f64>(16);
        let mut probs = vec![0.0; s.n_a];
        c.net.begin_batch(&c.start, &mut wr);
        for t in 0..c.actions.len() {
            let x = &c.obs[t * s.n_in..(t + 1) * s.n_in];
            c.net.act_recorded(&c.params, x, &mut wr, &mut probs);
        }
        c.net
            .critic_pass_recorded(&c.params, &c.obs, &c.nbr, &mut wr);
        let rec_values = c.net.recorded_values(&wr).to_vec();
        let mut g_rec = vec![0.0; c.params.len()];
        let l_rec = c
            .net
            .backward_recorded(&c.params, &mut g_rec, &batch(&c), coefs, &mut wr);
        assert!((l_rec.loss - l_rerun.loss).abs() < 1e-12);
        let scale = g_rerun.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        assert!(scale > 0.0);
        for (a, b) in g_rec.iter().zip(&g_rerun) {
            assert!((a - b).abs() <= 1e-11 * scale, "{a} vs {b}");
        }
        // The state after the batch is the re-run's final state.
        let mut st = c.net.new_state::<f64>();
        c.net.recorded_state(&wr, &mut st);
        let mut st_rollout = c.start.clone();
        let mut w1 = c.net.workspace::<f64>(1);
        for (t, &want) in rec_values.iter().enumerate() {
            let x = &c.obs[t * s.n_in..(t + 1) * s.n_in];
            c.net
                .act(&c.params, x, &mut st_rollout, &mut w1, &mut probs);
            let v = c.net.value(
                &c.params,
                x,
                &c.nbr[t * 2..t * 2 + 2],
                &mut st_rollout,
                &mut w1,
            );
            // The batch critic pass is the step-by-step critic: same kernels,
            // same order, same bits.
            assert_eq!(want.to_bits(), v.to_bits(), "step {t}");
        }
        for (a, b) in st.h.iter().chain(&st.c).chain(&st.h_c).zip(
            st_rollout
                .h
                .iter()
                .chain(&st_rollout.c)
                .chain(&st_rollout.h_c),
        ) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}

/// The f32 training path agrees with the f64 one (loss and gradients).
#[test]
fn f32_agrees_with_f64() {
    let c = case(false, true, 31);
    let coefs = A2cCoefs::default();
    let mut ws = c.net.workspace::<f64>(16);
    let mut g64 = vec![0.0; c.params.len()];
    let l64 = c
        .net
        .loss_backward(&c.params, &mut g64, &batch(&c), coefs, &mut ws);
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (obs, ret, adv, p) = (f(&c.obs), f(&c.returns), f(&c.adv), f(&c.params));
    let start = RecState {
        h: f(&c.start.h),
        c: f(&c.start.c),
        h_c: f(&c.start.h_c),
        c_c: f(&c.start.c_c),
    };
    let b32 = Batch {
        obs: &obs,
        actions: &c.actions,
        nbr_actions: &c.nbr,
        returns: &ret,
        advantages: &adv,
        start: &start,
    };
    let mut ws32 = c.net.workspace::<f32>(16);
    let mut g32 = vec![0.0f32; p.len()];
    let l32 = c.net.loss_backward(&p, &mut g32, &b32, coefs, &mut ws32);
    assert!((l32.loss as f64 - l64.loss).abs() < 1e-5 * (1.0 + l64.loss.abs()));
    let scale = g64.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    for (a, b) in g64.iter().zip(&g32) {
        assert!((a - *b as f64).abs() < 1e-4 * scale);
    }
}

/// The recorded steps read the LSTMs through their step copies: after
/// `params_changed` the next batch sees the new parameters (its values are
/// the re-run's with them), and without it the copies are stale.
#[test]
fn step_copies_follow_announced_changes() {
    for (fp, sep) in [(false, false), (false, true)] {
        let c = case(fp, sep, 31);
        let s = *c.net.shape();
        let mut q = c.params.clone();
        q.iter_mut().for_each(|w| *w *= 0.5);
        let rerun = |p: &[f64]| {
            let mut ws = c.net.workspace::<f64>(16);
            c.net
                .forward_loss(p, &batch(&c), A2cCoefs::default(), &mut ws);
            ws.values[..c.actions.len()].to_vec()
        };
        let (want_p, want_q) = (rerun(&c.params), rerun(&q));
        let mut ws = c.net.workspace::<f64>(16);
        let mut probs = vec![0.0; s.n_a];
        let mut batch_values = |p: &[f64], ws: &mut Workspace<f64>| {
            c.net.begin_batch(&c.start, ws);
            for t in 0..c.actions.len() {
                let x = &c.obs[t * s.n_in..(t + 1) * s.n_in];
                c.net.act_recorded(p, x, ws, &mut probs);
            }
            c.net.critic_pass_recorded(p, &c.obs, &c.nbr, ws);
            c.net.recorded_values(ws).to_vec()
        };
        let near = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(!near(&want_p, &want_q));
        assert!(near(&batch_values(&c.params, &mut ws), &want_p));
        // Not announced: the LSTMs' copies still hold the old parameters.
        assert!(!near(&batch_values(&q, &mut ws), &want_q));
        c.net.params_changed(&mut ws);
        assert!(near(&batch_values(&q, &mut ws), &want_q));
    }
}
