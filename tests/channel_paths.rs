//! Every message path through the V2V channel (issue 27), checked on
//! cases whose outcome is known without the code under test:
//!
//! - a channel that loses and delays nothing, but is simulated (a
//!   non-default `[channel]` table), trains every algorithm to the same
//!   bits as the perfect channel, which is not simulated: the relays,
//!   the consensus inbox and the gradient gate add nothing when every
//!   message arrives;
//! - the neighbours' states in an agent's input: with a delay of one step
//!   they are exactly the neighbours' observations of the step before;
//!   with total loss they are zeros (and the age input says "nothing");
//! - consensus with every message lost equals the same team with
//!   `eps_c = 0` bit for bit (eq. 8's sum over no arrivals is zero).

use macacc::algo::inputs::{AGE_SCALE, InputKind, JointInputs};
use macacc::algo::team::ChannelSpec;
use macacc::comm::channel::{ChannelConfig, Loss};
use macacc::config::Config;
use macacc::env::MultiAgentEnv;
use macacc::env::cacc::CaccEnv;
use macacc::train::Trainer;

fn config(text: &str) -> Config {
    Config::from_toml(text, "test").unwrap().resolved()
}

/// Every agent's parameters after `episodes` training episodes.
fn train(cfg: Config, episodes: usize) -> Vec<Vec<f32>> {
    let env = CaccEnv::new(&cfg.env);
    let mut t = Trainer::without_tests(cfg, Box::new(env)).unwrap();
    for _ in 0..episodes {
        t.advance().unwrap();
    }
    t.params().iter().map(|p| p.to_vec()).collect()
}

const ALGOS: [&str; 7] = [
    "ia2c",
    "fprint",
    "consensus",
    "neurcomm",
    "commnet",
    "dial",
    "macacc",
];

#[test]
fn a_simulated_channel_that_loses_nothing_gives_the_perfect_channels_bits() {
    for algo in ALGOS {
        let base = format!("[train]\nalgorithm = \"{algo}\"\nsteps = 1200\n");
        let perfect = train(config(&base), 2);
        // Simulated (not the default table) but lossless, undelayed and
        // unlimited: every message arrives in its own step.
        let lossless = train(
            config(&format!(
                "{base}[channel]\nloss = {{ model = \"independent\", p = 0.0 }}\n"
            )),
            2,
        );
        assert_eq!(
            perfect, lossless,
            "{algo}: a lossless channel changed the update"
        );
        // The same through the channel's simulated path (a queueing medium
        // far faster than anything sent: nothing waits, nothing is lost).
        let queued = train(
            config(&format!(
                "{base}[channel]\nmedium = \"queue\"\nrate_bps = 1e12\n"
            )),
            2,
        );
        assert_eq!(
            perfect, queued,
            "{algo}: a lossless queueing channel changed the update"
        );
        // And QMACACC(1)'s quantized messages through the same channel.
        if algo == "macacc" {
            let q = format!("{base}[consensus]\nquantize = 1\n");
            let lossless_q =
                format!("{q}[channel]\nloss = {{ model = \"independent\", p = 0.0 }}\n");
            assert_eq!(train(config(&q), 2), train(config(&lossless_q), 2));
        }
    }
}

#[test]
fn total_loss_of_the_consensus_messages_is_no_consensus() {
    let lost = "[channel]\nloss = { model = \"independent\", p = 1.0 }\n";
    for (algo, off) in [
        ("macacc", "[consensus]\neps_c = 0.0\n"),
        ("macacc", "[consensus]\neps_c = 0.0\nquantize = 1\n"),
    ] {
        let on = if off.contains("quantize") {
            "[consensus]\nquantize = 1\n"
        } else {
            ""
        };
        let base = format!("[train]\nalgorithm = \"{algo}\"\nsteps = 1200\n");
        let with = train(config(&format!("{base}{on}{lost}")), 2);
        let without = train(config(&format!("{base}{off}{lost}")), 2);
        assert_eq!(with, without, "{algo} {on}: a lost round moved the block");
        // Sanity: with the messages arriving, the consensus does move it.
        let arrive = train(config(&format!("{base}{on}")), 2);
        let plain = train(config(&format!("{base}{off}")), 2);
        assert_ne!(arrive, plain);
    }
}

fn spec(cfg: ChannelConfig) -> ChannelSpec {
    ChannelSpec {
        cfg,
        step_seconds: 0.1,
        round_seconds: 6.0,
    }
}

/// The platoon's agents' observations at the current step.
fn observations(env: &CaccEnv) -> Vec<Vec<f64>> {
    (0..env.n_agents())
        .map(|i| {
            let mut o = vec![0.0; env.obs_dim(i)];
            env.observe(i, &mut o);
            o
        })
        .collect()
}

