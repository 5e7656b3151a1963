//! A team of independent learners (IA2C, FPrint, MACACC, ConseNet): agents
//! that exchange nothing per step beyond what their inputs read (the
//! neighbours' observations and, for FPrint, their fingerprints) and the
//! actions their critics read. Each agent is the base A2C agent
//! ([`super::agent::Agent`]); an algorithm is an [`Independent`]: what its
//! agents observe, how its network is named (and whether its critic has
//! its own trunk), and an optional consensus round after each update.

use rayon::prelude::*;

use super::a2c::{AgentCheckpoint, UpdateConfig};
use super::agent::{Agent, GreedyAgent, clip_scale};
use super::consensus::{Consensus, ConsensusError, Incoming, Member, Rule, Settings};
use super::inputs::{InputKind, JointInputs, input_dim_aged};
use super::net::{AgentNet, NetDesign, NetShape};
use super::team::{
    Alternate, Policy, ReferenceBehaviour, Team, TeamComm, TeamError, TeamSpec, agent_seed,
    neighbour_actions,
};
use super::trace::UpdateTrace;
use crate::comm::StepTraffic;
use crate::comm::channel::ChannelError;
use crate::env::MultiAgentEnv;
use crate::nn::ParamLayout;

/// What makes an independent-learner algorithm.
pub trait Independent: Copy + Send + Sync + 'static {
    /// How received consensus blocks move an agent's own (an uninhabited
    /// type for algorithms without a consensus round).
    type Rule: Rule;
    /// What each agent observes (docs/model.md section 2).
    fn input(self) -> InputKind;
    /// Agent `i`'s network with `n_nbr` neighbours (docs/model.md section
    /// 4): its encoder, its trunk, and the state-dict names of its layers.
    fn network(self, i: usize, n_nbr: usize) -> NetDesign;
    /// The consensus round after every update, if the algorithm has one
    /// (its rule, the block it moves, how the block travels).
    fn consensus(self, _spec: &TeamSpec) -> Option<Settings<Self::Rule>> {
        None
    }
}

/// No consensus round: a rule that cannot be constructed.
#[derive(Debug, Clone, Copy)]
pub enum NoConsensus {}

impl Rule for NoConsensus {
    fn sends_before_update(self) -> bool {
        match self {}
    }
    fn term(self, _: f32, _: f32, _: f32) -> f32 {
        match self {}
    }
    fn scale(self, _: usize) -> f32 {
        match self {}
    }
    fn apply(self, _: &mut f32, _: f32, _: f32, _: f32) {
        match self {}
    }
}

impl Member for Agent {
    fn id(&self) -> usize {
        Agent::id(self)
    }
    fn send<R: Rule>(&mut self, round: u64, s: &Settings<R>) -> Result<(), ConsensusError> {
        self.consensus_message(round, s).map(|_| ())
    }
    fn outbox(&mut self) -> Option<&mut Vec<u8>> {
        Agent::outbox(self)
    }
    fn sent_message(&self) -> Option<&crate::comm::wire::Message> {
        self.consensus_port()
            .and_then(crate::algo::consensus::Port::sent_message)
    }
    fn absorb<'a, R: Rule>(
        &mut self,
        rule: R,
        inbox: impl Iterator<Item = Incoming<'a>>,
    ) -> Result<(), ConsensusError> {
        self.absorb_consensus(rule, inbox)
    }
}

/// Agent `i`'s network for algorithm `a` in `env` (docs/model.md section 4).
pub fn agent_net<A: Independent>(
    a: A,
    env: &dyn MultiAgentEnv,
    i: usize,
    spec: &TeamSpec,
) -> AgentNet {
    let nbrs = env.neighbors(i);
    let kind = a.input();
    let n_fp = match kind {
        InputKind::WithFingerprints => nbrs.iter().map(|&j| env.n_actions(j)).sum(),
        InputKind::Own | InputKind::WithNeighbours => 0,
    };
    let ages = spec.channel.as_ref().is_some_and(|c| c.cfg.age_input);
    let shape = NetShape {
        n_in: input_dim_aged(env, i, kind, ages),
        n_fp,
        n_a: env.n_actions(i),
        n_nbr: nbrs.len(),
        n_fc: spec.n_fc,
        n_lstm: spec.n_lstm,
    };
    let nbr_actions: Vec<usize> = nbrs.iter().map(|&j| env.n_actions(j)).collect();
    AgentNet::new(shape, &a.network(i, nbrs.len()), &nbr_actions)
}

