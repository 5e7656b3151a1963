//! The team of a message-passing algorithm ([`MessageAlgo`]: NeurComm,
//! CommNet, DIAL): agents that exchange a message with their neighbours
//! every step and are trained through those messages (docs/model.md section 4).
//!
//! Each agent owns its parameters, optimizer moments and RNG; what crosses
//! between agents is a message of f32 values. At the start of step t agent i
//! sends each neighbour `[x_i(t), p_i(t-1) (if the algorithm sends
//! fingerprints), h_i(t-1)]`, then,
//! once it has chosen, its action (the neighbours' critics read it). In the
//! update, gradients travel back along the same links ([`joint_backward`]).
//! Every message is counted by the f32 bytes it holds ([`StepTraffic`]).
//!
//! As in the reference, the team's summed loss is clipped by one global
//! gradient norm (these methods are not decentralised: docs/model.md section 5).

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;

use super::a2c::LossStats;
use super::a2c::{AgentCheckpoint, Rollout, UpdateConfig};
use super::msgnet::{
    JointMember, MessageAlgo, MsgBatch, MsgNet, MsgShape, MsgWs, Sent, StepInput, joint_backward,
};
use super::team::{
    Alternate, ChannelSpec, Policy, Team, TeamComm, TeamError, TeamSpec, agent_seed,
    neighbour_actions,
};
use super::trace::{AgentTrace, UpdateTrace};
use super::v2v::FlowLink;
use crate::comm::StepTraffic;
use crate::comm::channel::{ChannelError, Flow, Missing, Relay};
use crate::env::MultiAgentEnv;
use crate::nn::categorical::{argmax, sample};
use crate::nn::{AlignedParams, ParamLayout, RmsProp, RmsPropConfig, sum_squares};

