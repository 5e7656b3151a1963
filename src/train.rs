//! Training (SPEC sections 5 and 7): rollouts of `n_step` steps, one A2C
//! update per agent per batch, and after every training episode one greedy
//! test episode on the same initial condition (the paper's training curve).
//!
//! A run directory holds `config.toml` (the resolved configuration),
//! `train.csv` (one row per training episode), `checkpoint.safetensors`
//! (everything needed to continue: parameters, optimizer moments, every
//! RNG, counters, the curve so far) and, at the end, `model.safetensors`.
//! Checkpoints are taken at episode boundaries, where no rollout is in
//! flight, so a resumed run continues bit for bit.

use anyhow::{Context, Result, bail};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

use crate::algo::agent::{Agent, AgentCheckpoint, UpdateConfig};
use crate::algo::consensus::Settings;
use crate::algo::msgteam::{MsgTeam, msg_nets};
use crate::algo::net::A2cCoefs;
use crate::algo::team::{GreedyTeam, JointInputs, neighbour_actions};
use crate::algo::{Algorithm, TeamNets, agent_nets, greedy_team};
use crate::comm::{CommGraph, CommReport, Network, Quantizer, RangeMode, StepTraffic};
use crate::config::Config;
use crate::config::GraphKind;
use crate::env::MultiAgentEnv;
use crate::env::cacc::CaccEnv;
use crate::env::obs::InputKind;
use crate::env::reward::SpatialReward;
use crate::io::write_atomic;
use crate::model::{extract_tensors, insert_tensors, save_model};
use crate::nn::RmsPropConfig;
use crate::simulate::push_f64;
use crate::tensorfile::TensorFile;

/// File names inside a run directory.
pub const CONFIG_FILE: &str = "config.toml";
pub const CURVE_FILE: &str = "train.csv";
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
pub const MODEL_FILE: &str = "model.safetensors";
pub const COMM_FILE: &str = "comm.json";
const CHECKPOINT_FORMAT: &str = "macacc-checkpoint";
const CHECKPOINT_VERSION: &str = "1";
const CURVE_HEADER: &str = "step,episode,seed,reward,test_collided,train_reward,train_collided";

/// One row of `train.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeRow {
    /// Training steps after this episode.
    pub step: u64,
    /// 1-based episode number.
    pub episode: u64,
    /// Environment seed of the episode's initial condition.
    pub seed: u64,
    /// Greedy test episode: mean per-step global test-mode reward.
    pub reward: f64,
    pub test_collided: bool,
    /// The training episode's own mean per-step global (training-mode) reward.
    pub train_reward: f64,
    pub train_collided: bool,
}

impl EpisodeRow {
    fn push_csv(&self, s: &mut String) {
        use std::fmt::Write;
        let _ = write!(s, "{},{},{},", self.step, self.episode, self.seed);
        push_f64(s, self.reward);
        let _ = write!(s, ",{},", self.test_collided as u8);
        push_f64(s, self.train_reward);
        let _ = writeln!(s, ",{}", self.train_collided as u8);
    }
}

/// `train.csv` text of `rows`.
pub fn curve_csv(rows: &[EpisodeRow]) -> String {
    let mut s = String::with_capacity(64 * (rows.len() + 1));
    s.push_str(CURVE_HEADER);
    s.push('\n');
    rows.iter().for_each(|r| r.push_csv(&mut s));
    s
}

fn parse_curve(text: &str) -> Result<Vec<EpisodeRow>> {
    let mut lines = text.lines();
    if lines.next() != Some(CURVE_HEADER) {
        bail!("the stored training curve has an unexpected header");
    }
    lines
        .enumerate()
        .map(|(k, l)| {
            let f: Vec<&str> = l.split(',').collect();
            let bad = || anyhow::anyhow!("the stored training curve is corrupt at row {}", k + 1);
            if f.len() != 7 {
                return Err(bad());
            }
            Ok(EpisodeRow {
                step: f[0].parse().map_err(|_| bad())?,
                episode: f[1].parse().map_err(|_| bad())?,
                seed: f[2].parse().map_err(|_| bad())?,
                reward: f[3].parse().map_err(|_| bad())?,
                test_collided: f[4] == "1",
                train_reward: f[5].parse().map_err(|_| bad())?,
                train_collided: f[6] == "1",
            })
        })
        .collect()
}

/// Environment seed of training episode `k`: it increments every episode,
/// as the reference's does, but lives above 2^63, so it can never coincide
/// with an evaluation seed (those are below 2^63, e.g. 2000, 2010, ...).
pub fn training_seed(run_seed: u64, k: u64) -> u64 {
    (1 << 63) | ((run_seed << 32).wrapping_add(k) & !(1 << 63))
}

