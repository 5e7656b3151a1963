//! The team of a communicating baseline (NeurComm, CommNet, DIAL): agents
//! that exchange a message with their neighbours every step and are trained
//! through those messages (SPEC section 4).
//!
//! Each agent owns its parameters, optimizer moments and RNG; what crosses
//! between agents is a message of f32 values. At the start of step t agent i
//! sends each neighbour `[x_i(t), p_i(t-1) (NeurComm), h_i(t-1)]`, then,
//! once it has chosen, its action (the neighbours' critics read it). In the
//! update, gradients travel back along the same links ([`joint_backward`]).
//! Every message is counted by the f32 bytes it holds ([`StepTraffic`]).
//!
//! As in the reference, the team's summed loss is clipped by one global
//! gradient norm (these methods are not decentralised: SPEC section 5).

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;

use super::agent::{AgentCheckpoint, NonFinite, UpdateConfig};
use super::msgnet::{
    JointMember, MsgBatch, MsgKind, MsgNet, MsgShape, MsgWs, StepInput, joint_backward,
};
use super::returns::discounted_returns;
use super::team::neighbour_actions;
use crate::comm::StepTraffic;
use crate::env::MultiAgentEnv;
use crate::nn::categorical::{argmax, sample};
use crate::nn::{AlignedParams, RmsProp, RmsPropConfig, sum_squares};

/// Every agent's network of a message-passing team.
pub fn msg_nets(kind: MsgKind, env: &impl MultiAgentEnv, n_fc: usize, n_h: usize) -> Vec<MsgNet> {
    (0..env.n_agents())
        .map(|i| {
            let shape = MsgShape {
                n_s: env.obs_dim(i),
                n_nbr: env.neighbors(i).len(),
                n_a: env.n_actions(i),
                n_fc,
                n_h,
            };
            MsgNet::new(kind, i, shape)
        })
        .collect()
}

/// Where the parts of a step message sit: `[state | fingerprint | hidden]`.
#[derive(Debug, Clone, Copy)]
struct MsgLayout {
    n_s: usize,
    n_fp: usize,
    n_h: usize,
}

impl MsgLayout {
    fn of(net: &MsgNet) -> Self {
        let s = net.shape();
        MsgLayout {
            n_s: s.n_s,
            n_fp: if net.kind() == MsgKind::NeurComm {
                s.n_a
            } else {
                0
            },
            n_h: s.n_h,
        }
    }
    fn len(&self) -> usize {
        self.n_s + self.n_fp + self.n_h
    }
    fn state<'a>(&self, m: &'a [f32]) -> &'a [f32] {
        &m[..self.n_s]
    }
    fn fingerprint<'a>(&self, m: &'a [f32]) -> &'a [f32] {
        &m[self.n_s..self.n_s + self.n_fp]
    }
    fn hidden<'a>(&self, m: &'a [f32]) -> &'a [f32] {
        &m[self.n_s + self.n_fp..]
    }
}

/// What one agent computes with, shared by learning and greedy agents:
/// network, recorded batch, recurrent state, input buffers.
#[derive(Debug, Clone)]
struct Body {
    id: usize,
    net: MsgNet,
    nbrs: Vec<usize>,
    ws: MsgWs<f32>,
    /// Recurrent state at the batch start.
    h: Vec<f32>,
    c: Vec<f32>,
    /// Action probabilities of the last step (the fingerprint).
    probs: Vec<f32>,
    x: Vec<f32>,
    p: Vec<f32>,
    m: Vec<f32>,
    msg: MsgLayout,
}

impl Body {
    fn new(id: usize, net: MsgNet, nbrs: Vec<usize>, cap: usize) -> Self {
        let s = *net.shape();
        Body {
            id,
            ws: net.workspace(cap),
            h: vec![0.0; s.n_h],
            c: vec![0.0; s.n_h],
            probs: vec![1.0 / s.n_a as f32; s.n_a],
            x: vec![0.0; net.n_x()],
            p: vec![0.0; net.n_p()],
            m: vec![0.0; net.n_m()],
            msg: MsgLayout::of(&net),
            nbrs,
            net,
        }
    }

    /// Episode start: zero state, uniform fingerprint (SPEC section 2).
    fn begin_episode(&mut self) {
        self.h.fill(0.0);
        self.c.fill(0.0);
        let uniform = 1.0 / self.probs.len() as f32;
        self.probs.fill(uniform);
    }

