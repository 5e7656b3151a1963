//! The IA2C agent network of SPEC section 4, assembled from the layers, with
//! its rollout passes and the A2C loss gradient of SPEC section 5.
//!
//! `fc_layer` (n_s -> 64, ReLU) -> `lstm_layer` (64 -> 64) -> `actor_head`
//! (64 -> n_a logits) and `critic_head` (64 + n_a * n_nbr -> 1), the critic
//! reading `[h, one-hot of each neighbour's current action]` in neighbour
//! order. It demonstrates (and the tests check) how the layers compose; the
//! other algorithms' networks are built the same way.

use rand::Rng;

use super::Scalar;
use super::categorical::pg_entropy_grad;
use super::linear::{Linear, relu_backward};
use super::lstm::{LstmCell, LstmWorkspace};
use super::params::ParamLayout;

/// One IA2C agent: layer descriptors over one flat parameter vector.
#[derive(Clone, Debug)]
pub struct Ia2cNet {
    /// Parameter layout with the reference `state_dict` keys.
    pub layout: ParamLayout,
    /// `fc_layer`.
    pub fc: Linear,
    /// `lstm_layer`.
    pub lstm: LstmCell,
    /// `actor_head`.
    pub actor: Linear,
    /// `critic_head`.
    pub critic: Linear,
    /// Observation width.
    pub n_s: usize,
    /// Number of actions (per agent and per neighbour).
    pub n_a: usize,
    /// Number of neighbours in the critic input.
    pub n_nbr: usize,
}

/// One training batch of one agent (B steps of one episode).
#[derive(Clone, Copy, Debug)]
pub struct Ia2cBatch<'a, T> {
    /// Observations `[B, n_s]`.
    pub obs: &'a [T],
    /// Own actions `[B]`.
    pub actions: &'a [usize],
    /// Neighbours' actions `[B, n_nbr]`.
    pub nbr_actions: &'a [usize],
    /// Returns `R_t` `[B]`.
    pub returns: &'a [T],
    /// Advantages `A_t = R_t - v_t` with the stored rollout values `[B]`.
    pub advantages: &'a [T],
    /// LSTM hidden state at the batch start `[H]`.
    pub h0: &'a [T],
    /// LSTM cell state at the batch start `[H]`.
    pub c0: &'a [T],
}

/// Loss coefficients of SPEC section 5.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct A2cCoefs {
    /// Entropy bonus coefficient (0.05).
    pub entropy: f64,
    /// Value loss coefficient (0.5).
    pub value: f64,
}

impl Default for A2cCoefs {
    fn default() -> Self {
        Self {
            entropy: 0.05,
            value: 0.5,
        }
    }
}

/// Components of one agent's A2C loss over a batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossStats<T> {
    /// `policy_loss - entropy_coef * entropy + value_coef * value_loss`.
    pub loss: T,
    /// `-mean(log pi(a_t) * A_t)`.
    pub policy_loss: T,
    /// `mean(H(pi_t))`.
    pub entropy: T,
    /// `mean((R_t - V_t)^2)`.
    pub value_loss: T,
}

/// Caller-owned buffers for rollout and training passes of one agent, sized
/// once for batches of up to `capacity` steps.
#[derive(Clone, Debug)]
pub struct Ia2cWorkspace<T> {
    cap: usize,
    n_a: usize,
    /// LSTM cache.
    pub lstm: LstmWorkspace<T>,
    fc_out: Vec<T>,
    logits: Vec<T>,
    critic_x: Vec<T>,
    values: Vec<T>,
    dlogits: Vec<T>,
    dvalues: Vec<T>,
    dh: Vec<T>,
    dfc: Vec<T>,
    row_fc: Vec<T>,
    row_gates: Vec<T>,
    row_critic: Vec<T>,
}

