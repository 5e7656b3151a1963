//! Finite-difference proof of the gradients through the messages: a
//! 3-agent chain over several steps, where agent i's loss depends on its
//! neighbours' parameters through their hidden states.

#![allow(clippy::needless_range_loop)]

use super::*;
use crate::algo::commnet::CommNet;
use crate::algo::dial::Dial;
use crate::algo::neurcomm::NeurComm;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

const N_S: usize = 3;
const N_A: usize = 4;
const N_FC: usize = 6;
const N_H: usize = 5;
const B: usize = 5;

struct Member<A> {
    net: MsgNet<A>,
    params: Vec<f64>,
    grads: Vec<f64>,
    ws: MsgWs<f64>,
}

impl<A: MessageAlgo> JointMember<f64, A> for Member<A> {
    fn parts(&mut self) -> (&MsgNet<A>, &[f64], &mut [f64], &mut MsgWs<f64>) {
        (&self.net, &self.params, &mut self.grads, &mut self.ws)
    }
}

/// Everything the batch holds fixed: observations, fingerprints, previous
/// greedy actions, actions, returns, advantages, the batch-start states.
struct Fixed {
    /// Whether the message input is the neighbours' mean (CommNet) rather
    /// than their concatenation.
    mean: bool,
    nbrs: Vec<Vec<usize>>,
    obs: Vec<Vec<f64>>,
    fps: Vec<Vec<f64>>,
    a_prev: Vec<Vec<usize>>,
    actions: Vec<Vec<usize>>,
    returns: Vec<Vec<f64>>,
    advs: Vec<Vec<f64>>,
    h0: Vec<Vec<f64>>,
    c0: Vec<Vec<f64>>,
}

fn chain(n: usize) -> Vec<Vec<usize>> {
    (0..n)
        .map(|i| {
            [i.checked_sub(1), (i + 1 < n).then_some(i + 1)]
                .into_iter()
                .flatten()
                .collect()
        })
        .collect()
}

fn shape(n_s: usize, n_nbr: usize, n_a: usize, n_fc: usize, n_h: usize) -> MsgShape {
    MsgShape {
        n_s,
        n_x: n_s * (n_nbr + 1),
        n_p: n_a * n_nbr,
        n_nbr,
        n_a,
        n_fc,
        n_h,
    }
}

fn setup<A: MessageAlgo>(algo: A, mean: bool, n: usize, seed: u64) -> (Vec<Member<A>>, Fixed) {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let nbrs = chain(n);
    let mut u = |s: f64| (rng.random::<f64>() * 2.0 - 1.0) * s;
    let members: Vec<Member<A>> = (0..n)
        .map(|i| {
            let s = shape(N_S, nbrs[i].len(), N_A, N_FC, N_H);
            let net = MsgNet::new(algo, i, s, &vec![N_A; nbrs[i].len()]);
            // Random weights and biases (so ReLUs sit on both sides).
            let params: Vec<f64> = (0..net.layout().len()).map(|_| u(0.6)).collect();
            Member {
                grads: vec![0.0; params.len()],
                ws: net.workspace(B),
                params,
                net,
            }
        })
        .collect();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed + 1);
    let mut per_agent = |len: usize, s: f64| -> Vec<Vec<f64>> {
        (0..n)
            .map(|_| {
                (0..len)
                    .map(|_| (rng.random::<f64>() * 2.0 - 1.0) * s)
                    .collect()
            })
            .collect()
    };
    let obs = per_agent(B * N_S, 1.0);
    let fps = per_agent(B * N_A, 0.5);
    let returns = per_agent(B, 1.0);
    let advs = per_agent(B, 1.0);
    let h0 = per_agent(N_H, 0.5);
    let c0 = per_agent(N_H, 0.5);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed + 2);
    let mut ints = |len: usize| -> Vec<Vec<usize>> {
        (0..n)
            .map(|_| (0..len).map(|_| rng.random_range(0..N_A)).collect())
            .collect()
    };
    let a_prev = ints(B);
    let actions = ints(B);
    let fixed = Fixed {
        mean,
        nbrs,
        obs,
        fps,
        a_prev,
        actions,
        returns,
        advs,
        h0,
        c0,
    };
    (members, fixed)
}