    fn begin_batch(&mut self) {
        self.net.begin(&mut self.ws, &self.h, &self.c);
    }

    /// This step's message: own state, last fingerprint, last hidden state.
    fn write_message(&self, env: &impl MultiAgentEnv, obs: &mut [f64], out: &mut Vec<f32>) {
        out.clear();
        env.observe(self.id, obs);
        out.extend(obs.iter().map(|&v| v as f32));
        if self.msg.n_fp > 0 {
            out.extend_from_slice(&self.probs);
        }
        out.extend_from_slice(self.ws.final_h());
    }

    /// The step's inputs from the messages that arrived (neighbour order).
    fn gather(&mut self, outboxes: &[Vec<f32>]) -> usize {
        let l = self.msg;
        let ns = l.n_s;
        self.x[..ns].copy_from_slice(l.state(&outboxes[self.id]));
        let kind = self.net.kind();
        if kind == MsgKind::CommNet {
            self.m.fill(0.0);
        }
        for (k, &j) in self.nbrs.iter().enumerate() {
            let msg = &outboxes[j];
            self.x[(k + 1) * ns..(k + 2) * ns].copy_from_slice(l.state(msg));
            if l.n_fp > 0 {
                self.p[k * l.n_fp..(k + 1) * l.n_fp].copy_from_slice(l.fingerprint(msg));
            }
            let h = l.hidden(msg);
            match kind {
                MsgKind::CommNet => self.m.iter_mut().zip(h).for_each(|(a, &v)| *a += v),
                MsgKind::NeurComm | MsgKind::Dial => {
                    self.m[k * l.n_h..(k + 1) * l.n_h].copy_from_slice(h)
                }
            }
        }
        if kind == MsgKind::CommNet && !self.nbrs.is_empty() {
            let inv = 1.0 / self.nbrs.len() as f32;
            self.m.iter_mut().for_each(|v| *v *= inv);
        }
        // DIAL: own previous greedy action.
        argmax(&self.probs)
    }

    /// A step from the messages that is not recorded (bootstrap): the
    /// probabilities go to `probs`, the fingerprint stays the last step's.
    fn peek(&mut self, params: &[f32], outboxes: &[Vec<f32>], probs: &mut [f32]) {
        let a_prev = self.gather(outboxes);
        let inp = StepInput {
            x: &self.x,
            p: &self.p,
            m: &self.m,
            a_prev,
        };
        self.net.peek_step(params, &inp, &mut self.ws, probs);
    }

    /// Recorded step from the messages; the new probabilities in `probs`.
    fn forward(&mut self, params: &[f32], outboxes: &[Vec<f32>]) {
        let a_prev = self.gather(outboxes);
        let mut probs = std::mem::take(&mut self.probs);
        let inp = StepInput {
            x: &self.x,
            p: &self.p,
            m: &self.m,
            a_prev,
        };
        self.net
            .forward_step(params, &inp, &mut self.ws, &mut probs);
        self.probs = probs;
    }

    /// Commit the recorded steps as the state of the next batch.
    fn commit(&mut self) {
        self.h.copy_from_slice(self.ws.final_h());
        self.c.copy_from_slice(self.ws.final_c());
    }
}

/// One learning agent of the team.
#[derive(Debug, Clone)]
pub struct MsgAgent {
    body: Body,
    /// Cache-line aligned, so the weight rows load without splits.
    params: AlignedParams,
    grads: Vec<f32>,
    opt: RmsProp<f32>,
    rng: Xoshiro256PlusPlus,
    actions: Vec<usize>,
    rewards: Vec<f32>,
    values: Vec<f32>,
    dones: Vec<bool>,
    returns: Vec<f32>,
    advantages: Vec<f32>,
    len: usize,
    scratch_nbr: Vec<usize>,
    peek_probs: Vec<f32>,
}

impl JointMember<f32> for MsgAgent {
    fn parts(&mut self) -> (&MsgNet, &[f32], &mut [f32], &mut MsgWs<f32>) {
        (
            &self.body.net,
            &self.params,
            &mut self.grads,
            &mut self.body.ws,
        )
    }
}

