//! The A2C core every algorithm is built on (docs/model.md section 5): the loss and
//! its gradients, the two heads with the critic's input, one agent's
//! rollout buffer with its returns, the update settings, and what a
//! checkpoint keeps of an agent.

use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use super::returns::discounted_returns;
use crate::nn::Scalar;
use crate::nn::categorical::pg_entropy_grad;
use crate::nn::linear::Linear;
use crate::nn::params::ParamLayout;

/// Loss coefficients of docs/model.md section 5.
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

/// Hyperparameters of one agent's update.
#[derive(Debug, Clone, Copy)]
pub struct UpdateConfig {
    pub gamma: f32,
    pub coefs: A2cCoefs,
    pub max_grad_norm: f32,
}

/// What a checkpoint keeps of an agent besides its parameters and moments.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentCheckpoint {
    pub rng: Xoshiro256PlusPlus,
    pub optimizer_steps: u64,
}

/// The A2C loss of docs/model.md section 5 over a batch of B steps,
/// `-mean(log pi(a) A) - c_e mean(H(pi)) + c_v mean((R - V)^2)`, from the
/// logits `[B, n_a]` and values `[B]`; writes its gradients wrt them into
/// `dlogits` and `dvalues`. Shared by every network of the project.
#[allow(clippy::too_many_arguments)]
pub fn a2c_loss<T: Scalar>(
    logits: &[T],
    values: &[T],
    actions: &[usize],
    advantages: &[T],
    returns: &[T],
    coefs: A2cCoefs,
    dlogits: &mut [T],
    dvalues: &mut [T],
) -> LossStats<T> {
    let b = actions.len();
    let na = logits.len() / b.max(1);
    let inv_b = T::one() / T::from_f64(b as f64);
    let coef_ent = T::from_f64(coefs.entropy) * inv_b;
    let two_vc = T::from_f64(2.0 * coefs.value) * inv_b;
    let mut out = LossStats::<T>::default();
    for t in 0..b {
        let (lp, h) = pg_entropy_grad(
            &logits[t * na..(t + 1) * na],
            actions[t],
            advantages[t],
            inv_b,
            coef_ent,
            &mut dlogits[t * na..(t + 1) * na],
        );
        out.policy_loss = out.policy_loss - lp * advantages[t];
        out.entropy = out.entropy + h;
        let err = values[t] - returns[t];
        out.value_loss = out.value_loss + err * err;
        dvalues[t] = two_vc * err;
    }
    out.policy_loss = out.policy_loss * inv_b;
    out.entropy = out.entropy * inv_b;
    out.value_loss = out.value_loss * inv_b;
    out.loss = out.policy_loss - T::from_f64(coefs.entropy) * out.entropy
        + T::from_f64(coefs.value) * out.value_loss;
    out
}

/// The two heads of docs/model.md section 4 on a trunk of `n_h` units: the actor
/// (`n_h -> n_a` logits) and the critic, which reads the trunk output
/// concatenated with a one-hot of each neighbour's current action.
#[derive(Debug, Clone)]
pub struct Heads {
    pub actor: Linear,
    pub critic: Linear,
    n_h: usize,
    /// Where neighbour k's one-hot starts in the critic input, after `h`.
    nbr_offsets: Vec<usize>,
}

impl Heads {
    /// Register the actor head `{name}.weight/bias` (`n_h -> n_a`).
    pub fn actor_head(layout: &mut ParamLayout, name: &str, n_h: usize, n_a: usize) -> Linear {
        Linear::new(layout, name, n_h, n_a)
    }

    /// Register the critic head for neighbours with `nbr_actions` actions
    /// each (`n_h + sum(nbr_actions) -> 1`).
    pub fn critic_head(
        layout: &mut ParamLayout,
        name: &str,
        n_h: usize,
        nbr_actions: &[usize],
    ) -> Linear {
        Linear::new(layout, name, n_h + nbr_actions.iter().sum::<usize>(), 1)
    }

    /// The heads from their registered layers.
    pub fn new(actor: Linear, critic: Linear, nbr_actions: &[usize]) -> Self {
        let n_h = actor.n_in;
        let nbr_offsets = nbr_actions
            .iter()
            .scan(0, |at, &n| {
                let o = *at;
                *at += n;
                Some(o)
            })
            .collect();
        Heads {
            actor,
            critic,
            n_h,
            nbr_offsets,
        }
    }

