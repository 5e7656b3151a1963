//! One decentralised A2C agent (SPEC section 5): it owns its network
//! parameters, optimizer state, random number generator, recurrent state and
//! rollout buffer. Nothing here reads another agent's parameters; what it
//! learns from its neighbours arrives as observations, actions and (for the
//! consensus methods) messages.

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::a2c::{AgentCheckpoint, LossStats, Rollout, UpdateConfig};
use super::consensus::{ConsensusError, Port, Rule, Settings};
use super::net::{AgentNet, Batch, RecState, Workspace};
use super::team::TeamError;
use crate::comm::Delivery;
use crate::nn::categorical::{argmax, sample};
use crate::nn::{AlignedParams, RmsProp, RmsPropConfig, clip_grad_norm};

/// One learning agent.
#[derive(Debug, Clone)]
pub struct Agent {
    id: usize,
    net: AgentNet,
    /// Cache-line aligned (see [`AlignedParams`]).
    params: AlignedParams,
    grads: Vec<f32>,
    opt: RmsProp<f32>,
    rng: Xoshiro256PlusPlus,
    state: RecState<f32>,
    start: RecState<f32>,
    peek: RecState<f32>,
    ws: Workspace<f32>,
    /// Current input (f32) and action probabilities.
    x: Vec<f32>,
    probs: Vec<f32>,
    // Rollout buffer of the current batch: the inputs, and the A2C core's.
    obs: Vec<f32>,
    rollout: Rollout,
    /// Message buffers of the critic consensus (MACACC, ConseNet), made on
    /// the first round: the other algorithms never need their ~1 MB.
    port: Option<Port>,
}

impl Agent {
    /// A freshly initialised agent (orthogonal weights from its own RNG,
    /// seeded with `seed`), for batches of up to `n_step` steps.
    pub fn new(id: usize, net: AgentNet, seed: u64, n_step: usize, opt: RmsPropConfig) -> Self {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut params = net.layout().zeros::<f32>();
        net.init(&mut params, &mut rng);
        let s = *net.shape();
        let n = params.len();
        Agent {
            id,
            grads: vec![0.0; n],
            opt: RmsProp::new(n, opt),
            rng,
            state: net.new_state(),
            start: net.new_state(),
            peek: net.new_state(),
            ws: net.workspace(n_step),
            x: vec![0.0; s.n_in],
            probs: vec![0.0; s.n_a],
            obs: vec![0.0; n_step * s.n_in],
            rollout: Rollout::new(n_step, s.n_nbr),
            port: None,
            params: AlignedParams::from_slice(&params),
            net,
        }
    }

    /// This round's consensus message: the agent's critic recurrent layer,
    /// quantized with its own RNG if the settings say so, encoded as bytes.
    pub fn consensus_message<R: Rule>(
        &mut self,
        round: u64,
        s: &Settings<R>,
    ) -> Result<&[u8], ConsensusError> {
        let (id, net) = (self.id, &self.net);
        let port = self
            .port
            .get_or_insert_with(|| Port::new(id, net.layout(), net.critic_lstm_range()));
        let block = port.block();
        port.encode(&self.params[block], round, s, &mut self.rng)
    }

    /// The buffer holding the last [`Agent::consensus_message`] (`None`
    /// before the first), for the network to take.
    pub fn outbox(&mut self) -> Option<&mut Vec<u8>> {
        self.port.as_mut().map(Port::outbox)
    }