impl MsgAgent {
    fn new(body: Body, seed: u64, n_step: usize, opt: RmsPropConfig) -> Self {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut params = body.net.layout().zeros::<f32>();
        body.net.init(&mut params, &mut rng);
        let n = params.len();
        let n_nbr = body.nbrs.len();
        MsgAgent {
            grads: vec![0.0; n],
            opt: RmsProp::new(n, opt),
            rng,
            actions: vec![0; n_step],
            rewards: vec![0.0; n_step],
            values: vec![0.0; n_step],
            dones: vec![false; n_step],
            returns: vec![0.0; n_step],
            advantages: vec![0.0; n_step],
            len: 0,
            scratch_nbr: vec![0; n_nbr],
            peek_probs: vec![0.0; body.net.shape().n_a],
            params: AlignedParams::from_slice(&params),
            body,
        }
    }

    fn sample(&mut self, probs: &[f32]) -> usize {
        let u: f64 = self.rng.random();
        sample(probs, u)
    }
}

/// The learning team.
#[derive(Debug, Clone)]
pub struct MsgTeam {
    agents: Vec<MsgAgent>,
    outboxes: Vec<Vec<f32>>,
    inbox: Vec<f32>,
    nbrs: Vec<Vec<usize>>,
    obs: Vec<f64>,
    traffic: StepTraffic,
}

impl MsgTeam {
    /// A freshly initialised team; agent i's RNG is seeded with `seed(i)`.
    pub fn new(
        nets: Vec<MsgNet>,
        env: &impl MultiAgentEnv,
        seed: impl Fn(usize) -> u64,
        n_step: usize,
        opt: RmsPropConfig,
    ) -> Self {
        let nbrs: Vec<Vec<usize>> = (0..nets.len()).map(|i| env.neighbors(i).to_vec()).collect();
        let n_h = nets.first().map_or(0, |n| n.shape().n_h);
        let layout = nets.first().map(MsgLayout::of);
        let (what, floats) = match (nets.first().map(MsgNet::kind), layout) {
            (Some(MsgKind::NeurComm), Some(l)) => ("state, fingerprint, hidden state", l.len()),
            (Some(_), Some(l)) => ("state, hidden state", l.len()),
            _ => ("", 0),
        };
        let traffic = StepTraffic::new(&nbrs, format!("{what}; then the action"), floats);
        let agents = nets
            .into_iter()
            .enumerate()
            .map(|(i, net)| {
                MsgAgent::new(
                    Body::new(i, net, nbrs[i].clone(), n_step),
                    seed(i),
                    n_step,
                    opt,
                )
            })
            .collect();
        MsgTeam {
            agents,
            outboxes: vec![Vec::new(); nbrs.len()],
            inbox: vec![0.0; nbrs.len() * n_h],
            obs: vec![
                0.0;
                (0..env.n_agents())
                    .map(|i| env.obs_dim(i))
                    .max()
                    .unwrap_or(0)
            ],
            nbrs,
            traffic,
        }
    }

    /// Episode start.
    pub fn begin_episode(&mut self) {
        self.agents.iter_mut().for_each(|a| a.body.begin_episode());
    }

    /// Batch start: the rollout records the update's forward pass.
    pub fn begin_batch(&mut self) {
        for a in &mut self.agents {
            a.body.begin_batch();
            a.len = 0;
        }
    }

    /// Every agent sends this step's message to its neighbours.
    fn post(&mut self, env: &impl MultiAgentEnv, count: bool) {
        for (a, out) in self.agents.iter().zip(self.outboxes.iter_mut()) {
            a.body.write_message(env, &mut self.obs, out);
        }
        if count {
            for (i, nb) in self.nbrs.iter().enumerate() {
                for &j in nb {
                    self.traffic.forward(i, j, self.outboxes[i].len());
                }
            }
        }
    }

    /// One rollout step: messages, every agent's sampled action (in
    /// parallel, each from its own RNG), then the critics' values with the
    /// neighbours' actions. Returns nothing; actions are in `actions`.
    pub fn act(&mut self, env: &impl MultiAgentEnv, actions: &mut [usize]) {
        self.post(env, true);
        let outboxes = &self.outboxes;
        self.agents
            .par_iter_mut()
            .zip(actions.par_iter_mut())
            .for_each(|(a, act)| {
                a.body.forward(&a.params, outboxes);
                let probs = std::mem::take(&mut a.body.probs);
                *act = a.sample(&probs);
                a.body.probs = probs;
            });
        for (i, nb) in self.nbrs.iter().enumerate() {
            for &j in nb {
                self.traffic.forward(i, j, 1);
            }
        }
        for a in &mut self.agents {
            let mut nb = std::mem::take(&mut a.scratch_nbr);
            neighbour_actions(&a.body.nbrs, actions, &mut nb);
            a.values[a.len] = a.body.net.value_step(&a.params, &nb, &mut a.body.ws);
            a.scratch_nbr = nb;
        }
    }

