//! The networks of the communicating baselines, NeurComm, CommNet and DIAL
//! (docs/model.md section 4), and their backward pass through the messages.
//!
//! Every agent has `fc_x` (its own and its neighbours' raw states -> 64,
//! ReLU), an LSTMCell and the two heads of the A2C core; what differs is how
//! the neighbours' messages (their hidden states of the previous step, and
//! perhaps their fingerprints) enter the LSTM input `s_i`. That difference
//! is a [`MessageAlgo`], implemented in each algorithm's own file; this
//! module holds what they share and names none of them.
//!
//! Training runs through the messages: agent i's loss depends on neighbour
//! j's parameters through `h_j(t-1)`, so [`joint_backward`] walks the batch
//! backwards in time for all agents at once, and at each step sends every
//! neighbour the gradient of its hidden state (a message of `n_h` floats on
//! each link). The message of step 0 reads the states the batch started
//! from, which are constants (truncated BPTT, as the reference's detached
//! `states_bw`).

use rand::Rng;
use rayon::prelude::*;
use std::ops::Range;

use super::a2c::{A2cCoefs, Heads, LossStats, a2c_loss};
use crate::nn::categorical::softmax;
use crate::nn::linear::{Linear, relu_backward};
use crate::nn::lstm::{LstmCell, LstmWorkspace, StepWeights};
use crate::nn::params::ParamLayout;
use crate::nn::{Scalar, matvec_t_acc_cols};

/// What makes a message-passing algorithm: what a step message carries,
/// how the neighbours' hidden states enter the LSTM input `s` and the
/// backward of that encoding, and which part of the message gradient goes
/// back to which neighbour.
pub trait MessageAlgo: Copy + Send + Sync + std::fmt::Debug + 'static {
    /// Whether each step message carries the sender's fingerprint (its
    /// policy at t-1) besides its state and hidden state.
    const SENDS_FINGERPRINT: bool;
    /// Whether [`StepInput::a_prev`] is wanted (the agent's own previous
    /// greedy action).
    const READS_PREVIOUS_ACTION: bool = false;
    /// Width of `fc_m`'s input for `n_nbr` neighbours' hidden states of
    /// `n_h` units.
    fn message_inputs(n_h: usize, n_nbr: usize) -> usize;
    /// Width of the LSTM input `s`.
    fn lstm_inputs(n_fc: usize, has_nbrs: bool) -> usize;
    /// `fc_m`'s input from the neighbours' hidden states (neighbour order).
    fn gather_hidden<'a>(m: &mut [f32], hidden: impl Iterator<Item = &'a [f32]>);
    /// The LSTM input `s` of one step, with the encodings (after their
    /// activations) written to `ex`, `ep`, `em`. The state encoding
    /// `relu(fc_x(x))` is `ex` (every algorithm has one).
    #[allow(clippy::too_many_arguments)]
    fn encode<T: Scalar>(
        net: &MsgNet<Self>,
        params: &[T],
        inp: &StepInput<'_, T>,
        ex: &mut [T],
        ep: &mut [T],
        em: &mut [T],
        s: &mut [T],
    );
    /// The columns of `s` that `fc_m`'s encoding reaches: the part of
    /// dL/ds [`MessageAlgo::encode_backward`] reads, needed step by step
    /// (the gradient messages of step t-1 depend on it); the other columns
    /// are computed once per batch. A block of its own must be the last
    /// block of `s`.
    fn message_cols(n_fc: usize) -> Range<usize>;
    /// The backward of [`MessageAlgo::encode`]'s message branch at one
    /// step: from dL/ds (`ds`, one row, valid at least over
    /// [`MessageAlgo::message_cols`]) and the step's encoding `em`, write
    /// dL/d(`fc_m`'s output before its activation) to `dem`.
    fn encode_backward<T: Scalar>(ds: &[T], em: &[T], dem: &mut [T]);
    /// The backward of the other branches at one step: from the full
    /// dL/ds row, write dL/d(pre-activation) of the state encoding `ex`
    /// into `dex`, and of the fingerprint encoding `ep` into `dep` (`ep`
    /// and `dep` empty when the algorithm has none). By default `s` starts
    /// with `relu(fc_x(x))` and has no fingerprint block.
    fn encode_backward_inputs<T: Scalar>(
        ds: &[T],
        ex: &[T],
        _ep: &[T],
        dex: &mut [T],
        _dep: &mut [T],
    ) {
        relu_block_backward(ds, 0, ex, dex);
    }
    /// Adjust `dL/dm = W_m^T dL/d(fc_m out)` for how `m` was gathered.
    fn message_grad<T: Scalar>(_dm: &mut [T], _n_nbr: usize) {}
    /// The part of `dL/dm` that is the gradient of neighbour `k`'s hidden
    /// state (`n_h` values).
    fn grad_for<T>(dm: &[T], k: usize, n_h: usize) -> &[T];
    /// Reject sizes the algorithm cannot work with (message: what and why).
    fn check(_n_fc: usize, _n_actions: usize) -> Result<(), String> {
        Ok(())
    }
}

