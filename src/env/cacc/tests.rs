//! Hand-computed checks of every formula of docs/model.md section 1.

use super::*;
use crate::algo::inputs::{InputKind, input_dim, write_input};
use crate::env::reward::SpatialReward;

fn cfg(scenario: Scenario, n: usize) -> CaccConfig {
    CaccConfig {
        scenario,
        vehicles: n,
        ..CaccConfig::default()
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * (1.0 + b.abs())
}

macro_rules! assert_close {
    ($a:expr, $b:expr) => {{
        let (a, b) = ($a, $b);
        assert!(close(a, b), "{} = {a}, expected {b}", stringify!($a));
    }};
}

fn obs(env: &CaccEnv, i: usize) -> [f64; OBS_DIM] {
    let mut o = [0.0; OBS_DIM];
    env.observe(i, &mut o);
    o
}

#[test]
fn ovm_has_three_regions() {
    let vh = |h| ovm_speed(h, 5.0, 35.0, 30.0);
    // Stop region, including the boundary h = h_st.
    assert_eq!(vh(-1.0), 0.0);
    assert_eq!(vh(3.0), 0.0);
    assert_eq!(vh(5.0), 0.0);
    // Raised cosine: midpoint is v_max/2, quarter point v_max/2 (1 - cos(pi/4)).
    assert_close!(vh(20.0), 15.0);
    assert_close!(vh(12.5), 15.0 * (1.0 - std::f64::consts::FRAC_1_SQRT_2));
    assert_close!(vh(27.5), 15.0 * (1.0 + std::f64::consts::FRAC_1_SQRT_2));
    // Full speed from h_go on; continuous at both ends.
    assert_eq!(vh(35.0), 30.0);
    assert_eq!(vh(100.0), 30.0);
    assert!(vh(5.0 + 1e-9) < 1e-12);
    assert!(30.0 - vh(35.0 - 1e-9) < 1e-12);
}

#[test]
fn catchup_initial_state_and_lead_profile() {
    let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 3));
    env.reset_with_factor(2.0);
    assert_eq!(env.headways(), &[40.0, 20.0, 20.0]);
    assert_eq!(env.speeds(), &[15.0, 15.0, 15.0]);
    assert_eq!(env.accelerations(), &[0.0, 0.0, 0.0]);
    assert_eq!(env.lead_profile().len(), 601);
    assert!(env.lead_profile().iter().all(|&v| v == 15.0));
    assert_eq!(env.t(), 0);
}

#[test]
fn slowdown_initial_state_and_linspace_profile() {
    let mut env = CaccEnv::new(&cfg(Scenario::Slowdown, 2));
    env.reset_with_factor(2.0);
    assert_eq!(env.headways(), &[20.0, 20.0]);
    assert_eq!(env.speeds(), &[30.0, 30.0]);
    let v0 = env.lead_profile();
    assert_eq!(v0.len(), 601);
    // 300 points from 30 to 15, both ends included: step -15/299.
    assert_eq!(v0[0], 30.0);
    assert_close!(v0[1], 30.0 - 15.0 / 299.0);
    assert_close!(v0[150], 30.0 - 150.0 * 15.0 / 299.0);
    assert_eq!(v0[299], 15.0);
    assert!(v0[300..].iter().all(|&v| v == 15.0));
    assert!(v0[..300].windows(2).all(|w| w[1] < w[0]));
}