    /// Move the agent's critic recurrent layer by the messages that arrived
    /// (after its local update; it has sent its own message this round).
    pub fn absorb_consensus<'a, R: Rule>(
        &mut self,
        rule: R,
        inbox: impl Iterator<Item = Delivery<'a>>,
    ) -> Result<(), ConsensusError> {
        let (id, net) = (self.id, &self.net);
        let port = self
            .port
            .get_or_insert_with(|| Port::new(id, net.layout(), net.critic_lstm_range()));
        let block = port.block();
        self.net.params_changed(&mut self.ws);
        port.absorb(&mut self.params[block], rule, inbox)
    }

    /// After the batch's parameter changes (update, consensus): refresh
    /// the step copies while the parameters are in cache.
    pub fn prepare_steps(&mut self) {
        self.net.prepare_steps(&self.params[..], &mut self.ws);
    }

    /// The agent's index.
    pub fn id(&self) -> usize {
        self.id
    }
    /// Its network.
    pub fn net(&self) -> &AgentNet {
        &self.net
    }
    /// Its parameters (flat, in the network's layout).
    pub fn params(&self) -> &[f32] {
        &self.params
    }
    /// Mutable parameters (loading a model, consensus).
    pub fn params_mut(&mut self) -> &mut [f32] {
        self.net.params_changed(&mut self.ws);
        &mut self.params
    }
    /// RMSprop state.
    pub fn optimizer(&self) -> &RmsProp<f32> {
        &self.opt
    }
    /// Mutable RMSprop state (restoring a checkpoint).
    pub fn optimizer_mut(&mut self) -> &mut RmsProp<f32> {
        &mut self.opt
    }
    /// The action probabilities of the last [`Agent::act`].
    pub fn probs(&self) -> &[f32] {
        &self.probs
    }

    /// What a checkpoint needs besides parameters and optimizer moments.
    pub fn checkpoint(&self) -> AgentCheckpoint {
        AgentCheckpoint {
            rng: self.rng.clone(),
            optimizer_steps: self.opt.steps(),
        }
    }

    /// Restore [`Agent::checkpoint`] (parameters and moments separately).
    pub fn restore(&mut self, c: AgentCheckpoint, square_avg: &[f32]) {
        self.rng = c.rng;
        self.opt = RmsProp::from_state(*self.opt.config(), square_avg.to_vec(), c.optimizer_steps);
    }

    /// Episode start: zero recurrent state (SPEC section 5).
    pub fn begin_episode(&mut self) {
        self.state.zero();
        self.rollout.clear();
    }

    /// Batch start: the rollout records its forward pass from the current
    /// recurrent state, and the update back-propagates through that record
    /// (the weights do not change within a batch, so this is the re-run of
    /// SPEC section 5 without computing it twice).
    pub fn begin_batch(&mut self) {
        self.start.copy_from(&self.state);
        self.net.begin_batch(&self.start, &mut self.ws);
        self.rollout.clear();
    }

    fn load_input(&mut self, input: &[f64]) {
        for (x, &v) in self.x.iter_mut().zip(input) {
            *x = v as f32;
        }
    }

    /// Rollout actor step on `input` (recorded for the update): samples an
    /// action from the categorical with the agent's own RNG.
    pub fn act(&mut self, input: &[f64]) -> usize {
        self.load_input(input);
        self.net
            .act_recorded(&self.params[..], &self.x, &mut self.ws, &mut self.probs);
        self.sample()
    }

    fn sample(&mut self) -> usize {
        let u: f64 = self.rng.random();
        sample(&self.probs, u)
    }

    /// Store one transition of the current batch.
    pub fn record(&mut self, action: usize, nbr_actions: &[usize], reward: f32, done: bool) {
        let (t, n_in) = (self.rollout.len(), self.net.shape().n_in);
        self.obs[t * n_in..(t + 1) * n_in].copy_from_slice(&self.x);
        self.rollout.push(action, nbr_actions, reward, done);
    }

    /// Bootstrap, first half: sample an action for the observation after the
    /// batch without advancing the recurrent state (each state steps once
    /// per observation: SPEC section 10, item 2).
    pub fn peek_act(&mut self, input: &[f64]) -> usize {
        self.load_input(input);
        self.net.recorded_state(&self.ws, &mut self.peek);
        self.net.act(
            &self.params[..],
            &self.x,
            &mut self.peek,
            &mut self.ws,
            &mut self.probs,
        );
        self.sample()
    }

    /// Bootstrap, second half (after the batch's critic pass): the critic
    /// value of that observation with the neighbours' freshly sampled
    /// actions.
    fn peek_value(&mut self, nbr_actions: &[usize]) -> f32 {
        self.net.recorded_critic_state(&self.ws, &mut self.peek);
        self.net.value(
            &self.params[..],
            &self.x,
            nbr_actions,
            &mut self.peek,
            &mut self.ws,
        )
    }

    /// The A2C update of the recorded batch (SPEC section 5): the critic's
    /// values over the batch, the bootstrap value (of the observation
    /// [`Agent::peek_act`] saw, given the neighbours' actions sampled for it
    /// in `next`; zero when the episode ended, `next = None`), returns and
    /// advantages, loss backward from the batch-start state,
    /// this agent's own gradient-norm clip, one RMSprop step.
    pub fn update(
        &mut self,
        next: Option<&[usize]>,
        cfg: &UpdateConfig,
    ) -> Result<LossStats<f32>, TeamError> {
        let b = self.rollout.len();
        let n_in = self.net.shape().n_in;
        self.net.critic_pass_recorded(
            &self.params[..],
            &self.obs[..b * n_in],
            self.rollout.nbr_actions(),
            &mut self.ws,
        );
        self.rollout.values[..b].copy_from_slice(self.net.recorded_values(&self.ws));
        let bootstrap = next.map_or(0.0, |nb| self.peek_value(nb));
        self.rollout.compute_returns(bootstrap, cfg.gamma);
        // The state the next batch starts from.
        self.net.recorded_state(&self.ws, &mut self.state);
        self.grads.fill(0.0);
        let r = &self.rollout;
        let batch = Batch {
            obs: &self.obs[..b * n_in],
            actions: &r.actions[..b],
            nbr_actions: r.nbr_actions(),
            returns: &r.returns[..b],
            advantages: &r.advantages[..b],
            start: &self.start,
        };
        let stats = self.net.backward_recorded(
            &self.params[..],
            &mut self.grads,
            &batch,
            cfg.coefs,
            &mut self.ws,
        );
        if !stats.loss.is_finite() {
            return Err(TeamError::NonFinite {
                agent: self.id,
                what: "loss",
            });
        }
        let norm = clip_grad_norm(&mut self.grads, cfg.max_grad_norm);
        if !norm.is_finite() {
            return Err(TeamError::NonFinite {
                agent: self.id,
                what: "gradient",
            });
        }
        self.net.params_changed(&mut self.ws);
        self.opt.step(&mut self.params[..], &self.grads);
        self.rollout.clear();
        Ok(stats)
    }
}