/// Seed of agent `i`'s own RNG (network init, then action sampling).
fn agent_seed(run_seed: u64, i: usize) -> u64 {
    run_seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0xD1B5_4A32_D192_ED03u64.wrapping_mul(i as u64 + 1))
}

/// The learning side: the training environment, the agents and what one
/// rollout step needs.
struct Learners<E> {
    env: E,
    agents: Vec<Agent>,
    inputs: JointInputs,
    mixer: SpatialReward,
    update: UpdateConfig,
    n_step: usize,
    neighbors: Vec<Vec<usize>>,
    nbr_actions: Vec<Vec<usize>>,
    actions: Vec<usize>,
    rewards: Vec<f64>,
    mixed: Vec<f64>,
    consensus: Option<Consensus>,
    /// What each agent shares with each neighbour every step (its state
    /// and fingerprint when the neighbours' inputs hold them, its action
    /// for their critics).
    traffic: StepTraffic,
    step_floats: usize,
}

/// The values agent i shares with each neighbour per step for inputs of
/// `kind`: its state and fingerprint when their inputs hold them, and its
/// action, which their critics read.
fn shared_floats(env: &impl MultiAgentEnv, kind: InputKind) -> (usize, &'static str) {
    match kind {
        InputKind::Own => (1, "action"),
        InputKind::WithNeighbours => (env.obs_dim(0) + 1, "state, action"),
        InputKind::WithFingerprints => (
            env.obs_dim(0) + env.n_actions(0) + 1,
            "state, fingerprint, action",
        ),
    }
}

/// The learning side of the communicating baselines: the team trained
/// through its messages.
struct MsgLearners<E> {
    env: E,
    team: MsgTeam,
    mixer: SpatialReward,
    update: UpdateConfig,
    n_step: usize,
    actions: Vec<usize>,
    rewards: Vec<f64>,
    mixed: Vec<f64>,
    values: Vec<f32>,
}

impl<E: MultiAgentEnv> MsgLearners<E> {
    /// One training episode (SPEC section 5 with the step messages).
    fn train_episode(&mut self, seed: u64, step0: u64) -> Result<TrainedEpisode> {
        self.env.set_train_mode(true);
        self.env.reset(seed)?;
        self.team.begin_episode();
        let (mut total, mut steps) = (0.0, 0u64);
        loop {
            self.team.begin_batch();
            let mut done = false;
            for _ in 0..self.n_step {
                self.team.act(&self.env, &mut self.actions);
                done = self.env.step(&self.actions, &mut self.rewards)?;
                total += self.rewards.iter().sum::<f64>();
                steps += 1;
                self.mixer.apply(&self.rewards, &mut self.mixed);
                self.team.record(&self.actions, &self.mixed, done);
                if done {
                    break;
                }
            }
            if done {
                self.values.fill(0.0);
            } else {
                self.team
                    .bootstrap(&self.env, &mut self.actions, &mut self.values);
            }
            self.team
                .update(&self.values, &self.update)
                .with_context(|| format!("training stopped at step {}", step0 + steps))?;
            if done {
                break;
            }
        }
        Ok(TrainedEpisode {
            seed,
            steps,
            mean_reward: total / steps as f64,
            collided: self.env.collided(),
        })
    }
}

/// The learning side of a run (one per trainer, so the variants' sizes
/// do not matter).
#[allow(clippy::large_enum_variant)]
enum Learn<E> {
    /// Independent learners (IA2C, FPrint, MACACC, ConseNet).
    Independent(Learners<E>),
    /// A team trained through its messages (NeurComm, CommNet, DIAL).
    Message(MsgLearners<E>),
}

impl<E: MultiAgentEnv> Learn<E> {
    fn train_episode(&mut self, seed: u64, step0: u64) -> Result<TrainedEpisode> {
        match self {
            Learn::Independent(l) => l.train_episode(seed, step0),
            Learn::Message(l) => l.train_episode(seed, step0),
        }
    }
}

impl<E> Learn<E> {
    fn params(&self) -> Vec<&[f32]> {
        match self {
            Learn::Independent(l) => l.agents.iter().map(Agent::params).collect(),
            Learn::Message(l) => l.team.params(),
        }
    }

    fn moments(&self) -> Vec<&[f32]> {
        match self {
            Learn::Independent(l) => l
                .agents
                .iter()
                .map(|a| a.optimizer().square_avg())
                .collect(),
            Learn::Message(l) => l.team.moments(),
        }
    }