/// The values agent `i` shares with each neighbour per step for inputs of
/// `kind`: its state and fingerprint when their inputs hold them, and its
/// action, which their critics read.
fn shared_floats(env: &dyn MultiAgentEnv, i: usize, kind: InputKind) -> usize {
    match kind {
        InputKind::Own => 1,
        InputKind::WithNeighbours => env.obs_dim(i) + 1,
        InputKind::WithFingerprints => env.obs_dim(i) + env.n_actions(i) + 1,
    }
}

/// The learning team.
pub struct IndependentTeam<A: Independent> {
    agents: Vec<Agent>,
    inputs: JointInputs,
    neighbors: Vec<Vec<usize>>,
    nbr_actions: Vec<Vec<usize>>,
    /// The actions sampled for the bootstrap observation.
    next_actions: Vec<usize>,
    consensus: Option<Consensus<A::Rule>>,
    update: UpdateConfig,
    /// What each agent shares with each neighbour every step, and the
    /// values each link carries.
    traffic: StepTraffic,
    link_floats: Vec<usize>,
    order: Alternate,
    /// Whether the next update is traced, and the last traced one.
    tracing: bool,
    trace: Option<UpdateTrace>,
    reference: ReferenceBehaviour,
    /// A channel failure in a step (reported by the next update).
    failed: Option<ChannelError>,
}

impl<A: Independent> IndependentTeam<A> {
    /// A freshly initialised team: agent i's network from its own RNG,
    /// seeded from the run seed. `Err` when the algorithm's consensus
    /// block is not in its network.
    pub fn new(algo: A, env: &dyn MultiAgentEnv, spec: &TeamSpec) -> Result<Self, String> {
        let n = env.n_agents();
        let settings = algo.consensus(spec);
        let neighbors: Vec<Vec<usize>> = (0..n).map(|i| env.neighbors(i).to_vec()).collect();
        let kind = algo.input();
        let agents = (0..n)
            .map(|i| {
                let net = agent_net(algo, env, i, spec);
                let mut a = Agent::new(i, net, agent_seed(spec.seed, i), spec.n_step, spec.opt);
                if let Some(clr) = spec.critic_lr {
                    a.set_learning_rates(spec.opt.lr, clr);
                }
                a.set_reference_rollout(spec.reference.rollout_value);
                if let Some(s) = &settings {
                    a.set_consensus_block(s.block).map_err(|e| e.to_string())?;
                }
                Ok(a)
            })
            .collect::<Result<Vec<_>, String>>()?;
        let what = match kind {
            InputKind::Own => "action",
            InputKind::WithNeighbours => "state, action",
            InputKind::WithFingerprints => "state, fingerprint, action",
        };
        let floats = if n > 0 {
            shared_floats(env, 0, kind)
        } else {
            0
        };
        let traffic = StepTraffic::new(&neighbors, what.into(), floats);
        let link_floats = traffic
            .per_link
            .iter()
            .map(|l| shared_floats(env, l.from, kind))
            .collect();
        let graph = spec.consensus.graph.clone();
        let consensus = match (settings, &spec.channel) {
            (None, _) => None,
            (Some(s), None) => Some(Consensus::new(s, graph)),
            (Some(s), Some(_)) if spec.reference.sequential_consensus => {
                return Err(format!(
                    "reference.sequential_consensus with a lossy [channel] is not supported (the in-place loop reads messages the channel has not delivered): use one or the other; {:?}",
                    s.block
                ));
            }
            (Some(s), Some(ch)) => {
                Some(Consensus::with_channel(s, graph, ch, spec.seed).map_err(|e| e.to_string())?)
            }
        };
        let inputs = match &spec.channel {
            Some(ch) => {
                JointInputs::with_channel(env, kind, ch, spec.seed).map_err(|e| e.to_string())?
            }
            None => JointInputs::new(env, kind),
        };
        Ok(IndependentTeam {
            agents,
            inputs,
            nbr_actions: neighbors.iter().map(|nb| vec![0; nb.len()]).collect(),
            neighbors,
            next_actions: vec![0; n],
            consensus,
            update: spec.update,
            traffic,
            link_floats,
            order: Alternate::default(),
            tracing: false,
            trace: None,
            reference: spec.reference,
            failed: None,
        })
    }

