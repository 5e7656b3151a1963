//! LSTM cell (PyTorch `nn.LSTMCell`, docs/model.md section 4) with hand-derived
//! backpropagation through time.
//!
//! Gates, in PyTorch order `i, f, g, o`:
//! `z = W_ih x + b_ih + W_hh h + b_hh`, `i = σ(z_i)`, `f = σ(z_f)`,
//! `g = tanh(z_g)`, `o = σ(z_o)`, `c' = f*c + i*g`, `h' = o*tanh(c')`.
//!
//! Three ways to run it, for the three uses in docs/model.md section 5:
//! - [`LstmCell::step`]: one rollout step, nothing cached, no allocation.
//!   Single steps read the weights through [`StepWeights`], a transposed
//!   copy in which the step is a sum of scaled weight rows: no horizontal
//!   sums, and the zero entries of a ReLU encoding (about half of them)
//!   skip their row of `W_ih` entirely.
//! - [`LstmCell::forward_seq`] / [`LstmCell::backward_seq`]: the training
//!   re-run over a batch from the state it had at the batch start, with the
//!   input projection, weight gradients and input gradients as single gemms.
//! - [`LstmCell::forward_step_cached`] / [`LstmCell::backward_step`] /
//!   [`LstmCell::backward_finish`]: the same, one step at a time, for the
//!   communicating algorithms (NeurComm, CommNet, DIAL) whose input at step t
//!   depends on other agents' hidden states at t-1, so the multi-agent graph
//!   must be unrolled step by step in both directions.

use std::ops::Range;

use rand::Rng;

use super::kernels::{
    add_assign, matvec_acc, matvec_cols_acc, matvec_t_acc, sigmoid_slice, tanh_slice,
};
use super::params::{AlignedVec, ParamLayout};
use super::{Scalar, init, simd};

/// Descriptor of an LSTMCell inside a flat parameter vector. The four tensors
/// are contiguous in the order `weight_ih [4H, in]`, `weight_hh [4H, H]`,
/// `bias_ih [4H]`, `bias_hh [4H]` (see [`LstmCell::param_range`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LstmCell {
    /// Offset of `weight_ih`.
    pub w_ih: usize,
    /// Offset of `weight_hh`.
    pub w_hh: usize,
    /// Offset of `bias_ih`.
    pub b_ih: usize,
    /// Offset of `bias_hh`.
    pub b_hh: usize,
    /// Input width.
    pub n_in: usize,
    /// Hidden width H.
    pub hidden: usize,
}

/// Caller-owned cache of a sequence forward pass and scratch of its backward
/// pass, sized once for at most `capacity` steps (so training allocates
/// nothing per batch).
#[derive(Clone, Debug)]
pub struct LstmWorkspace<T> {
    n_in: usize,
    hidden: usize,
    cap: usize,
    steps: usize,
    /// Inputs `[cap, in]`.
    x: Vec<T>,
    /// Gate activations `[cap, 4H]` (i, f, g, o after their nonlinearity).
    gates: Vec<T>,
    /// Hidden states `[cap + 1, H]`; row 0 is the initial state.
    h: Vec<T>,
    /// Cell states `[cap + 1, H]`; row 0 is the initial state.
    c: Vec<T>,
    /// `tanh(c_t)` for the output rows, `[cap, H]`.
    tanh_c: Vec<T>,
    /// Pre-activation gate gradients `[cap, 4H]`.
    dgates: Vec<T>,
    /// Running dL/dh through the recurrence; dL/dh0 after `backward_seq`.
    dh_run: Vec<T>,
    /// Running dL/dc; dL/dc0 after `backward_seq`.
    dc_run: Vec<T>,
    /// Scratch `[H]`.
    dh_tmp: Vec<T>,
    /// Scratch `[H]`.
    dc_tmp: Vec<T>,
}

/// The cell's weights laid out for single steps: `[W_ih | W_hh]^T`
/// row-major (`[in + H, 4H]`: row j holds input j's weight in every gate)
/// and `b_ih + b_hh`. A copy of the parameters: whoever changes them calls
/// [`StepWeights::invalidate`], and the next step refreshes the copy.
#[derive(Clone, Debug)]
pub struct StepWeights<T> {
    wt: AlignedVec<T>,
    bias: Vec<T>,
    fresh: bool,
}