    /// Store the step's outcome: own action, mixed normalised reward, done.
    pub fn record(&mut self, actions: &[usize], rewards: &[f64], done: bool) {
        self.traffic.env_steps += 1;
        for (i, a) in self.agents.iter_mut().enumerate() {
            let t = a.len;
            a.actions[t] = actions[i];
            a.rewards[t] = rewards[i] as f32;
            a.dones[t] = done;
            a.len += 1;
        }
    }

    /// Bootstrap values of the observation after the batch (each recurrent
    /// state steps once per observation: SPEC section 10, item 2): a
    /// non-committing step with freshly sampled actions.
    pub fn bootstrap(&mut self, env: &impl MultiAgentEnv, actions: &mut [usize], out: &mut [f32]) {
        self.post(env, false);
        let outboxes = &self.outboxes;
        for (a, act) in self.agents.iter_mut().zip(actions.iter_mut()) {
            let mut probs = std::mem::take(&mut a.peek_probs);
            a.body.peek(&a.params, outboxes, &mut probs);
            *act = a.sample(&probs);
            a.peek_probs = probs;
        }
        for (a, v) in self.agents.iter_mut().zip(out.iter_mut()) {
            let mut nb = std::mem::take(&mut a.scratch_nbr);
            neighbour_actions(&a.body.nbrs, actions, &mut nb);
            *v = a.body.net.peek_value(&a.params, &nb, &mut a.body.ws);
            a.scratch_nbr = nb;
        }
    }

    /// The A2C update of the recorded batch for the whole team: returns per
    /// agent, loss through the heads, back-propagation through the messages,
    /// one global gradient-norm clip, each agent's RMSprop step.
    pub fn update(&mut self, bootstrap: &[f32], cfg: &UpdateConfig) -> Result<(), NonFinite> {
        let Some(b) = self.agents.first().map(|a| a.len) else {
            return Ok(());
        };
        if b == 0 {
            return Ok(());
        }
        let coefs = cfg.coefs;
        let losses: Vec<f32> = self
            .agents
            .par_iter_mut()
            .zip(bootstrap.par_iter())
            .map(|(a, &boot)| {
                discounted_returns(
                    &a.rewards[..b],
                    &a.values[..b],
                    &a.dones[..b],
                    boot,
                    cfg.gamma,
                    &mut a.returns[..b],
                    &mut a.advantages[..b],
                );
                a.grads.fill(0.0);
                let batch = MsgBatch {
                    actions: &a.actions[..b],
                    returns: &a.returns[..b],
                    advantages: &a.advantages[..b],
                };
                a.body
                    .net
                    .head_backward(&a.params, &mut a.grads, &batch, coefs, &mut a.body.ws)
                    .loss
            })
            .collect();
        if let Some(i) = losses.iter().position(|l| !l.is_finite()) {
            return Err(NonFinite {
                agent: i,
                what: "loss",
            });
        }
        let traffic = &mut self.traffic;
        joint_backward(
            &mut self.agents,
            &self.nbrs,
            b,
            &mut self.inbox,
            &mut |from, to, floats| traffic.gradient(from, to, floats),
        );
        // One norm over every agent's gradient (the reference's clip): the
        // agents' sums in parallel, added in agent order.
        let per_agent: Vec<f64> = self
            .agents
            .par_iter()
            .map(|a| sum_squares(&a.grads))
            .collect();
        let sq: f64 = per_agent.iter().sum();
        let norm = sq.sqrt();
        if !norm.is_finite() {
            return Err(NonFinite {
                agent: 0,
                what: "gradient",
            });
        }
        let coef = cfg.max_grad_norm as f64 / (norm + 1e-6);
        self.agents.par_iter_mut().for_each(|a| {
            if coef < 1.0 {
                let c = coef as f32;
                a.grads.iter_mut().for_each(|g| *g *= c);
            }
            a.opt.step(&mut a.params, &a.grads);
            a.body.net.params_changed(&mut a.body.ws);
            a.body.net.prepare_steps(&a.params[..], &mut a.body.ws);
            a.body.commit();
            a.len = 0;
        });
        Ok(())
    }

