//! One decentralised agent's actor-critic network (docs/model.md section 4), in the
//! variants the paper's independent learners need:
//!
//! - an *encoder* `relu(fc_x(x))`, or for FPrint `[relu(fc_x(x_state)),
//!   relu(fc_p(x_fingerprints))]`;
//! - a recurrent *trunk* `LSTMCell(encoder)`, shared by the actor and critic
//!   heads (IA2C, FPrint, ConseNet) or separate for each (MACACC);
//! - `actor_head` (trunk -> action logits) and `critic_head`
//!   (`[trunk, one-hot of each neighbour's current action]` -> value).
//!
//! The forward and hand-derived backward passes of docs/model.md section 5's loss
//! `-mean(log pi(a) A) - c_e mean(H(pi)) + c_v mean((R - V)^2)` are checked
//! against finite differences in the tests.

use rand::Rng;
use std::ops::Range;

use super::a2c::{A2cCoefs, Heads, LossStats, a2c_loss};
use crate::nn::Scalar;
use crate::nn::categorical::softmax;
use crate::nn::linear::{Linear, relu_backward};
use crate::nn::lstm::{LstmCell, LstmWorkspace, StepWeights};
use crate::nn::params::ParamLayout;

/// How an agent encodes its input before the recurrent layer: the
/// algorithm's choice (docs/model.md section 4), with the state-dict names
/// of the layers it makes.
#[derive(Debug, Clone)]
pub enum EncoderDesign {
    /// `relu(fc(x))` over the whole input (IA2C, MACACC, ConseNet).
    Single { fc: String },
    /// `[relu(fc_x(x_state)), relu(fc_p(x_fingerprints))]`: the input's last
    /// `n_fp` values (the neighbours' fingerprints) get an encoder of their
    /// own (FPrint).
    Split { state: String, fingerprints: String },
}

/// Which recurrent trunk feeds which head: the algorithm's choice.
#[derive(Debug, Clone)]
pub enum TrunkDesign {
    /// One `LSTMCell(encoder)` read by both heads.
    Shared { lstm: String },
    /// The actor's `LSTMCell(encoder)`, and a critic trunk of its own
    /// (`relu(fc(x)) -> LSTMCell`, from the same input) with its own
    /// recurrent state (MACACC).
    Separate {
        actor_lstm: String,
        critic_fc: String,
        critic_lstm: String,
    },
}

/// An agent's network as its algorithm designs it.
#[derive(Debug, Clone)]
pub struct NetDesign {
    pub encoder: EncoderDesign,
    pub trunk: TrunkDesign,
    pub actor_head: String,
    pub critic_head: String,
}

/// The parameters a consensus round moves (docs/model.md section 6): the
/// algorithm names the block, the network knows where it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConsensusBlock {
    /// The recurrent layer of a shared trunk (ConseNet).
    SharedLstm,
    /// The recurrent layer of a separate actor trunk.
    ActorLstm,
    /// The recurrent layer of a separate critic trunk (MACACC).
    CriticLstm,
}

/// Sizes of one agent's network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NetShape {
    /// Input length.
    pub n_in: usize,
    /// Length of the fingerprint part at the end of the input (0: none).
    pub n_fp: usize,
    /// Number of actions (own and each neighbour's).
    pub n_a: usize,
    /// Number of neighbours whose actions the critic reads.
    pub n_nbr: usize,
    pub n_fc: usize,
    pub n_lstm: usize,
}

#[derive(Debug, Clone)]
struct Encoder {
    fc_x: Linear,
    fc_p: Option<Linear>,
}

impl Encoder {
    fn new(layout: &mut ParamLayout, s: &NetShape, design: &EncoderDesign) -> Self {
        let n_x = s.n_in - s.n_fp;
        let (fc_x, fc_p) = match design {
            EncoderDesign::Single { fc } => (fc, None),
            EncoderDesign::Split {
                state,
                fingerprints,
            } => (state, Some(fingerprints)),
        };
        Encoder {
            fc_x: Linear::new(layout, fc_x, n_x, s.n_fc),
            fc_p: fc_p.map(|name| Linear::new(layout, name, s.n_fp, s.n_fc)),
        }
    }