/// dL/d(pre-activation) of a ReLU encoding whose output is columns
/// `col..col + y.len()` of `s` (a helper for
/// [`MessageAlgo::encode_backward`] and its `_inputs`).
pub fn relu_block_backward<T: Scalar>(ds: &[T], col: usize, y: &[T], dy: &mut [T]) {
    dy.copy_from_slice(&ds[col..col + y.len()]);
    relu_backward(y, dy);
}

/// `m` = the hidden states one after another (the concatenating
/// algorithms' [`MessageAlgo::gather_hidden`]).
pub fn concat_hidden<'a>(m: &mut [f32], hidden: impl Iterator<Item = &'a [f32]>) {
    let mut at = 0;
    for h in hidden {
        m[at..at + h.len()].copy_from_slice(h);
        at += h.len();
    }
}

/// Sizes of one agent's network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MsgShape {
    /// Length of the agent's own state.
    pub n_s: usize,
    /// Length of `[x_i, x_nbrs]` (own and neighbours' states).
    pub n_x: usize,
    /// Length of the neighbours' fingerprints together.
    pub n_p: usize,
    pub n_nbr: usize,
    pub n_a: usize,
    pub n_fc: usize,
    pub n_h: usize,
}

/// One agent's network: descriptors into its flat parameter vector.
#[derive(Debug, Clone)]
pub struct MsgNet<A> {
    pub(super) algo: A,
    pub(super) shape: MsgShape,
    layout: ParamLayout,
    pub(super) fc_x: Linear,
    pub(super) fc_p: Option<Linear>,
    pub(super) fc_m: Option<Linear>,
    pub(super) lstm: LstmCell,
    heads: Heads,
}

/// One agent's inputs at one step, besides what it computes itself.
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a, T> {
    /// `[x_i, x_nbr_1, ...]`, `n_s * (n_nbr + 1)`.
    pub x: &'a [T],
    /// Neighbours' fingerprints (NeurComm), `n_a * n_nbr`; empty otherwise.
    pub p: &'a [T],
    /// The message input of `fc_m`: neighbours' hidden states concatenated
    /// (NeurComm, DIAL) or their mean (CommNet); empty without neighbours.
    pub m: &'a [T],
    /// The agent's own greedy action of the previous step, when the
    /// algorithm reads it ([`MessageAlgo::READS_PREVIOUS_ACTION`]).
    pub a_prev: Option<usize>,
}

/// Caller-owned buffers of one agent's batch (forward cache and backward
/// scratch), sized once.
#[derive(Debug, Clone)]
pub struct MsgWs<T> {
    cap: usize,
    pub(super) lstm: LstmWorkspace<T>,
    /// The LSTM's weights laid out for single steps.
    sw: StepWeights<T>,
    pub(super) x: Vec<T>,
    pub(super) p: Vec<T>,
    pub(super) m: Vec<T>,
    /// Encodings after their activation `[cap, n_fc]` each.
    pub(super) ex: Vec<T>,
    pub(super) ep: Vec<T>,
    pub(super) em: Vec<T>,
    logits: Vec<T>,
    critic_x: Vec<T>,
    values: Vec<T>,
    dlogits: Vec<T>,
    dvalues: Vec<T>,
    /// dL/dh from the heads `[cap, H]`.
    dh_head: Vec<T>,
    /// dL/ds, the LSTM input `[cap, n_in]`.
    pub(super) ds: Vec<T>,
    /// dL/d(fc_m output before its activation) `[cap, n_fc]`.
    pub(super) dem: Vec<T>,
    /// Scratch `[cap, n_fc]` for dL/d(fc_x pre-activation), and for
    /// dL/d(fc_p pre-activation) (empty without `fc_p`).
    pub(super) dtmp: Vec<T>,
    pub(super) dtmp_p: Vec<T>,
    dh: Vec<T>,
    dh_rec: Vec<T>,
    dc: Vec<T>,
    dh_prev: Vec<T>,
    dc_prev: Vec<T>,
    /// dL/dm at the current backward step (the gradient messages).
    pub(super) dm: Vec<T>,
    // Single-row scratch (rollout, bootstrap peek).
    pub(super) row_s: Vec<T>,
    pub(super) row_ex: Vec<T>,
    pub(super) row_ep: Vec<T>,
    pub(super) row_em: Vec<T>,
    row_gates: Vec<T>,
    row_h: Vec<T>,
    row_c: Vec<T>,
    row_logits: Vec<T>,
    row_critic: Vec<T>,
}