impl<T: Scalar> StepWeights<T> {
    /// An empty copy for `cell` (filled by the first step).
    pub fn new(cell: &LstmCell) -> Self {
        let g = 4 * cell.hidden;
        Self {
            wt: AlignedVec::from_slice(&vec![T::zero(); (cell.n_in + cell.hidden) * g]),
            bias: vec![T::zero(); g],
            fresh: false,
        }
    }
}

impl<T> StepWeights<T> {
    /// The parameters changed: refresh before the next step.
    pub fn invalidate(&mut self) {
        self.fresh = false;
    }
}

impl<T: Scalar> LstmWorkspace<T> {
    /// Workspace for `cell` and sequences of up to `capacity` steps.
    pub fn new(cell: &LstmCell, capacity: usize) -> Self {
        let (ni, h) = (cell.n_in, cell.hidden);
        let z = |n: usize| vec![T::zero(); n];
        Self {
            n_in: ni,
            hidden: h,
            cap: capacity,
            steps: 0,
            x: z(capacity * ni),
            gates: z(capacity * 4 * h),
            h: z((capacity + 1) * h),
            c: z((capacity + 1) * h),
            tanh_c: z(capacity * h),
            dgates: z(capacity * 4 * h),
            dh_run: z(h),
            dc_run: z(h),
            dh_tmp: z(h),
            dc_tmp: z(h),
        }
    }

    /// Maximum number of steps.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Number of steps currently cached.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Hidden outputs `h_1..h_B` as `[B, H]` (the heads' input).
    pub fn outputs(&self) -> &[T] {
        &self.h[self.hidden..(self.steps + 1) * self.hidden]
    }

    /// Hidden output of step `t` (0-based), i.e. `h_{t+1}`.
    pub fn h(&self, t: usize) -> &[T] {
        let hs = self.hidden;
        &self.h[(t + 1) * hs..(t + 2) * hs]
    }

    /// Cell state after step `t` (0-based).
    pub fn c(&self, t: usize) -> &[T] {
        let hs = self.hidden;
        &self.c[(t + 1) * hs..(t + 2) * hs]
    }

    /// Hidden state after the last cached step (the initial one if none).
    pub fn final_h(&self) -> &[T] {
        let hs = self.hidden;
        &self.h[self.steps * hs..(self.steps + 1) * hs]
    }

    /// Cell state after the last cached step (the initial one if none).
    pub fn final_c(&self) -> &[T] {
        let hs = self.hidden;
        &self.c[self.steps * hs..(self.steps + 1) * hs]
    }

    /// Cached inputs `[B, in]`.
    pub fn inputs(&self) -> &[T] {
        &self.x[..self.steps * self.n_in]
    }

    /// dL/dh0 after [`LstmCell::backward_seq`].
    pub fn dh0(&self) -> &[T] {
        &self.dh_run
    }

    /// dL/dc0 after [`LstmCell::backward_seq`].
    pub fn dc0(&self) -> &[T] {
        &self.dc_run
    }

    /// Pre-activation gate gradients `[B, 4H]` of the last backward pass.
    pub fn dgates(&self) -> &[T] {
        &self.dgates[..self.steps * 4 * self.hidden]
    }
}

impl LstmCell {
    /// Registers `{prefix}.weight_ih`, `.weight_hh`, `.bias_ih`, `.bias_hh`
    /// (PyTorch names and shapes) in `layout`, contiguously.
    pub fn new(layout: &mut ParamLayout, prefix: &str, n_in: usize, hidden: usize) -> Self {
        let g = 4 * hidden;
        let w_ih = layout.add(format!("{prefix}.weight_ih"), &[g, n_in]);
        let w_hh = layout.add(format!("{prefix}.weight_hh"), &[g, hidden]);
        let b_ih = layout.add(format!("{prefix}.bias_ih"), &[g]);
        let b_hh = layout.add(format!("{prefix}.bias_hh"), &[g]);
        Self {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            n_in,
            hidden,
        }
    }