    fn n_x(&self) -> usize {
        self.fc_x.n_in
    }

    fn n_out(&self) -> usize {
        self.fc_x.n_out + self.fc_p.map_or(0, |p| p.n_out)
    }

    fn init<T: Scalar, R: Rng + ?Sized>(&self, params: &mut [T], rng: &mut R) {
        self.fc_x.init(params, rng);
        if let Some(p) = &self.fc_p {
            p.init(params, rng);
        }
    }

    /// One input row -> `out [n_out]`.
    fn forward_row<T: Scalar>(&self, params: &[T], x: &[T], out: &mut [T]) {
        let nx = self.n_x();
        let nf = self.fc_x.n_out;
        self.fc_x.forward_row_relu(params, &x[..nx], &mut out[..nf]);
        if let Some(p) = &self.fc_p {
            p.forward_row_relu(params, &x[nx..], &mut out[nf..]);
        }
    }
}

/// Recurrent states of one agent: actor (or shared) trunk, and the critic
/// trunk when it is separate (empty otherwise).
#[derive(Debug, Clone, PartialEq)]
pub struct RecState<T> {
    pub h: Vec<T>,
    pub c: Vec<T>,
    pub h_c: Vec<T>,
    pub c_c: Vec<T>,
}

impl<T: Scalar> RecState<T> {
    /// Zero state (episode start).
    pub fn zero(&mut self) {
        for v in [&mut self.h, &mut self.c, &mut self.h_c, &mut self.c_c] {
            v.fill(T::zero());
        }
    }

    /// Copy `other` into `self` without allocating.
    pub fn copy_from(&mut self, other: &Self) {
        self.h.copy_from_slice(&other.h);
        self.c.copy_from_slice(&other.c);
        self.h_c.copy_from_slice(&other.h_c);
        self.c_c.copy_from_slice(&other.c_c);
    }
}

/// One agent's training batch (B steps of one episode).
#[derive(Debug, Clone, Copy)]
pub struct Batch<'a, T> {
    /// Inputs `[B, n_in]`.
    pub obs: &'a [T],
    /// Own actions `[B]`.
    pub actions: &'a [usize],
    /// Neighbours' actions `[B, n_nbr]`.
    pub nbr_actions: &'a [usize],
    /// Returns `R_t` `[B]`.
    pub returns: &'a [T],
    /// Advantages `A_t = R_t - v_t` with the rollout values `[B]`.
    pub advantages: &'a [T],
    /// Recurrent state at the batch start.
    pub start: &'a RecState<T>,
}

/// Per-trunk batch buffers.
#[derive(Debug, Clone)]
struct TrunkWs<T> {
    lstm: LstmWorkspace<T>,
    /// The trunk LSTM's weights laid out for single steps.
    sw: StepWeights<T>,
    /// Encoder output `[B, n_enc]` (ReLU applied).
    enc: Vec<T>,
    /// Split-encoder scratch: state part `[B, n_x]`, fingerprint part
    /// `[B, n_fp]`, their encodings `[B, n_fc]` each.
    xs: Vec<T>,
    ps: Vec<T>,
    ex: Vec<T>,
    ep: Vec<T>,
    /// Gradient wrt the trunk output `[B, H]` and the encoder `[B, n_enc]`.
    dh: Vec<T>,
    denc: Vec<T>,
}