impl<T: Scalar> MsgWs<T> {
    /// Steps cached so far in this batch.
    pub fn steps(&self) -> usize {
        self.lstm.steps()
    }
    /// Hidden state after the cached steps.
    pub fn final_h(&self) -> &[T] {
        self.lstm.final_h()
    }
    /// Cell state after the cached steps.
    pub fn final_c(&self) -> &[T] {
        self.lstm.final_c()
    }
    /// The gradient message of the last [`MsgNet::backward_step`]: dL/dm.
    pub fn message_grad(&self) -> &[T] {
        &self.dm
    }
}

/// One agent's batch for the loss: actions, neighbours' actions, returns,
/// advantages (from the stored rollout values).
#[derive(Debug, Clone, Copy)]
pub struct MsgBatch<'a, T> {
    pub actions: &'a [usize],
    pub returns: &'a [T],
    pub advantages: &'a [T],
}

impl<A: MessageAlgo> MsgNet<A> {
    /// Agent `i`'s network, tensors under the reference's multi-agent
    /// `state_dict` names (docs/model.md section 4); its neighbours have
    /// `nbr_actions` actions each.
    pub fn new(algo: A, i: usize, shape: MsgShape, nbr_actions: &[usize]) -> Self {
        let s = shape;
        let mut layout = ParamLayout::new();
        let fc_x = Linear::new(&mut layout, &format!("fc_x_layers.{i}"), s.n_x, s.n_fc);
        let has_nbrs = s.n_nbr > 0;
        let fc_p = (has_nbrs && A::SENDS_FINGERPRINT)
            .then(|| Linear::new(&mut layout, &format!("fc_p_layers.{i}"), s.n_p, s.n_fc));
        let fc_m = has_nbrs.then(|| {
            let n_m = A::message_inputs(s.n_h, s.n_nbr);
            Linear::new(&mut layout, &format!("fc_m_layers.{i}"), n_m, s.n_fc)
        });
        let n_in = A::lstm_inputs(s.n_fc, has_nbrs);
        let lstm = LstmCell::new(&mut layout, &format!("lstm_layers.{i}"), n_in, s.n_h);
        let actor = Heads::actor_head(&mut layout, &format!("actor_heads.{i}"), s.n_h, s.n_a);
        let critic = Heads::critic_head(
            &mut layout,
            &format!("critic_heads.{i}"),
            s.n_h,
            nbr_actions,
        );
        MsgNet {
            algo,
            shape,
            layout,
            fc_x,
            fc_p,
            fc_m,
            lstm,
            heads: Heads::new(actor, critic, nbr_actions),
        }
    }

    /// Parameter layout (names, shapes, offsets).
    pub fn layout(&self) -> &ParamLayout {
        &self.layout
    }
    /// Sizes.
    pub fn shape(&self) -> &MsgShape {
        &self.shape
    }
    /// The algorithm.
    pub fn algo(&self) -> A {
        self.algo
    }
    /// Length of the fingerprint input (NeurComm with neighbours).
    pub fn n_p(&self) -> usize {
        self.fc_p.map_or(0, |l| l.n_in)
    }
    /// Length of the message input of `fc_m` (0 without neighbours).
    pub fn n_m(&self) -> usize {
        self.fc_m.map_or(0, |l| l.n_in)
    }
    /// Length of `[x_i, x_nbrs]`.
    pub fn n_x(&self) -> usize {
        self.fc_x.n_in
    }