    fn extras(&self) -> Vec<AgentCheckpoint> {
        match self {
            Learn::Independent(l) => l.agents.iter().map(Agent::checkpoint).collect(),
            Learn::Message(l) => l.team.checkpoints(),
        }
    }

    fn nets(&self) -> TeamNets {
        match self {
            Learn::Independent(l) => {
                TeamNets::Independent(l.agents.iter().map(|a| a.net().clone()).collect())
            }
            Learn::Message(l) => TeamNets::Message(l.team.nets()),
        }
    }

    fn restore(&mut self, params: &[Vec<f32>], moments: &[Vec<f32>], extra: Vec<AgentCheckpoint>) {
        match self {
            Learn::Independent(l) => {
                for (((a, p), m), e) in l.agents.iter_mut().zip(params).zip(moments).zip(extra) {
                    a.params_mut().copy_from_slice(p);
                    a.restore(e, m);
                }
            }
            Learn::Message(l) => l.team.restore(params, moments, extra),
        }
    }

    fn env(&self) -> &E {
        match self {
            Learn::Independent(l) => &l.env,
            Learn::Message(l) => &l.env,
        }
    }

    fn consensus(&self) -> Option<&Consensus> {
        match self {
            Learn::Independent(l) => l.consensus.as_ref(),
            Learn::Message(_) => None,
        }
    }

    /// The per-step traffic counted so far.
    fn traffic(&self) -> StepTraffic {
        let mut t = match self {
            Learn::Independent(l) => l.traffic.clone(),
            Learn::Message(l) => l.team.traffic(),
        };
        let n = self.params().len();
        t.finish(n);
        t
    }

    fn reset_counts(&mut self) {
        match self {
            Learn::Independent(l) => {
                l.traffic = l.traffic.cleared();
                if let Some(c) = &mut l.consensus {
                    c.network.reset_stats();
                }
            }
            Learn::Message(l) => l.team.reset_traffic(),
        }
    }
}

/// The critic consensus of MACACC / ConseNet: settings, the byte-level
/// network between the agents, and the round counter.
struct Consensus {
    settings: Settings,
    network: Network,
    round: u64,
}

impl Consensus {
    /// Every agent encodes its block; the network carries the bytes.
    fn exchange(&mut self, agents: &mut [Agent]) -> Result<()> {
        let (round, settings) = (self.round, self.settings);
        agents
            .par_iter_mut()
            .map(|a| a.consensus_message(round, &settings).map(|_| ()))
            .collect::<Result<Vec<()>, _>>()?;
        self.network.clear();
        // The encoded bytes move into the network (no copy of the ~200 KB
        // full-precision blocks on this sequential path).
        for a in agents.iter_mut() {
            let id = a.id();
            if let Some(buf) = a.outbox() {
                self.network.broadcast_take(id, buf)?;
            }
        }
        self.round += 1;
        Ok(())
    }

    /// Every agent moves its block by what it received.
    fn absorb(&self, agent: &mut Agent) -> Result<()> {
        let inbox = self.network.inbox(agent.id())?;
        Ok(agent.absorb_consensus(self.settings.rule, inbox)?)
    }
}

/// The communication graph of the configuration.
fn comm_graph(kind: GraphKind, n: usize, w: f32) -> Result<CommGraph> {
    let nbrs: Vec<Vec<(usize, f32)>> = (0..n)
        .map(|i| {
            let mut v: Vec<usize> = match kind {
                GraphKind::Chain => [i.checked_sub(1), (i + 1 < n).then_some(i + 1)]
                    .into_iter()
                    .flatten()
                    .collect(),
                GraphKind::Ring => [(i + n - 1) % n, (i + 1) % n]
                    .into_iter()
                    .filter(|&j| j != i)
                    .collect(),
                GraphKind::Complete => (0..n).filter(|&j| j != i).collect(),
            };
            v.sort_unstable();
            v.dedup();
            v.into_iter().map(|j| (j, w)).collect()
        })
        .collect();
    Ok(CommGraph::from_neighbours(nbrs)?)
}