    /// The cell's whole parameter block (the consensus sub-range of docs/model.md
    /// section 6: weight_ih, weight_hh, bias_ih, bias_hh).
    pub fn param_range(&self) -> Range<usize> {
        self.w_ih..self.b_hh + 4 * self.hidden
    }

    #[inline]
    fn w_ih<'a, T>(&self, p: &'a [T]) -> &'a [T] {
        &p[self.w_ih..self.w_ih + 4 * self.hidden * self.n_in]
    }

    #[inline]
    fn w_hh<'a, T>(&self, p: &'a [T]) -> &'a [T] {
        &p[self.w_hh..self.w_hh + 4 * self.hidden * self.hidden]
    }

    /// Orthogonal `weight_ih` and `weight_hh` (separately, gain 1), zero
    /// biases (docs/model.md section 4).
    pub fn init<T: Scalar, R: Rng + ?Sized>(&self, params: &mut [T], rng: &mut R) {
        let (g, ni, h) = (4 * self.hidden, self.n_in, self.hidden);
        init::orthogonal(&mut params[self.w_ih..self.w_ih + g * ni], g, ni, 1.0, rng);
        init::orthogonal(&mut params[self.w_hh..self.w_hh + g * h], g, h, 1.0, rng);
        params[self.b_ih..self.b_ih + g].fill(T::zero());
        params[self.b_hh..self.b_hh + g].fill(T::zero());
    }

    /// `gates = b_ih + b_hh`.
    #[inline]
    fn bias_into<T: Scalar>(&self, params: &[T], gates: &mut [T]) {
        let g = 4 * self.hidden;
        let bi = &params[self.b_ih..self.b_ih + g];
        let bh = &params[self.b_hh..self.b_hh + g];
        for ((z, &a), &b) in gates.iter_mut().zip(bi).zip(bh) {
            *z = a + b;
        }
    }

    /// Applies the gate nonlinearities in place to pre-activations `[4H]`.
    #[inline]
    fn activate<T: Scalar>(&self, gates: &mut [T]) {
        let h = self.hidden;
        let (ifg, o) = gates.split_at_mut(3 * h);
        let (i_f, g) = ifg.split_at_mut(2 * h);
        sigmoid_slice(i_f);
        tanh_slice(g);
        sigmoid_slice(o);
    }

    /// One rollout step: updates `h` and `c` in place from input `x`.
    /// `gates` is caller-owned scratch of length 4H (so nothing allocates).
    pub fn step<T: Scalar>(
        &self,
        params: &[T],
        sw: &mut StepWeights<T>,
        x: &[T],
        h: &mut [T],
        c: &mut [T],
        gates: &mut [T],
    ) {
        let hs = self.hidden;
        debug_assert_eq!(x.len(), self.n_in);
        debug_assert_eq!(h.len(), hs);
        debug_assert_eq!(c.len(), hs);
        debug_assert_eq!(gates.len(), 4 * hs);
        self.pre_activations(params, sw, x, h, gates);
        self.activate(gates);
        simd::dispatch(
            #[inline(always)]
            || cell_update_inplace(hs, gates, c, h),
        );
    }

    /// Fill `sw` from `params` (see [`StepWeights`]).
    pub fn refresh_step_weights<T: Scalar>(&self, params: &[T], sw: &mut StepWeights<T>) {
        let (g, ni) = (4 * self.hidden, self.n_in);
        debug_assert_eq!(sw.wt.len(), (ni + self.hidden) * g);
        for (w, cols, row0) in [
            (self.w_ih(params), ni, 0),
            (self.w_hh(params), self.hidden, ni),
        ] {
            T::transpose_into(w, g, cols, &mut sw.wt[row0 * g..], g);
        }
        self.bias_into(params, &mut sw.bias);
        sw.fresh = true;
    }

    /// Refresh `sw` if the parameters changed since it was filled.
    pub fn ensure_step_weights<T: Scalar>(&self, params: &[T], sw: &mut StepWeights<T>) {
        if !sw.fresh {
            self.refresh_step_weights(params, sw);
        }
    }

    /// `gates = (b_ih + b_hh) + W_ih x + W_hh h` from the step copy
    /// (refreshed first if the parameters changed).
    #[inline]
    fn pre_activations<T: Scalar>(
        &self,
        params: &[T],
        sw: &mut StepWeights<T>,
        x: &[T],
        h: &[T],
        gates: &mut [T],
    ) {
        self.ensure_step_weights(params, sw);
        let split = self.n_in * 4 * self.hidden;
        let (wi, wh) = sw.wt.split_at(split);
        gates.copy_from_slice(&sw.bias);
        matvec_cols_acc(wi, x, gates);
        matvec_cols_acc(wh, h, gates);
    }

    /// Starts a cached sequence from the initial state `(h0, c0)`.
    pub fn begin<T: Scalar>(&self, ws: &mut LstmWorkspace<T>, h0: &[T], c0: &[T]) {
        let hs = self.hidden;
        debug_assert!(
            ws.hidden == hs && ws.n_in == self.n_in,
            "workspace of another cell"
        );
        ws.steps = 0;
        ws.h[..hs].copy_from_slice(h0);
        ws.c[..hs].copy_from_slice(c0);
    }

    /// Recurrent part of step `t`: expects the input projection plus biases
    /// already in `ws.gates[t]`, adds `W_hh h_t`, applies the nonlinearities
    /// and writes `h_{t+1}`, `c_{t+1}` and `tanh(c_{t+1})`.
    fn recur<T: Scalar>(&self, params: &[T], ws: &mut LstmWorkspace<T>, t: usize) {
        let hs = self.hidden;
        let g4 = 4 * hs;
        let gates = &mut ws.gates[t * g4..(t + 1) * g4];
        matvec_acc(self.w_hh(params), &ws.h[t * hs..(t + 1) * hs], gates);
        self.finish_step(ws, t);
    }

    /// Step `t` from its pre-activations in `ws.gates[t]`: nonlinearities,
    /// then `h_{t+1}`, `c_{t+1}` and `tanh(c_{t+1})`.
    fn finish_step<T: Scalar>(&self, ws: &mut LstmWorkspace<T>, t: usize) {
        let hs = self.hidden;
        let g4 = 4 * hs;
        let gates = &mut ws.gates[t * g4..(t + 1) * g4];
        self.activate(gates);
        let h_next = &mut ws.h[(t + 1) * hs..(t + 2) * hs];
        let (c_prev, c_next) = ws.c.split_at_mut((t + 1) * hs);
        let c_prev = &c_prev[t * hs..];
        let c_next = &mut c_next[..hs];
        let tc = &mut ws.tanh_c[t * hs..(t + 1) * hs];
        simd::dispatch(
            #[inline(always)]
            || cell_update(hs, gates, c_prev, c_next, tc, h_next),
        );
    }

    /// Appends one cached step with input `x` (after [`LstmCell::begin`]).
    /// Its output is `ws.h(t)` with `t` the returned step index.
    ///
    /// # Panics
    /// If the workspace is full.
    pub fn forward_step_cached<T: Scalar>(
        &self,
        params: &[T],
        sw: &mut StepWeights<T>,
        ws: &mut LstmWorkspace<T>,
        x: &[T],
    ) -> usize {
        let t = ws.steps;
        assert!(t < ws.cap, "LSTM workspace capacity {} exceeded", ws.cap);
        let (ni, hs, g4) = (self.n_in, self.hidden, 4 * self.hidden);
        debug_assert_eq!(x.len(), ni);
        ws.x[t * ni..(t + 1) * ni].copy_from_slice(x);
        let gates = &mut ws.gates[t * g4..(t + 1) * g4];
        self.pre_activations(params, sw, x, &ws.h[t * hs..(t + 1) * hs], gates);
        self.finish_step(ws, t);
        ws.steps = t + 1;
        t
    }

    /// `steps` cached steps with inputs `x [steps, in]` from the state
    /// given to [`LstmCell::begin`] (replacing any steps cached since): the
    /// same arithmetic, in the same order, as that many
    /// [`LstmCell::forward_step_cached`] calls, with every step's input
    /// projection done first (it does not depend on the recurrence).
    ///
    /// # Panics
    /// If `steps` exceeds the workspace capacity.
    pub fn forward_cached_batch<T: Scalar>(
        &self,
        params: &[T],
        sw: &mut StepWeights<T>,
        ws: &mut LstmWorkspace<T>,
        x: &[T],
        steps: usize,
    ) {
        assert!(
            steps <= ws.cap,
            "LSTM workspace capacity {} exceeded",
            ws.cap
        );
        let (ni, hs, g4) = (self.n_in, self.hidden, 4 * self.hidden);
        debug_assert_eq!(x.len(), steps * ni);
        self.ensure_step_weights(params, sw);
        ws.x[..steps * ni].copy_from_slice(x);
        let (wi, wh) = sw.wt.split_at(ni * g4);
        for t in 0..steps {
            let gates = &mut ws.gates[t * g4..(t + 1) * g4];
            gates.copy_from_slice(&sw.bias);
            matvec_cols_acc(wi, &ws.x[t * ni..(t + 1) * ni], gates);
        }
        for t in 0..steps {
            let gates = &mut ws.gates[t * g4..(t + 1) * g4];
            matvec_cols_acc(wh, &ws.h[t * hs..(t + 1) * hs], gates);
            self.finish_step(ws, t);
        }
        ws.steps = steps;
    }

    /// Sequence forward over `steps` inputs `x [steps, in]` from `(h0, c0)`,
    /// caching everything the backward pass needs in `ws`. The input
    /// projection of all steps is one gemm; the recurrence runs step by step.
    ///
    /// # Panics
    /// If `steps` exceeds the workspace capacity.
    pub fn forward_seq<T: Scalar>(
        &self,
        params: &[T],
        x: &[T],
        steps: usize,
        h0: &[T],
        c0: &[T],
        ws: &mut LstmWorkspace<T>,
    ) {
        assert!(
            steps <= ws.cap,
            "LSTM workspace capacity {} exceeded",
            ws.cap
        );
        let (ni, g4) = (self.n_in, 4 * self.hidden);
        debug_assert_eq!(x.len(), steps * ni);
        self.begin(ws, h0, c0);
        ws.x[..steps * ni].copy_from_slice(x);
        let gates = &mut ws.gates[..steps * g4];
        for row in gates.chunks_exact_mut(g4) {
            self.bias_into(params, row);
        }
        // gates += X W_ih^T (B = W_ih^T through strides).
        T::gemm(
            steps,
            ni,
            g4,
            T::one(),
            &ws.x,
            ni,
            1,
            self.w_ih(params),
            1,
            ni,
            T::one(),
            gates,
            g4,
            1,
        );
        for t in 0..steps {
            self.recur(params, ws, t);
        }
        ws.steps = steps;
    }

    /// BPTT over the cached sequence.
    ///
    /// `dh_out [B, H]` is dL/dh_t from the layers above (the heads);
    /// `dh_end`, `dc_end` optionally add gradient flowing into the final
    /// state (None = zero, the normal case). Accumulates dW_ih, dW_hh,
    /// dbias_ih, dbias_hh into `grads` and, if given, `dx [B, in] += dL/dx`.
    /// Afterwards [`LstmWorkspace::dh0`] / [`LstmWorkspace::dc0`] hold the
    /// gradient with respect to the initial state.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_seq<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        ws: &mut LstmWorkspace<T>,
        dh_out: &[T],
        dh_end: Option<&[T]>,
        dc_end: Option<&[T]>,
        dx: Option<&mut [T]>,
    ) {
        let (hs, g4, ni) = (self.hidden, 4 * self.hidden, self.n_in);
        let steps = ws.steps;
        debug_assert_eq!(dh_out.len(), steps * hs);
        match dh_end {
            Some(d) => ws.dh_run.copy_from_slice(d),
            None => ws.dh_run.fill(T::zero()),
        }
        match dc_end {
            Some(d) => ws.dc_run.copy_from_slice(d),
            None => ws.dc_run.fill(T::zero()),
        }
        let w_hh = self.w_hh(params);
        for t in (0..steps).rev() {
            // Total dL/dh_{t+1} = from the heads + through the recurrence.
            ws.dh_tmp.copy_from_slice(&dh_out[t * hs..(t + 1) * hs]);
            add_assign(&mut ws.dh_tmp, &ws.dh_run);
            ws.dc_tmp.fill(T::zero());
            gate_backward(
                hs,
                &ws.gates[t * g4..(t + 1) * g4],
                &ws.c[t * hs..(t + 1) * hs],
                &ws.tanh_c[t * hs..(t + 1) * hs],
                &ws.dh_tmp,
                &ws.dc_run,
                &mut ws.dgates[t * g4..(t + 1) * g4],
                &mut ws.dc_tmp,
            );
            std::mem::swap(&mut ws.dc_run, &mut ws.dc_tmp);
            ws.dh_run.fill(T::zero());
            matvec_t_acc(w_hh, &ws.dgates[t * g4..(t + 1) * g4], &mut ws.dh_run);
        }
        self.backward_finish(grads, ws);
        if let Some(dx) = dx {
            debug_assert_eq!(dx.len(), steps * ni);
            // dX += dG W_ih.
            T::gemm(
                steps,
                g4,
                ni,
                T::one(),
                &ws.dgates,
                g4,
                1,
                self.w_ih(params),
                ni,
                1,
                T::one(),
                dx,
                ni,
                1,
            );
        }
    }

    /// One step of BPTT at step `t` (call for `t = B-1` down to 0, then
    /// [`LstmCell::backward_finish`] once).
    ///
    /// `dh` is the *total* dL/dh_{t+1} (the output of step t): from the layers
    /// above, from this cell's step t+1 (the `dh_prev` it returned) and from
    /// anything else that read it (other agents' messages). `dc` is dL/dc_{t+1}
    /// from step t+1 (`dc_prev` it returned; zero at the last step).
    /// Accumulates `dh_prev += dL/dh_t` through `W_hh`, `dc_prev += dL/dc_t`
    /// and, if given, `dx += dL/dx_t`; stores the gate gradient of step t in
    /// the workspace for `backward_finish`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_step<T: Scalar>(
        &self,
        params: &[T],
        ws: &mut LstmWorkspace<T>,
        t: usize,
        dh: &[T],
        dc: &[T],
        dh_prev: &mut [T],
        dc_prev: &mut [T],
        dx: Option<&mut [T]>,
    ) {
        let (hs, g4) = (self.hidden, 4 * self.hidden);
        assert!(t < ws.steps, "backward_step: step {t} not cached");
        gate_backward(
            hs,
            &ws.gates[t * g4..(t + 1) * g4],
            &ws.c[t * hs..(t + 1) * hs],
            &ws.tanh_c[t * hs..(t + 1) * hs],
            dh,
            dc,
            &mut ws.dgates[t * g4..(t + 1) * g4],
            dc_prev,
        );
        let dg = &ws.dgates[t * g4..(t + 1) * g4];
        matvec_t_acc(self.w_hh(params), dg, dh_prev);
        if let Some(dx) = dx {
            matvec_t_acc(self.w_ih(params), dg, dx);
        }
    }

    /// Accumulates the parameter gradients of the whole cached sequence from
    /// the stored gate gradients: `dW_ih += dG^T X`, `dW_hh += dG^T H_prev`
    /// (two gemms) and both biases `+= sum_t dG_t`.
    pub fn backward_finish<T: Scalar>(&self, grads: &mut [T], ws: &LstmWorkspace<T>) {
        let (hs, g4, ni) = (self.hidden, 4 * self.hidden, self.n_in);
        let steps = ws.steps;
        let dg = &ws.dgates[..steps * g4];
        T::gemm(
            g4,
            steps,
            ni,
            T::one(),
            dg,
            1,
            g4,
            &ws.x,
            ni,
            1,
            T::one(),
            &mut grads[self.w_ih..self.w_ih + g4 * ni],
            ni,
            1,
        );
        T::gemm(
            g4,
            steps,
            hs,
            T::one(),
            dg,
            1,
            g4,
            &ws.h,
            hs,
            1,
            T::one(),
            &mut grads[self.w_hh..self.w_hh + g4 * hs],
            hs,
            1,
        );
        for b in [self.b_ih, self.b_hh] {
            let db = &mut grads[b..b + g4];
            for row in dg.chunks_exact(g4) {
                add_assign(db, row);
            }
        }
    }
}

