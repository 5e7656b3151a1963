//! CommNet (SPEC section 4): the message is the *mean* of the neighbours'
//! hidden states of t-1, added (through `fc_m`, without a ReLU) to the state
//! encoding: `s_i = relu(fc_x([x_i, x_nbrs])) + fc_m(mean(h_nbrs))`, 64 ->
//! LSTMCell(64 -> 64). No fingerprints. The rest is the A2C core trained
//! through the messages ([`super::msgnet`]).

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
        fc_m.forward_row(params, inp.m, em);
        for (v, &e) in s.iter_mut().zip(em.iter()) {
            *v = *v + e;
        }
    }
}