    /// This step's inputs (through the channel, when there is one).
    fn observe(&mut self, env: &dyn MultiAgentEnv) {
        if let Err(e) = self.inputs.observe_via_channel(env) {
            self.failed.get_or_insert(e);
        }
    }
}

impl<A: Independent> Team for IndependentTeam<A> {
    fn n_agents(&self) -> usize {
        self.agents.len()
    }

    fn begin_episode(&mut self) {
        self.agents.iter_mut().for_each(Agent::begin_episode);
        self.inputs.reset_fingerprints();
    }

    fn seed_episode(&mut self, seed: u64) {
        let r = self.inputs.seed_episode(seed).and_then(|()| {
            match self.consensus.as_mut().and_then(|c| c.link.as_mut()) {
                Some(l) => l.restart(seed),
                None => Ok(()),
            }
        });
        if let Err(e) = r {
            self.failed.get_or_insert(e);
        }
    }

    fn begin_batch(&mut self) {
        self.agents.iter_mut().for_each(Agent::begin_batch);
    }

    fn act(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]) {
        self.observe(env);
        // Agents act in parallel: each touches only its own state. The
        // critics run over the whole batch in the update (no step of the
        // rollout reads a value).
        // In alternating order (see `Alternate`; one thread runs them in it).
        let inputs = &self.inputs;
        let work = |(agent, a): (&mut Agent, &mut usize)| *a = agent.act(inputs.row(agent.id()));
        let pairs = self.agents.par_iter_mut().zip(actions.par_iter_mut());
        if self.order.flip() {
            pairs.rev().for_each(work);
        } else {
            pairs.for_each(work);
        }
        for (nbrs, nb) in self.neighbors.iter().zip(self.nbr_actions.iter_mut()) {
            neighbour_actions(nbrs, actions, nb);
        }
        if self.reference.rollout_value {
            self.agents
                .par_iter_mut()
                .zip(self.nbr_actions.par_iter())
                .for_each(|(a, nb)| a.reference_value(nb));
        }
        for agent in &self.agents {
            self.inputs.set_fingerprint(agent.id(), agent.probs());
        }
    }

    fn record(&mut self, actions: &[usize], rewards: &[f64], done: bool) {
        for (i, agent) in self.agents.iter_mut().enumerate() {
            agent.record(actions[i], &self.nbr_actions[i], rewards[i] as f32, done);
        }
        self.traffic.add_step(&self.link_floats);
    }

    fn bootstrap(&mut self, env: &dyn MultiAgentEnv) {
        // Actions sampled for the next observation here, values in the update.
        self.observe(env);
        // The next batch's first step reads the same observation: one
        // message per step on the channel.
        self.inputs.keep_for_next(env.t());
        let inputs = &self.inputs;
        self.agents
            .par_iter_mut()
            .zip(self.next_actions.par_iter_mut())
            .for_each(|(agent, a)| *a = agent.peek_act(inputs.row(agent.id())));
    }

    /// Every agent's A2C update of the batch, with the consensus round of
    /// MACACC (messages of the pre-update blocks, eq. 8) or ConseNet
    /// (messages of the post-update blocks). Each agent changes only
    /// itself, so the order (and the thread count) cannot change the result.
    fn update(&mut self, done: bool) -> Result<(), TeamError> {
        if let Some(e) = self.failed.take() {
            return Err(e.into());
        }
        let update = self.update;
        let (actions, neighbors) = (&self.next_actions, &self.neighbors);
        // The reference's clip (a switch): every agent's gradient first,
        // then one norm over all of them. Gradients do not change the
        // parameters, so the consensus messages below are the same.
        let global = if self.reference.global_clip {
            let per = self
                .agents
                .par_iter_mut()
                .zip(self.nbr_actions.par_iter_mut())
                .map(|(a, nb)| {
                    neighbour_actions(&neighbors[a.id()], actions, nb);
                    let st = a.gradient((!done).then_some(nb.as_slice()), &update)?;
                    Ok((st, a.gradient_sum_squares()))
                })
                .collect::<Result<Vec<_>, TeamError>>()?;
            let norm = per.iter().map(|p| p.1).sum::<f64>().sqrt();
            Some((per, norm))
        } else {
            None
        };
        let max_norm = f64::from(update.max_grad_norm);
        // The bootstrap reads the neighbours' actions sampled for the next
        // observation (`nb`: the agent's own buffer, free after the rollout).
        let local = |a: &mut Agent, nb: &mut Vec<usize>| match &global {
            Some((per, norm)) => {
                let (st, sq) = per[a.id()];
                let scale = clip_scale(*norm, max_norm);
                a.apply(st, sq.sqrt(), scale, Some(scale))
            }
            None => {
                neighbour_actions(&neighbors[a.id()], actions, nb);
                a.update((!done).then_some(nb.as_slice()), &update)
                    .map(|_| ())
            }
        };
        // Each agent's step copies refresh on its own thread right after
        // its last change, while its parameters are in that core's cache.
        let refresh = |a: &mut Agent| a.prepare_steps();
        let sequential = self.reference.sequential_consensus;
        match &mut self.consensus {
            None => {
                self.agents
                    .par_iter_mut()
                    .zip(self.nbr_actions.par_iter_mut())
                    .map(|(a, nb)| local(a, nb).map(|_| refresh(a)))
                    .collect::<Result<Vec<()>, _>>()?;
            }
            Some(c) if c.settings.rule.sends_before_update() => {
                c.exchange(&mut self.agents)?;
                let c = &*c;
                self.agents
                    .par_iter_mut()
                    .zip(self.nbr_actions.par_iter_mut())
                    .map(|(a, nb)| {
                        local(a, nb)?;
                        c.absorb(a)?;
                        refresh(a);
                        Ok(())
                    })
                    .collect::<Result<Vec<()>, TeamError>>()?;
            }
            Some(c) => {
                self.agents
                    .par_iter_mut()
                    .zip(self.nbr_actions.par_iter_mut())
                    .map(|(a, nb)| local(a, nb))
                    .collect::<Result<Vec<()>, _>>()?;
                c.exchange(&mut self.agents)?;
                if sequential {
                    // The reference's in-place loop: agent after agent, each
                    // reading its predecessors' new blocks.
                    for a in self.agents.iter_mut() {
                        c.absorb(a)?;
                        c.resend(a)?;
                        refresh(a);
                    }
                } else {
                    let c = &*c;
                    self.agents
                        .par_iter_mut()
                        .map(|a| {
                            c.absorb(a)?;
                            refresh(a);
                            Ok(())
                        })
                        .collect::<Result<Vec<()>, TeamError>>()?;
                }
            }
        }
        if std::mem::take(&mut self.tracing) {
            let mut t = UpdateTrace {
                agents: self
                    .agents
                    .iter_mut()
                    .filter_map(Agent::finish_trace)
                    .collect(),
                global_grad_norm: 0.0,
                consensus_round: self.consensus.as_ref().map(|c| c.round.saturating_sub(1)),
            };
            t.finish();
            self.trace = Some(t);
        }
        Ok(())
    }

    fn set_learning_rates(&mut self, lr: f64, critic_lr: f64) {
        for a in &mut self.agents {
            a.set_learning_rates(lr, critic_lr);
        }
    }

    fn arm_trace(&mut self) {
        self.tracing = true;
        self.agents.iter_mut().for_each(Agent::arm_trace);
    }

    fn take_trace(&mut self) -> Option<UpdateTrace> {
        self.trace.take()
    }

    fn layouts(&self) -> Vec<&ParamLayout> {
        self.agents.iter().map(|a| a.net().layout()).collect()
    }
    fn params(&self) -> Vec<&[f32]> {
        self.agents.iter().map(Agent::params).collect()
    }
    fn moments(&self) -> Vec<&[f32]> {
        self.agents
            .iter()
            .map(|a| a.optimizer().square_avg())
            .collect()
    }
    fn agent_states(&self) -> Vec<AgentCheckpoint> {
        self.agents.iter().map(Agent::checkpoint).collect()
    }
    fn restore(&mut self, params: &[Vec<f32>], moments: &[Vec<f32>], states: Vec<AgentCheckpoint>) {
        for (((a, p), m), e) in self.agents.iter_mut().zip(params).zip(moments).zip(states) {
            a.params_mut().copy_from_slice(p);
            a.restore(e, m);
        }
    }

    fn greedy(&self) -> Box<dyn Policy> {
        let agents = self
            .agents
            .iter()
            .map(|a| GreedyAgent::new(a.net().clone(), a.params().to_vec()))
            .collect();
        Box::new(IndependentPolicy {
            agents,
            inputs: self.inputs.fresh_copy(),
            order: Alternate::default(),
        })
    }

    fn comm(&self) -> TeamComm {
        let mut steps = self.traffic.clone();
        steps.finish(self.agents.len());
        let consensus_link = self.consensus.as_ref().and_then(|c| c.link.as_ref());
        TeamComm {
            params: self.consensus.as_ref().map(|c| c.network.stats().report()),
            steps,
            channels: self
                .inputs
                .channel_report()
                .into_iter()
                .chain(consensus_link.map(|l| l.report()))
                .collect(),
        }
    }
    fn reset_comm(&mut self) {
        self.traffic = self.traffic.cleared();
        self.inputs.reset_channel_stats();
        if let Some(c) = &mut self.consensus {
            c.network.reset_stats();
            if let Some(l) = &mut c.link {
                l.reset_stats();
            }
        }
    }
    fn consensus_round(&self) -> Option<u64> {
        self.consensus.as_ref().map(|c| c.round)
    }
    fn set_consensus_round(&mut self, round: u64) {
        if let Some(c) = &mut self.consensus {
            c.round = round;
        }
    }
}

