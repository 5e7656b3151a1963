//! What each agent of an independent learner observes (docs/model.md section 2),
//! built from any environment's observations and neighbour graph.

use super::v2v::{ChannelSpec, FlowLink};
use crate::comm::channel::{ChannelError, ChannelReport, Flow};
use crate::env::MultiAgentEnv;

/// The age a neighbour's state is read with, as a network input: its age
/// in control steps over [`AGE_SCALE`], capped at 1 (1 also when nothing
/// was received).
pub const AGE_SCALE: f64 = 10.0;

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

/// [`input_dim`] with, when `ages` is set and the input reads neighbours,
/// one age input per neighbour (after the neighbours' states, before any
/// fingerprints).
pub fn input_dim_aged<E: MultiAgentEnv + ?Sized>(
    env: &E,
    i: usize,
    kind: InputKind,
    ages: bool,
) -> usize {
    let extra = match kind {
        InputKind::Own => 0,
        InputKind::WithNeighbours | InputKind::WithFingerprints if ages => env.neighbors(i).len(),
        InputKind::WithNeighbours | InputKind::WithFingerprints => 0,
    };
    input_dim(env, i, kind) + extra
}

/// The neighbours' states (and fingerprints) travelling over a V2V
/// channel: each agent broadcasts `[state, fingerprint]` every step; a
/// receiver reads what arrived, holds or zeroes what did not
/// (docs/channel.md, "What a receiver uses").
#[derive(Debug, Clone)]
struct StatesLink {
    link: FlowLink<f64>,
    ages: bool,
    nbrs: Vec<Vec<usize>>,
    obs_dims: Vec<usize>,
    /// The environment time of the last exchange, when the next `observe`
    /// is of the same step (a bootstrap then the next batch's first act).
    reuse_at: Option<usize>,
}

/// Every agent's input row at the current step.
#[derive(Debug, Clone)]
pub struct JointInputs {
    kind: InputKind,
    rows: Vec<Vec<f64>>,
    /// Each agent's action probabilities of the previous step.
    fingerprints: Vec<Vec<f64>>,
    states: Option<StatesLink>,
}

impl JointInputs {
    /// Buffers for `env`'s agents.
    pub fn new<E: MultiAgentEnv + ?Sized>(env: &E, kind: InputKind) -> Self {
        let n = env.n_agents();
        let mut s = JointInputs {
            kind,
            rows: (0..n).map(|i| vec![0.0; input_dim(env, i, kind)]).collect(),
            fingerprints: (0..n).map(|i| vec![0.0; env.n_actions(i)]).collect(),
            states: None,
        };
        s.reset_fingerprints();
        s
    }

    /// Buffers for `env`'s agents whose neighbours' states travel over the
    /// channel `spec` (no channel for inputs of the agent's own state only).
    pub fn with_channel<E: MultiAgentEnv + ?Sized>(
        env: &E,
        kind: InputKind,
        spec: &ChannelSpec,
        run_seed: u64,
    ) -> Result<Self, ChannelError> {
        let mut s = Self::new(env, kind);
        if kind == InputKind::Own {
            return Ok(s);
        }
        let n = env.n_agents();
        let ages = spec.cfg.age_input;
        let nbrs: Vec<Vec<usize>> = (0..n).map(|i| env.neighbors(i).to_vec()).collect();
        let obs_dims: Vec<usize> = (0..n).map(|i| env.obs_dim(i)).collect();
        let widths: Vec<usize> = (0..n)
            .map(|j| match kind {
                InputKind::WithFingerprints => obs_dims[j] + env.n_actions(j),
                InputKind::Own | InputKind::WithNeighbours => obs_dims[j],
            })
            .collect();
        for (i, row) in s.rows.iter_mut().enumerate() {
            row.resize(input_dim_aged(env, i, kind, ages), 0.0);
        }
        s.states = Some(StatesLink {
            link: FlowLink::new(
                spec,
                &nbrs,
                &widths,
                Flow::States,
                run_seed,
                spec.cfg.missing,
            )?,
            ages,
            nbrs,
            obs_dims,
            reuse_at: None,
        });
        Ok(s)
    }