    /// Where the message encoding starts in the LSTM input when it is a
    /// block of its own (whose gradient alone is needed step by step);
    /// `None` when it reaches the whole input.
    fn message_block(&self) -> Option<usize> {
        let c = A::message_cols(self.shape.n_fc);
        debug_assert!(c.start == 0 || c.end == self.lstm.n_in);
        (c.start > 0 && self.fc_m.is_some()).then_some(c.start)
    }

    /// Orthogonal weights, zero biases (docs/model.md section 4), in layout order.
    pub fn init<T: Scalar, R: Rng + ?Sized>(&self, params: &mut [T], rng: &mut R) {
        self.fc_x.init(params, rng);
        if let Some(l) = &self.fc_p {
            l.init(params, rng);
        }
        if let Some(l) = &self.fc_m {
            l.init(params, rng);
        }
        self.lstm.init(params, rng);
        self.heads.actor.init(params, rng);
        self.heads.critic.init(params, rng);
    }

    /// The parameters changed: the LSTM's step copy refreshes before its
    /// next step. Every change of the parameters must be followed by this.
    pub fn params_changed<T>(&self, ws: &mut MsgWs<T>) {
        ws.sw.invalidate();
    }

    /// Refresh the step copy now (see [`AgentNet::prepare_steps`]).
    ///
    /// [`AgentNet::prepare_steps`]: super::net::AgentNet::prepare_steps
    pub fn prepare_steps<T: Scalar>(&self, params: &[T], ws: &mut MsgWs<T>) {
        self.lstm.ensure_step_weights(params, &mut ws.sw);
    }

    /// Buffers for batches of up to `cap` steps.
    pub fn workspace<T: Scalar>(&self, cap: usize) -> MsgWs<T> {
        let s = &self.shape;
        let z = |n: usize| vec![T::zero(); n];
        let (nf, h, ni) = (s.n_fc, s.n_h, self.lstm.n_in);
        MsgWs {
            cap,
            lstm: LstmWorkspace::new(&self.lstm, cap),
            sw: StepWeights::new(&self.lstm),
            x: z(cap * self.n_x()),
            p: z(cap * self.n_p()),
            m: z(cap * self.n_m()),
            ex: z(cap * nf),
            ep: z(cap * nf),
            em: z(cap * nf),
            logits: z(cap * s.n_a),
            critic_x: z(cap * self.heads.critic.n_in),
            values: z(cap),
            dlogits: z(cap * s.n_a),
            dvalues: z(cap),
            dh_head: z(cap * h),
            ds: z(cap * ni),
            dem: z(cap * nf),
            dtmp: z(cap * nf),
            dtmp_p: z(if self.fc_p.is_some() { cap * nf } else { 0 }),
            dh: z(h),
            dh_rec: z(h),
            dc: z(h),
            dh_prev: z(h),
            dc_prev: z(h),
            dm: z(self.n_m()),
            row_s: z(ni),
            row_ex: z(nf),
            row_ep: z(nf),
            row_em: z(nf),
            row_gates: z(4 * h),
            row_h: z(h),
            row_c: z(h),
            row_logits: z(s.n_a),
            row_critic: z(self.heads.critic.n_in),
        }
    }

    /// Start a batch from the recurrent state `(h0, c0)`.
    pub fn begin<T: Scalar>(&self, ws: &mut MsgWs<T>, h0: &[T], c0: &[T]) {
        self.lstm.begin(&mut ws.lstm, h0, c0);
    }

    /// The LSTM input `s` from `inp`, with the encodings written to
    /// `ex`, `ep`, `em` (the algorithm's difference).
    fn encode<T: Scalar>(
        &self,
        params: &[T],
        inp: &StepInput<'_, T>,
        ex: &mut [T],
        ep: &mut [T],
        em: &mut [T],
        s: &mut [T],
    ) {
        A::encode(self, params, inp, ex, ep, em, s)
    }

