//! What each agent observes (SPEC section 2).

use super::MultiAgentEnv;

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
pub fn input_dim(env: &impl MultiAgentEnv, i: usize, kind: InputKind) -> usize {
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
pub fn write_input(
    env: &impl MultiAgentEnv,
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
