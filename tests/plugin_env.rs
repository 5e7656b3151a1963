//! The plug-in point of the learner abstraction: a small environment that
//! is not the platoon (an irregular neighbour graph, agents with different
//! observation lengths and action counts), defined here with nothing but
//! the public `MultiAgentEnv` interface, trains every algorithm of the
//! paper with no change to `src/algo`, and every one of them improves.
//!
//! The game: at every step each agent is shown a target action (a one-hot
//! over its own actions, followed by `i % 3` constant features) and is
//! paid 1 for taking it. A policy that ignores its observation earns about
//! 1 / n_actions per agent and step; one that reads it earns 1.

use macacc::algo::Algorithm;
use macacc::algo::team::greedy_episode;
use macacc::config::Config;
use macacc::env::{EnvError, MultiAgentEnv, check_actions};
use macacc::train::Trainer;
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// A cycle 0-1-3-2-0 with a tail 3-4.
const EDGES: [(usize, usize); 5] = [(0, 1), (0, 2), (1, 3), (2, 3), (3, 4)];
const ACTIONS: [usize; 5] = [2, 3, 2, 3, 4];
const STEPS: usize = 20;

#[derive(Clone)]
struct MatchGame {
    nbrs: Vec<Vec<usize>>,
    dist: Vec<Vec<usize>>,
    targets: Vec<usize>,
    rng: Xoshiro256PlusPlus,
    t: usize,
}

impl MatchGame {
    fn new() -> Self {
        let n = ACTIONS.len();
        let mut nbrs = vec![Vec::new(); n];
        for &(a, b) in &EDGES {
            nbrs[a].push(b);
            nbrs[b].push(a);
        }
        nbrs.iter_mut().for_each(|v| v.sort_unstable());
        // Breadth-first graph distances.
        let dist = (0..n)
            .map(|s| {
                let mut d = vec![usize::MAX; n];
                d[s] = 0;
                let mut queue = std::collections::VecDeque::from([s]);
                while let Some(u) = queue.pop_front() {
                    for &v in &nbrs[u] {
                        if d[v] == usize::MAX {
                            d[v] = d[u] + 1;
                            queue.push_back(v);
                        }
                    }
                }
                d
            })
            .collect();
        MatchGame {
            nbrs,
            dist,
            targets: vec![0; n],
            rng: Xoshiro256PlusPlus::seed_from_u64(0),
            t: 0,
        }
    }

    fn draw_targets(&mut self) {
        for (i, t) in self.targets.iter_mut().enumerate() {
            *t = self.rng.random_range(0..ACTIONS[i]);
        }
    }
}

impl MultiAgentEnv for MatchGame {
    fn n_agents(&self) -> usize {
        ACTIONS.len()
    }
    fn n_actions(&self, i: usize) -> usize {
        ACTIONS[i]
    }
    fn obs_dim(&self, i: usize) -> usize {
        ACTIONS[i] + i % 3
    }
    fn neighbors(&self, i: usize) -> &[usize] {
        &self.nbrs[i]
    }
    fn distance(&self, i: usize, j: usize) -> usize {
        self.dist[i][j]
    }
    fn episode_steps(&self) -> usize {
        STEPS
    }
    fn t(&self) -> usize {
        self.t
    }
    fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        self.rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        self.t = 0;
        self.draw_targets();
        Ok(())
    }
    fn set_train_mode(&mut self, _: bool) {}
    fn step(&mut self, actions: &[usize], rewards: &mut [f64]) -> Result<bool, EnvError> {
        check_actions(self, actions)?;
        if self.t >= STEPS {
            return Err(EnvError::EpisodeOver);
        }
        for ((r, &a), &target) in rewards.iter_mut().zip(actions).zip(&self.targets) {
            *r = if a == target { 1.0 } else { 0.0 };
        }
        self.t += 1;
        self.draw_targets();
        Ok(self.t >= STEPS)
    }
    fn observe(&self, i: usize, out: &mut [f64]) {
        out.fill(0.5);
        out[..ACTIONS[i]].fill(0.0);
        out[self.targets[i]] = 1.0;
    }
}

/// Mean per-step global reward of the greedy policy over 20 fixed seeds.
fn greedy_reward(t: &Trainer) -> f64 {
    let mut env = MatchGame::new();
    let mut policy = t.greedy();
    let total: f64 = (0..20u64)
        .map(|s| {
            greedy_episode(&mut env, &mut *policy, 1000 + s, |_| {})
                .unwrap()
                .reward
        })
        .sum();
    total / 20.0
}

#[test]
fn every_algorithm_learns_the_matching_game() {
    // The expected reward of ignoring the observation: sum of 1/n_actions.
    let blind: f64 = ACTIONS.iter().map(|&n| 1.0 / n as f64).sum();
    let mut report = Vec::new();
    for &alg in Algorithm::ALL {
        let mut cfg = Config::default();
        cfg.env.n_step = 10;
        cfg.train.algorithm = alg;
        cfg.train.steps = 20_000;
        cfg.train.seed = 1;
        cfg.train.lr = 5e-3;
        cfg.train.entropy_coef = Some(0.01);
        cfg.train.n_fc = 16;
        cfg.train.n_lstm = 16;
        cfg.train.coop_gamma = Some(0.0);
        cfg.train.reward_norm = Some(1.0);
        let cfg = cfg.resolved();
        let mut t = Trainer::new(cfg, MatchGame::new()).unwrap();
        let before = greedy_reward(&t);
        while !t.finished() {
            t.advance().unwrap();
        }
        t.flush().unwrap();
        let after = greedy_reward(&t);
        report.push(format!("{alg}: {before:.2} -> {after:.2}"));
        eprintln!("{}", report.last().unwrap());
        // 5 agents: perfect play earns 5, blind play about 1.92.
        assert!(
            after > blind + 1.0 && after > before + 1.0,
            "{alg} did not learn: {before:.2} -> {after:.2} (blind {blind:.2}); {report:?}"
        );
    }
    eprintln!("{report:?}");
}
