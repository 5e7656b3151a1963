//! NeurComm (docs/model.md section 4): each step agent i sends its neighbours its
//! state, its fingerprint (its policy at t-1) and its hidden state of t-1.
//! The LSTM input concatenates three encodings,
//! `s_i = [relu(fc_x([x_i, x_nbrs])), relu(fc_p(p_nbrs)), relu(fc_m(h_nbrs))]`
//! (3 * 64 = 192), the neighbours' fingerprints and hidden states
//! concatenated in neighbour order. In the update the gradient of `h_nbrs`
//! (through `fc_m`'s ReLU) goes back along each link: neighbour k gets its
//! own `n_h` slice. The rest is the A2C core trained through the messages
//! ([`super::msgnet`], [`super::msgteam`]).

use std::ops::Range;

use super::msgnet::{MessageAlgo, MsgNet, StepInput, concat_hidden, relu_block_backward};
use super::{Describe, RewardFamily};
use crate::nn::Scalar;

/// NeurComm.
#[derive(Debug, Clone, Copy)]
pub struct NeurComm;

impl Describe for NeurComm {
    const NAME: &'static str = "neurcomm";
    const PAPER_NAME: &'static str = "NeurComm";
    const REWARD: RewardFamily = RewardFamily::Communicating;
}

impl MessageAlgo for NeurComm {
    const SENDS_FINGERPRINT: bool = true;

    fn message_inputs(n_h: usize, n_nbr: usize) -> usize {
        n_h * n_nbr
    }

    fn lstm_inputs(n_fc: usize, has_nbrs: bool) -> usize {
        if has_nbrs { 3 * n_fc } else { n_fc }
    }

    /// The neighbours' hidden states concatenated in neighbour order.
    fn gather_hidden<'a>(m: &mut [f32], hidden: impl Iterator<Item = &'a [f32]>) {
        concat_hidden(m, hidden)
    }

    /// `ep`, `em` unused without neighbours.
    fn encode<T: Scalar>(
        net: &MsgNet<Self>,
        params: &[T],
        inp: &StepInput<'_, T>,
        ex: &mut [T],
        ep: &mut [T],
        em: &mut [T],
        s: &mut [T],
    ) {
        let nf = net.shape.n_fc;
        net.fc_x.forward_row_relu(params, inp.x, ex);
        s[..nf].copy_from_slice(ex);
        if let (Some(fc_p), Some(fc_m)) = (&net.fc_p, &net.fc_m) {
            fc_p.forward_row_relu(params, inp.p, ep);
            fc_m.forward_row_relu(params, inp.m, em);
            s[nf..2 * nf].copy_from_slice(ep);
            s[2 * nf..].copy_from_slice(em);
        }
    }

    /// The message encoding is the third block of `s`.
    fn message_cols(n_fc: usize) -> Range<usize> {
        2 * n_fc..3 * n_fc
    }

    /// `s[2 n_fc..] = relu(fc_m(m))`.
    fn encode_backward<T: Scalar>(ds: &[T], em: &[T], dem: &mut [T]) {
        relu_block_backward(ds, 2 * em.len(), em, dem);
    }

    /// `s[..n_fc] = relu(fc_x(x))`, `s[n_fc..2 n_fc] = relu(fc_p(p))`.
    fn encode_backward_inputs<T: Scalar>(
        ds: &[T],
        ex: &[T],
        ep: &[T],
        dex: &mut [T],
        dep: &mut [T],
    ) {
        relu_block_backward(ds, 0, ex, dex);
        if !ep.is_empty() {
            relu_block_backward(ds, ex.len(), ep, dep);
        }
    }

    fn grad_for<T>(dm: &[T], k: usize, n_h: usize) -> &[T] {
        &dm[k * n_h..(k + 1) * n_h]
    }
}
