//! The plug-in point of the algorithm layer: a made-up algorithm, defined
//! here with nothing but the public traits of `macacc::algo`, chooses its
//! own network (separate actor and critic trunks) and its own consensus
//! block (the *actor's* recurrent layer, which no algorithm of the paper
//! moves), and trains with no change to `src/algo`.
//!
//! What is checked, against values derived here: one batch update of the
//! made-up team equals the same team without its consensus round plus
//! eq. 8's term over the actor block, `eps_c * sum_j w_ij (x_j - x_i)`
//! with every `x` taken before the update (full-precision messages), and
//! leaves every other parameter bit-identical.

use macacc::algo::consensus::Settings;
use macacc::algo::independent::{Independent, IndependentTeam};
use macacc::algo::inputs::InputKind;
use macacc::algo::macacc::Eq8;
use macacc::algo::net::{ConsensusBlock, EncoderDesign, NetDesign, TrunkDesign};
use macacc::algo::team::{Team, TeamSpec};
use macacc::config::Config;
use macacc::env::MultiAgentEnv;
use macacc::env::cacc::CaccEnv;

/// MACACC's network with the consensus over the actor's recurrent layer
/// (or, `agree: false`, no consensus round at all).
#[derive(Debug, Clone, Copy)]
struct ActorAgree {
    agree: bool,
    block: ConsensusBlock,
}

impl Independent for ActorAgree {
    type Rule = Eq8;

    fn input(self) -> InputKind {
        InputKind::WithNeighbours
    }

    fn network(self, i: usize, _n_nbr: usize) -> NetDesign {
        NetDesign {
            encoder: EncoderDesign::Single {
                fc: format!("{i}.fc_a"),
            },
            trunk: TrunkDesign::Separate {
                actor_lstm: format!("{i}.lstm_a"),
                critic_fc: format!("{i}.fc_c"),
                critic_lstm: format!("{i}.lstm_c"),
            },
            actor_head: format!("{i}.actor_head"),
            critic_head: format!("{i}.critic_head"),
        }
    }

    fn consensus(self, spec: &TeamSpec) -> Option<Settings<Eq8>> {
        self.agree.then_some(Settings {
            rule: Eq8 {
                eps_c: spec.consensus.eps_c as f32,
            },
            block: self.block,
            quantizer: None,
            ranges: None,
            coding: spec.consensus.coding,
        })
    }
}

const EPS_C: f64 = 0.05;

fn setup() -> (Config, CaccEnv, TeamSpec) {
    let mut cfg = Config::default();
    cfg.env.vehicles = 3;
    cfg.consensus.eps_c = Some(EPS_C);
    cfg.train.seed = 7;
    let env = CaccEnv::new(&cfg.env);
    let spec = macacc::train::team_spec(&cfg, &env).expect("a valid test configuration");
    (cfg, env, spec)
}

/// One batch of the configuration's length from episode seed 5, then the
/// update.
fn one_update(team: &mut dyn Team, env: &mut CaccEnv, n_step: usize) {
    env.reset(5).expect("reset");
    let n = env.n_agents();
    let (mut actions, mut rewards) = (vec![0; n], vec![0.0; n]);
    team.begin_episode();
    team.begin_batch();
    let mut done = false;
    for _ in 0..n_step {
        team.act(env, &mut actions);
        done = env.step(&actions, &mut rewards).expect("step");
        team.record(&actions, &rewards, done);
        if done {
            break;
        }
    }
    if !done {
        team.bootstrap(env);
    }
    team.update(done).expect("a finite update");
}

#[test]
fn a_made_up_algorithm_moves_the_block_it_names() {
    let (cfg, mut env, spec) = setup();
    let with = ActorAgree {
        agree: true,
        block: ConsensusBlock::ActorLstm,
    };
    let without = ActorAgree {
        agree: false,
        ..with
    };
    let mut a = IndependentTeam::new(with, &env, &spec).expect("a team");
    let mut b = IndependentTeam::new(without, &env, &spec).expect("a team");
    let before: Vec<Vec<f32>> = a.params().iter().map(|p| p.to_vec()).collect();
    assert_eq!(
        before,
        b.params().iter().map(|p| p.to_vec()).collect::<Vec<_>>()
    );
    let n_step = cfg.n_step();
    one_update(&mut a, &mut env, n_step);
    one_update(&mut b, &mut env, n_step);

    let n = env.n_agents();
    // Agent i's block (its actor recurrent layer) as a range of its flat
    // parameters; agents' inputs differ in width, so their blocks start at
    // different offsets but have the same shape.
    let block = |i: usize| {
        let prefix = format!("{i}.lstm_a.");
        let ts: Vec<_> = a.layouts()[i]
            .tensors()
            .iter()
            .filter(|t| t.name.starts_with(&prefix))
            .map(|t| t.range())
            .collect();
        let start = ts.iter().map(|r| r.start).min().expect("a block");
        let end = ts.iter().map(|r| r.end).max().expect("a block");
        start..end
    };
    let mut moved = 0;
    for i in 0..n {
        let layout = a.layouts()[i];
        let (pa, pb) = (a.params()[i], b.params()[i]);
        // The separate critic's tensors exist under the names chosen here.
        assert!(
            layout
                .tensors()
                .iter()
                .any(|t| t.name == format!("{i}.lstm_c.weight_hh"))
        );
        let bi = block(i);
        for k in 0..pa.len() {
            if !bi.contains(&k) {
                assert_eq!(pa[k].to_bits(), pb[k].to_bits(), "agent {i} param {k}");
                continue;
            }
            // Eq. 8 with the pre-update blocks, weights w_ij = 1 on the chain.
            let at = k - bi.start;
            let sum: f64 = env
                .neighbors(i)
                .iter()
                .map(|&j| f64::from(before[j][block(j).start + at]) - f64::from(before[i][k]))
                .sum();
            let expect = f64::from(pb[k]) + EPS_C * sum;
            let got = f64::from(pa[k]);
            assert!(
                (got - expect).abs() <= 1e-6 * (1.0 + expect.abs()),
                "agent {i} param {k}: {got} vs {expect}"
            );
            if sum != 0.0 {
                moved += 1;
            }
        }
    }
    // Orthogonal initialisations differ between agents: the term is not 0.
    assert!(moved > 1000, "only {moved} block values differ");
}

#[test]
fn a_block_the_network_lacks_is_refused_by_name() {
    let (_, env, spec) = setup();
    let wrong = ActorAgree {
        agree: true,
        block: ConsensusBlock::SharedLstm,
    };
    let err = match IndependentTeam::new(wrong, &env, &spec) {
        Ok(_) => panic!("a shared-trunk block on separate trunks was accepted"),
        Err(e) => e,
    };
    assert!(err.contains("SharedLstm"), "{err}");
}
