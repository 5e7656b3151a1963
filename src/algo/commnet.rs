//! CommNet (docs/model.md section 4): each step agent i sends its neighbours its
//! state and its hidden state of t-1. The message input is the *mean* of
//! the neighbours' hidden states, added (through `fc_m`, without a ReLU)
//! to the state encoding: `s_i = relu(fc_x([x_i, x_nbrs])) +
//! fc_m(mean(h_nbrs))`, 64 -> LSTMCell(64 -> 64). No fingerprints. In the
//! update every neighbour gets the same gradient message, `dL/dmean / k`
//! for k neighbours. The rest is the A2C core trained through the messages
//! ([`super::msgnet`], [`super::msgteam`]).

use std::ops::Range;

use super::msgnet::{MessageAlgo, MsgNet, StepInput};
use super::{Describe, RewardFamily};
use crate::nn::Scalar;

/// CommNet.
#[derive(Debug, Clone, Copy)]
pub struct CommNet;

impl Describe for CommNet {
    const NAME: &'static str = "commnet";
    const PAPER_NAME: &'static str = "CommNet";
    const REWARD: RewardFamily = RewardFamily::Communicating;
}

impl MessageAlgo for CommNet {
    const SENDS_FINGERPRINT: bool = false;

    fn message_inputs(n_h: usize, _n_nbr: usize) -> usize {
        n_h
    }

    fn lstm_inputs(n_fc: usize, _has_nbrs: bool) -> usize {
        n_fc
    }

    /// The mean of the neighbours' hidden states.
    fn gather_hidden<'a>(m: &mut [f32], hidden: impl Iterator<Item = &'a [f32]>) {
        m.fill(0.0);
        let mut k = 0usize;
        for h in hidden {
            m.iter_mut().zip(h).for_each(|(a, &v)| *a += v);
            k += 1;
        }
        if k > 0 {
            let inv = 1.0 / k as f32;
            m.iter_mut().for_each(|v| *v *= inv);
        }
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
            fc_m.forward_row(params, inp.m, em);
            for (v, &e) in s.iter_mut().zip(em.iter()) {
                *v = *v + e;
            }
        }
    }

    /// Added to the whole state encoding.
    fn message_cols(n_fc: usize) -> Range<usize> {
        0..n_fc
    }

    /// `s += fc_m(m)`, no activation: the gradient passes unchanged.
    fn encode_backward<T: Scalar>(ds: &[T], em: &[T], dem: &mut [T]) {
        dem.copy_from_slice(&ds[..em.len()]);
    }

    /// `m` is the mean of the neighbours' states.
    fn message_grad<T: Scalar>(dm: &mut [T], n_nbr: usize) {
        let inv = T::one() / T::from_f64(n_nbr as f64);
        dm.iter_mut().for_each(|g| *g = *g * inv);
    }

    /// Every neighbour's hidden state entered the mean alike.
    fn grad_for<T>(dm: &[T], _k: usize, _n_h: usize) -> &[T] {
        dm
    }
}