#[test]
fn neighbour_states_arrive_one_step_late_with_their_age() {
    let cfg = config("");
    let mut env = CaccEnv::new(&cfg.env);
    env.set_train_mode(false);
    env.reset(2000).unwrap();
    let ch = ChannelConfig {
        delay_steps: 1,
        age_input: true,
        ..ChannelConfig::default()
    };
    let mut inputs =
        JointInputs::with_channel(&env, InputKind::WithNeighbours, &spec(ch), 1).unwrap();
    inputs.seed_episode(2000).unwrap();
    let n = env.n_agents();
    let mut prev = observations(&env);
    let mut rewards = vec![0.0; n];
    for t in 0..5 {
        inputs.observe_via_channel(&env).unwrap();
        let now = observations(&env);
        for (i, own) in now.iter().enumerate() {
            let row = inputs.row(i);
            let d = env.obs_dim(i);
            // The agent's own state is its own sensing: never delayed.
            assert_eq!(&row[..d], &own[..]);
            let nbrs = env.neighbors(i).to_vec();
            let mut at = d;
            for &j in &nbrs {
                let dj = env.obs_dim(j);
                let want: Vec<f64> = if t == 0 {
                    vec![0.0; dj]
                } else {
                    prev[j].clone()
                };
                assert_eq!(
                    &row[at..at + dj],
                    &want[..],
                    "t={t} agent {i} neighbour {j}"
                );
                at += dj;
            }
            // One age input per neighbour: 1 before anything arrived,
            // then one step = 1 / AGE_SCALE.
            for k in 0..nbrs.len() {
                let want = if t == 0 { 1.0 } else { 1.0 / AGE_SCALE };
                assert_eq!(row[at + k], want, "t={t} agent {i} age {k}");
            }
            assert_eq!(row.len(), at + nbrs.len());
        }
        prev = now;
        let actions = vec![1; n];
        env.step(&actions, &mut rewards).unwrap();
    }
}

#[test]
fn with_every_state_lost_the_neighbours_read_zeros() {
    let cfg = config("");
    let mut env = CaccEnv::new(&cfg.env);
    env.set_train_mode(false);
    env.reset(2010).unwrap();
    let ch = ChannelConfig {
        loss: Loss::Independent { p: 1.0 },
        ..ChannelConfig::default()
    };
    let mut inputs =
        JointInputs::with_channel(&env, InputKind::WithFingerprints, &spec(ch), 3).unwrap();
    let mut plain = JointInputs::new(&env, InputKind::WithFingerprints);
    let n = env.n_agents();
    let mut rewards = vec![0.0; n];
    for _ in 0..4 {
        inputs.observe_via_channel(&env).unwrap();
        plain.observe(&env);
        for i in 0..n {
            let d = env.obs_dim(i);
            let (row, full) = (inputs.row(i), plain.row(i));
            assert_eq!(row.len(), full.len());
            assert_eq!(&row[..d], &full[..d], "own state");
            // Neighbours' states and fingerprints: all zeros.
            assert!(row[d..].iter().all(|&v| v == 0.0), "agent {i}: {row:?}");
            assert!(full[d..].iter().any(|&v| v != 0.0));
        }
        env.step(&vec![2; n], &mut rewards).unwrap();
    }
}

#[test]
fn evaluation_over_a_channel_checks_the_age_input() {
    // A run trained without age inputs cannot be evaluated with them.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg = config("[train]\nalgorithm = \"ia2c\"\nsteps = 600\n");
    let opts = macacc::train::RunOptions {
        dir: run.clone(),
        resume: false,
        steps: None,
    };
    macacc::train::train_cacc(Some(cfg), &opts, &mut ()).unwrap();
    let rd = macacc::run::RunDir::open(&run).unwrap();
    let req = macacc::eval::request::EvalRequest {
        episodes: Some(2),
        channel: Some(ChannelConfig {
            age_input: true,
            ..ChannelConfig::default()
        }),
        ..Default::default()
    };
    let e = macacc::eval::request::run(&rd, &req)
        .unwrap_err()
        .to_string();
    assert!(e.contains("age_input"), "{e}");
    // Without age inputs it runs, and total loss costs reward or nothing,
    // never panics; the report carries the channel's counts.
    let req = macacc::eval::request::EvalRequest {
        episodes: Some(2),
        channel: Some(ChannelConfig {
            loss: Loss::Independent { p: 1.0 },
            ..ChannelConfig::default()
        }),
        ..Default::default()
    };
    let ev = macacc::eval::request::run(&rd, &req).unwrap();
    let stats = &ev.channel_stats[0];
    let (sent, lost) = stats.per_link.iter().fold((0, 0), |(s, l), x| {
        (s + x.messages_sent, l + x.messages_lost)
    });
    assert!(sent > 0);
    assert_eq!(sent, lost);
}