    /// Number of neighbours whose actions the critic reads.
    pub fn n_nbr(&self) -> usize {
        self.nbr_offsets.len()
    }

    /// `[h, one-hot(a_0), ..., one-hot(a_{n_nbr-1})]` into `out`.
    pub fn critic_input<T: Scalar>(&self, h: &[T], nbr_actions: &[usize], out: &mut [T]) {
        let hs = self.n_h;
        debug_assert_eq!(nbr_actions.len(), self.nbr_offsets.len());
        out[..hs].copy_from_slice(h);
        let oh = &mut out[hs..];
        oh.fill(T::zero());
        for (&o, &a) in self.nbr_offsets.iter().zip(nbr_actions) {
            oh[o + a] = T::one();
        }
    }

    /// The critic's value of trunk output `h` given the neighbours'
    /// actions (`scratch`: the critic input row).
    pub fn value_row<T: Scalar>(
        &self,
        params: &[T],
        h: &[T],
        nbr_actions: &[usize],
        scratch: &mut [T],
    ) -> T {
        self.critic_input(h, nbr_actions, scratch);
        let mut v = [T::zero()];
        self.critic.forward_row(params, scratch, &mut v);
        v[0]
    }

    /// Backward of both heads over a batch of `b` rows: parameter
    /// gradients, and dL/dh into `dh_actor` (zeroed by the caller) from the
    /// actor and into `dh_critic` from the critic (the same buffer when the
    /// trunk is shared: pass `None`).
    #[allow(clippy::too_many_arguments)]
    pub fn backward<T: Scalar>(
        &self,
        params: &[T],
        grads: &mut [T],
        h_actor: &[T],
        critic_x: &[T],
        dlogits: &[T],
        dvalues: &[T],
        b: usize,
        dh_actor: &mut [T],
        dh_critic: Option<&mut [T]>,
    ) {
        let hs = self.n_h;
        self.actor.backward_params(grads, h_actor, dlogits, b);
        self.actor.backward_input(params, dlogits, b, hs, dh_actor);
        self.critic.backward_params(grads, critic_x, dvalues, b);
        let dh = match dh_critic {
            Some(d) => d,
            None => dh_actor,
        };
        self.critic.backward_input(params, dvalues, b, hs, dh);
    }
}

/// One agent's rollout buffer for batches of up to `cap` steps: its
/// actions, its neighbours' actions, its training rewards, the rollout
/// values, the episode-end flags, and the returns and advantages of
/// docs/model.md section 5.
#[derive(Debug, Clone)]
pub struct Rollout {
    n_nbr: usize,
    pub actions: Vec<usize>,
    pub nbr_actions: Vec<usize>,
    pub rewards: Vec<f32>,
    pub values: Vec<f32>,
    pub dones: Vec<bool>,
    pub returns: Vec<f32>,
    pub advantages: Vec<f32>,
    len: usize,
}

impl Rollout {
    /// An empty buffer.
    pub fn new(cap: usize, n_nbr: usize) -> Self {
        Rollout {
            n_nbr,
            actions: vec![0; cap],
            nbr_actions: vec![0; cap * n_nbr],
            rewards: vec![0.0; cap],
            values: vec![0.0; cap],
            dones: vec![false; cap],
            returns: vec![0.0; cap],
            advantages: vec![0.0; cap],
            len: 0,
        }
    }

    /// Steps recorded in this batch.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is recorded.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Start a new batch.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Store one step (the value is set separately, when it is known).
    pub fn push(&mut self, action: usize, nbr_actions: &[usize], reward: f32, done: bool) {
        let (t, nn) = (self.len, self.n_nbr);
        self.actions[t] = action;
        self.nbr_actions[t * nn..(t + 1) * nn].copy_from_slice(nbr_actions);
        self.rewards[t] = reward;
        self.dones[t] = done;
        self.len += 1;
    }

    /// The recorded neighbours' actions `[len, n_nbr]`.
    pub fn nbr_actions(&self) -> &[usize] {
        &self.nbr_actions[..self.len * self.n_nbr]
    }

    /// Returns and advantages of the batch from the values and the
    /// bootstrap value of the next observation (0 when the episode ended).
    pub fn compute_returns(&mut self, bootstrap: f32, gamma: f32) {
        let b = self.len;
        discounted_returns(
            &self.rewards[..b],
            &self.values[..b],
            &self.dones[..b],
            bootstrap,
            gamma,
            &mut self.returns[..b],
            &mut self.advantages[..b],
        );
    }
}