/// Caller-owned buffers of one agent's rollout and training passes, sized
/// once (nothing allocates per step or batch).
#[derive(Debug, Clone)]
pub struct Workspace<T> {
    cap: usize,
    actor: TrunkWs<T>,
    critic: Option<TrunkWs<T>>,
    logits: Vec<T>,
    dlogits: Vec<T>,
    critic_x: Vec<T>,
    values: Vec<T>,
    dvalues: Vec<T>,
    row_enc: Vec<T>,
    row_gates: Vec<T>,
    row_logits: Vec<T>,
    row_critic: Vec<T>,
}

/// The network of one agent.
#[derive(Debug, Clone)]
pub struct AgentNet {
    layout: ParamLayout,
    shape: NetShape,
    enc: Encoder,
    lstm: LstmCell,
    critic_trunk: Option<(Encoder, LstmCell)>,
    heads: Heads,
}

impl AgentNet {
    /// Register every tensor under its state-dict name; the critic reads
    /// the actions of neighbours with `nbr_actions` actions each.
    pub fn new(shape: NetShape, design: &NetDesign, nbr_actions: &[usize]) -> Self {
        debug_assert_eq!(nbr_actions.len(), shape.n_nbr);
        let mut layout = ParamLayout::new();
        let enc = Encoder::new(&mut layout, &shape, &design.encoder);
        let lstm_name = match &design.trunk {
            TrunkDesign::Shared { lstm } => lstm,
            TrunkDesign::Separate { actor_lstm, .. } => actor_lstm,
        };
        let lstm = LstmCell::new(&mut layout, lstm_name, enc.n_out(), shape.n_lstm);
        let actor = Heads::actor_head(&mut layout, &design.actor_head, shape.n_lstm, shape.n_a);
        let critic_trunk = match &design.trunk {
            TrunkDesign::Shared { .. } => None,
            TrunkDesign::Separate {
                critic_fc,
                critic_lstm,
                ..
            } => {
                let fc = EncoderDesign::Single {
                    fc: critic_fc.clone(),
                };
                let e = Encoder::new(&mut layout, &shape, &fc);
                let l = LstmCell::new(&mut layout, critic_lstm, e.n_out(), shape.n_lstm);
                Some((e, l))
            }
        };
        let critic =
            Heads::critic_head(&mut layout, &design.critic_head, shape.n_lstm, nbr_actions);
        AgentNet {
            layout,
            shape,
            enc,
            lstm,
            critic_trunk,
            heads: Heads::new(actor, critic, nbr_actions),
        }
    }

    /// Parameter layout (names, shapes, offsets).
    pub fn layout(&self) -> &ParamLayout {
        &self.layout
    }

    /// Whether the critic has its own trunk (MACACC) rather than sharing
    /// the actor's.
    pub fn has_separate_critic(&self) -> bool {
        self.critic_trunk.is_some()
    }

    /// Sizes.
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// Where `block` is in the parameters (its recurrent layer's
    /// weight_ih, weight_hh, bias_ih, bias_hh); `None` when the network has
    /// no such block (a shared trunk asked of separate ones, or the
    /// reverse).
    pub fn block_range(&self, block: ConsensusBlock) -> Option<Range<usize>> {
        match (block, &self.critic_trunk) {
            (ConsensusBlock::SharedLstm, None) => Some(self.lstm.param_range()),
            (ConsensusBlock::ActorLstm, Some(_)) => Some(self.lstm.param_range()),
            (ConsensusBlock::CriticLstm, Some((_, l))) => Some(l.param_range()),
            _ => None,
        }
    }

    /// The parameters only the critic uses: a separate critic trunk
    /// (encoder and recurrent layer) and the critic head (the paper's
    /// critic learning rate applies to these).
    pub fn critic_ranges(&self) -> Vec<Range<usize>> {
        // A layer's weight and bias are registered one after the other.
        let lin = |l: &Linear| l.w..l.b + l.n_out;
        let mut out = Vec::new();
        if let Some((e, l)) = &self.critic_trunk {
            out.push(lin(&e.fc_x));
            out.push(l.param_range());
        }
        out.push(lin(&self.heads.critic));
        out
    }