/// The consensus stage an algorithm needs, if any.
fn consensus_stage(cfg: &Config, n: usize) -> Result<Option<Consensus>> {
    let c = &cfg.consensus;
    let eps_c = c
        .eps_c
        .unwrap_or(crate::algo::macacc::reference_eps_c(cfg.env.scenario));
    let Some(rule) = cfg.train.algorithm.consensus_rule(eps_c) else {
        return Ok(None);
    };
    let quantizer = match c.quantize {
        0 => None,
        levels => {
            let range = match c.fixed_range {
                Some(r) => RangeMode::Fixed(r as f32),
                None => RangeMode::InfNorm,
            };
            Some(Quantizer::with_range(levels, range)?)
        }
    };
    Ok(Some(Consensus {
        settings: Settings {
            rule,
            quantizer,
            coding: c.coding,
        },
        network: Network::new(comm_graph(c.graph, n, c.weight as f32)?),
        round: 0,
    }))
}

/// What one training episode produced.
#[derive(Debug, Clone, Copy)]
struct TrainedEpisode {
    seed: u64,
    steps: u64,
    mean_reward: f64,
    collided: bool,
}

impl<E: MultiAgentEnv> Learners<E> {
    /// One training episode from the environment's initial condition `seed`;
    /// `step0` is the global step count before it (for error messages).
    fn train_episode(&mut self, seed: u64, step0: u64) -> Result<TrainedEpisode> {
        self.env.set_train_mode(true);
        self.env.reset(seed)?;
        self.agents.iter_mut().for_each(Agent::begin_episode);
        self.inputs.reset_fingerprints();
        let (mut total, mut steps) = (0.0, 0u64);
        loop {
            self.agents.iter_mut().for_each(Agent::begin_batch);
            let mut done = false;
            for _ in 0..self.n_step {
                self.inputs.observe(&self.env);
                // Agents act in parallel: each touches only its own state.
                // The critics run over the whole batch in the update (no
                // step of the rollout reads a value).
                let inputs = &self.inputs;
                self.agents
                    .par_iter_mut()
                    .zip(self.actions.par_iter_mut())
                    .for_each(|(agent, a)| *a = agent.act(inputs.row(agent.id())));
                for (nbrs, nb) in self.neighbors.iter().zip(self.nbr_actions.iter_mut()) {
                    neighbour_actions(nbrs, &self.actions, nb);
                }
                for agent in &self.agents {
                    self.inputs.set_fingerprint(agent.id(), agent.probs());
                }
                done = self.env.step(&self.actions, &mut self.rewards)?;
                total += self.rewards.iter().sum::<f64>();
                steps += 1;
                self.mixer.apply(&self.rewards, &mut self.mixed);
                for (i, agent) in self.agents.iter_mut().enumerate() {
                    agent.record(
                        self.actions[i],
                        &self.nbr_actions[i],
                        self.mixed[i] as f32,
                        done,
                    );
                }
                if done {
                    break;
                }
            }
            // Bootstrap from the next observation unless the episode ended:
            // actions sampled for it here, values in the update.
            if !done {
                self.inputs.observe(&self.env);
                let inputs = &self.inputs;
                self.agents
                    .par_iter_mut()
                    .zip(self.actions.par_iter_mut())
                    .for_each(|(agent, a)| *a = agent.peek_act(inputs.row(agent.id())));
            }
            self.update_all(done)
                .with_context(|| format!("training stopped at step {}", step0 + steps))?;
            if done {
                break;
            }
        }
        self.traffic.add_uniform_steps(steps, self.step_floats);
        Ok(TrainedEpisode {
            seed,
            steps,
            mean_reward: total / steps as f64,
            collided: self.env.collided(),
        })
    }
}

impl<E> Learners<E> {
    /// Every agent's A2C update of the batch, with the consensus round of
    /// MACACC (messages of the pre-update blocks, eq. 8) or ConseNet
    /// (messages of the post-update blocks). Each agent changes only
    /// itself, so the order (and the thread count) cannot change the result.
    fn update_all(&mut self, done: bool) -> Result<()> {
        let update = self.update;
        let (actions, neighbors) = (&self.actions, &self.neighbors);
        // The bootstrap reads the neighbours' actions sampled for the next
        // observation (`nb`: the agent's own buffer, free after the rollout).
        let local = |a: &mut Agent, nb: &mut Vec<usize>| {
            neighbour_actions(&neighbors[a.id()], actions, nb);
            a.update((!done).then_some(nb.as_slice()), &update)
                .map(|_| ())
        };
        // Each agent's step copies refresh on its own thread right after
        // its last change, while its parameters are in that core's cache.
        let refresh = |a: &mut Agent| a.prepare_steps();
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
                    .collect::<Result<Vec<()>>>()?;
            }
            Some(c) => {
                self.agents
                    .par_iter_mut()
                    .zip(self.nbr_actions.par_iter_mut())
                    .map(|(a, nb)| local(a, nb))
                    .collect::<Result<Vec<()>, _>>()?;
                c.exchange(&mut self.agents)?;
                let c = &*c;
                self.agents
                    .par_iter_mut()
                    .map(|a| {
                        c.absorb(a)?;
                        refresh(a);
                        Ok(())
                    })
                    .collect::<Result<Vec<()>>>()?;
            }
        }
        Ok(())
    }
}

