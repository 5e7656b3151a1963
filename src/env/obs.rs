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
    let nb = env.neighbors(i).len();
    match kind {
        InputKind::Own => env.obs_dim(),
        InputKind::WithNeighbours => (1 + nb) * env.obs_dim(),
        InputKind::WithFingerprints => (1 + nb) * env.obs_dim() + nb * env.n_actions(),
    }
}

/// Write agent `i`'s input into `out` (length [`input_dim`]).
/// `fingerprints` holds every agent's previous action probabilities,
/// `n_actions` per agent; it is read only for [`InputKind::WithFingerprints`].
pub fn write_input(
    env: &impl MultiAgentEnv,
    i: usize,
    kind: InputKind,
    fingerprints: &[f64],
    out: &mut [f64],
) {
    let d = env.obs_dim();
    env.observe(i, &mut out[..d]);
    if kind == InputKind::Own {
        return;
    }
    let nbrs = env.neighbors(i);
    for (k, &j) in nbrs.iter().enumerate() {
        env.observe(j, &mut out[(k + 1) * d..(k + 2) * d]);
    }
    if kind == InputKind::WithFingerprints {
        let na = env.n_actions();
        let base = (1 + nbrs.len()) * d;
        for (k, &j) in nbrs.iter().enumerate() {
            out[base + k * na..base + (k + 1) * na]
                .copy_from_slice(&fingerprints[j * na..(j + 1) * na]);
        }
    }
}