/// `c' = f*c + i*g`, `tanh(c')`, `h' = o*tanh(c')` from activated gates.
#[inline(always)]
fn cell_update<T: Scalar>(
    hs: usize,
    gates: &[T],
    c_prev: &[T],
    c_next: &mut [T],
    tc: &mut [T],
    h_next: &mut [T],
) {
    let (gi, rest) = gates.split_at(hs);
    let (gf, rest) = rest.split_at(hs);
    let (gg, go) = rest.split_at(hs);
    let (c_prev, c_next, tc, h_next) = (
        &c_prev[..hs],
        &mut c_next[..hs],
        &mut tc[..hs],
        &mut h_next[..hs],
    );
    for j in 0..hs {
        let cn = gf[j] * c_prev[j] + gi[j] * gg[j];
        c_next[j] = cn;
        let t = cn.tanh_act();
        tc[j] = t;
        h_next[j] = go[j] * t;
    }
}

/// [`cell_update`] updating `(h, c)` in place (rollout).
#[inline(always)]
fn cell_update_inplace<T: Scalar>(hs: usize, gates: &[T], c: &mut [T], h: &mut [T]) {
    let (gi, rest) = gates.split_at(hs);
    let (gf, rest) = rest.split_at(hs);
    let (gg, go) = rest.split_at(hs);
    let (c, h) = (&mut c[..hs], &mut h[..hs]);
    for j in 0..hs {
        let cn = gf[j] * c[j] + gi[j] * gg[j];
        c[j] = cn;
        h[j] = go[j] * cn.tanh_act();
    }
}