/// The trainer of every algorithm: the learners, the greedy tests queued
/// behind them, the curve and the communication accounting.
pub struct Trainer<E: MultiAgentEnv> {
    cfg: Config,
    algorithm: Algorithm,
    learn: Learn<E>,
    tests: TestPool<E>,
    /// Finished test rows waiting for an earlier episode's row.
    early: Vec<EpisodeRow>,
    step: u64,
    episode: u64,
    rows: Vec<EpisodeRow>,
    /// Communication counted before the checkpoint this run resumed from.
    comm_base: Option<CommReport>,
    step_base: Option<StepTraffic>,
}

/// `comm.json`: the parameter messages of the consensus algorithms (empty
/// for the others) and every algorithm's per-step messages.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct CommFile {
    #[serde(flatten)]
    pub params: CommReport,
    pub step_messages: StepTraffic,
    /// All bytes sent (parameter and step messages) per agent per training
    /// environment step.
    pub total_bytes_per_agent_per_step: f64,
}

/// The sum of two accounting reports of the same graph.
fn merge_reports(a: &CommReport, b: &CommReport) -> CommReport {
    let mut out = a.clone();
    for (x, y) in out.per_agent.iter_mut().zip(&b.per_agent) {
        x.messages_sent += y.messages_sent;
        x.bytes_sent += y.bytes_sent;
        x.parameters_sent += y.parameters_sent;
        x.messages_received += y.messages_received;
        x.bytes_received += y.bytes_received;
    }
    for (x, y) in out.per_link.iter_mut().zip(&b.per_link) {
        x.messages += y.messages;
        x.bytes += y.bytes;
        x.parameters += y.parameters;
    }
    out.total_bits += b.total_bits;
    out.total_bytes += b.total_bytes;
    out.parameters_sent += b.parameters_sent;
    out.full_precision_bits += b.full_precision_bits;
    out.messages += b.messages;
    let ratio = |n: u64, d: u64| if d == 0 { 0.0 } else { n as f64 / d as f64 };
    out.bits_per_parameter = ratio(out.total_bits, out.parameters_sent);
    out.fraction_of_full_precision = ratio(out.total_bits, out.full_precision_bits);
    out
}