impl<T: Scalar> Ia2cWorkspace<T> {
    /// Buffers for `net` and batches of up to `capacity` steps.
    pub fn new(net: &Ia2cNet, capacity: usize) -> Self {
        let z = |n: usize| vec![T::zero(); n];
        let (nf, h, ci) = (net.fc.n_out, net.lstm.hidden, net.critic.n_in);
        Self {
            cap: capacity,
            n_a: net.n_a,
            lstm: LstmWorkspace::new(&net.lstm, capacity),
            fc_out: z(capacity * nf),
            logits: z(capacity * net.n_a),
            critic_x: z(capacity * ci),
            values: z(capacity),
            dlogits: z(capacity * net.n_a),
            dvalues: z(capacity),
            dh: z(capacity * h),
            dfc: z(capacity * nf),
            row_fc: z(nf),
            row_gates: z(4 * h),
            row_critic: z(ci),
        }
    }

    /// Logits `[B, n_a]` of the last batch pass.
    pub fn logits(&self) -> &[T] {
        &self.logits[..self.lstm.steps() * self.n_a]
    }

    /// Values `[B]` of the last batch pass.
    pub fn values(&self) -> &[T] {
        &self.values[..self.lstm.steps()]
    }
}

impl Ia2cNet {
    /// IA2C agent with tensor names `{prefix}fc_layer.weight`, ... (the
    /// reference uses `prefix = "{i}."` for agent i), hidden sizes `n_fc`
    /// and `n_lstm` (64 in SPEC section 4).
    pub fn new(
        prefix: &str,
        n_s: usize,
        n_a: usize,
        n_nbr: usize,
        n_fc: usize,
        n_lstm: usize,
    ) -> Self {
        let mut layout = ParamLayout::new();
        let fc = Linear::new(&mut layout, &format!("{prefix}fc_layer"), n_s, n_fc);
        let lstm = LstmCell::new(&mut layout, &format!("{prefix}lstm_layer"), n_fc, n_lstm);
        let actor = Linear::new(&mut layout, &format!("{prefix}actor_head"), n_lstm, n_a);
        let critic = Linear::new(
            &mut layout,
            &format!("{prefix}critic_head"),
            n_lstm + n_a * n_nbr,
            1,
        );
        Self {
            layout,
            fc,
            lstm,
            actor,
            critic,
            n_s,
            n_a,
            n_nbr,
        }
    }

    /// Orthogonal weights, zero biases, layer by layer in layout order.
    pub fn init<T: Scalar, R: Rng + ?Sized>(&self, params: &mut [T], rng: &mut R) {
        self.fc.init(params, rng);
        self.lstm.init(params, rng);
        self.actor.init(params, rng);
        self.critic.init(params, rng);
    }

    /// Rollout actor step: `fc -> ReLU -> LSTM step` (updating `h`, `c` in
    /// place) `-> actor_head`, writing `logits [n_a]`.
    pub fn actor_step<T: Scalar>(
        &self,
        params: &[T],
        obs: &[T],
        h: &mut [T],
        c: &mut [T],
        ws: &mut Ia2cWorkspace<T>,
        logits: &mut [T],
    ) {
        self.fc.forward_row_relu(params, obs, &mut ws.row_fc);
        self.lstm.step(params, &ws.row_fc, h, c, &mut ws.row_gates);
        self.actor.forward_row(params, h, logits);
    }

    /// Rollout value `V(h, neighbour actions)`.
    pub fn value<T: Scalar>(
        &self,
        params: &[T],
        h: &[T],
        nbr_actions: &[usize],
        ws: &mut Ia2cWorkspace<T>,
    ) -> T {
        self.critic_input(h, nbr_actions, &mut ws.row_critic);
        let mut v = [T::zero()];
        self.critic.forward_row(params, &ws.row_critic, &mut v);
        v[0]
    }

    /// Writes `[h, one-hot(a_0), ..., one-hot(a_{n_nbr-1})]` into `out`.
    fn critic_input<T: Scalar>(&self, h: &[T], nbr_actions: &[usize], out: &mut [T]) {
        let hs = self.lstm.hidden;
        debug_assert_eq!(nbr_actions.len(), self.n_nbr);
        out[..hs].copy_from_slice(h);
        let oh = &mut out[hs..];
        oh.fill(T::zero());
        for (k, &a) in nbr_actions.iter().enumerate() {
            debug_assert!(a < self.n_a, "neighbour action {a} out of range");
            oh[k * self.n_a + a] = T::one();
        }
    }