#[test]
fn init_factor_is_seeded_and_in_range() {
    let mut c = cfg(Scenario::Catchup, 2);
    let env = CaccEnv::new(&c);
    assert_eq!(env.draw_init_factor(7), env.draw_init_factor(7));
    assert_ne!(env.draw_init_factor(7), env.draw_init_factor(8));
    let draws: Vec<f64> = (0..4000).map(|s| env.draw_init_factor(s)).collect();
    assert!(draws.iter().all(|&a| (1.5..2.5).contains(&a)));
    // Uniform on [1.5, 2.5): mean 2, sd 1/sqrt(12); 5 sigma of the mean.
    let mean = draws.iter().sum::<f64>() / draws.len() as f64;
    assert!((mean - 2.0).abs() < 5.0 * (1.0 / 12f64).sqrt() / (4000f64).sqrt());
    // An unseen range is honoured, and reset() applies the drawn factor.
    c.init_range = [2.5, 3.5];
    let mut env = CaccEnv::new(&c);
    env.reset(3).unwrap();
    let a = env.init_factor();
    assert!((2.5..3.5).contains(&a));
    assert_eq!(env.headways()[0], 20.0 * a);
}

#[test]
fn speed_and_acceleration_clipping() {
    // v_max clip: slowdown b = 2.5 starts at 37.5 m/s; action 0 keeps the
    // command at 0, but the speed is clipped to 30, so u = (30-37.5)/0.1.
    let mut env = CaccEnv::new(&cfg(Scenario::Slowdown, 1));
    env.reset_with_factor(2.5);
    env.step(&[0], &mut [0.0]).unwrap();
    assert_eq!(env.speeds(), &[30.0]);
    assert_close!(env.accelerations()[0], -75.0);

    let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 2));
    env.reset_with_factor(1.0);
    // Follower at h = 3 <= h_st (vh = 0), action 1 (alpha only).
    // Unclipped: 0.5*(0 - 0.1) = -0.05 -> v = 0.095.
    env.set_state(&[20.0, 3.0], &[15.0, 0.1]);
    env.step(&[0, 1], &mut [0.0; 2]).unwrap();
    assert_close!(env.speeds()[1], 0.095);
    assert_close!(env.accelerations()[1], -0.05);
    // Below u_min: 0.5*(0 - 15) = -7.5 -> -2.5 -> v = 14.75.
    env.set_state(&[20.0, 3.0], &[15.0, 15.0]);
    env.step(&[0, 1], &mut [0.0; 2]).unwrap();
    assert_close!(env.speeds()[1], 14.75);
    assert_close!(env.accelerations()[1], -2.5);
}

#[test]
fn speed_floor_at_zero() {
    // With dt = 2 s a braking command can overshoot 0: follower at 1 m/s
    // behind a stopped leader, h = 3: 0.5*(0-1) + 0.5*(0-1) = -1 -> v = 1 - 2
    // -> clipped to 0, applied u = (0 - 1)/2.
    let c = CaccConfig {
        dt: 2.0,
        ..cfg(Scenario::Catchup, 2)
    };
    let mut env = CaccEnv::new(&c);
    env.set_state(&[20.0, 3.0], &[0.0, 1.0]);
    env.step(&[0, 3], &mut [0.0; 2]).unwrap();
    assert_eq!(env.speeds()[1], 0.0);
    assert_close!(env.accelerations()[1], -0.5);
}

#[test]
fn one_step_trapezoid_and_rewards_by_hand() {
    let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 2));
    env.reset_with_factor(2.0);
    let mut r = [0.0; 2];
    let done = env.step(&[3, 0], &mut r).unwrap();
    assert!(!done);
    // Vehicle 0: h = 40 >= h_go so vh = 30; command 0.5*15 + 0.5*0 = 7.5,
    // clipped to 2.5: v = 15.25. Vehicle 1 (action 0) keeps 15.
    assert_close!(env.speeds()[0], 15.25);
    assert_close!(env.speeds()[1], 15.0);
    assert_close!(env.accelerations()[0], 2.5);
    assert_eq!(env.accelerations()[1], 0.0);
    // h0 = 40 + 0.05*(15 + 15 - 15 - 15.25); h1 = 20 + 0.05*(15 + 15.25 - 30).
    assert_close!(env.headways()[0], 39.9875);
    assert_close!(env.headways()[1], 20.0125);
    // r0 = -(19.9875)^2 - 0.25^2 - 0.1*2.5^2; r1 = -(0.0125)^2.
    assert_close!(r[0], -399.50015625 - 0.0625 - 0.625);
    assert_close!(r[1], -0.00015625);
    assert_eq!(env.t(), 1);
}