impl<E: MultiAgentEnv + Clone + Send + 'static> Trainer<E> {
    /// A fresh run: every agent initialised from its own seeded RNG.
    /// `cfg` must be validated and [`Config::resolved`].
    pub fn new(cfg: Config, env: E) -> Result<Self> {
        let algorithm = cfg.train.algorithm;
        let t = &cfg.train;
        let opt = RmsPropConfig {
            lr: t.lr,
            alpha: t.rmsprop_alpha,
            eps: t.rmsprop_eps,
        };
        let n_step = cfg.env.n_step;
        let n = env.n_agents();
        let neighbors: Vec<Vec<usize>> = (0..n).map(|i| env.neighbors(i).to_vec()).collect();
        let mixer = SpatialReward::new(
            &env,
            t.coop_gamma
                .unwrap_or(algorithm.reference_coop_gamma(cfg.env.scenario)),
            t.reward_norm.unwrap_or(algorithm.reference_reward_norm()),
        );
        let update = UpdateConfig {
            gamma: t.gamma as f32,
            coefs: A2cCoefs {
                entropy: t.entropy_coef,
                value: t.value_coef,
            },
            max_grad_norm: t.max_grad_norm as f32,
        };
        if let Some(kind) = algorithm.msg_kind() {
            if kind == crate::algo::msgnet::MsgKind::Dial && t.n_fc < env.n_actions(0) {
                bail!(
                    "DIAL adds the previous action as a one-hot to the {}-wide encoding: n_fc must be at least the {} actions",
                    t.n_fc,
                    env.n_actions(0)
                );
            }
            let nets = msg_nets(kind, &env, t.n_fc, t.n_lstm);
            let seed = t.seed;
            let team = MsgTeam::new(nets.clone(), &env, |i| agent_seed(seed, i), n_step, opt);
            let params = team.params().into_iter().map(<[f32]>::to_vec).collect();
            let greedy = greedy_team(algorithm, &env, TeamNets::Message(nets), params);
            let learn = Learn::Message(MsgLearners {
                team,
                mixer,
                update,
                n_step,
                actions: vec![0; n],
                rewards: vec![0.0; n],
                mixed: vec![0.0; n],
                values: vec![0.0; n],
                env: env.clone(),
            });
            return Ok(Self::assemble(cfg, learn, Tester { env, team: greedy }));
        }
        let nets = agent_nets(algorithm, &env, t.n_fc, t.n_lstm);
        let agents: Vec<Agent> = nets
            .iter()
            .enumerate()
            .map(|(i, net)| Agent::new(i, net.clone(), agent_seed(t.seed, i), n_step, opt))
            .collect();
        let params = agents.iter().map(|a| a.params().to_vec()).collect();
        let kind = algorithm.input_kind();
        let team = GreedyTeam::new(&env, kind, nets.clone(), params);
        let (step_floats, what) = shared_floats(&env, kind);
        let learn = Learners {
            traffic: StepTraffic::new(&neighbors, what.into(), step_floats),
            step_floats,
            inputs: JointInputs::new(&env, kind),
            nbr_actions: neighbors.iter().map(|nb| vec![0; nb.len()]).collect(),
            neighbors,
            agents,
            mixer,
            update,
            n_step,
            actions: vec![0; n],
            rewards: vec![0.0; n],
            mixed: vec![0.0; n],
            consensus: consensus_stage(&cfg, n)?,
            env: env.clone(),
        };
        Ok(Self::assemble(
            cfg,
            Learn::Independent(learn),
            Tester { env, team },
        ))
    }

    fn assemble(cfg: Config, learn: Learn<E>, tester: Tester<E>) -> Self {
        Trainer {
            tests: TestPool::new(tester, rayon::current_num_threads()),
            learn,
            early: Vec::new(),
            step: 0,
            episode: 0,
            rows: Vec::new(),
            comm_base: None,
            step_base: None,
            algorithm: cfg.train.algorithm,
            cfg,
        }
    }

    /// The parameter-message accounting so far (consensus algorithms only).
    pub fn comm_report(&self) -> Option<CommReport> {
        let now = self.learn.consensus()?.network.stats().report();
        Some(match &self.comm_base {
            Some(base) => merge_reports(base, &now),
            None => now,
        })
    }

    /// The per-step message accounting so far.
    pub fn step_traffic(&self) -> StepTraffic {
        let now = self.learn.traffic();
        match &self.step_base {
            Some(base) => base.merged(&now, self.params().len()),
            None => now,
        }
    }

    /// Everything `comm.json` reports.
    pub fn comm_file(&self) -> CommFile {
        let params = self
            .comm_report()
            .unwrap_or_else(|| crate::comm::CommStats::new().report());
        let step_messages = self.step_traffic();
        let d = (self.params().len() as u64 * step_messages.env_steps) as f64;
        let bytes = params.total_bytes + step_messages.forward_bytes + step_messages.gradient_bytes;
        CommFile {
            total_bytes_per_agent_per_step: if d > 0.0 { bytes as f64 / d } else { 0.0 },
            params,
            step_messages,
        }
    }

    /// Training steps done.
    pub fn step(&self) -> u64 {
        self.step
    }
    /// Episodes done.
    pub fn episode(&self) -> u64 {
        self.episode
    }
    /// The training curve so far.
    pub fn rows(&self) -> &[EpisodeRow] {
        &self.rows
    }
    /// The run's configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }
    /// Whether the configured number of steps is done.
    pub fn finished(&self) -> bool {
        self.step >= self.cfg.train.steps
    }

    /// Train one episode, queue its greedy test, and return the test rows
    /// completed since the last call, in episode order (tests run on
    /// whichever thread is free; see `train/tester.rs`).
    pub fn advance(&mut self) -> Result<Vec<EpisodeRow>> {
        let seed = training_seed(self.cfg.train.seed, self.episode);
        let (learn, step0) = (&mut self.learn, self.step);
        // On a pool thread, so that the rollout's parallel loops start
        // from a worker rather than from outside the pool.
        let trained = rayon::scope(|_| learn.train_episode(seed, step0))?;
        self.step += trained.steps;
        self.episode += 1;
        let done = self
            .tests
            .submit(trained, self.step, self.episode, &self.learn.params())?;
        Ok(self.collect(done))
    }

    /// Append finished rows to the curve in episode order; returns those
    /// appended.
    fn collect(&mut self, done: Vec<EpisodeRow>) -> Vec<EpisodeRow> {
        self.early.extend(done);
        self.early.sort_by_key(|r| r.episode);
        let mut out = Vec::new();
        while let Some(r) = self.early.first()
            && r.episode == (self.rows.len() + out.len()) as u64 + 1
        {
            out.push(self.early.remove(0));
        }
        self.rows.extend_from_slice(&out);
        out
    }

    /// Run the queued greedy tests and return their rows (episode order).
    pub fn flush(&mut self) -> Result<Vec<EpisodeRow>> {
        let done = self.tests.finish()?;
        let out = self.collect(done);
        debug_assert!(self.early.is_empty());
        Ok(out)
    }

    /// One training episode and its test episode, in order.
    pub fn run_episode(&mut self) -> Result<EpisodeRow> {
        self.flush()?;
        self.advance()?;
        self.flush()?.pop().context("no episode was trained")
    }

    /// Every agent's parameters.
    pub fn params(&self) -> Vec<&[f32]> {
        self.learn.params()
    }

    /// A greedy copy of the current policies (for evaluation).
    pub fn greedy_team(&self) -> GreedyTeam {
        let params = self.params().into_iter().map(<[f32]>::to_vec).collect();
        greedy_team(self.algorithm, self.learn.env(), self.nets(), params)
    }

    /// Every agent's network.
    pub fn nets(&self) -> TeamNets {
        self.learn.nets()
    }

    /// The complete training state as a checkpoint file (the pending test
    /// runs first, so the curve is complete).
    pub fn checkpoint(&mut self) -> Result<TensorFile> {
        self.flush()?;
        let nets = self.nets();
        let layouts = nets.layouts();
        let mut f = TensorFile::default();
        insert_tensors(&mut f, "model.", &layouts, &self.params());
        insert_tensors(&mut f, "optimizer.", &layouts, &self.learn.moments());
        let extra = self.learn.extras();
        let m = &mut f.metadata;
        m.insert("format".into(), CHECKPOINT_FORMAT.into());
        m.insert("version".into(), CHECKPOINT_VERSION.into());
        m.insert("algorithm".into(), self.algorithm.name().into());
        m.insert("step".into(), self.step.to_string());
        m.insert("episode".into(), self.episode.to_string());
        m.insert("agents".into(), serde_json::to_string(&extra)?);
        m.insert("config".into(), self.cfg.to_toml());
        m.insert("curve".into(), curve_csv(&self.rows));
        if let (Some(r), Some(c)) = (self.comm_report(), self.learn.consensus()) {
            m.insert("comm".into(), serde_json::to_string(&r)?);
            m.insert("round".into(), c.round.to_string());
        }
        m.insert(
            "steps_comm".into(),
            serde_json::to_string(&self.step_traffic())?,
        );
        Ok(f)
    }

    /// Continue from a checkpoint written by [`Trainer::checkpoint`] of a
    /// run with the same configuration (apart from `train.steps`).
    pub fn restore(&mut self, f: &TensorFile) -> Result<()> {
        if f.meta("format")? != CHECKPOINT_FORMAT {
            bail!("not a macacc checkpoint");
        }
        if f.meta("version")? != CHECKPOINT_VERSION {
            bail!(
                "checkpoint version {} is not supported (this build reads {CHECKPOINT_VERSION})",
                f.meta("version")?
            );
        }
        let alg = f.meta("algorithm")?;
        if alg != self.algorithm.name() {
            bail!(
                "the checkpoint is from algorithm `{alg}`, the run is configured for `{}`",
                self.algorithm
            );
        }
        let nets = self.nets();
        let layouts = nets.layouts();
        let params = extract_tensors(f, "model.", &layouts)?;
        let moments = extract_tensors(f, "optimizer.", &layouts)?;
        let extra: Vec<AgentCheckpoint> = serde_json::from_str(f.meta("agents")?)
            .context("corrupt agent state in the checkpoint")?;
        if extra.len() != layouts.len() {
            bail!(
                "the checkpoint has {} agents, the run has {}",
                extra.len(),
                layouts.len()
            );
        }
        let bad = |k: &str| anyhow::anyhow!("corrupt `{k}` in the checkpoint");
        self.step = f.meta("step")?.parse().map_err(|_| bad("step"))?;
        self.episode = f.meta("episode")?.parse().map_err(|_| bad("episode"))?;
        self.rows = parse_curve(f.meta("curve")?)?;
        if self.rows.len() as u64 != self.episode {
            bail!(
                "the checkpoint's curve has {} rows for {} episodes",
                self.rows.len(),
                self.episode
            );
        }
        self.learn.restore(&params, &moments, extra);
        self.early.clear();
        self.learn.reset_counts();
        // Checkpoints written before per-step accounting existed lack it.
        self.step_base = match f.metadata.get("steps_comm") {
            Some(text) => {
                Some(serde_json::from_str(text).context("corrupt `steps_comm` in the checkpoint")?)
            }
            None => None,
        };
        if let Learn::Independent(Learners {
            consensus: Some(c), ..
        }) = &mut self.learn
        {
            let text = f.meta("comm")?;
            self.comm_base =
                Some(serde_json::from_str(text).context("corrupt `comm` in the checkpoint")?);
            // Rounds continue where they were (messages carry the round).
            c.round = f.meta("round")?.parse().map_err(|_| bad("round"))?;
        }
        Ok(())
    }
}