    /// Recorded rollout step: the step's inputs and activations are cached
    /// for the update, the action probabilities written to `probs`.
    ///
    /// # Panics
    /// If the batch is full.
    pub fn forward_step<T: Scalar>(
        &self,
        params: &[T],
        inp: &StepInput<'_, T>,
        ws: &mut MsgWs<T>,
        probs: &mut [T],
    ) {
        let t = ws.lstm.steps();
        assert!(t < ws.cap, "batch capacity {} exceeded", ws.cap);
        let (nx, np, nm, nf) = (self.n_x(), self.n_p(), self.n_m(), self.shape.n_fc);
        ws.x[t * nx..(t + 1) * nx].copy_from_slice(inp.x);
        ws.p[t * np..(t + 1) * np].copy_from_slice(inp.p);
        ws.m[t * nm..(t + 1) * nm].copy_from_slice(inp.m);
        let r = t * nf..(t + 1) * nf;
        self.encode(
            params,
            inp,
            &mut ws.ex[r.clone()],
            &mut ws.ep[r.clone()],
            &mut ws.em[r],
            &mut ws.row_s,
        );
        self.lstm
            .forward_step_cached(params, &mut ws.sw, &mut ws.lstm, &ws.row_s);
        let na = self.shape.n_a;
        let logits = &mut ws.logits[t * na..(t + 1) * na];
        self.heads
            .actor
            .forward_row(params, ws.lstm.final_h(), logits);
        softmax(logits, probs);
    }

    /// Recorded value of the last [`MsgNet::forward_step`] given the
    /// neighbours' current actions.
    pub fn value_step<T: Scalar>(
        &self,
        params: &[T],
        nbr_actions: &[usize],
        ws: &mut MsgWs<T>,
    ) -> T {
        let t = ws.lstm.steps() - 1;
        let ci = self.heads.critic.n_in;
        let h = ws.lstm.h(t);
        let mut cx = std::mem::take(&mut ws.critic_x);
        let v = self
            .heads
            .value_row(params, h, nbr_actions, &mut cx[t * ci..(t + 1) * ci]);
        ws.critic_x = cx;
        ws.values[t] = v;
        v
    }

    /// A step that is not recorded (greedy play, bootstrap peek): from the
    /// state after the cached steps, without advancing it. The new hidden
    /// state is in [`MsgNet::peek_h`].
    pub fn peek_step<T: Scalar>(
        &self,
        params: &[T],
        inp: &StepInput<'_, T>,
        ws: &mut MsgWs<T>,
        probs: &mut [T],
    ) {
        let mut s = std::mem::take(&mut ws.row_s);
        let (mut ex, mut ep, mut em) = (
            std::mem::take(&mut ws.row_ex),
            std::mem::take(&mut ws.row_ep),
            std::mem::take(&mut ws.row_em),
        );
        self.encode(params, inp, &mut ex, &mut ep, &mut em, &mut s);
        ws.row_h.copy_from_slice(ws.lstm.final_h());
        ws.row_c.copy_from_slice(ws.lstm.final_c());
        self.lstm.step(
            params,
            &mut ws.sw,
            &s,
            &mut ws.row_h,
            &mut ws.row_c,
            &mut ws.row_gates,
        );
        self.heads
            .actor
            .forward_row(params, &ws.row_h, &mut ws.row_logits);
        softmax(&ws.row_logits, probs);
        (ws.row_s, ws.row_ex, ws.row_ep, ws.row_em) = (s, ex, ep, em);
    }