#[test]
fn safety_term_only_in_training_mode() {
    for (train, expected) in [(true, -144.0 - 5.0 * 4.0), (false, -144.0)] {
        let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 2));
        env.set_train_mode(train);
        env.reset_with_factor(1.0);
        // Vehicle 1 at 8 m (< h_c = 10), everyone at v*; action 0 keeps it.
        env.set_state(&[20.0, 8.0], &[15.0, 15.0]);
        let mut r = [0.0; 2];
        env.step(&[0, 0], &mut r).unwrap();
        assert_eq!(env.headways(), &[20.0, 8.0]);
        assert_eq!(r[0], 0.0);
        assert_close!(r[1], expected);
    }
}

fn crash_at_first_step(n_step: usize) -> CaccEnv {
    let c = CaccConfig {
        n_step,
        ..cfg(Scenario::Catchup, 2)
    };
    let mut env = CaccEnv::new(&c);
    env.reset_with_factor(1.0);
    // Follower at 25 m/s, 1.5 m behind: h = 1.5 + 0.05*(30 - 50) = 0.5 < 1.
    env.set_state(&[20.0, 1.5], &[15.0, 25.0]);
    env
}

#[test]
fn collision_freezes_and_ends_at_batch_boundary() {
    let mut env = crash_at_first_step(60);
    let mut r = [0.0; 2];
    assert!(!env.step(&[0, 0], &mut r).unwrap());
    assert!(env.collided());
    assert_eq!(r, [-1000.0, -1000.0]);
    assert_close!(env.headways()[1], 0.5);
    let (h, v, u) = (
        env.headways().to_vec(),
        env.speeds().to_vec(),
        env.accelerations().to_vec(),
    );
    for t in 2..=60 {
        let done = env.step(&[3, 3], &mut r).unwrap();
        assert_eq!(r, [-1000.0, -1000.0]);
        assert_eq!((env.headways(), env.speeds()), (&h[..], &v[..]));
        assert_eq!(env.accelerations(), &u[..]);
        assert_eq!(done, t == 60, "t = {t}");
    }
    assert!(matches!(
        env.step(&[0, 0], &mut r),
        Err(EnvError::EpisodeOver)
    ));
}

#[test]
fn collision_on_a_boundary_ends_at_once() {
    let mut env = crash_at_first_step(1);
    assert!(env.step(&[0, 0], &mut [0.0; 2]).unwrap());
    let mut env = crash_at_first_step(3);
    let mut r = [0.0; 2];
    assert!(!env.step(&[0, 0], &mut r).unwrap());
    assert!(!env.step(&[0, 0], &mut r).unwrap());
    assert!(env.step(&[0, 0], &mut r).unwrap());
}

#[test]
fn episode_ends_at_t() {
    let c = CaccConfig {
        episode_steps: 5,
        ..cfg(Scenario::Catchup, 1)
    };
    let mut env = CaccEnv::new(&c);
    env.reset_with_factor(1.0);
    let mut r = [0.0];
    for t in 1..=5 {
        assert_eq!(env.step(&[0], &mut r).unwrap(), t == 5);
    }
    env.reset_with_factor(1.0);
    assert_eq!(env.t(), 0);
    assert!(!env.step(&[0], &mut r).unwrap());
}

#[test]
fn bad_actions_are_rejected() {
    let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 2));
    let mut r = [0.0; 2];
    assert!(matches!(
        env.step(&[0], &mut r),
        Err(EnvError::ActionCount {
            expected: 2,
            got: 1
        })
    ));
    assert!(matches!(
        env.step(&[0, 4], &mut r),
        Err(EnvError::ActionRange {
            agent: 1,
            action: 4,
            max: 3
        })
    ));
}

