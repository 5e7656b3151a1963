//! NeurComm (SPEC section 4): the LSTM input concatenates three encodings,
//! `s_i = [relu(fc_x([x_i, x_nbrs])), relu(fc_p(p_nbrs)), relu(fc_m(h_nbrs)))]`
//! (3 * 64 = 192), where `p_nbrs` are the neighbours' fingerprints (their
//! policies at t-1) and `h_nbrs` their hidden states of t-1, concatenated
//! in neighbour order. The rest is the A2C core trained through the
//! messages ([`super::msgnet`]).

use super::msgnet::{MsgNet, StepInput};
use crate::nn::Scalar;

/// The LSTM input of one step (`ep`, `em` unused without neighbours).
pub(super) fn encode<T: Scalar>(
    net: &MsgNet,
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
