//! One decentralised A2C agent (docs/model.md section 5): it owns its network
//! parameters, optimizer state, random number generator, recurrent state and
//! rollout buffer. Nothing here reads another agent's parameters; what it
//! learns from its neighbours arrives as observations, actions and (for the
//! consensus methods) messages.

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::a2c::{AgentCheckpoint, LossStats, Rollout, UpdateConfig};
use super::consensus::{ConsensusError, Incoming, Port, Rule, Settings};
use super::net::{AgentNet, Batch, ConsensusBlock, RecState, Workspace};
use super::team::TeamError;
use super::trace::{AgentTrace, quantizer_draws};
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
    /// Where the consensus block is (see [`Agent::set_consensus_block`]).
    block: Option<std::ops::Range<usize>>,
    /// The record of the next update, when the trainer traces it.
    trace: Option<Box<AgentTrace>>,
    /// Parameter ranges with a learning rate of their own (the critic's,
    /// when `train.critic_lr` differs from `train.lr`); empty: none.
    lr_segments: Vec<(std::ops::Range<usize>, f64)>,
    /// The reference's rollout (`ReferenceBehaviour::rollout_value`): the
    /// acting state `fw`, which steps twice on each batch's last
    /// observation, apart from `state`, the update's single-stepped chain;
    /// values are computed and stored as the rollout goes.
    reference_rollout: bool,
    fw: RecState<f32>,
    /// Whether the next step is an episode's first (the reference's done
    /// mask then zeroes the state of its second recurrent step too).
    first_step: bool,
    scratch_probs: Vec<f32>,
}