/// The greedy joint policy of independent learners.
#[derive(Debug, Clone)]
pub struct IndependentPolicy {
    agents: Vec<GreedyAgent>,
    inputs: JointInputs,
    order: Alternate,
}

impl Policy for IndependentPolicy {
    fn reset(&mut self) {
        self.agents.iter_mut().for_each(GreedyAgent::reset);
        self.inputs.reset_fingerprints();
    }

    fn seed_episode(&mut self, seed: u64) {
        // A channel that was built once builds again with another seed.
        let _ = self.inputs.seed_episode(seed);
    }

    fn channel_reports(&self) -> Vec<crate::comm::channel::ChannelReport> {
        self.inputs.channel_report().into_iter().collect()
    }

    fn choose(&mut self, env: &dyn MultiAgentEnv, actions: &mut [usize]) {
        // The channel was built and ticks in order: its errors are bugs,
        // never a user's input (and the perfect channel has none).
        let _ = self.inputs.observe_via_channel(env);
        for i in self.order.order(self.agents.len()) {
            actions[i] = self.agents[i].act(self.inputs.row(i));
        }
        for (i, agent) in self.agents.iter().enumerate() {
            self.inputs.set_fingerprint(i, agent.probs());
        }
    }

    fn set_params(&mut self, params: &[&[f32]]) {
        for (g, p) in self.agents.iter_mut().zip(params) {
            g.set_params(p);
        }
    }

    fn probs(&self, i: usize) -> Option<&[f32]> {
        self.agents.get(i).map(GreedyAgent::probs)
    }
}