    /// Hidden state of the last [`MsgNet::peek_step`].
    pub fn peek_h<'a, T>(&self, ws: &'a MsgWs<T>) -> &'a [T] {
        &ws.row_h
    }

    /// Value of the last [`MsgNet::peek_step`].
    pub fn peek_value<T: Scalar>(
        &self,
        params: &[T],
        nbr_actions: &[usize],
        ws: &mut MsgWs<T>,
    ) -> T {
        let mut cx = std::mem::take(&mut ws.row_critic);
        let v = self
            .heads
            .value_row(params, &ws.row_h, nbr_actions, &mut cx);
        ws.row_critic = cx;
        v
    }

    /// The A2C loss of docs/model.md section 5 from the cached batch, its gradient
    /// through both heads into the parameters and into dL/dh (kept in the
    /// workspace for [`joint_backward`]).
    pub fn head_backward<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        batch: &MsgBatch<'_, T>,
        coefs: A2cCoefs,
        ws: &mut MsgWs<T>,
    ) -> LossStats<T> {
        let b = batch.actions.len();
        debug_assert_eq!(b, ws.lstm.steps());
        let (na, hs, ci) = (self.shape.n_a, self.shape.n_h, self.heads.critic.n_in);
        let out = a2c_loss(
            &ws.logits[..b * na],
            &ws.values[..b],
            batch.actions,
            batch.advantages,
            batch.returns,
            coefs,
            &mut ws.dlogits[..b * na],
            &mut ws.dvalues[..b],
        );
        let dh = &mut ws.dh_head[..b * hs];
        dh.fill(T::zero());
        self.heads.backward(
            params,
            grads,
            ws.lstm.outputs(),
            &ws.critic_x[..b * ci],
            &ws.dlogits[..b * na],
            &ws.dvalues[..b],
            b,
            dh,
            None,
        );
        ws.dh_rec.fill(T::zero());
        ws.dc.fill(T::zero());
        out
    }

    /// Backward step `t` (call for `t = B-1` down to 0 after
    /// [`MsgNet::head_backward`]). `dh_in` is the gradient the neighbours
    /// sent for this agent's hidden state `h(t)` (they read it at step t+1).
    /// Leaves dL/dm of step t in [`MsgWs::message_grad`]: the gradient of
    /// the neighbours' `h(t-1)`, to be sent back to them.
    pub fn backward_step<T: Scalar>(&self, params: &[T], ws: &mut MsgWs<T>, t: usize, dh_in: &[T]) {
        let (hs, ni) = (self.shape.n_h, self.lstm.n_in);
        let head = &ws.dh_head[t * hs..(t + 1) * hs];
        for (((d, &a), &r), &m) in ws.dh.iter_mut().zip(head).zip(&ws.dh_rec).zip(dh_in) {
            *d = a + r + m;
        }
        ws.dh_prev.fill(T::zero());
        ws.dc_prev.fill(T::zero());
        let ds = &mut ws.ds[t * ni..(t + 1) * ni];
        ds.fill(T::zero());
        // With the message encoding in a block of its own, only that block
        // of dL/ds is needed step by step; the rest is one gemm in
        // `finish_backward`.
        let split = self.message_block();
        self.lstm.backward_step(
            params,
            &mut ws.lstm,
            t,
            &ws.dh,
            &ws.dc,
            &mut ws.dh_prev,
            &mut ws.dc_prev,
            if split.is_some() { None } else { Some(ds) },
        );
        if let Some(mc) = split {
            let g4 = 4 * hs;
            let dg = &ws.lstm.dgates()[t * g4..(t + 1) * g4];
            let w_ih = &params[self.lstm.w_ih..self.lstm.w_ih + g4 * ni];
            matvec_t_acc_cols(w_ih, ni, mc, dg, &mut ws.ds[t * ni + mc..(t + 1) * ni]);
        }
        std::mem::swap(&mut ws.dh_rec, &mut ws.dh_prev);
        std::mem::swap(&mut ws.dc, &mut ws.dc_prev);
        let Some(fc_m) = &self.fc_m else {
            return;
        };
        let nf = self.shape.n_fc;
        let dem = &mut ws.dem[t * nf..(t + 1) * nf];
        let ds = &ws.ds[t * ni..(t + 1) * ni];
        A::encode_backward(ds, &ws.em[t * nf..(t + 1) * nf], dem);
        // dL/dm = W_m^T dem.
        let nm = fc_m.n_in;
        let w = fc_m.weight(params);
        ws.dm.fill(T::zero());
        matvec_t_acc_cols(w, nm, 0, dem, &mut ws.dm);
        A::message_grad(&mut ws.dm, self.shape.n_nbr);
    }

    /// The batched parameter gradients once every step is back-propagated:
    /// the LSTM's (two gemms), `fc_m`'s and the encoders'.
    pub fn finish_backward<T: Scalar>(&self, params: &[T], grads: &mut [T], ws: &mut MsgWs<T>) {
        let b = ws.lstm.steps();
        let (nf, ni) = (self.shape.n_fc, self.lstm.n_in);
        self.lstm.backward_finish(grads, &ws.lstm);
        if let Some(mc) = self.message_block() {
            // dS[:, ..mc] += dG W_ih[:, ..mc] (the message block is done).
            let g4 = 4 * self.shape.n_h;
            T::gemm(
                b,
                g4,
                mc,
                T::one(),
                &ws.lstm.dgates()[..b * g4],
                g4,
                1,
                &params[self.lstm.w_ih..self.lstm.w_ih + g4 * ni],
                ni,
                1,
                T::one(),
                &mut ws.ds[..b * ni],
                ni,
                1,
            );
        }
        if let Some(fc_m) = &self.fc_m {
            fc_m.backward_params(grads, &ws.m[..b * fc_m.n_in], &ws.dem[..b * nf], b);
        }
        let np = if self.fc_p.is_some() { nf } else { 0 };
        for t in 0..b {
            A::encode_backward_inputs(
                &ws.ds[t * ni..(t + 1) * ni],
                &ws.ex[t * nf..(t + 1) * nf],
                &ws.ep[t * np..(t + 1) * np],
                &mut ws.dtmp[t * nf..(t + 1) * nf],
                &mut ws.dtmp_p[t * np..(t + 1) * np],
            );
        }
        self.fc_x
            .backward_params(grads, &ws.x[..b * self.n_x()], &ws.dtmp[..b * nf], b);
        if let Some(fc_p) = &self.fc_p {
            fc_p.backward_params(grads, &ws.p[..b * fc_p.n_in], &ws.dtmp_p[..b * nf], b);
        }
    }
}