/// The message buffers of agent `id`'s consensus rounds, made on the first
/// (the other algorithms never need their ~1 MB).
fn port<'a>(
    port: &'a mut Option<Port>,
    block: &Option<std::ops::Range<usize>>,
    id: usize,
    net: &AgentNet,
) -> Result<&'a mut Port, ConsensusError> {
    let block = block
        .clone()
        .ok_or(ConsensusError::BlockNotSet { agent: id })?;
    Ok(port.get_or_insert_with(|| Port::new(id, net.layout(), block)))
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
            block: None,
            trace: None,
            lr_segments: Vec::new(),
            reference_rollout: false,
            fw: net.new_state(),
            first_step: true,
            scratch_probs: vec![0.0; s.n_a],
            params: AlignedParams::from_slice(&params),
            net,
        }
    }

    /// The block the consensus rounds move (its algorithm's
    /// [`ConsensusBlock`]); `Err` when the network has none such.
    pub fn set_consensus_block(&mut self, block: ConsensusBlock) -> Result<(), ConsensusError> {
        let r = self.net.block_range(block).ok_or(ConsensusError::NoBlock {
            agent: self.id,
            block,
        })?;
        self.block = Some(r);
        Ok(())
    }

    /// This round's consensus message: the agent's consensus block,
    /// quantized with its own RNG if the settings say so, encoded as bytes.
    pub fn consensus_message<R: Rule>(
        &mut self,
        round: u64,
        s: &Settings<R>,
    ) -> Result<&[u8], ConsensusError> {
        let port = port(&mut self.port, &self.block, self.id, &self.net)?;
        let block = port.block();
        if let Some(t) = &mut self.trace {
            // The quantizer takes one draw per coordinate of the block, in
            // order: a copy of the RNG gives the same ones.
            if s.quantizer.is_some() {
                quantizer_draws(&mut self.rng.clone(), block.len(), &mut t.draws);
            }
            t.block = block.clone();
        }
        port.encode(&self.params[block], round, s, &mut self.rng)?;
        if let Some(t) = &mut self.trace {
            t.sent = port.sent().to_vec();
        }
        Ok(port.outbox().as_slice())
    }

    /// The learning rates: `lr` for the actor (and shared) parameters,
    /// `critic_lr` for those only the critic uses.
    pub fn set_learning_rates(&mut self, lr: f64, critic_lr: f64) {
        self.opt.config_mut().lr = lr;
        self.lr_segments = if critic_lr == lr {
            Vec::new()
        } else {
            self.net
                .critic_ranges()
                .into_iter()
                .map(|r| (r, critic_lr))
                .collect()
        };
    }

    /// Roll out as the reference code does (see [`Agent`]'s `fw`).
    pub fn set_reference_rollout(&mut self, on: bool) {
        self.reference_rollout = on;
    }

    /// Record the next update (see [`super::trace`]).
    pub fn arm_trace(&mut self) {
        self.trace = Some(Box::default());
    }

    /// The record of the traced update, its parameters after everything
    /// the update did (`None` when it was not armed).
    pub fn finish_trace(&mut self) -> Option<AgentTrace> {
        let mut t = self.trace.take()?;
        t.after = self.params.to_vec();
        Some(*t)
    }

    /// The buffer holding the last [`Agent::consensus_message`] (`None`
    /// before the first), for the network to take.
    pub fn outbox(&mut self) -> Option<&mut Vec<u8>> {
        self.port.as_mut().map(Port::outbox)
    }

    /// The agent's consensus buffers (`None` before its first message).
    pub fn consensus_port(&self) -> Option<&Port> {
        self.port.as_ref()
    }

    /// Move the agent's consensus block by the messages that arrived
    /// (after its local update; it has sent its own message this round).
    pub fn absorb_consensus<'a, R: Rule>(
        &mut self,
        rule: R,
        inbox: impl Iterator<Item = Incoming<'a>>,
    ) -> Result<(), ConsensusError> {
        let port = port(&mut self.port, &self.block, self.id, &self.net)?;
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

    /// Episode start: zero recurrent state (docs/model.md section 5).
    pub fn begin_episode(&mut self) {
        self.state.zero();
        self.fw.zero();
        self.first_step = true;
        self.rollout.clear();
    }

    /// Batch start: the rollout records its forward pass from the current
    /// recurrent state, and the update back-propagates through that record
    /// (the weights do not change within a batch, so this is the re-run of
    /// docs/model.md section 5 without computing it twice).
    pub fn begin_batch(&mut self) {
        if let Some(t) = &mut self.trace {
            // The acting state (the reference rollout's own; otherwise the
            // update's, which it then equals).
            let fw = if self.reference_rollout {
                &self.fw
            } else {
                &self.state
            };
            t.state_fw = [&fw.h[..], &fw.c[..]].concat();
            t.state_fw_c = [&fw.h_c[..], &fw.c_c[..]].concat();
        }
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
        if self.reference_rollout {
            self.act_fw();
        } else {
            self.net
                .act_recorded(&self.params[..], &self.x, &mut self.ws, &mut self.probs);
        }
        self.sample()
    }

    /// The reference's rollout value of the current input (after every
    /// agent acted: the critic reads the neighbours' actions), stored for
    /// the next [`Agent::record`]. A shared trunk steps a second time on the
    /// same input from the state [`Agent::act`] left, without keeping it; a
    /// separate critic trunk steps (and keeps) its own state.
    pub fn reference_value(&mut self, nbr_actions: &[usize]) {
        let v = self.value_from_fw(nbr_actions);
        let t = self.rollout.len();
        self.rollout.values[t] = v;
        self.first_step = false;
    }

    /// The reference rollout's actor step on the loaded input, kept in `fw`.
    fn act_fw(&mut self) {
        let p = &self.params[..];
        self.net
            .act(p, &self.x, &mut self.fw, &mut self.ws, &mut self.probs);
    }

    fn value_from_fw(&mut self, nbr_actions: &[usize]) -> f32 {
        let (p, x) = (&self.params[..], &self.x);
        if self.net.has_separate_critic() {
            self.net
                .value(p, x, nbr_actions, &mut self.fw, &mut self.ws)
        } else {
            // The reference's value call steps once more from the state
            // its policy call left, after its done mask: at an episode's
            // first step that mask zeroes the state.
            if self.first_step {
                self.peek.zero();
            } else {
                self.peek.copy_from(&self.fw);
            }
            self.net
                .act(p, x, &mut self.peek, &mut self.ws, &mut self.scratch_probs);
            self.net
                .value(p, x, nbr_actions, &mut self.peek, &mut self.ws)
        }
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
    /// per observation: docs/model.md section 10, item 2).
    pub fn peek_act(&mut self, input: &[f64]) -> usize {
        self.load_input(input);
        if self.reference_rollout {
            // The reference keeps this step: the next batch's first step
            // runs on the same observation again.
            self.act_fw();
            return self.sample();
        }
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
        if self.reference_rollout {
            return self.value_from_fw(nbr_actions);
        }
        self.net.recorded_critic_state(&self.ws, &mut self.peek);
        self.net.value(
            &self.params[..],
            &self.x,
            nbr_actions,
            &mut self.peek,
            &mut self.ws,
        )
    }

    /// The A2C update of the recorded batch (docs/model.md section 5): the critic's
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
        let stats = self.gradient(next, cfg)?;
        let norm = clip_grad_norm(&mut self.grads, cfg.max_grad_norm);
        let scale = clip_scale(f64::from(norm), f64::from(cfg.max_grad_norm));
        self.apply(stats, f64::from(norm), scale, None)?;
        Ok(stats)
    }

    /// The first half of [`Agent::update`]: values, returns and the loss
    /// gradient of the recorded batch (in the agent's gradient buffer, not
    /// yet clipped). The bootstrap value is of the observation
    /// [`Agent::peek_act`] saw, given the neighbours' actions sampled for it
    /// in `next` (`None`: the episode ended, the value is 0).
    pub fn gradient(
        &mut self,
        next: Option<&[usize]>,
        cfg: &UpdateConfig,
    ) -> Result<LossStats<f32>, TeamError> {
        let b = self.rollout.len();
        let n_in = self.net.shape().n_in;
        if let Some(t) = &mut self.trace {
            t.before = self.params.to_vec();
            t.opt_before = self.opt.square_avg().to_vec();
            t.opt_steps = self.opt.steps();
            t.state = [&self.start.h[..], &self.start.c[..]].concat();
            t.state_c = [&self.start.h_c[..], &self.start.c_c[..]].concat();
        }
        if !self.reference_rollout {
            self.net.critic_pass_recorded(
                &self.params[..],
                &self.obs[..b * n_in],
                self.rollout.nbr_actions(),
                &mut self.ws,
            );
            self.rollout.values[..b].copy_from_slice(self.net.recorded_values(&self.ws));
        }
        let bootstrap = next.map_or(0.0, |nb| self.peek_value(nb));
        self.rollout.compute_returns(bootstrap, cfg.gamma);
        if !self.reference_rollout {
            // The state the next batch starts from.
            self.net.recorded_state(&self.ws, &mut self.state);
        }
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
        let stats = if self.reference_rollout {
            // The acting states differ from the update's chain: re-run the
            // batch from the single-stepped state, as the reference does.
            let st = self.net.loss_backward(
                &self.params[..],
                &mut self.grads,
                &batch,
                cfg.coefs,
                &mut self.ws,
            );
            self.net.recorded_state(&self.ws, &mut self.state);
            st
        } else {
            self.net.backward_recorded(
                &self.params[..],
                &mut self.grads,
                &batch,
                cfg.coefs,
                &mut self.ws,
            )
        };
        if !stats.loss.is_finite() {
            return Err(TeamError::NonFinite {
                agent: self.id,
                what: "loss",
            });
        }
        if let Some(t) = &mut self.trace {
            t.grad = self.grads.clone();
            t.bootstrap = next.is_some().then_some(bootstrap);
        }
        Ok(stats)
    }

    /// The sum of squares of the (unclipped) gradient, in f64 (for a clip
    /// over several agents).
    pub fn gradient_sum_squares(&self) -> f64 {
        crate::nn::optim::sum_squares(&self.grads)
    }

    /// The second half of [`Agent::update`]: the RMSprop step with the
    /// gradient, whose L2 norm before clipping was `norm`, multiplied by
    /// `scale`; `rescale` multiplies the gradient first (a clip over
    /// several agents; `None`: the gradient is already clipped).
    pub fn apply(
        &mut self,
        stats: LossStats<f32>,
        norm: f64,
        scale: f64,
        rescale: Option<f64>,
    ) -> Result<(), TeamError> {
        if !norm.is_finite() {
            return Err(TeamError::NonFinite {
                agent: self.id,
                what: "gradient",
            });
        }
        if let Some(c) = rescale.filter(|&c| c < 1.0) {
            // As clip_grad_norm scales.
            let c = c as f32;
            self.grads.iter_mut().for_each(|g| *g *= c);
        }
        self.net.params_changed(&mut self.ws);
        if self.lr_segments.is_empty() {
            self.opt.step(&mut self.params[..], &self.grads);
        } else {
            self.opt
                .step_segments(&mut self.params[..], &self.grads, &self.lr_segments);
        }
        if let Some(t) = &mut self.trace {
            let (b, n_in) = (self.rollout.len(), self.net.shape().n_in);
            let r = &self.rollout;
            t.loss = stats;
            t.grad_norm = norm;
            t.clip_scale = scale;
            t.stepped = self.params.to_vec();
            t.n_in = n_in;
            t.obs = self.obs[..b * n_in].to_vec();
            t.n_nbr = self.net.shape().n_nbr;
            t.nbr_actions = r.nbr_actions().to_vec();
            t.actions = r.actions[..b].to_vec();
            t.dones = r.dones[..b].to_vec();
            t.rewards = r.rewards[..b].to_vec();
            t.values = r.values[..b].to_vec();
            t.returns = r.returns[..b].to_vec();
            t.advantages = r.advantages[..b].to_vec();
        }
        self.rollout.clear();
        Ok(())
    }
}

/// The factor `clip_grad_norm` multiplies a gradient of L2 norm `norm`
/// by (PyTorch's rule).
pub fn clip_scale(norm: f64, max_norm: f64) -> f64 {
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 { coef } else { 1.0 }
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
