//! DIAL (SPEC section 4): the neighbours' hidden states of t-1, concatenated,
//! enter through `relu(fc_m(.))`, added to the state encoding together with
//! the agent's own previous greedy action as a one-hot in the 64-vector:
//! `s_i = relu(fc_x([x_i, x_nbrs])) + relu(fc_m(h_nbrs)) + onehot_64(argmax
//! p_i)` -> LSTMCell(64 -> 64). Without neighbours the reference uses the
//! state encoding alone. The rest is the A2C core trained through the
//! messages ([`super::msgnet`]).

use super::msgnet::{MsgNet, StepInput};
use crate::nn::Scalar;

/// The LSTM input of one step (`em` unused without neighbours).
pub(super) fn encode<T: Scalar>(
    net: &MsgNet,
    params: &[T],
    inp: &StepInput<'_, T>,
    ex: &mut [T],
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
        // Training and loading reject n_fc < n_actions; this only keeps a
        // programming error from panicking.
        if let Some(v) = s.get_mut(inp.a_prev) {
            *v = *v + T::one();
        }
    }
}