#[test]
fn observation_values_and_clipping() {
    let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 2));
    env.reset_with_factor(1.0);
    env.set_state(&[40.0, 8.0], &[15.0, 20.0]);
    // Leader: v = v*, same speed as the virtual lead, vh(40) = 30 -> (30-15)/5
    // = 3 clipped to 2, h term (40 - 20)/20.
    assert_eq!(obs(&env, 0), [0.0, 0.0, 2.0, 1.0, 0.0]);
    // Follower: (20-15)/15, (15-20)/5, vh(8) - 20 < -10 -> clipped -2,
    // (8 + (15-20)*0.1 - 20)/20.
    let o = obs(&env, 1);
    assert_close!(o[0], 1.0 / 3.0);
    assert_close!(o[1], -1.0);
    assert_eq!(o[2], -2.0);
    assert_close!(o[3], -0.625);
    // Unclipped vh term: h = 20 gives vh = 15, v = 16 -> (15-16)/5.
    env.set_state(&[20.0, 20.0], &[15.0, 16.0]);
    assert_close!(obs(&env, 1)[2], -0.2);
    // The acceleration term is u/u_max after a step.
    env.reset_with_factor(2.0);
    env.step(&[3, 0], &mut [0.0; 2]).unwrap();
    assert_close!(obs(&env, 0)[4], 1.0);
    assert_eq!(obs(&env, 1)[4], 0.0);
}

#[test]
fn slowdown_leader_observes_the_profile_at_t() {
    let mut env = CaccEnv::new(&cfg(Scenario::Slowdown, 1));
    env.reset_with_factor(2.0);
    env.step(&[0], &mut [0.0]).unwrap();
    // At t = 1 the virtual lead drives v0[1] = 30 - 15/299; the leader kept
    // 30 (action 0): v_lead - v = -15/299.
    assert_close!(obs(&env, 0)[1], -15.0 / 299.0 / 5.0);
}

#[test]
fn chain_neighbours_and_distances() {
    let env = CaccEnv::new(&cfg(Scenario::Catchup, 1));
    assert!(env.neighbors(0).is_empty());
    let env = CaccEnv::new(&cfg(Scenario::Catchup, 4));
    assert_eq!(env.neighbors(0), &[1]);
    assert_eq!(env.neighbors(1), &[0, 2]);
    assert_eq!(env.neighbors(2), &[1, 3]);
    assert_eq!(env.neighbors(3), &[2]);
    assert_eq!(env.distance(0, 3), 3);
    assert_eq!(env.distance(2, 1), 1);
    assert_eq!(env.distance(2, 2), 0);
}

#[test]
fn agent_inputs_per_algorithm() {
    let mut env = CaccEnv::new(&cfg(Scenario::Catchup, 3));
    env.reset_with_factor(2.0);
    env.step(&[3, 1, 2], &mut [0.0; 3]).unwrap();
    assert_eq!(input_dim(&env, 0, InputKind::Own), 5);
    assert_eq!(input_dim(&env, 0, InputKind::WithNeighbours), 10);
    assert_eq!(input_dim(&env, 1, InputKind::WithNeighbours), 15);
    assert_eq!(input_dim(&env, 0, InputKind::WithFingerprints), 14);
    assert_eq!(input_dim(&env, 1, InputKind::WithFingerprints), 23);
    let fp: Vec<Vec<f64>> = (0..3)
        .map(|j| (0..4).map(|k| (4 * j + k) as f64 / 100.0).collect())
        .collect();
    let mut x = vec![0.0; 23];
    write_input(&env, 1, InputKind::WithFingerprints, &fp, &mut x);
    assert_eq!(&x[0..5], &obs(&env, 1));
    assert_eq!(&x[5..10], &obs(&env, 0));
    assert_eq!(&x[10..15], &obs(&env, 2));
    assert_eq!(&x[15..19], &[0.0, 0.01, 0.02, 0.03]);
    assert_eq!(&x[19..23], &[0.08, 0.09, 0.10, 0.11]);
    let mut x = vec![0.0; 10];
    write_input(&env, 2, InputKind::WithNeighbours, &fp, &mut x);
    assert_eq!(&x[0..5], &obs(&env, 2));
    assert_eq!(&x[5..10], &obs(&env, 1));
}