    /// Batch forward and the loss of SPEC section 5; leaves everything the
    /// backward pass needs (including the head gradients) in `ws`.
    ///
    /// # Panics
    /// If the batch is longer than the workspace capacity.
    pub fn forward_loss<T: Scalar>(
        &self,
        params: &[T],
        batch: &Ia2cBatch<'_, T>,
        coefs: A2cCoefs,
        ws: &mut Ia2cWorkspace<T>,
    ) -> LossStats<T> {
        let b = batch.actions.len();
        assert!(
            b <= ws.cap,
            "batch of {b} steps exceeds workspace capacity {}",
            ws.cap
        );
        debug_assert_eq!(batch.obs.len(), b * self.n_s);
        debug_assert_eq!(batch.nbr_actions.len(), b * self.n_nbr);
        let (nf, hs, na, ci) = (self.fc.n_out, self.lstm.hidden, self.n_a, self.critic.n_in);
        let fc_out = &mut ws.fc_out[..b * nf];
        self.fc.forward_relu(params, batch.obs, b, fc_out);
        self.lstm
            .forward_seq(params, fc_out, b, batch.h0, batch.c0, &mut ws.lstm);
        let hseq = ws.lstm.outputs();
        self.actor
            .forward(params, hseq, b, &mut ws.logits[..b * na]);
        for t in 0..b {
            let nb = &batch.nbr_actions[t * self.n_nbr..(t + 1) * self.n_nbr];
            self.critic_input(
                &hseq[t * hs..(t + 1) * hs],
                nb,
                &mut ws.critic_x[t * ci..(t + 1) * ci],
            );
        }
        self.critic
            .forward(params, &ws.critic_x[..b * ci], b, &mut ws.values[..b]);

        let inv_b = T::one() / T::from_f64(b as f64);
        let coef_ent = T::from_f64(coefs.entropy) * inv_b;
        let two_vc = T::from_f64(2.0 * coefs.value) * inv_b;
        let mut st = LossStats::<T>::default();
        for t in 0..b {
            let (lp, h) = pg_entropy_grad(
                &ws.logits[t * na..(t + 1) * na],
                batch.actions[t],
                batch.advantages[t],
                inv_b,
                coef_ent,
                &mut ws.dlogits[t * na..(t + 1) * na],
            );
            st.policy_loss = st.policy_loss - lp * batch.advantages[t];
            st.entropy = st.entropy + h;
            let err = ws.values[t] - batch.returns[t];
            st.value_loss = st.value_loss + err * err;
            ws.dvalues[t] = two_vc * err;
        }
        st.policy_loss = st.policy_loss * inv_b;
        st.entropy = st.entropy * inv_b;
        st.value_loss = st.value_loss * inv_b;
        st.loss = st.policy_loss - T::from_f64(coefs.entropy) * st.entropy
            + T::from_f64(coefs.value) * st.value_loss;
        st
    }

    /// Forward, loss and backward of one batch: accumulates dLoss/dparams
    /// into `grads` (zero it first) and returns the loss components.
    pub fn loss_backward<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        batch: &Ia2cBatch<'_, T>,
        coefs: A2cCoefs,
        ws: &mut Ia2cWorkspace<T>,
    ) -> LossStats<T> {
        let st = self.forward_loss(params, batch, coefs, ws);
        let b = batch.actions.len();
        let (nf, hs, na, ci) = (self.fc.n_out, self.lstm.hidden, self.n_a, self.critic.n_in);
        let dh = &mut ws.dh[..b * hs];
        dh.fill(T::zero());
        let dlogits = &ws.dlogits[..b * na];
        self.actor
            .backward_params(grads, ws.lstm.outputs(), dlogits, b);
        self.actor.backward_input(params, dlogits, b, hs, dh);
        let dv = &ws.dvalues[..b];
        self.critic
            .backward_params(grads, &ws.critic_x[..b * ci], dv, b);
        self.critic.backward_input(params, dv, b, hs, dh);
        let dfc = &mut ws.dfc[..b * nf];
        dfc.fill(T::zero());
        self.lstm
            .backward_seq(params, grads, &mut ws.lstm, dh, None, None, Some(dfc));
        relu_backward(&ws.fc_out[..b * nf], dfc);
        self.fc.backward_params(grads, batch.obs, dfc, b);
        st
    }
}