/// The recorded joint forward of the batch; every agent at step t reads its
/// neighbours' hidden states of t-1.
fn forward<A: MessageAlgo>(members: &mut [Member<A>], f: &Fixed) {
    let n = members.len();
    for (m, (h, c)) in members.iter_mut().zip(f.h0.iter().zip(&f.c0)) {
        // The finite differences move the parameters between passes.
        m.net.params_changed(&mut m.ws);
        m.net.begin(&mut m.ws, h, c);
    }
    let mut probs = vec![0.0; N_A];
    for t in 0..B {
        let prev_h: Vec<Vec<f64>> = members.iter().map(|m| m.ws.final_h().to_vec()).collect();
        for i in 0..n {
            let nb = &f.nbrs[i];
            let mut x = f.obs[i][t * N_S..(t + 1) * N_S].to_vec();
            let mut p = Vec::new();
            for &j in nb {
                x.extend_from_slice(&f.obs[j][t * N_S..(t + 1) * N_S]);
                if members[i].net.n_p() > 0 {
                    p.extend_from_slice(&f.fps[j][t * N_A..(t + 1) * N_A]);
                }
            }
            let m: Vec<f64> = if nb.is_empty() {
                Vec::new()
            } else if f.mean {
                (0..N_H)
                    .map(|k| nb.iter().map(|&j| prev_h[j][k]).sum::<f64>() / nb.len() as f64)
                    .collect()
            } else {
                nb.iter().flat_map(|&j| prev_h[j].clone()).collect()
            };
            let inp = StepInput {
                x: &x,
                p: &p,
                m: &m,
                a_prev: Some(f.a_prev[i][t]),
            };
            let mb = &mut members[i];
            mb.net
                .forward_step(&mb.params, &inp, &mut mb.ws, &mut probs);
        }
        for i in 0..n {
            let na: Vec<usize> = f.nbrs[i].iter().map(|&j| f.actions[j][t]).collect();
            let mb = &mut members[i];
            mb.net.value_step(&mb.params, &na, &mut mb.ws);
        }
    }
}

/// Per-agent losses after a forward pass (gradients go to scratch).
fn losses<A: MessageAlgo>(members: &mut [Member<A>], f: &Fixed) -> Vec<f64> {
    forward(members, f);
    members
        .iter_mut()
        .enumerate()
        .map(|(i, m)| {
            let mut scratch = vec![0.0; m.params.len()];
            let batch = MsgBatch {
                actions: &f.actions[i],
                returns: &f.returns[i],
                advantages: &f.advs[i],
            };
            m.net
                .head_backward(
                    &m.params,
                    &mut scratch,
                    &batch,
                    A2cCoefs::default(),
                    &mut m.ws,
                )
                .loss
        })
        .collect()
}

fn analytic<A: MessageAlgo>(members: &mut [Member<A>], f: &Fixed) -> Vec<Vec<f64>> {
    forward(members, f);
    for (i, m) in members.iter_mut().enumerate() {
        m.grads.fill(0.0);
        let batch = MsgBatch {
            actions: &f.actions[i],
            returns: &f.returns[i],
            advantages: &f.advs[i],
        };
        m.net.head_backward(
            &m.params,
            &mut m.grads,
            &batch,
            A2cCoefs::default(),
            &mut m.ws,
        );
    }
    let mut inbox = vec![0.0; members.len() * N_H];
    let mut sent = 0;
    joint_backward(members, &f.nbrs, B, &mut inbox, &mut |m| {
        sent += m.floats;
        true
    });
    // One gradient message per link per step after the first.
    let links: usize = f.nbrs.iter().map(Vec::len).sum();
    assert_eq!(sent, links * (B - 1) * N_H);
    members.iter().map(|m| m.grads.clone()).collect()
}

fn check<A: MessageAlgo>(algo: A, mean: bool, n: usize, seed: u64) {
    let kind = algo;
    let (mut members, f) = setup(algo, mean, n, seed);
    let grads = analytic(&mut members, &f);
    let eps = 1e-6;
    let mut cross = 0.0f64;
    for a in 0..n {
        for k in 0..members[a].params.len() {
            let orig = members[a].params[k];
            members[a].params[k] = orig + eps;
            let lp = losses(&mut members, &f);
            members[a].params[k] = orig - eps;
            let lm = losses(&mut members, &f);
            members[a].params[k] = orig;
            let fd: f64 = (lp.iter().sum::<f64>() - lm.iter().sum::<f64>()) / (2.0 * eps);
            let g = grads[a][k];
            let name = &members[a]
                .net
                .layout()
                .tensors()
                .iter()
                .find(|s| s.range().contains(&k))
                .map(|s| s.name.clone())
                .unwrap_or_default();
            assert!(
                (fd - g).abs() <= 1e-6 + 1e-5 * fd.abs().max(g.abs()),
                "{kind:?}: agent {a} param {k} ({name}): finite difference {fd}, backward {g}"
            );
            // How much agent a's parameters move its neighbours' losses.
            let others = |l: &[f64]| -> f64 {
                l.iter()
                    .enumerate()
                    .filter(|&(i, _)| i != a)
                    .map(|(_, v)| v)
                    .sum()
            };
            cross = cross.max(((others(&lp) - others(&lm)) / (2.0 * eps)).abs());
        }
    }
    if n > 1 {
        // The check above covers real cross-agent terms, not only each
        // agent's own loss.
        assert!(cross > 1e-3, "{kind:?}: cross-agent gradient only {cross}");
    }
}