/// A gradient message of [`joint_backward`]: `dL/dh_to(t-1)` from agent
/// `from`, which read `to`'s message in its neighbour slot `slot` at step
/// `t` of the batch, `floats` values long.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    pub t: usize,
    pub from: usize,
    pub slot: usize,
    pub to: usize,
    pub floats: usize,
}

/// One member of a team in [`joint_backward`]: its network, parameters,
/// gradient accumulator and recorded batch.
pub trait JointMember<T, A> {
    fn parts(&mut self) -> (&MsgNet<A>, &[T], &mut [T], &mut MsgWs<T>);
}

/// Back-propagate a recorded batch through the whole team (after every
/// member's [`MsgNet::head_backward`]): backwards in time, each agent's
/// gradient of its neighbours' hidden states is delivered to them at the
/// previous step. `nbrs[i]` are agent i's neighbours (message order), `inbox`
/// scratch of `n * n_h`; `on_message(from, to, floats)` is told of every
/// gradient message sent (communication accounting). Deterministic: sums
/// run in a fixed order.
pub fn joint_backward<T: Scalar, A: MessageAlgo, M: JointMember<T, A> + Send>(
    members: &mut [M],
    nbrs: &[Vec<usize>],
    b: usize,
    inbox: &mut [T],
    on_message: &mut dyn FnMut(Sent) -> bool,
) {
    let Some(first) = members.first_mut() else {
        return;
    };
    let hs = first.parts().0.shape.n_h;
    inbox.fill(T::zero());
    for t in (0..b).rev() {
        // Agents step back in parallel: each reads only its own inbox.
        let inb = &*inbox;
        members.par_iter_mut().enumerate().for_each(|(i, m)| {
            let (net, params, _, ws) = m.parts();
            net.backward_step(params, ws, t, &inb[i * hs..(i + 1) * hs]);
        });
        inbox.fill(T::zero());
        if t == 0 {
            // Step 0 read the batch-start states: constants.
            break;
        }
        // Deliver dL/dh_j(t-1) to every neighbour j.
        for (i, m) in members.iter_mut().enumerate() {
            let (_, _, _, ws) = m.parts();
            let dm = ws.message_grad();
            for (k, &j) in nbrs[i].iter().enumerate() {
                // A gradient goes back only along a message the step read
                // from its sender, and only if it arrives (a lossy channel).
                if !on_message(Sent {
                    t,
                    from: i,
                    slot: k,
                    to: j,
                    floats: hs,
                }) {
                    continue;
                }
                let part = A::grad_for(dm, k, hs);
                for (g, &d) in inbox[j * hs..(j + 1) * hs].iter_mut().zip(part) {
                    *g = *g + d;
                }
            }
        }
    }
    members.par_iter_mut().for_each(|m| {
        let (net, params, grads, ws) = m.parts();
        net.finish_backward(params, grads, ws);
    });
}

#[cfg(test)]
mod tests;