    /// Orthogonal weights, zero biases (docs/model.md section 4), in layout order.
    pub fn init<T: Scalar, R: Rng + ?Sized>(&self, params: &mut [T], rng: &mut R) {
        self.enc.init(params, rng);
        self.lstm.init(params, rng);
        self.heads.actor.init(params, rng);
        if let Some((e, l)) = &self.critic_trunk {
            e.init(params, rng);
            l.init(params, rng);
        }
        self.heads.critic.init(params, rng);
    }

    /// A zero recurrent state.
    pub fn new_state<T: Scalar>(&self) -> RecState<T> {
        let h = self.shape.n_lstm;
        let hc = if self.critic_trunk.is_some() { h } else { 0 };
        RecState {
            h: vec![T::zero(); h],
            c: vec![T::zero(); h],
            h_c: vec![T::zero(); hc],
            c_c: vec![T::zero(); hc],
        }
    }

    /// Buffers for batches of up to `cap` steps.
    pub fn workspace<T: Scalar>(&self, cap: usize) -> Workspace<T> {
        let s = &self.shape;
        let z = |n: usize| vec![T::zero(); n];
        let trunk = |e: &Encoder, l: &LstmCell| TrunkWs {
            lstm: LstmWorkspace::new(l, cap),
            sw: StepWeights::new(l),
            enc: z(cap * e.n_out()),
            xs: if e.fc_p.is_some() {
                z(cap * e.n_x())
            } else {
                Vec::new()
            },
            ps: if e.fc_p.is_some() {
                z(cap * s.n_fp)
            } else {
                Vec::new()
            },
            ex: if e.fc_p.is_some() {
                z(cap * s.n_fc)
            } else {
                Vec::new()
            },
            ep: if e.fc_p.is_some() {
                z(cap * s.n_fc)
            } else {
                Vec::new()
            },
            dh: z(cap * s.n_lstm),
            denc: z(cap * e.n_out()),
        };
        let n_ci = self.heads.critic.n_in;
        let max_enc = self.enc.n_out().max(s.n_fc);
        Workspace {
            cap,
            actor: trunk(&self.enc, &self.lstm),
            critic: self.critic_trunk.as_ref().map(|(e, l)| trunk(e, l)),
            logits: z(cap * s.n_a),
            dlogits: z(cap * s.n_a),
            critic_x: z(cap * n_ci),
            values: z(cap),
            dvalues: z(cap),
            row_enc: z(max_enc),
            row_gates: z(4 * s.n_lstm),
            row_logits: z(s.n_a),
            row_critic: z(n_ci),
        }
    }

    /// The parameters changed: the LSTMs' step copies (see
    /// [`StepWeights`]) refresh before their next step. Every change of an
    /// agent's parameters must be followed by this call.
    pub fn params_changed<T>(&self, ws: &mut Workspace<T>) {
        ws.actor.sw.invalidate();
        if let Some(cw) = &mut ws.critic {
            cw.sw.invalidate();
        }
    }

    /// Refresh the step copies now, while `params` are in cache (right
    /// after an update) rather than at the next step, by which time the
    /// other agents' updates have evicted them.
    pub fn prepare_steps<T: Scalar>(&self, params: &[T], ws: &mut Workspace<T>) {
        self.lstm.ensure_step_weights(params, &mut ws.actor.sw);
        if let (Some((_, l)), Some(cw)) = (&self.critic_trunk, &mut ws.critic) {
            l.ensure_step_weights(params, &mut cw.sw);
        }
    }

