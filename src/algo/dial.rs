//! DIAL (docs/model.md section 4): each step agent i sends its neighbours its state
//! and its hidden state of t-1. The neighbours' hidden states,
//! concatenated, enter through `relu(fc_m(.))`, added to the state encoding
//! together with the agent's own previous greedy action as a one-hot in
//! the 64-vector: `s_i = relu(fc_x([x_i, x_nbrs])) + relu(fc_m(h_nbrs)) +
//! onehot_64(argmax p_i)` -> LSTMCell(64 -> 64). Without neighbours the
//! reference uses the state encoding alone. In the update neighbour k gets
//! its own `n_h` slice of the gradient. The rest is the A2C core trained
//! through the messages ([`super::msgnet`], [`super::msgteam`]).

use std::ops::Range;

use super::msgnet::{MessageAlgo, MsgNet, StepInput, concat_hidden, relu_block_backward};
use super::{Describe, RewardFamily};
use crate::nn::Scalar;

/// DIAL.
#[derive(Debug, Clone, Copy)]
pub struct Dial;

impl Describe for Dial {
    const NAME: &'static str = "dial";
    const PAPER_NAME: &'static str = "DIAL";
    const REWARD: RewardFamily = RewardFamily::Communicating;
}

impl MessageAlgo for Dial {
    const SENDS_FINGERPRINT: bool = false;
    const READS_PREVIOUS_ACTION: bool = true;

    fn message_inputs(n_h: usize, n_nbr: usize) -> usize {
        n_h * n_nbr
    }

    fn lstm_inputs(n_fc: usize, _has_nbrs: bool) -> usize {
        n_fc
    }

    /// The neighbours' hidden states concatenated in neighbour order.
    fn gather_hidden<'a>(m: &mut [f32], hidden: impl Iterator<Item = &'a [f32]>) {
        concat_hidden(m, hidden)
    }

    /// `em` unused without neighbours.
    fn encode<T: Scalar>(
        net: &MsgNet<Self>,
        params: &[T],
        inp: &StepInput<'_, T>,
        ex: &mut [T],
        _ep: &mut [T],
        em: &mut [T],
        s: &mut [T],
    ) {
        net.fc_x.forward_row_relu(params, inp.x, ex);
        s.copy_from_slice(ex);
        if let Some(fc_m) = &net.fc_m {
            fc_m.forward_row_relu(params, inp.m, em);
            for (v, &e) in s.iter_mut().zip(em.iter()) {
                *v = *v + e;
            }
            // `check` rejects n_fc < n_actions; this only keeps a
            // programming error from panicking.
            if let Some(v) = inp.a_prev.and_then(|a| s.get_mut(a)) {
                *v = *v + T::one();
            }
        }
    }

    /// Added to the whole state encoding.
    fn message_cols(n_fc: usize) -> Range<usize> {
        0..n_fc
    }

    /// `s += relu(fc_m(m))` (the one-hot is a constant).
    fn encode_backward<T: Scalar>(ds: &[T], em: &[T], dem: &mut [T]) {
        relu_block_backward(ds, 0, em, dem);
    }

    fn grad_for<T>(dm: &[T], k: usize, n_h: usize) -> &[T] {
        &dm[k * n_h..(k + 1) * n_h]
    }

    /// The previous action's one-hot must fit in the encoding.
    fn check(n_fc: usize, n_actions: usize) -> Result<(), String> {
        if n_fc < n_actions {
            return Err(format!(
                "DIAL adds the previous action as a one-hot to the {n_fc}-wide encoding: n_fc must be at least the {n_actions} actions"
            ));
        }
        Ok(())
    }
}