/// Gate backward of one step: from dL/dh' (`dh`) and dL/dc' from the future
/// (`dc`), writes the pre-activation gate gradients `dg [4H]` and adds
/// dL/dc (previous cell state) into `dc_prev`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gate_backward<T: Scalar>(
    hs: usize,
    gates: &[T],
    c_prev: &[T],
    tc: &[T],
    dh: &[T],
    dc: &[T],
    dg: &mut [T],
    dc_prev: &mut [T],
) {
    simd::dispatch(
        #[inline(always)]
        || gate_backward_body(hs, gates, c_prev, tc, dh, dc, dg, dc_prev),
    );
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gate_backward_body<T: Scalar>(
    hs: usize,
    gates: &[T],
    c_prev: &[T],
    tc: &[T],
    dh: &[T],
    dc: &[T],
    dg: &mut [T],
    dc_prev: &mut [T],
) {
    let one = T::one();
    let (gi, rest) = gates.split_at(hs);
    let (gf, rest) = rest.split_at(hs);
    let (gg, go) = rest.split_at(hs);
    let (dgi, rest) = dg.split_at_mut(hs);
    let (dgf, rest) = rest.split_at_mut(hs);
    let (dgg, dgo) = rest.split_at_mut(hs);
    let (c_prev, tc, dh, dc, dc_prev) = (
        &c_prev[..hs],
        &tc[..hs],
        &dh[..hs],
        &dc[..hs],
        &mut dc_prev[..hs],
    );
    for j in 0..hs {
        let (i, f, g, o) = (gi[j], gf[j], gg[j], go[j]);
        let t = tc[j];
        let d_h = dh[j];
        let d_c = dc[j] + d_h * o * (one - t * t);
        dgi[j] = d_c * g * i * (one - i);
        dgf[j] = d_c * c_prev[j] * f * (one - f);
        dgg[j] = d_c * i * (one - g * g);
        dgo[j] = d_h * t * o * (one - o);
        dc_prev[j] = dc_prev[j] + d_c * f;
    }
}