    /// Rollout actor step: advance the actor (or shared) trunk on input `x`
    /// and write the action probabilities into `probs`.
    pub fn act<T: Scalar>(
        &self,
        params: &[T],
        x: &[T],
        st: &mut RecState<T>,
        ws: &mut Workspace<T>,
        probs: &mut [T],
    ) {
        let ne = self.enc.n_out();
        self.enc.forward_row(params, x, &mut ws.row_enc[..ne]);
        self.lstm.step(
            params,
            &mut ws.actor.sw,
            &ws.row_enc[..ne],
            &mut st.h,
            &mut st.c,
            &mut ws.row_gates,
        );
        self.heads
            .actor
            .forward_row(params, &st.h, &mut ws.row_logits);
        softmax(&ws.row_logits, probs);
    }

    /// Rollout value of input `x` given the neighbours' current actions.
    /// With a shared trunk it reads the state [`AgentNet::act`] just
    /// produced; a separate critic trunk is advanced here.
    pub fn value<T: Scalar>(
        &self,
        params: &[T],
        x: &[T],
        nbr_actions: &[usize],
        st: &mut RecState<T>,
        ws: &mut Workspace<T>,
    ) -> T {
        let h: &[T] = match (&self.critic_trunk, &mut ws.critic) {
            (Some((e, l)), Some(cw)) => {
                let ne = e.n_out();
                e.forward_row(params, x, &mut ws.row_enc[..ne]);
                l.step(
                    params,
                    &mut cw.sw,
                    &ws.row_enc[..ne],
                    &mut st.h_c,
                    &mut st.c_c,
                    &mut ws.row_gates,
                );
                &st.h_c
            }
            _ => &st.h,
        };
        self.heads
            .value_row(params, h, nbr_actions, &mut ws.row_critic)
    }

    /// Batch forward of one trunk from `(h0, c0)`: encoder into `tw.enc`,
    /// LSTM cached in `tw.lstm`.
    #[allow(clippy::too_many_arguments)]
    fn trunk_forward<T: Scalar>(
        e: &Encoder,
        l: &LstmCell,
        n_fp: usize,
        params: &[T],
        obs: &[T],
        b: usize,
        h0: &[T],
        c0: &[T],
        tw: &mut TrunkWs<T>,
    ) {
        let ne = e.n_out();
        match &e.fc_p {
            None => e.fc_x.forward_relu(params, obs, b, &mut tw.enc[..b * ne]),
            Some(p) => {
                // Split the rows, encode both parts, concatenate.
                let (nx, nf, n_in) = (e.n_x(), e.fc_x.n_out, e.n_x() + n_fp);
                for t in 0..b {
                    let row = &obs[t * n_in..(t + 1) * n_in];
                    tw.xs[t * nx..(t + 1) * nx].copy_from_slice(&row[..nx]);
                    tw.ps[t * n_fp..(t + 1) * n_fp].copy_from_slice(&row[nx..]);
                }
                e.fc_x
                    .forward_relu(params, &tw.xs[..b * nx], b, &mut tw.ex[..b * nf]);
                p.forward_relu(params, &tw.ps[..b * n_fp], b, &mut tw.ep[..b * nf]);
                for t in 0..b {
                    let out = &mut tw.enc[t * ne..(t + 1) * ne];
                    out[..nf].copy_from_slice(&tw.ex[t * nf..(t + 1) * nf]);
                    out[nf..].copy_from_slice(&tw.ep[t * nf..(t + 1) * nf]);
                }
            }
        }
        l.forward_seq(params, &tw.enc[..b * ne], b, h0, c0, &mut tw.lstm);
    }