#[test]
fn spatial_reward_mixing() {
    let env = CaccEnv::new(&cfg(Scenario::Catchup, 3));
    let r = [1.0, 2.0, 4.0];
    let mut out = [0.0; 3];
    SpatialReward::new(&env, 0.0, 1.0).apply(&r, &mut out);
    assert_eq!(out, r);
    SpatialReward::new(&env, 1.0, 1.0).apply(&r, &mut out);
    assert_eq!(out, [7.0, 7.0, 7.0]);
    SpatialReward::new(&env, 0.9, 2.0).apply(&r, &mut out);
    // Agent 0: 1 + 0.9*2 + 0.81*4; agent 1: 2 + 0.9*(1+4); agent 2: 4 + 1.8 + 0.81.
    assert_close!(out[0], 6.04 / 2.0);
    assert_close!(out[1], 6.5 / 2.0);
    assert_close!(out[2], 6.61 / 2.0);
}

#[test]
fn snapshot_restore_continues_bit_for_bit() {
    for scenario in [Scenario::Catchup, Scenario::Slowdown] {
        let c = cfg(scenario, 4);
        let mut a = CaccEnv::new(&c);
        a.set_train_mode(false);
        a.reset(3).unwrap();
        let mut r = [0.0; 4];
        for t in 0..37 {
            a.step(&[t % 4, (t + 1) % 4, 3, 0], &mut r).unwrap();
        }
        // A fresh env of the same configuration, moved to a's state.
        let mut b = CaccEnv::new(&c);
        b.set_train_mode(false);
        b.restore(&a.snapshot()).unwrap();
        assert_eq!(b.snapshot(), a.snapshot());
        let (mut ra, mut rb) = ([0.0; 4], [0.0; 4]);
        for t in 0..100 {
            let act = [(t * 3) % 4, t % 4, (t / 2) % 4, 1];
            let da = a.step(&act, &mut ra).unwrap();
            let db = b.step(&act, &mut rb).unwrap();
            assert_eq!(da, db);
            assert_eq!(ra.map(f64::to_bits), rb.map(f64::to_bits));
            for i in 0..4 {
                assert_eq!(obs(&a, i).map(f64::to_bits), obs(&b, i).map(f64::to_bits));
            }
        }
        assert_eq!(a.t(), 137);
    }
}

#[test]
fn restore_refuses_states_of_another_env() {
    let mut e = CaccEnv::new(&cfg(Scenario::Catchup, 3));
    e.reset(0).unwrap();
    let before = e.snapshot();
    let mut s = before.clone();
    s.h.pop();
    let err = e.restore(&s).unwrap_err().to_string();
    assert_eq!(
        err,
        "invalid platoon state: `h` has 2 values: expected 3 (one per vehicle)"
    );
    let mut s = before.clone();
    s.v[1] = f64::NAN;
    assert!(
        e.restore(&s)
            .unwrap_err()
            .to_string()
            .contains("`v` holds NaN")
    );
    let mut s = before.clone();
    s.t = 601;
    assert!(
        e.restore(&s)
            .unwrap_err()
            .to_string()
            .contains("`t` = 601 is out of range: allowed 0..=600")
    );
    let mut s = before.clone();
    s.init_factor = 0.0;
    assert!(e.restore(&s).is_err());
    // Refused states leave the env as it was.
    assert_eq!(e.snapshot(), before);
}
