//! What each agent of an independent learner observes (docs/model.md section 2),
//! built from any environment's observations and neighbour graph.

use crate::env::MultiAgentEnv;

/// The composition of an agent's input vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    /// Own observation only (ConseNet, NeurComm, CommNet, DIAL: neighbour
    /// information enters through the network).
    Own,
    /// Own observation, then each neighbour's, in neighbour order
    /// (IA2C, MACACC, QMACACC).
    WithNeighbours,
    /// As [`InputKind::WithNeighbours`], then each neighbour's fingerprint
    /// (its action probabilities from the previous step) at the end (FPrint).
    WithFingerprints,
}

/// Length of agent `i`'s input of the given kind.
pub fn input_dim<E: MultiAgentEnv + ?Sized>(env: &E, i: usize, kind: InputKind) -> usize {
    let nbrs = env.neighbors(i);
    let states = env.obs_dim(i) + nbrs.iter().map(|&j| env.obs_dim(j)).sum::<usize>();
    match kind {
        InputKind::Own => env.obs_dim(i),
        InputKind::WithNeighbours => states,
        InputKind::WithFingerprints => {
            states + nbrs.iter().map(|&j| env.n_actions(j)).sum::<usize>()
        }
    }
}

/// Write agent `i`'s input into `out` (length [`input_dim`]).
/// `fingerprints[j]` holds agent j's previous action probabilities; it is
/// read only for [`InputKind::WithFingerprints`].
pub fn write_input<E: MultiAgentEnv + ?Sized>(
    env: &E,
    i: usize,
    kind: InputKind,
    fingerprints: &[Vec<f64>],
    out: &mut [f64],
) {
    let mut at = env.obs_dim(i);
    env.observe(i, &mut out[..at]);
    if kind == InputKind::Own {
        return;
    }
    let nbrs = env.neighbors(i);
    for &j in nbrs {
        let d = env.obs_dim(j);
        env.observe(j, &mut out[at..at + d]);
        at += d;
    }
    if kind == InputKind::WithFingerprints {
        for &j in nbrs {
            let fp = &fingerprints[j];
            out[at..at + fp.len()].copy_from_slice(fp);
            at += fp.len();
        }
    }
}

/// Every agent's input row at the current step.
#[derive(Debug, Clone)]
pub struct JointInputs {
    kind: InputKind,
    rows: Vec<Vec<f64>>,
    /// Each agent's action probabilities of the previous step.
    fingerprints: Vec<Vec<f64>>,
}

impl JointInputs {
    /// Buffers for `env`'s agents.
    pub fn new<E: MultiAgentEnv + ?Sized>(env: &E, kind: InputKind) -> Self {
        let n = env.n_agents();
        let mut s = JointInputs {
            kind,
            rows: (0..n).map(|i| vec![0.0; input_dim(env, i, kind)]).collect(),
            fingerprints: (0..n).map(|i| vec![0.0; env.n_actions(i)]).collect(),
        };
        s.reset_fingerprints();
        s
    }

    /// Episode start: fingerprints are uniform (docs/model.md section 2).
    pub fn reset_fingerprints(&mut self) {
        for f in &mut self.fingerprints {
            let uniform = 1.0 / f.len() as f64;
            f.fill(uniform);
        }
    }

    /// Build every agent's input from the environment's current step.
    pub fn observe<E: MultiAgentEnv + ?Sized>(&mut self, env: &E) {
        for (i, row) in self.rows.iter_mut().enumerate() {
            write_input(env, i, self.kind, &self.fingerprints, row);
        }
    }

    /// Agent `i`'s input.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.rows[i]
    }

    /// Agent `i`'s fingerprint for the next step.
    pub fn set_fingerprint(&mut self, i: usize, probs: &[f32]) {
        for (f, &p) in self.fingerprints[i].iter_mut().zip(probs) {
            *f = p as f64;
        }
    }
}