#[test]
fn neurcomm_gradients_through_messages() {
    check(NeurComm, false, 3, 11);
}

#[test]
fn commnet_gradients_through_messages() {
    check(CommNet, true, 3, 12);
}

#[test]
fn dial_gradients_through_messages() {
    check(Dial, false, 3, 13);
}

#[test]
fn lone_agent_gradients() {
    check(NeurComm, false, 1, 14);
    check(CommNet, true, 1, 14);
    check(Dial, false, 1, 14);
}

#[test]
fn reference_shapes() {
    // 8-vehicle platoon, middle agent: NeurComm 192 -> LSTM.
    let s = shape(5, 2, 4, 64, 64);
    fn shape_of<A: MessageAlgo>(net: &MsgNet<A>, name: &str) -> Option<Vec<usize>> {
        net.layout().get(name).map(|t| t.shape.clone())
    }
    let nc = MsgNet::new(NeurComm, 3, s, &[4, 4]);
    assert_eq!(shape_of(&nc, "fc_x_layers.3.weight"), Some(vec![64, 15]));
    assert_eq!(shape_of(&nc, "fc_p_layers.3.weight"), Some(vec![64, 8]));
    assert_eq!(shape_of(&nc, "fc_m_layers.3.weight"), Some(vec![64, 128]));
    assert_eq!(
        shape_of(&nc, "lstm_layers.3.weight_ih"),
        Some(vec![256, 192])
    );
    assert_eq!(shape_of(&nc, "critic_heads.3.weight"), Some(vec![1, 72]));
    let cn = MsgNet::new(CommNet, 3, s, &[4, 4]);
    assert_eq!(shape_of(&cn, "fc_m_layers.3.weight"), Some(vec![64, 64]));
    assert_eq!(shape_of(&cn, "fc_p_layers.3.weight"), None);
    assert_eq!(
        shape_of(&cn, "lstm_layers.3.weight_ih"),
        Some(vec![256, 64])
    );
    let di = MsgNet::new(Dial, 3, s, &[4, 4]);
    assert_eq!(shape_of(&di, "fc_m_layers.3.weight"), Some(vec![64, 128]));
    assert_eq!(
        shape_of(&di, "lstm_layers.3.weight_ih"),
        Some(vec![256, 64])
    );
    // A lone vehicle has no message layers.
    let lone = MsgNet::new(NeurComm, 0, shape(5, 0, 4, 64, 64), &[]);
    assert_eq!(shape_of(&lone, "fc_m_layers.0.weight"), None);
    assert_eq!(
        shape_of(&lone, "lstm_layers.0.weight_ih"),
        Some(vec![256, 64])
    );
}

#[test]
fn dial_adds_previous_greedy_action() {
    // With zero weights everywhere, s is exactly the one-hot.
    let net = MsgNet::new(Dial, 0, shape(2, 1, 4, 6, 3), &[4]);
    let params = vec![0.0f64; net.layout().len()];
    let mut ws = net.workspace::<f64>(2);
    net.begin(&mut ws, &[0.0; 3], &[0.0; 3]);
    let mut probs = [0.0; 4];
    let inp = StepInput {
        x: &[1.0, 2.0, 3.0, 4.0],
        p: &[],
        m: &[0.5, 0.5, 0.5],
        a_prev: Some(2),
    };
    net.forward_step(&params, &inp, &mut ws, &mut probs);
    assert_eq!(ws.lstm.inputs()[..6], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
    // Uniform policy from zero logits.
    assert!(probs.iter().all(|&p| (p - 0.25).abs() < 1e-15));
}