/// Every agent's network of a message-passing team in `env`.
pub fn msg_nets<A: MessageAlgo>(
    algo: A,
    env: &dyn MultiAgentEnv,
    n_fc: usize,
    n_h: usize,
) -> Vec<MsgNet<A>> {
    (0..env.n_agents())
        .map(|i| {
            let nbrs = env.neighbors(i);
            let shape = MsgShape {
                n_s: env.obs_dim(i),
                n_x: env.obs_dim(i) + nbrs.iter().map(|&j| env.obs_dim(j)).sum::<usize>(),
                n_p: nbrs.iter().map(|&j| env.n_actions(j)).sum(),
                n_nbr: nbrs.len(),
                n_a: env.n_actions(i),
                n_fc,
                n_h,
            };
            let nbr_actions: Vec<usize> = nbrs.iter().map(|&j| env.n_actions(j)).collect();
            MsgNet::new(algo, i, shape, &nbr_actions)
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
    fn of<A: MessageAlgo>(net: &MsgNet<A>) -> Self {
        let s = net.shape();
        MsgLayout {
            n_s: s.n_s,
            n_fp: if A::SENDS_FINGERPRINT { s.n_a } else { 0 },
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
struct Body<A> {
    id: usize,
    net: MsgNet<A>,
    nbrs: Vec<usize>,
    /// Each neighbour's message layout (neighbour order).
    nbr_msg: Vec<MsgLayout>,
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
    /// Zeros for a neighbour's hidden state that did not arrive.
    zeros: Vec<f32>,
    /// Per recorded step and neighbour slot: whether the step read that
    /// neighbour's message of the same step (a lossy channel only; a
    /// gradient flows back only through those).
    current: Vec<bool>,
}

impl<A: MessageAlgo> Body<A> {
    fn new(
        id: usize,
        net: MsgNet<A>,
        nbrs: Vec<usize>,
        nbr_msg: Vec<MsgLayout>,
        cap: usize,
    ) -> Self {
        let s = *net.shape();
        Body {
            id,
            nbr_msg,
            ws: net.workspace(cap),
            h: vec![0.0; s.n_h],
            c: vec![0.0; s.n_h],
            probs: vec![1.0 / s.n_a as f32; s.n_a],
            x: vec![0.0; net.n_x()],
            p: vec![0.0; net.n_p()],
            m: vec![0.0; net.n_m()],
            msg: MsgLayout::of(&net),
            zeros: vec![0.0; s.n_h],
            current: Vec::new(),
            nbrs,
            net,
        }
    }

    /// Episode start: zero state, uniform fingerprint (docs/model.md section 2).
    fn begin_episode(&mut self) {
        self.h.fill(0.0);
        self.c.fill(0.0);
        let uniform = 1.0 / self.probs.len() as f32;
        self.probs.fill(uniform);
    }

    fn begin_batch(&mut self) {
        self.net.begin(&mut self.ws, &self.h, &self.c);
        self.current.clear();
    }

    /// This step's message: own state, last fingerprint, last hidden state.
    fn write_message(&self, env: &dyn MultiAgentEnv, obs: &mut [f64], out: &mut Vec<f32>) {
        out.clear();
        let obs = &mut obs[..self.msg.n_s];
        env.observe(self.id, obs);
        out.extend(obs.iter().map(|&v| v as f32));
        if self.msg.n_fp > 0 {
            out.extend_from_slice(&self.probs);
        }
        out.extend_from_slice(self.ws.final_h());
    }

    /// The step's inputs from the messages that arrived (neighbour order),
    /// and the agent's own previous greedy action if the algorithm reads it.
    /// Over a lossy channel (`relay`), a neighbour's message is what the
    /// relay holds for this step, zeros when it holds nothing.
    fn gather(&mut self, outboxes: &[Vec<f32>], relay: Option<&Relay<f32>>) -> Option<usize> {
        let ns = self.msg.n_s;
        self.x[..ns].copy_from_slice(self.msg.state(&outboxes[self.id]));
        let (mut at_x, mut at_p) = (ns, 0);
        let id = self.id;
        let msg_of = |k: usize, j: usize| -> Option<&[f32]> {
            match relay {
                None => Some(&outboxes[j]),
                Some(r) => r.view(id, k).values,
            }
        };
        for (k, (&j, l)) in self.nbrs.iter().zip(&self.nbr_msg).enumerate() {
            let msg = msg_of(k, j);
            let xs = &mut self.x[at_x..at_x + l.n_s];
            match msg {
                Some(m) => xs.copy_from_slice(l.state(m)),
                None => xs.fill(0.0),
            }
            at_x += l.n_s;
            if l.n_fp > 0 {
                let ps = &mut self.p[at_p..at_p + l.n_fp];
                match msg {
                    Some(m) => ps.copy_from_slice(l.fingerprint(m)),
                    None => ps.fill(0.0),
                }
                at_p += l.n_fp;
            }
            if let Some(r) = relay {
                self.current.push(r.view(id, k).is_current());
            }
        }
        let zeros = &self.zeros;
        let hidden = self
            .nbrs
            .iter()
            .zip(&self.nbr_msg)
            .enumerate()
            .map(|(k, (&j, l))| msg_of(k, j).map_or(&zeros[..l.n_h], |m| l.hidden(m)));
        A::gather_hidden(&mut self.m, hidden);
        A::READS_PREVIOUS_ACTION.then(|| argmax(&self.probs))
    }

    /// A step from the messages that is not recorded (bootstrap): the
    /// probabilities go to `probs`, the fingerprint stays the last step's.
    fn peek(
        &mut self,
        params: &[f32],
        outboxes: &[Vec<f32>],
        relay: Option<&Relay<f32>>,
        probs: &mut [f32],
    ) {
        let n = self.current.len();
        let a_prev = self.gather(outboxes, relay);
        // Not a recorded step.
        self.current.truncate(n);
        let inp = StepInput {
            x: &self.x,
            p: &self.p,
            m: &self.m,
            a_prev,
        };
        self.net.peek_step(params, &inp, &mut self.ws, probs);
    }

    /// Recorded step from the messages; the new probabilities in `probs`.
    fn forward(&mut self, params: &[f32], outboxes: &[Vec<f32>], relay: Option<&Relay<f32>>) {
        let a_prev = self.gather(outboxes, relay);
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
struct MsgAgent<A> {
    body: Body<A>,
    /// Cache-line aligned, so the weight rows load without splits.
    params: AlignedParams,
    grads: Vec<f32>,
    opt: RmsProp<f32>,
    rng: Xoshiro256PlusPlus,
    rollout: Rollout,
    scratch_nbr: Vec<usize>,
    peek_probs: Vec<f32>,
}

impl<A: MessageAlgo> JointMember<f32, A> for MsgAgent<A> {
    fn parts(&mut self) -> (&MsgNet<A>, &[f32], &mut [f32], &mut MsgWs<f32>) {
        (
            &self.body.net,
            &self.params,
            &mut self.grads,
            &mut self.body.ws,
        )
    }
}

impl<A: MessageAlgo> MsgAgent<A> {
    fn new(body: Body<A>, seed: u64, n_step: usize, opt: RmsPropConfig) -> Self {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut params = body.net.layout().zeros::<f32>();
        body.net.init(&mut params, &mut rng);
        let n = params.len();
        let n_nbr = body.nbrs.len();
        MsgAgent {
            grads: vec![0.0; n],
            opt: RmsProp::new(n, opt),
            rng,
            rollout: Rollout::new(n_step, 0),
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
pub struct MessageTeam<A> {
    agents: Vec<MsgAgent<A>>,
    outboxes: Vec<Vec<f32>>,
    inbox: Vec<f32>,
    nbrs: Vec<Vec<usize>>,
    obs: Vec<f64>,
    /// The values of the bootstrap observation.
    bootstrap: Vec<f32>,
    /// Actions sampled for the bootstrap observation.
    next_actions: Vec<usize>,
    update: UpdateConfig,
    traffic: StepTraffic,
    order: Alternate,
    /// Whether this batch and its update are traced, the records being
    /// filled, and the last finished one.
    tracing: bool,
    trace_rows: Vec<AgentTrace>,
    trace: Option<UpdateTrace>,
    /// The channels of the step messages and of the gradients sent back
    /// (`None`: the perfect channel).
    v2v: Option<MsgChannels>,
    failed: Option<ChannelError>,
    /// The environment time of the bootstrap's exchange.
    reuse_at: Option<usize>,
}

/// A message team's lossy channels: the step messages (read as the
/// configuration's `missing` says) and the gradients sent back in the
/// update, whose loss drops a gradient (their delay does not matter: the
/// update waits for the batch).
#[derive(Debug, Clone)]
pub struct MsgChannels {
    steps: FlowLink<f32>,
    grads: FlowLink<f32>,
    /// The batch step whose gradient messages were last delivered, and
    /// which of them arrived (per sender, per neighbour slot).
    grad_t: Option<usize>,
    grad_arrived: Vec<Vec<bool>>,
}

impl MsgChannels {
    fn new(
        spec: &ChannelSpec,
        nbrs: &[Vec<usize>],
        widths: &[usize],
        n_h: usize,
        seed: u64,
    ) -> Result<Self, ChannelError> {
        let mut gspec = spec.clone();
        gspec.cfg.delay_steps = 0;
        gspec.cfg.jitter_steps = 0;
        gspec.cfg.medium = crate::comm::channel::Medium::Unlimited;
        // Gradients travel against the messages: `to` hears `from` when
        // `from` read `to`'s message.
        let n = nbrs.len();
        let mut back = vec![Vec::new(); n];
        for (i, nb) in nbrs.iter().enumerate() {
            for &j in nb {
                back[j].push(i);
            }
        }
        Ok(MsgChannels {
            steps: FlowLink::new(
                spec,
                nbrs,
                widths,
                Flow::StepMessages,
                seed,
                spec.cfg.missing,
            )?,
            grads: FlowLink::new(
                &gspec,
                &back,
                &vec![n_h; n],
                Flow::Gradients,
                seed,
                Missing::Zeros,
            )?,
            grad_t: None,
            grad_arrived: nbrs.iter().map(|nb| vec![false; nb.len()]).collect(),
        })
    }

    fn restart(&mut self, seed: u64) -> Result<(), ChannelError> {
        self.steps.restart(seed)?;
        self.grads.restart(seed)
    }

    /// Whether the gradient message `m` arrives: at a new batch step,
    /// every gradient message of that step goes out (one per link whose
    /// forward message was read as sent, `current`), then arrives or not.
    fn gradient_arrives(
        &mut self,
        m: Sent,
        current: &[&[bool]],
        nbrs: &[Vec<usize>],
    ) -> Result<bool, ChannelError> {
        if self.grad_t != Some(m.t) {
            self.grad_t = Some(m.t);
            let relay = &mut self.grads.relay;
            // Each receiver of a gradient keys it by the slot it has the
            // sender in; the payload is not needed (the sum is local).
            relay.exchange(|_, _| {})?;
            for (i, nb) in nbrs.iter().enumerate() {
                for (k, &j) in nb.iter().enumerate() {
                    let read = current[i].get(m.t * nb.len() + k).copied().unwrap_or(false);
                    let slot = relay_slot(nbrs, j, i);
                    self.grad_arrived[i][k] =
                        read && slot.is_some_and(|s| relay.view(j, s).is_current());
                }
            }
        }
        Ok(self.grad_arrived[m.from][m.slot])
    }
}

/// The slot of `from` among the senders of gradients to `to` (the agents
/// that read `to`'s messages, in agent order).
fn relay_slot(nbrs: &[Vec<usize>], to: usize, from: usize) -> Option<usize> {
    nbrs.iter()
        .enumerate()
        .filter(|(_, nb)| nb.contains(&to))
        .position(|(i, _)| i == from)
}

/// Every agent's body (network, buffers, neighbours' message layouts).
fn bodies<A: MessageAlgo>(
    nets: Vec<MsgNet<A>>,
    env: &dyn MultiAgentEnv,
    cap: usize,
) -> Vec<Body<A>> {
    let layouts: Vec<MsgLayout> = nets.iter().map(MsgLayout::of).collect();
    nets.into_iter()
        .enumerate()
        .map(|(i, net)| {
            let nbrs = env.neighbors(i).to_vec();
            let nbr_msg = nbrs.iter().map(|&j| layouts[j]).collect();
            Body::new(i, net, nbrs, nbr_msg, cap)
        })
        .collect()
}

/// Scratch for one agent's observation: the longest of the team's.
fn obs_scratch(env: &dyn MultiAgentEnv) -> Vec<f64> {
    let n = (0..env.n_agents()).map(|i| env.obs_dim(i)).max();
    vec![0.0; n.unwrap_or(0)]
}

impl<A: MessageAlgo> MessageTeam<A> {
    /// A freshly initialised team; agent i's RNG is seeded from the run seed.
    pub fn new(algo: A, env: &dyn MultiAgentEnv, spec: &TeamSpec) -> Result<Self, String> {
        for i in 0..env.n_agents() {
            A::check(spec.n_fc, env.n_actions(i))?;
        }
        let nets = msg_nets(algo, env, spec.n_fc, spec.n_lstm);
        let n = nets.len();
        let nbrs: Vec<Vec<usize>> = (0..n).map(|i| env.neighbors(i).to_vec()).collect();
        let n_h = spec.n_lstm;
        let what = if A::SENDS_FINGERPRINT {
            "state, fingerprint, hidden state"
        } else {
            "state, hidden state"
        };
        let floats = nets.first().map_or(0, |n| MsgLayout::of(n).len());
        let traffic = StepTraffic::new(&nbrs, format!("{what}; then the action"), floats);
        let widths: Vec<usize> = nets.iter().map(|n| MsgLayout::of(n).len()).collect();
        let v2v = match &spec.channel {
            Some(ch) if ch.cfg.age_input => {
                return Err("channel.age_input is for the algorithms whose input holds the neighbours' states (IA2C, FPrint, MACACC); NeurComm, CommNet and DIAL read their neighbours through their message layers: set channel.age_input = false".into());
            }
            Some(ch) => Some(
                MsgChannels::new(ch, &nbrs, &widths, n_h, spec.seed).map_err(|e| e.to_string())?,
            ),
            None => None,
        };
        let agents = bodies(nets, env, spec.n_step)
            .into_iter()
            .enumerate()
            .map(|(i, body)| MsgAgent::new(body, agent_seed(spec.seed, i), spec.n_step, spec.opt))
            .collect();
        Ok(MessageTeam {
            v2v,
            failed: None,
            reuse_at: None,
            agents,
            outboxes: vec![Vec::new(); n],
            inbox: vec![0.0; n * n_h],
            obs: obs_scratch(env),
            nbrs,
            bootstrap: vec![0.0; n],
            next_actions: vec![0; n],
            update: spec.update,
            traffic,
            order: Alternate::default(),
            tracing: false,
            trace_rows: Vec::new(),
            trace: None,
        })
    }

    /// Every agent sends this step's message to its neighbours.
    fn post(&mut self, env: &dyn MultiAgentEnv, count: bool) {
        for (a, out) in self.agents.iter().zip(self.outboxes.iter_mut()) {
            a.body.write_message(env, &mut self.obs, out);
        }
        // A batch's first step is the observation its predecessor's
        // bootstrap already exchanged: one message per step on the channel.
        let again = self.reuse_at.take() == Some(env.t());
        if let Some(v) = self.v2v.as_mut().filter(|_| !again) {
            let outboxes = &self.outboxes;
            if let Err(e) = v
                .steps
                .relay
                .exchange(|j, out| out.copy_from_slice(&outboxes[j]))
            {
                self.failed.get_or_insert(e);
            }
        }
        if count {
            for (i, nb) in self.nbrs.iter().enumerate() {
                for &j in nb {
                    self.traffic.forward(i, j, self.outboxes[i].len());
                }
            }
        }
    }
}

impl<A: MessageAlgo> Team for MessageTeam<A> {
    fn n_agents(&self) -> usize {
        self.agents.len()
    }

    fn begin_episode(&mut self) {
        self.agents.iter_mut().for_each(|a| a.body.begin_episode());
        self.reuse_at = None;
        if let Some(v) = &mut self.v2v {
            v.steps.relay.begin_episode();
        }
    }

    fn seed_episode(&mut self, seed: u64) {
        self.reuse_at = None;
        if let Some(v) = &mut self.v2v
            && let Err(e) = v.restart(seed)
        {
            self.failed.get_or_insert(e);
        }
    }

    fn begin_batch(&mut self) {
        for a in &mut self.agents {
            a.body.begin_batch();
            a.rollout.clear();
        }
        if self.tracing {
            self.trace_rows = self
                .agents
                .iter()
                .map(|a| AgentTrace {
                    state: [&a.body.h[..], &a.body.c[..]].concat(),
                    n_in: a.body.msg.n_s,
                    n_nbr: a.body.nbrs.len(),
                    ..AgentTrace::default()
                })
                .collect();
        }
    }

    /// Messages, every agent's sampled action (in parallel, each from its
    /// own RNG), then the critics' values with the neighbours' actions.
    fn act(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]) {
        self.post(env, true);
        if self.tracing {
            // The agent's own state as it sent it, and its fingerprint
            // before this step's forward pass replaces it.
            for ((a, row), out) in self
                .agents
                .iter()
                .zip(&mut self.trace_rows)
                .zip(&self.outboxes)
            {
                row.obs.extend_from_slice(&out[..a.body.msg.n_s]);
                row.fingerprints.extend_from_slice(&a.body.probs);
            }
        }
        // In alternating order (see `Alternate`; one thread runs them in it).
        let outboxes = &self.outboxes;
        let relay = self.v2v.as_ref().map(|v| &v.steps.relay);
        let work = |(a, act): (&mut MsgAgent<A>, &mut usize)| {
            a.body.forward(&a.params, outboxes, relay);
            let probs = std::mem::take(&mut a.body.probs);
            *act = a.sample(&probs);
            a.body.probs = probs;
        };
        let pairs = self.agents.par_iter_mut().zip(actions.par_iter_mut());
        if self.order.flip() {
            pairs.rev().for_each(work);
        } else {
            pairs.for_each(work);
        }
        for (i, nb) in self.nbrs.iter().enumerate() {
            for &j in nb {
                self.traffic.forward(i, j, 1);
            }
        }
        for a in &mut self.agents {
            let mut nb = std::mem::take(&mut a.scratch_nbr);
            neighbour_actions(&a.body.nbrs, actions, &mut nb);
            let t = a.rollout.len();
            a.rollout.values[t] = a.body.net.value_step(&a.params, &nb, &mut a.body.ws);
            if let Some(row) = self.trace_rows.get_mut(a.body.id).filter(|_| self.tracing) {
                row.nbr_actions.extend_from_slice(&nb);
            }
            a.scratch_nbr = nb;
        }
    }

    /// Own action, mixed normalised reward, done.
    fn record(&mut self, actions: &[usize], rewards: &[f64], done: bool) {
        self.traffic.env_steps += 1;
        for (i, a) in self.agents.iter_mut().enumerate() {
            a.rollout.push(actions[i], &[], rewards[i] as f32, done);
        }
    }

    /// Bootstrap values of the observation after the batch (each recurrent
    /// state steps once per observation: docs/model.md section 10, item 2): a
    /// non-committing step with freshly sampled actions.
    fn bootstrap(&mut self, env: &dyn MultiAgentEnv) {
        self.post(env, false);
        self.reuse_at = Some(env.t());
        let outboxes = &self.outboxes;
        let relay = self.v2v.as_ref().map(|v| &v.steps.relay);
        for (a, act) in self.agents.iter_mut().zip(self.next_actions.iter_mut()) {
            let mut probs = std::mem::take(&mut a.peek_probs);
            a.body.peek(&a.params, outboxes, relay, &mut probs);
            *act = a.sample(&probs);
            a.peek_probs = probs;
        }
        let actions = &self.next_actions;
        for (a, v) in self.agents.iter_mut().zip(self.bootstrap.iter_mut()) {
            let mut nb = std::mem::take(&mut a.scratch_nbr);
            neighbour_actions(&a.body.nbrs, actions, &mut nb);
            *v = a.body.net.peek_value(&a.params, &nb, &mut a.body.ws);
            a.scratch_nbr = nb;
        }
    }

    /// The A2C update of the recorded batch for the whole team: returns per
    /// agent, loss through the heads, back-propagation through the messages,
    /// one global gradient-norm clip, each agent's RMSprop step.
    fn update(&mut self, episode_over: bool) -> Result<(), TeamError> {
        if let Some(e) = self.failed.take() {
            return Err(e.into());
        }
        if episode_over {
            self.bootstrap.fill(0.0);
        }
        let Some(b) = self.agents.first().map(|a| a.rollout.len()) else {
            return Ok(());
        };
        if b == 0 {
            return Ok(());
        }
        let cfg = self.update;
        let coefs = cfg.coefs;
        if self.tracing {
            for (a, row) in self.agents.iter().zip(&mut self.trace_rows) {
                row.before = a.params.to_vec();
                row.opt_before = a.opt.square_avg().to_vec();
                row.opt_steps = a.opt.steps();
            }
        }
        let losses: Vec<LossStats<f32>> = self
            .agents
            .par_iter_mut()
            .zip(self.bootstrap.par_iter())
            .map(|(a, &boot)| {
                a.rollout.compute_returns(boot, cfg.gamma);
                a.grads.fill(0.0);
                let r = &a.rollout;
                let batch = MsgBatch {
                    actions: &r.actions[..b],
                    returns: &r.returns[..b],
                    advantages: &r.advantages[..b],
                };
                a.body
                    .net
                    .head_backward(&a.params, &mut a.grads, &batch, coefs, &mut a.body.ws)
            })
            .collect();
        if let Some(i) = losses.iter().position(|l| !l.loss.is_finite()) {
            return Err(TeamError::NonFinite {
                agent: i,
                what: "loss",
            });
        }
        let traffic = &mut self.traffic;
        match &mut self.v2v {
            None => joint_backward(&mut self.agents, &self.nbrs, b, &mut self.inbox, &mut |m| {
                traffic.gradient(m.from, m.to, m.floats);
                true
            }),
            Some(v) => {
                // Which forward messages each agent read as sent, per step.
                let current: Vec<Vec<bool>> =
                    self.agents.iter().map(|a| a.body.current.clone()).collect();
                let rows: Vec<&[bool]> = current.iter().map(Vec::as_slice).collect();
                let nbrs = &self.nbrs;
                let mut failed = None;
                v.grad_t = None;
                joint_backward(&mut self.agents, nbrs, b, &mut self.inbox, &mut |m| {
                    traffic.gradient(m.from, m.to, m.floats);
                    match v.gradient_arrives(m, &rows, nbrs) {
                        Ok(ok) => ok,
                        Err(e) => {
                            failed.get_or_insert(e);
                            false
                        }
                    }
                });
                if let Some(e) = failed {
                    return Err(e.into());
                }
            }
        }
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
            return Err(TeamError::NonFinite {
                agent: 0,
                what: "gradient",
            });
        }
        let coef = cfg.max_grad_norm as f64 / (norm + 1e-6);
        if self.tracing {
            for (((a, row), l), sq) in self
                .agents
                .iter()
                .zip(&mut self.trace_rows)
                .zip(&losses)
                .zip(&per_agent)
            {
                let r = &a.rollout;
                row.grad = a.grads.clone();
                row.grad_norm = sq.sqrt();
                row.clip_scale = coef.min(1.0);
                row.loss = *l;
                row.actions = r.actions[..b].to_vec();
                row.dones = r.dones[..b].to_vec();
                row.rewards = r.rewards[..b].to_vec();
                row.values = r.values[..b].to_vec();
                row.returns = r.returns[..b].to_vec();
                row.advantages = r.advantages[..b].to_vec();
                row.bootstrap = (!episode_over).then_some(self.bootstrap[a.body.id]);
            }
        }
        self.agents.par_iter_mut().for_each(|a| {
            if coef < 1.0 {
                let c = coef as f32;
                a.grads.iter_mut().for_each(|g| *g *= c);
            }
            a.opt.step(&mut a.params, &a.grads);
            a.body.net.params_changed(&mut a.body.ws);
            a.body.net.prepare_steps(&a.params[..], &mut a.body.ws);
            a.body.commit();
            a.rollout.clear();
        });
        if std::mem::take(&mut self.tracing) {
            let mut rows = std::mem::take(&mut self.trace_rows);
            for (a, row) in self.agents.iter().zip(&mut rows) {
                row.stepped = a.params.to_vec();
                row.after = a.params.to_vec();
            }
            self.trace = Some(UpdateTrace {
                agents: rows,
                global_grad_norm: norm,
                consensus_round: None,
            });
        }
        Ok(())
    }

    /// Message-passing teams have no critic-only learning rate (the
    /// configuration refuses one).
    fn set_learning_rates(&mut self, lr: f64, _critic_lr: f64) {
        for a in &mut self.agents {
            a.opt.config_mut().lr = lr;
        }
    }

    fn arm_trace(&mut self) {
        self.tracing = true;
    }

    fn take_trace(&mut self) -> Option<UpdateTrace> {
        self.trace.take()
    }

    fn layouts(&self) -> Vec<&ParamLayout> {
        self.agents.iter().map(|a| a.body.net.layout()).collect()
    }
    fn params(&self) -> Vec<&[f32]> {
        self.agents.iter().map(|a| &a.params[..]).collect()
    }
    fn moments(&self) -> Vec<&[f32]> {
        self.agents.iter().map(|a| a.opt.square_avg()).collect()
    }
    fn agent_states(&self) -> Vec<AgentCheckpoint> {
        self.agents
            .iter()
            .map(|a| AgentCheckpoint {
                rng: a.rng.clone(),
                optimizer_steps: a.opt.steps(),
            })
            .collect()
    }
    fn restore(&mut self, params: &[Vec<f32>], moments: &[Vec<f32>], states: Vec<AgentCheckpoint>) {
        for (((a, p), m), e) in self.agents.iter_mut().zip(params).zip(moments).zip(states) {
            a.params.copy_from_slice(p);
            a.body.net.params_changed(&mut a.body.ws);
            a.rng = e.rng;
            a.opt = RmsProp::from_state(*a.opt.config(), m.clone(), e.optimizer_steps);
        }
    }

    fn greedy(&self) -> Box<dyn Policy> {
        let bodies = self
            .agents
            .iter()
            .map(|a| {
                let b = &a.body;
                Body::new(b.id, b.net.clone(), b.nbrs.clone(), b.nbr_msg.clone(), 1)
            })
            .collect();
        Box::new(MessagePolicy {
            v2v: self.v2v.as_ref().map(|v| v.steps.fresh_copy()),
            bodies,
            params: self
                .agents
                .iter()
                .map(|a| AlignedParams::from_slice(&a.params))
                .collect(),
            outboxes: vec![Vec::new(); self.agents.len()],
            obs: self.obs.clone(),
            order: Alternate::default(),
        })
    }

    fn comm(&self) -> TeamComm {
        let mut steps = self.traffic.clone();
        steps.finish(self.agents.len());
        TeamComm {
            params: None,
            steps,
            channels: self
                .v2v
                .iter()
                .flat_map(|v| [v.steps.report(), v.grads.report()])
                .collect(),
        }
    }
    fn reset_comm(&mut self) {
        self.traffic = self.traffic.cleared();
        if let Some(v) = &mut self.v2v {
            v.steps.reset_stats();
            v.grads.reset_stats();
        }
    }
}

/// The greedy team (test episodes, evaluation, `simulate --policy`): the
/// same messages, argmax actions, nothing recorded.
#[derive(Debug, Clone)]
pub struct MessagePolicy<A> {
    bodies: Vec<Body<A>>,
    params: Vec<AlignedParams>,
    outboxes: Vec<Vec<f32>>,
    obs: Vec<f64>,
    order: Alternate,
    /// The step messages' channel (`None`: perfect).
    v2v: Option<FlowLink<f32>>,
}

impl<A: MessageAlgo> Policy for MessagePolicy<A> {
    fn channel_reports(&self) -> Vec<crate::comm::channel::ChannelReport> {
        self.v2v.iter().map(FlowLink::report).collect()
    }

    fn seed_episode(&mut self, seed: u64) {
        // Built once already with the same settings: cannot fail here.
        if let Some(v) = &mut self.v2v {
            let _ = v.restart(seed);
        }
    }

    fn probs(&self, i: usize) -> Option<&[f32]> {
        self.bodies.get(i).map(|b| b.probs.as_slice())
    }

    fn set_params(&mut self, params: &[&[f32]]) {
        for ((p, src), b) in self.params.iter_mut().zip(params).zip(&mut self.bodies) {
            p.copy_from_slice(src);
            b.net.params_changed(&mut b.ws);
        }
    }

    fn reset(&mut self) {
        self.bodies.iter_mut().for_each(Body::begin_episode);
        // Nothing of the last episode is held (a no-op after seed_episode).
        if let Some(v) = &mut self.v2v {
            v.relay.begin_episode();
        }
    }

    fn choose(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]) {
        for (b, out) in self.bodies.iter_mut().zip(self.outboxes.iter_mut()) {
            b.begin_batch();
            b.write_message(env, &mut self.obs, out);
        }
        if let Some(v) = &mut self.v2v {
            let outboxes = &self.outboxes;
            // The channel was built and ticks in order: no error to expect.
            let _ = v.relay.exchange(|j, out| out.copy_from_slice(&outboxes[j]));
        }
        let relay = self.v2v.as_ref().map(|v| &v.relay);
        for i in self.order.order(self.bodies.len()) {
            let b = &mut self.bodies[i];
            b.forward(&self.params[i], &self.outboxes, relay);
            actions[i] = argmax(&b.probs);
        }
        self.bodies.iter_mut().for_each(Body::commit);
    }
}