/// What `macacc train` does with a run directory.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub dir: PathBuf,
    /// Continue the run in `dir` instead of starting a new one.
    pub resume: bool,
    /// With `resume`: a new total number of steps.
    pub steps: Option<u64>,
}

/// Called after every episode (progress display).
pub trait Observer {
    fn episode(&mut self, row: &EpisodeRow, total_steps: u64);
}

impl Observer for () {
    fn episode(&mut self, _: &EpisodeRow, _: u64) {}
}

fn write_checkpoint<E: MultiAgentEnv + Clone + Send + 'static>(
    t: &mut Trainer<E>,
    dir: &Path,
) -> Result<()> {
    t.checkpoint()?.save(&dir.join(CHECKPOINT_FILE))?;
    write_atomic(&dir.join(CURVE_FILE), curve_csv(t.rows()).as_bytes())
}

/// Train on the CACC platoon into a run directory: a new run from `cfg`
/// (validated), or with `opts.resume` the run already in `opts.dir`.
pub fn train_cacc(
    cfg: Option<Config>,
    opts: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<Trainer<CaccEnv>> {
    let dir = &opts.dir;
    let (cfg, checkpoint) = if opts.resume {
        let ck_path = dir.join(CHECKPOINT_FILE);
        if !ck_path.exists() {
            bail!(
                "no checkpoint to resume from: {} does not exist",
                ck_path.display()
            );
        }
        let f = TensorFile::load(&ck_path)?;
        let mut cfg = Config::from_toml(
            f.meta("config")?,
            &format!("stored in {}", ck_path.display()),
        )?;
        if let Some(s) = opts.steps {
            cfg.train.steps = s;
        }
        (cfg, Some(f))
    } else {
        let cfg = cfg.context("a new run needs a configuration")?.resolved();
        if dir.join(CHECKPOINT_FILE).exists() || dir.join(MODEL_FILE).exists() {
            bail!(
                "{} already holds a run; continue it with --resume {} or choose another --output",
                dir.display(),
                dir.display()
            );
        }
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        (cfg, None)
    };
    write_atomic(&dir.join(CONFIG_FILE), cfg.to_toml().as_bytes())?;
    let env = CaccEnv::new(&cfg.env);
    let mut t = Trainer::new(cfg, env)?;
    if let Some(f) = &checkpoint {
        t.restore(f).with_context(|| {
            format!("cannot resume from {}", dir.join(CHECKPOINT_FILE).display())
        })?;
    }
    let every = t.config().train.checkpoint_every;
    let total = t.config().train.steps;
    let mut last_ckpt = t.step();
    while !t.finished() {
        match t.advance() {
            Ok(rows) => rows.iter().for_each(|r| observer.episode(r, total)),
            Err(e) => {
                return Err(e.context(format!(
                    "the last good checkpoint (step {last_ckpt}) is in {}",
                    dir.join(CHECKPOINT_FILE).display()
                )));
            }
        }
        if t.step() - last_ckpt >= every && !t.finished() {
            t.flush()?.iter().for_each(|r| observer.episode(r, total));
            write_checkpoint(&mut t, dir)?;
            last_ckpt = t.step();
        }
    }
    t.flush()?.iter().for_each(|r| observer.episode(r, total));
    write_checkpoint(&mut t, dir)?;
    write_atomic(
        &dir.join(COMM_FILE),
        serde_json::to_string_pretty(&t.comm_file())?.as_bytes(),
    )?;
    let nets = t.nets();
    save_model(
        &dir.join(MODEL_FILE),
        t.algorithm,
        &nets.layouts(),
        &t.params(),
    )?;
    Ok(t)
}

mod tester;
use tester::{TestPool, Tester};

#[cfg(test)]
mod tests;