    /// Backward of one trunk given `tw.dh`: LSTM BPTT, ReLU, encoder
    /// parameter gradients (the raw input needs no gradient).
    #[allow(clippy::too_many_arguments)]
    fn trunk_backward<T: Scalar>(
        e: &Encoder,
        l: &LstmCell,
        n_fp: usize,
        params: &[T],
        grads: &mut [T],
        obs: &[T],
        b: usize,
        tw: &mut TrunkWs<T>,
    ) {
        let ne = e.n_out();
        let denc = &mut tw.denc[..b * ne];
        denc.fill(T::zero());
        l.backward_seq(
            params,
            grads,
            &mut tw.lstm,
            &tw.dh[..b * l.hidden],
            None,
            None,
            Some(denc),
        );
        relu_backward(&tw.enc[..b * ne], denc);
        match &e.fc_p {
            None => e.fc_x.backward_params(grads, obs, denc, b),
            Some(p) => {
                let (nx, nf) = (e.n_x(), e.fc_x.n_out);
                // Reuse ex/ep as the split encoder gradients.
                for t in 0..b {
                    let d = &denc[t * ne..(t + 1) * ne];
                    tw.ex[t * nf..(t + 1) * nf].copy_from_slice(&d[..nf]);
                    tw.ep[t * nf..(t + 1) * nf].copy_from_slice(&d[nf..]);
                }
                e.fc_x
                    .backward_params(grads, &tw.xs[..b * nx], &tw.ex[..b * nf], b);
                p.backward_params(grads, &tw.ps[..b * n_fp], &tw.ep[..b * nf], b);
            }
        }
    }

    /// Batch forward and the loss of docs/model.md section 5, leaving in `ws`
    /// everything the backward pass needs.
    ///
    /// # Panics
    /// If the batch is longer than the workspace capacity.
    pub fn forward_loss<T: Scalar>(
        &self,
        params: &[T],
        batch: &Batch<'_, T>,
        coefs: A2cCoefs,
        ws: &mut Workspace<T>,
    ) -> LossStats<T> {
        let s = &self.shape;
        let b = batch.actions.len();
        assert!(
            b <= ws.cap,
            "batch of {b} steps exceeds workspace capacity {}",
            ws.cap
        );
        let (hs, na, ci) = (s.n_lstm, s.n_a, self.heads.critic.n_in);
        let st = batch.start;
        Self::trunk_forward(
            &self.enc,
            &self.lstm,
            s.n_fp,
            params,
            batch.obs,
            b,
            &st.h,
            &st.c,
            &mut ws.actor,
        );
        self.heads
            .actor
            .forward(params, ws.actor.lstm.outputs(), b, &mut ws.logits[..b * na]);
        if let (Some((e, l)), Some(cw)) = (&self.critic_trunk, &mut ws.critic) {
            Self::trunk_forward(e, l, 0, params, batch.obs, b, &st.h_c, &st.c_c, cw);
        }
        let hseq = match &ws.critic {
            Some(cw) => cw.lstm.outputs(),
            None => ws.actor.lstm.outputs(),
        };
        for t in 0..b {
            let nb = &batch.nbr_actions[t * s.n_nbr..(t + 1) * s.n_nbr];
            self.heads.critic_input(
                &hseq[t * hs..(t + 1) * hs],
                nb,
                &mut ws.critic_x[t * ci..(t + 1) * ci],
            );
        }
        self.heads
            .critic
            .forward(params, &ws.critic_x[..b * ci], b, &mut ws.values[..b]);
        Self::loss_from_cache(batch, coefs, na, ws)
    }

    /// The loss of docs/model.md section 5 from the cached logits and values, and
    /// its gradients wrt them (`ws.dlogits`, `ws.dvalues`).
    fn loss_from_cache<T: Scalar>(
        batch: &Batch<'_, T>,
        coefs: A2cCoefs,
        na: usize,
        ws: &mut Workspace<T>,
    ) -> LossStats<T> {
        let b = batch.actions.len();
        a2c_loss(
            &ws.logits[..b * na],
            &ws.values[..b],
            batch.actions,
            batch.advantages,
            batch.returns,
            coefs,
            &mut ws.dlogits[..b * na],
            &mut ws.dvalues[..b],
        )
    }

    // ---- Recorded rollout: the rollout's own forward pass is the training
    // forward pass (the weights do not change within a batch), so training
    // needs only the backward pass. Same gradients as the re-run.

