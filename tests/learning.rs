//! A short training run clearly improves on the untrained policy: a
//! 2-vehicle catchup platoon, 100k steps for each of 3 seeds, IA2C,
//! MACACC and DIAL (trained through its messages). Single snapshots of a policy are noisy, so the test compares
//! windows: the greedy test reward of the first and last fifth of the
//! training episodes, and the evaluation on 10 unseen seeds before and
//! after, each averaged over the seeds.

use macacc::algo::Algorithm;
use macacc::config::Config;
use macacc::env::cacc::CaccEnv;
use macacc::eval::{default_seeds, evaluate};
use macacc::train::Trainer;

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = xs.collect();
    v.iter().sum::<f64>() / v.len() as f64
}

fn learns(algorithm: Algorithm) {
    let seeds = default_seeds(10);
    let (mut first, mut last, mut before, mut after) = (vec![], vec![], vec![], vec![]);
    for seed in 1..=3 {
        let mut cfg = Config::default();
        cfg.env.vehicles = 2;
        cfg.train.algorithm = algorithm;
        cfg.train.steps = 100_000;
        cfg.train.seed = seed;
        let cfg = cfg.resolved();
        let mut env = CaccEnv::new(&cfg.env);
        let mut t = Trainer::new(cfg.clone(), CaccEnv::new(&cfg.env)).unwrap();
        before.push(
            evaluate(&mut env, &mut *t.greedy(), &seeds)
                .unwrap()
                .summary
                .reward,
        );
        while !t.finished() {
            t.advance().unwrap();
        }
        t.flush().unwrap();
        after.push(
            evaluate(&mut env, &mut *t.greedy(), &seeds)
                .unwrap()
                .summary
                .reward,
        );
        let rows = t.rows();
        let k = rows.len() / 5;
        assert!(k >= 20);
        first.push(mean(rows[..k].iter().map(|r| r.reward)));
        last.push(mean(rows[rows.len() - k..].iter().map(|r| r.reward)));
    }
    let m = |v: &[f64]| mean(v.iter().copied());
    eprintln!(
        "{algorithm}: test reward first fifth {first:?} last fifth {last:?}; evaluation before {before:?} after {after:?}"
    );
    assert!(m(&last) > m(&first) + 100.0, "curve: {first:?} -> {last:?}");
    assert!(
        m(&after) > m(&before) + 100.0,
        "evaluation: {before:?} -> {after:?}"
    );
}

#[test]
fn ia2c_learns_the_small_catchup_platoon() {
    learns(Algorithm::Ia2c);
}

#[test]
fn macacc_learns_the_small_catchup_platoon() {
    learns(Algorithm::Macacc);
}

#[test]
fn dial_learns_the_small_catchup_platoon() {
    // Trained through its messages (one team graph, global clip).
    learns(Algorithm::Dial);
}