    /// A new episode of the states' channel, seeded `seed`.
    pub fn seed_episode(&mut self, seed: u64) -> Result<(), ChannelError> {
        if let Some(st) = &mut self.states {
            st.link.restart(seed)?;
            st.reuse_at = None;
        }
        Ok(())
    }

    /// What the states' channel counted (none on the perfect channel).
    pub fn channel_report(&self) -> Option<ChannelReport> {
        self.states.as_ref().map(|s| s.link.report())
    }

    /// Forget what the states' channel counted.
    pub fn reset_channel_stats(&mut self) {
        if let Some(s) = &mut self.states {
            s.link.reset_stats();
        }
    }

    /// A copy for a greedy policy (nothing counted).
    pub fn fresh_copy(&self) -> Self {
        let mut c = self.clone();
        c.reset_channel_stats();
        c
    }

    /// The next [`JointInputs::observe`] is of the step just observed (a
    /// bootstrap's observation, then the next batch's first): the rows
    /// are kept, not exchanged again (one message per step on the channel).
    pub fn keep_for_next(&mut self, t: usize) {
        if let Some(s) = &mut self.states {
            s.reuse_at = Some(t);
        }
    }

    /// Build every agent's input from the environment's current step,
    /// the neighbours' parts from what the channel delivered.
    pub fn observe_via_channel<E: MultiAgentEnv + ?Sized>(
        &mut self,
        env: &E,
    ) -> Result<(), ChannelError> {
        let Some(st) = &mut self.states else {
            self.observe(env);
            return Ok(());
        };
        if st.reuse_at.take() == Some(env.t()) {
            return Ok(());
        }
        let kind = self.kind;
        let fps = &self.fingerprints;
        let dims = &st.obs_dims;
        st.link.relay.exchange(|j, out| {
            let d = dims[j];
            env.observe(j, &mut out[..d]);
            if kind == InputKind::WithFingerprints {
                out[d..].copy_from_slice(&fps[j]);
            }
        })?;
        for (i, row) in self.rows.iter_mut().enumerate() {
            let own = dims[i];
            env.observe(i, &mut row[..own]);
            let nb = &st.nbrs[i];
            let states_end = own + nb.iter().map(|&j| dims[j]).sum::<usize>();
            let (mut at, mut at_age) = (own, states_end);
            let mut at_fp = states_end + if st.ages { nb.len() } else { 0 };
            for (k, &j) in nb.iter().enumerate() {
                let (d, a) = (dims[j], fps[j].len());
                let v = st.link.relay.view(i, k);
                match v.values {
                    Some(vals) => {
                        row[at..at + d].copy_from_slice(&vals[..d]);
                        if kind == InputKind::WithFingerprints {
                            row[at_fp..at_fp + a].copy_from_slice(&vals[d..]);
                        }
                    }
                    None => {
                        row[at..at + d].fill(0.0);
                        if kind == InputKind::WithFingerprints {
                            row[at_fp..at_fp + a].fill(0.0);
                        }
                    }
                }
                at += d;
                if kind == InputKind::WithFingerprints {
                    at_fp += a;
                }
                if st.ages {
                    row[at_age] = v
                        .age
                        .filter(|_| v.values.is_some())
                        .map_or(1.0, |g| (g as f64 / AGE_SCALE).min(1.0));
                    at_age += 1;
                }
            }
        }
        Ok(())
    }

    /// Episode start: fingerprints are uniform (docs/model.md section 2),
    /// and nothing of the last episode is held from the channel (a no-op
    /// right after [`JointInputs::seed_episode`]).
    pub fn reset_fingerprints(&mut self) {
        if let Some(st) = &mut self.states {
            st.link.relay.begin_episode();
            st.reuse_at = None;
        }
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
