//! A short training run clearly improves on the untrained policy: a
//! 2-vehicle catchup platoon, 20k IA2C steps per seed, evaluated greedily on
//! 10 unseen seeds before and after training.

use macacc::algo::Algorithm;
use macacc::config::Config;
use macacc::env::cacc::CaccEnv;
use macacc::eval::{default_seeds, evaluate};
use macacc::train::Trainer;

#[test]
fn ia2c_learns_the_small_catchup_platoon() {
    let seeds = default_seeds(10);
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for seed in 1..=3 {
        let mut cfg = Config::default();
        cfg.env.vehicles = 2;
        cfg.train.algorithm = Algorithm::Ia2c;
        cfg.train.steps = 20_000;
        cfg.train.seed = seed;
        let cfg = cfg.resolved();
        let mut env = CaccEnv::new(&cfg.env);
        let mut t = Trainer::new(cfg.clone(), CaccEnv::new(&cfg.env)).unwrap();
        before.push(evaluate(&mut env, &mut t.greedy_team(), &seeds).summary);
        while !t.finished() {
            t.advance().unwrap();
        }
        after.push(evaluate(&mut env, &mut t.greedy_team(), &seeds).summary);
    }
    let mean =
        |v: &[macacc::eval::Summary]| v.iter().map(|s| s.reward).sum::<f64>() / v.len() as f64;
    let (b, a) = (mean(&before), mean(&after));
    eprintln!("untrained {b:.2}, trained {a:.2}");
    // The untrained policies average about -280 here, trained ones about -36.
    assert!(a > b + 100.0, "trained {a:.2} vs untrained {b:.2}");
    for s in &after {
        assert!(s.reward > -100.0 && s.collisions == 0, "{s:?}");
    }
}