    /// Start recording a batch from the recurrent state `st`.
    pub fn begin_batch<T: Scalar>(&self, st: &RecState<T>, ws: &mut Workspace<T>) {
        self.lstm.begin(&mut ws.actor.lstm, &st.h, &st.c);
        if let (Some((_, l)), Some(cw)) = (&self.critic_trunk, &mut ws.critic) {
            l.begin(&mut cw.lstm, &st.h_c, &st.c_c);
        }
    }

    /// Encode one input row into row `t` of the trunk's batch cache.
    fn encode_row_cached<T: Scalar>(
        e: &Encoder,
        n_fp: usize,
        params: &[T],
        x: &[T],
        t: usize,
        tw: &mut TrunkWs<T>,
    ) {
        let ne = e.n_out();
        e.forward_row(params, x, &mut tw.enc[t * ne..(t + 1) * ne]);
        if e.fc_p.is_some() {
            let nx = e.n_x();
            tw.xs[t * nx..(t + 1) * nx].copy_from_slice(&x[..nx]);
            tw.ps[t * n_fp..(t + 1) * n_fp].copy_from_slice(&x[nx..]);
        }
    }

    /// Recorded actor step: like [`AgentNet::act`], with the trunk state
    /// kept in (and advanced by) the workspace.
    pub fn act_recorded<T: Scalar>(
        &self,
        params: &[T],
        x: &[T],
        ws: &mut Workspace<T>,
        probs: &mut [T],
    ) {
        let (ne, na) = (self.enc.n_out(), self.shape.n_a);
        let t = ws.actor.lstm.steps();
        Self::encode_row_cached(&self.enc, self.shape.n_fp, params, x, t, &mut ws.actor);
        let tw = &mut ws.actor;
        self.lstm.forward_step_cached(
            params,
            &mut tw.sw,
            &mut tw.lstm,
            &tw.enc[t * ne..(t + 1) * ne],
        );
        let logits = &mut ws.logits[t * na..(t + 1) * na];
        self.heads
            .actor
            .forward_row(params, ws.actor.lstm.final_h(), logits);
        softmax(logits, probs);
    }

    /// The critic over the recorded batch, after its actor steps: a
    /// separate critic trunk runs over the recorded inputs from the batch
    /// start, then the critic head reads each step's trunk output and the
    /// neighbours' actions `nbr_actions [B, n_nbr]`. The values land in the
    /// workspace (see [`AgentNet::recorded_values`]) with everything the
    /// backward pass needs.
    ///
    /// Why after the rollout rather than step by step: nothing in the
    /// rollout reads a value (docs/model.md section 5 uses them only in the update),
    /// and the weights do not change within a batch, so this is the same
    /// arithmetic as stepping the critic with the actor (the same kernels in
    /// the same order: the same bits), moved out of the per-step phase that
    /// every agent must finish before the environment steps.
    pub fn critic_pass_recorded<T: Scalar>(
        &self,
        params: &[T],
        obs: &[T],
        nbr_actions: &[usize],
        ws: &mut Workspace<T>,
    ) {
        let b = ws.actor.lstm.steps();
        let (hs, ci, nn) = (self.shape.n_lstm, self.heads.critic.n_in, self.shape.n_nbr);
        debug_assert_eq!(obs.len(), b * self.shape.n_in);
        debug_assert_eq!(nbr_actions.len(), b * nn);
        if let (Some((e, l)), Some(cw)) = (&self.critic_trunk, &mut ws.critic) {
            let (ne, ni) = (e.n_out(), self.shape.n_in);
            for (t, x) in obs.chunks_exact(ni).enumerate() {
                Self::encode_row_cached(e, 0, params, x, t, cw);
            }
            l.forward_cached_batch(params, &mut cw.sw, &mut cw.lstm, &cw.enc[..b * ne], b);
        }
        let hseq = match &ws.critic {
            Some(cw) => cw.lstm.outputs(),
            None => ws.actor.lstm.outputs(),
        };
        for t in 0..b {
            let x = &mut ws.critic_x[t * ci..(t + 1) * ci];
            ws.values[t] = self.heads.value_row(
                params,
                &hseq[t * hs..(t + 1) * hs],
                &nbr_actions[t * nn..(t + 1) * nn],
                x,
            );
        }
    }