/// An inference-only copy of an agent's policy (greedy test episodes,
/// evaluation, `simulate --policy`): parameters, recurrent state, buffers.
#[derive(Debug, Clone)]
pub struct GreedyAgent {
    net: AgentNet,
    params: AlignedParams,
    state: RecState<f32>,
    ws: Workspace<f32>,
    x: Vec<f32>,
    probs: Vec<f32>,
}

impl GreedyAgent {
    /// A policy from a network and its parameters.
    pub fn new(net: AgentNet, params: Vec<f32>) -> Self {
        let s = *net.shape();
        GreedyAgent {
            state: net.new_state(),
            ws: net.workspace(1),
            x: vec![0.0; s.n_in],
            probs: vec![0.0; s.n_a],
            params: AlignedParams::from_slice(&params),
            net,
        }
    }

    /// Copy in new parameters of the same shape (reusing buffers).
    pub fn set_params(&mut self, params: &[f32]) {
        self.params.copy_from_slice(params);
        self.net.params_changed(&mut self.ws);
    }

    /// Episode start.
    pub fn reset(&mut self) {
        self.state.zero();
    }

    /// Greedy action for `input`; the probabilities are in [`GreedyAgent::probs`].
    pub fn act(&mut self, input: &[f64]) -> usize {
        for (x, &v) in self.x.iter_mut().zip(input) {
            *x = v as f32;
        }
        self.net.act(
            &self.params[..],
            &self.x,
            &mut self.state,
            &mut self.ws,
            &mut self.probs,
        );
        argmax(&self.probs)
    }

    /// Action probabilities of the last [`GreedyAgent::act`].
    pub fn probs(&self) -> &[f32] {
        &self.probs
    }
}
