//! What a team of agents shares each step: the per-agent inputs built from
//! the environment (with the fingerprints of SPEC section 2), and the greedy
//! joint policy used by test episodes, evaluation and `simulate --policy`.

use super::agent::GreedyAgent;
use super::msgteam::MsgGreedy;
use super::net::AgentNet;
use crate::env::obs::{InputKind, input_dim, write_input};
use crate::env::{EnvError, MultiAgentEnv};

/// Every agent's input row at the current step.
#[derive(Debug, Clone)]
pub struct JointInputs {
    kind: InputKind,
    rows: Vec<Vec<f64>>,
    /// Each agent's action probabilities of the previous step.
    fingerprints: Vec<Vec<f64>>,
}

impl JointInputs {
    /// Buffers for `env`'s agents.
    pub fn new(env: &impl MultiAgentEnv, kind: InputKind) -> Self {
        let n = env.n_agents();
        let mut s = JointInputs {
            kind,
            rows: (0..n).map(|i| vec![0.0; input_dim(env, i, kind)]).collect(),
            fingerprints: (0..n).map(|i| vec![0.0; env.n_actions(i)]).collect(),
        };
        s.reset_fingerprints();
        s
    }

    /// Episode start: fingerprints are uniform (SPEC section 2).
    pub fn reset_fingerprints(&mut self) {
        for f in &mut self.fingerprints {
            let uniform = 1.0 / f.len() as f64;
            f.fill(uniform);
        }
    }

    /// Build every agent's input from the environment's current step.
    pub fn observe(&mut self, env: &impl MultiAgentEnv) {
        for (i, row) in self.rows.iter_mut().enumerate() {
            write_input(env, i, self.kind, &self.fingerprints, row);
        }
    }

    /// Agent `i`'s input.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.rows[i]
    }

    /// Agent `i`'s fingerprint for the next step.
    pub fn set_fingerprint(&mut self, i: usize, probs: &[f32]) {
        for (f, &p) in self.fingerprints[i].iter_mut().zip(probs) {
            *f = p as f64;
        }
    }
}

/// Write the actions of `nbrs` (in neighbour order) into `out`.
pub fn neighbour_actions(nbrs: &[usize], actions: &[usize], out: &mut [usize]) {
    for (o, &j) in out.iter_mut().zip(nbrs) {
        *o = actions[j];
    }
}

/// The greedy joint policy: every agent takes its argmax action.
#[derive(Debug, Clone)]
pub struct GreedyTeam {
    inner: Inner,
}

#[derive(Debug, Clone)]
enum Inner {
    /// Independent policies on their inputs.
    Independent {
        agents: Vec<GreedyAgent>,
        inputs: JointInputs,
    },
    /// Policies that exchange step messages (NeurComm, CommNet, DIAL).
    Message(MsgGreedy),
}

impl GreedyTeam {
    /// A team from networks and their parameters (one per agent).
    pub fn new(
        env: &impl MultiAgentEnv,
        kind: InputKind,
        nets: Vec<AgentNet>,
        params: Vec<Vec<f32>>,
    ) -> Self {
        let agents = nets
            .into_iter()
            .zip(params)
            .map(|(n, p)| GreedyAgent::new(n, p))
            .collect();
        GreedyTeam {
            inner: Inner::Independent {
                agents,
                inputs: JointInputs::new(env, kind),
            },
        }
    }

    /// A team of message-passing policies.
    pub fn message(team: MsgGreedy) -> Self {
        GreedyTeam {
            inner: Inner::Message(team),
        }
    }

    /// Refresh every agent's parameters (same shapes).
    pub fn set_params(&mut self, params: &[&[f32]]) {
        match &mut self.inner {
            Inner::Independent { agents, .. } => {
                for (g, p) in agents.iter_mut().zip(params) {
                    g.set_params(p);
                }
            }
            Inner::Message(t) => t.set_params(params),
        }
    }

    /// Episode start.
    pub fn reset(&mut self) {
        match &mut self.inner {
            Inner::Independent { agents, inputs } => {
                agents.iter_mut().for_each(GreedyAgent::reset);
                inputs.reset_fingerprints();
            }
            Inner::Message(t) => t.reset(),
        }
    }

    /// Choose every agent's action for the environment's current step.
    pub fn choose(&mut self, env: &impl MultiAgentEnv, actions: &mut [usize]) {
        let (agents, inputs) = match &mut self.inner {
            Inner::Independent { agents, inputs } => (agents, inputs),
            Inner::Message(t) => return t.choose(env, actions),
        };
        inputs.observe(env);
        for (i, (agent, a)) in agents.iter_mut().zip(actions.iter_mut()).enumerate() {
            *a = agent.act(inputs.row(i));
        }
        for (i, agent) in agents.iter().enumerate() {
            inputs.set_fingerprint(i, agent.probs());
        }
    }
}

/// Result of one greedy episode in test mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    /// Mean over steps of the global (summed over agents) reward.
    pub reward: f64,
    pub steps: usize,
    pub collided: bool,
}

/// Run one greedy test-mode episode from the environment's seeded initial
/// condition `seed`, calling `on_step` after every step (for metrics).
pub fn greedy_episode<E: MultiAgentEnv>(
    env: &mut E,
    team: &mut GreedyTeam,
    seed: u64,
    mut on_step: impl FnMut(&E),
) -> Result<EpisodeOutcome, EnvError> {
    env.set_train_mode(false);
    env.reset(seed)?;
    team.reset();
    on_step(env);
    let n = env.n_agents();
    let mut actions = vec![0; n];
    let mut rewards = vec![0.0; n];
    let (mut total, mut steps) = (0.0, 0);
    loop {
        team.choose(env, &mut actions);
        let done = env.step(&actions, &mut rewards)?;
        total += rewards.iter().sum::<f64>();
        steps += 1;
        on_step(env);
        if done {
            break;
        }
    }
    Ok(EpisodeOutcome {
        reward: total / steps as f64,
        steps,
        collided: env.collided(),
    })
}