    /// The values of the last [`AgentNet::critic_pass_recorded`].
    pub fn recorded_values<'a, T: Scalar>(&self, ws: &'a Workspace<T>) -> &'a [T] {
        &ws.values[..ws.actor.lstm.steps()]
    }

    /// The separate critic trunk's state after the recorded batch (after
    /// [`AgentNet::critic_pass_recorded`]) into `st`; nothing for a shared
    /// trunk.
    pub fn recorded_critic_state<T: Scalar>(&self, ws: &Workspace<T>, st: &mut RecState<T>) {
        if let Some(cw) = &ws.critic {
            st.h_c.copy_from_slice(cw.lstm.final_h());
            st.c_c.copy_from_slice(cw.lstm.final_c());
        }
    }

    /// The recurrent state after the recorded steps, into `st`.
    pub fn recorded_state<T: Scalar>(&self, ws: &Workspace<T>, st: &mut RecState<T>) {
        st.h.copy_from_slice(ws.actor.lstm.final_h());
        st.c.copy_from_slice(ws.actor.lstm.final_c());
        if let Some(cw) = &ws.critic {
            st.h_c.copy_from_slice(cw.lstm.final_h());
            st.c_c.copy_from_slice(cw.lstm.final_c());
        }
    }

    /// Loss and backward of the recorded batch (`batch.start` is not used:
    /// the recorded pass started from it).
    pub fn backward_recorded<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        batch: &Batch<'_, T>,
        coefs: A2cCoefs,
        ws: &mut Workspace<T>,
    ) -> LossStats<T> {
        debug_assert_eq!(ws.actor.lstm.steps(), batch.actions.len());
        let out = Self::loss_from_cache(batch, coefs, self.shape.n_a, ws);
        self.backward_cached(params, grads, batch, ws);
        out
    }

    /// Forward, loss and backward of one batch: accumulates dLoss/dparams
    /// into `grads` (zero it first) and returns the loss components.
    pub fn loss_backward<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        batch: &Batch<'_, T>,
        coefs: A2cCoefs,
        ws: &mut Workspace<T>,
    ) -> LossStats<T> {
        let out = self.forward_loss(params, batch, coefs, ws);
        self.backward_cached(params, grads, batch, ws);
        out
    }

    /// Backward from the cached forward pass and head gradients.
    fn backward_cached<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        batch: &Batch<'_, T>,
        ws: &mut Workspace<T>,
    ) {
        let s = &self.shape;
        let b = batch.actions.len();
        let (hs, na, ci) = (s.n_lstm, s.n_a, self.heads.critic.n_in);
        ws.actor.dh[..b * hs].fill(T::zero());
        if let Some(cw) = &mut ws.critic {
            cw.dh[..b * hs].fill(T::zero());
        }
        self.heads.backward(
            params,
            grads,
            ws.actor.lstm.outputs(),
            &ws.critic_x[..b * ci],
            &ws.dlogits[..b * na],
            &ws.dvalues[..b],
            b,
            &mut ws.actor.dh[..b * hs],
            ws.critic.as_mut().map(|cw| &mut cw.dh[..b * hs]),
        );
        if let (Some((e, l)), Some(cw)) = (&self.critic_trunk, &mut ws.critic) {
            Self::trunk_backward(e, l, 0, params, grads, batch.obs, b, cw);
        }
        Self::trunk_backward(
            &self.enc,
            &self.lstm,
            s.n_fp,
            params,
            grads,
            batch.obs,
            b,
            &mut ws.actor,
        );
    }
}

#[cfg(test)]
mod tests;