    /// Every agent's parameters.
    pub fn params(&self) -> Vec<&[f32]> {
        self.agents.iter().map(|a| &a.params[..]).collect()
    }
    /// Every agent's RMSprop moments.
    pub fn moments(&self) -> Vec<&[f32]> {
        self.agents.iter().map(|a| a.opt.square_avg()).collect()
    }
    /// Every agent's network.
    pub fn nets(&self) -> Vec<MsgNet> {
        self.agents.iter().map(|a| a.body.net.clone()).collect()
    }
    /// What a checkpoint keeps of each agent besides parameters and moments.
    pub fn checkpoints(&self) -> Vec<AgentCheckpoint> {
        self.agents
            .iter()
            .map(|a| AgentCheckpoint {
                rng: a.rng.clone(),
                optimizer_steps: a.opt.steps(),
            })
            .collect()
    }
    /// Restore parameters, moments and [`MsgTeam::checkpoints`].
    pub fn restore(
        &mut self,
        params: &[Vec<f32>],
        moments: &[Vec<f32>],
        extra: Vec<AgentCheckpoint>,
    ) {
        for (((a, p), m), e) in self.agents.iter_mut().zip(params).zip(moments).zip(extra) {
            a.params.copy_from_slice(p);
            a.body.net.params_changed(&mut a.body.ws);
            a.rng = e.rng;
            a.opt = RmsProp::from_state(*a.opt.config(), m.clone(), e.optimizer_steps);
        }
    }
    /// The per-step traffic counted so far.
    pub fn traffic(&self) -> StepTraffic {
        let mut t = self.traffic.clone();
        t.finish(self.agents.len());
        t
    }
    /// Forget the traffic counted so far (a resumed run adds its base).
    pub fn reset_traffic(&mut self) {
        self.traffic = self.traffic.cleared();
    }
}

/// The greedy team (test episodes, evaluation, `simulate --policy`): the
/// same messages, argmax actions, nothing recorded.
#[derive(Debug, Clone)]
pub struct MsgGreedy {
    bodies: Vec<Body>,
    params: Vec<AlignedParams>,
    outboxes: Vec<Vec<f32>>,
    obs: Vec<f64>,
}

impl MsgGreedy {
    /// A team from networks and their parameters.
    pub fn new(nets: Vec<MsgNet>, params: Vec<Vec<f32>>, env: &impl MultiAgentEnv) -> Self {
        let bodies: Vec<Body> = nets
            .into_iter()
            .enumerate()
            .map(|(i, net)| Body::new(i, net, env.neighbors(i).to_vec(), 1))
            .collect();
        MsgGreedy {
            outboxes: vec![Vec::new(); bodies.len()],
            bodies,
            params: params
                .iter()
                .map(|p| AlignedParams::from_slice(p))
                .collect(),
            obs: vec![
                0.0;
                (0..env.n_agents())
                    .map(|i| env.obs_dim(i))
                    .max()
                    .unwrap_or(0)
            ],
        }
    }

    /// Replace the parameters (same shapes).
    pub fn set_params(&mut self, params: &[&[f32]]) {
        for ((p, src), b) in self.params.iter_mut().zip(params).zip(&mut self.bodies) {
            p.copy_from_slice(src);
            b.net.params_changed(&mut b.ws);
        }
    }

    /// Episode start.
    pub fn reset(&mut self) {
        self.bodies.iter_mut().for_each(Body::begin_episode);
    }

    /// Every agent's greedy action for the environment's current step.
    pub fn choose(&mut self, env: &impl MultiAgentEnv, actions: &mut [usize]) {
        for (b, out) in self.bodies.iter_mut().zip(self.outboxes.iter_mut()) {
            b.begin_batch();
            b.write_message(env, &mut self.obs, out);
        }
        for ((b, p), a) in self
            .bodies
            .iter_mut()
            .zip(&self.params)
            .zip(actions.iter_mut())
        {
            b.forward(p, &self.outboxes);
            *a = argmax(&b.probs);
        }
        self.bodies.iter_mut().for_each(Body::commit);
    }
}
