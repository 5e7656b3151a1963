//! Determinism, resumption and learning of the trainer.

use super::curve::{CURVE_HEADER, parse_curve};
use super::*;
use crate::algo::Algorithm;
use crate::env::cacc::{CaccConfig, CaccEnv, Scenario};

fn small(algorithm: Algorithm, vehicles: usize, steps: u64) -> Config {
    let mut c = Config {
        env: CaccConfig {
            scenario: Scenario::Catchup,
            vehicles,
            ..CaccConfig::default()
        },
        ..Config::default()
    };
    c.train.algorithm = algorithm;
    c.train.steps = steps;
    c.train.seed = 3;
    c.resolved()
}

fn trainer(cfg: &Config) -> Trainer {
    Trainer::new(cfg.clone(), CaccEnv::new(&cfg.env)).unwrap()
}

fn run(t: &mut Trainer, episodes: usize) {
    for _ in 0..episodes {
        t.run_episode().unwrap();
    }
}

fn same_state(a: &Trainer, b: &Trainer) {
    assert_eq!(a.rows(), b.rows());
    for (pa, pb) in a.params().iter().zip(b.params()) {
        assert!(pa.iter().zip(pb).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}

/// Tests queued behind training (several in flight, on any thread) give
/// the curve of strictly alternating training and test episodes, and every
/// row is returned once, in episode order.
#[test]
fn pipelined_tests_give_the_alternating_curve() {
    for alg in [Algorithm::Ia2c, Algorithm::Neurcomm] {
        let cfg = small(alg, 3, 100_000);
        let mut a = trainer(&cfg);
        run(&mut a, 7);
        for threads in [1, 2, 3] {
            let mut b = trainer(&cfg);
            let returned = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let mut got = Vec::new();
                    for _ in 0..7 {
                        got.extend(b.advance().unwrap());
                    }
                    got.extend(b.flush().unwrap());
                    got
                });
            same_state(&a, &b);
            assert_eq!(returned, a.rows(), "{alg}, {threads} threads");
        }
    }
}

#[test]
fn same_seed_same_run_whatever_the_thread_count() {
    for &alg in Algorithm::ALL {
        let cfg = small(alg, 3, 10_000);
        let mut a = trainer(&cfg);
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| run(&mut a, 2));
        let mut b = trainer(&cfg);
        rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap()
            .install(|| run(&mut b, 2));
        same_state(&a, &b);
        assert_eq!(a.step(), 1200);
        // A different seed gives a different run.
        let mut other = cfg.clone();
        other.train.seed = 4;
        let mut c = trainer(&other);
        run(&mut c, 1);
        assert_ne!(c.rows()[0].reward, a.rows()[0].reward);
    }
}

#[test]
fn checkpoint_restore_continues_bit_for_bit() {
    for alg in [Algorithm::Fprint, Algorithm::Neurcomm, Algorithm::Dial] {
        let cfg = small(alg, 3, 10_000);
        let mut straight = trainer(&cfg);
        run(&mut straight, 3);
        let mut first = trainer(&cfg);
        run(&mut first, 1);
        let bytes = first.checkpoint().unwrap().to_bytes().unwrap();
        let mut resumed = trainer(&cfg);
        resumed
            .restore(&TensorFile::from_bytes(&bytes).unwrap())
            .unwrap();
        assert_eq!(resumed.step(), 600);
        run(&mut resumed, 2);
        same_state(&straight, &resumed);
        assert_eq!(straight.step_traffic(), resumed.step_traffic(), "{alg}");
    }
}

#[test]
fn step_messages_are_counted_per_link() {
    // 3 agents on a chain: 4 directed links; batches of 60 steps (episodes
    // always end on a batch boundary).
    let links = 4u64;
    for (alg, floats) in [
        // state 5 + action 1
        (Algorithm::Ia2c, 6u64),
        // state 5 + fingerprint 4 + action 1
        (Algorithm::Fprint, 10),
        // the critic's neighbour action only
        (Algorithm::Consensus, 1),
        // state 5 + fingerprint 4 + hidden 64, then the action
        (Algorithm::Neurcomm, 74),
        // state 5 + hidden 64, then the action
        (Algorithm::Commnet, 70),
        (Algorithm::Dial, 70),
    ] {
        let mut t = trainer(&small(alg, 3, 10_000));
        run(&mut t, 2);
        let steps = t.step();
        let tr = t.step_traffic();
        assert_eq!(tr.env_steps, steps, "{alg}");
        assert_eq!(tr.forward_bytes, steps * links * floats * 4, "{alg}");
        let per_link: u64 = tr.per_link.iter().map(|l| l.forward_bytes).sum();
        assert_eq!(per_link, tr.forward_bytes);
        let grads = if alg.trains_through_messages() {
            // 59 gradient steps per batch (step 0 reads the batch-start
            // state), 64 floats per link each.
            (steps / 60) * 59 * links * 64 * 4
        } else {
            0
        };
        assert_eq!(tr.gradient_bytes, grads, "{alg}");
        let expect = (tr.forward_bytes + grads) as f64 / (3 * steps) as f64;
        assert!((tr.bytes_per_agent_per_step - expect).abs() < 1e-9);
    }
}

#[test]
fn dial_needs_room_for_the_action_one_hot() {
    let mut cfg = small(Algorithm::Dial, 3, 1000);
    cfg.train.n_fc = 3;
    let e = Trainer::new(cfg.clone(), CaccEnv::new(&cfg.env))
        .err()
        .unwrap();
    assert!(e.to_string().contains("n_fc"), "{e}");
}

#[test]
fn restore_rejects_another_algorithm_or_platoon() {
    let mut ia2c = trainer(&small(Algorithm::Ia2c, 3, 1000));
    let f = ia2c.checkpoint().unwrap();
    let mut fp = trainer(&small(Algorithm::Fprint, 3, 1000));
    assert!(
        fp.restore(&f)
            .unwrap_err()
            .to_string()
            .contains("algorithm")
    );
    let mut bigger = trainer(&small(Algorithm::Ia2c, 4, 1000));
    let e = format!("{:#}", bigger.restore(&f).unwrap_err());
    assert!(e.contains("missing") || e.contains("shape"), "{e}");
}

#[test]
fn run_directory_resume_matches_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    // QMACACC(1): consensus rounds, quantizer draws and their accounting
    // must all continue where they were.
    let mut cfg = small(Algorithm::Macacc, 2, 2400);
    cfg.consensus.quantize = 1;
    cfg.train.checkpoint_every = 1200;
    let whole = RunOptions {
        dir: dir.path().join("whole"),
        resume: false,
        steps: None,
    };
    train_cacc(Some(cfg.clone()), &whole, &mut ()).unwrap();
    // The same run, stopped after 1200 steps, then resumed to 2400.
    let mut short = cfg.clone();
    short.train.steps = 1200;
    let part = RunOptions {
        dir: dir.path().join("part"),
        resume: false,
        steps: None,
    };
    train_cacc(Some(short), &part, &mut ()).unwrap();
    // Starting again over an existing run is refused.
    assert!(train_cacc(Some(cfg.clone()), &part, &mut ()).is_err());
    let resume = RunOptions {
        resume: true,
        steps: Some(2400),
        ..part.clone()
    };
    train_cacc(None, &resume, &mut ()).unwrap();
    for f in [MODEL_FILE, CURVE_FILE, COMM_FILE] {
        let a = std::fs::read(whole.dir.join(f)).unwrap();
        let b = std::fs::read(part.dir.join(f)).unwrap();
        assert!(a == b, "{f} differs after resume");
    }
    let curve = std::fs::read_to_string(whole.dir.join(CURVE_FILE)).unwrap();
    assert_eq!(curve.lines().count(), 5);
    let comm: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.dir.join(COMM_FILE)).unwrap()).unwrap();
    // 2 agents on a chain, one message each way per 60-step batch.
    assert_eq!(comm["messages"], 2 * 2400 / 60);
    let bpp = comm["bits_per_parameter"].as_f64().unwrap();
    assert!(bpp > 0.0 && bpp < 1.6, "{bpp}");
    assert!(curve.starts_with(CURVE_HEADER));
}

#[test]
fn non_finite_loss_stops_with_the_step_and_keeps_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = small(Algorithm::Ia2c, 2, 6000);
    // Rewards / 1e-40 overflow f32: the first update sees an infinite loss.
    cfg.train.reward_norm = Some(1e-40);
    let opts = RunOptions {
        dir: dir.path().join("nan"),
        resume: false,
        steps: None,
    };
    let e = format!("{:#}", train_cacc(Some(cfg), &opts, &mut ()).err().unwrap());
    assert!(e.contains("step 60") && e.contains("non-finite"), "{e}");
    assert!(!opts.dir.join(MODEL_FILE).exists());
}

#[test]
fn curve_csv_round_trips() {
    let rows = vec![EpisodeRow {
        step: 600,
        episode: 1,
        seed: 12,
        reward: -123.456789,
        test_collided: false,
        train_reward: -1e-7,
        train_collided: true,
    }];
    assert_eq!(parse_curve(&curve_csv(&rows)).unwrap(), rows);
    assert!(parse_curve("bogus\n").is_err());
}

/// A run directory's TensorBoard file holds its curve: read back with
/// TensorBoard's own reader (the test venv of scripts/components/10-python.sh),
/// every row's reward at its step, as the f32 of the `train.csv` value.
#[test]
fn run_directory_events_hold_the_curve() {
    let Some(py) = std::env::var_os("MACACC_PYTHON") else {
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("MACACC_PYTHON is not set: scripts/components/10-python.sh makes the venv");
        }
        eprintln!("skipped: MACACC_PYTHON is not set (source scripts/components/10-python.sh)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg = small(Algorithm::Ia2c, 2, 2400);
    let opts = RunOptions {
        dir: run.clone(),
        resume: false,
        steps: None,
    };
    let t = train_cacc(Some(cfg), &opts, &mut ()).unwrap();
    let script = r#"
import sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
for e in acc.Scalars("test/reward"):
    print(e.step, repr(e.value))
"#;
    let out = std::process::Command::new(py)
        .arg("-c")
        .arg(script)
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want: String = t
        .rows()
        .iter()
        .map(|r| format!("{} {:?}\n", r.step, f64::from(r.reward as f32)))
        .collect();
    assert!(!t.rows().is_empty());
    assert_eq!(String::from_utf8(out.stdout).unwrap(), want);
}

/// An observer that stops the run after `after` episodes.
struct StopAfter {
    after: usize,
    seen: usize,
}

impl Observer for StopAfter {
    fn episode(&mut self, _: &EpisodeRow, _: u64) {
        self.seen += 1;
    }
    fn stop(&mut self) -> bool {
        self.seen >= self.after
    }
}

/// A run its observer stops ends with [`Stopped`] and a current
/// checkpoint; resuming it gives the uninterrupted run's files, byte for
/// byte.
#[test]
fn an_observer_stops_a_run_that_then_resumes_to_the_same_bits() {
    let dir = tempfile::tempdir().unwrap();
    let opts = |name: &str, resume: bool| RunOptions {
        dir: dir.path().join(name),
        resume,
        steps: None,
    };
    // Ten episodes: the stop waits for two test rows, which come from a
    // pool and may lag the training by several episodes under load.
    let cfg = small(Algorithm::Macacc, 3, 6000);
    train_cacc(Some(cfg.clone()), &opts("whole", false), &mut ()).unwrap();
    let mut obs = StopAfter { after: 2, seen: 0 };
    let err = train_cacc(Some(cfg), &opts("stopped", false), &mut obs)
        .err()
        .expect("the observer stops the run");
    let stopped = err.downcast_ref::<Stopped>().expect("a Stopped error");
    // Episodes of the small platoon are 600 steps: stopped at an episode
    // boundary once two rows were seen (later when test rows lag).
    assert!(
        (1200..6000).contains(&stopped.step) && stopped.step.is_multiple_of(600),
        "stopped at {}",
        stopped.step
    );
    assert!(err.to_string().contains("--resume"), "{err}");
    let part = dir.path().join("stopped");
    assert!(part.join(CHECKPOINT_FILE).is_file() && !part.join(MODEL_FILE).exists());
    train_cacc(None, &opts("stopped", true), &mut ()).unwrap();
    for f in [MODEL_FILE, CURVE_FILE, COMM_FILE] {
        assert_eq!(
            std::fs::read(dir.path().join("whole").join(f)).unwrap(),
            std::fs::read(part.join(f)).unwrap(),
            "{f} differs"
        );
    }
}

#[test]
fn timing_counts_every_attempt_up_to_its_checkpoint() {
    use super::rundir::{TIMING_FILE, Timing};
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let opts = |resume: bool| RunOptions {
        dir: run.clone(),
        resume,
        steps: None,
    };
    let cfg = small(Algorithm::Ia2c, 3, 2400);
    let t0 = std::time::Instant::now();
    // Stopped at the first check, after one episode: the test rows arrive
    // from a pool and may lag, so a stop that waits for rows could land
    // after the last of these four episodes (it did, under load).
    let err = train_cacc(
        Some(cfg),
        &opts(false),
        &mut StopAfter { after: 0, seen: 0 },
    )
    .err();
    let first = t0.elapsed().as_secs_f64();
    let stopped = err.unwrap().downcast::<Stopped>().unwrap().step;
    // Written with the checkpoint: its step, and no more than the attempt.
    let t = Timing::load(&run).unwrap().unwrap();
    assert_eq!(t.step, stopped);
    assert_eq!(t.from_step, 0);
    assert!(t.train_seconds > 0.0 && t.train_seconds <= first, "{t:?}");
    // Pretend the earlier attempts took 1000 s: the resume adds its own.
    let fake = Timing {
        step: stopped,
        train_seconds: 1000.0,
        from_step: 0,
    };
    std::fs::write(run.join(TIMING_FILE), serde_json::to_string(&fake).unwrap()).unwrap();
    let t1 = std::time::Instant::now();
    train_cacc(None, &opts(true), &mut ()).unwrap();
    let second = t1.elapsed().as_secs_f64();
    let t = Timing::load(&run).unwrap().unwrap();
    assert_eq!(t.step, 2400);
    assert!(
        t.train_seconds > 1000.0 && t.train_seconds <= 1000.0 + second,
        "{t:?}"
    );
    // A damaged file is an error on load, naming the file and the rule...
    std::fs::write(run.join(TIMING_FILE), r#"{"step": 1, "train_seconds": -3}"#).unwrap();
    let e = format!("{:#}", Timing::load(&run).unwrap_err());
    assert!(e.contains(TIMING_FILE) && e.contains(">= 0"), "{e}");
    std::fs::write(run.join(TIMING_FILE), "not json").unwrap();
    assert!(Timing::load(&run).is_err());
    // ... but does not stop a resume (here: more steps), which counts anew.
    let more = RunOptions {
        steps: Some(3000),
        ..opts(true)
    };
    let t2 = std::time::Instant::now();
    train_cacc(None, &more, &mut ()).unwrap();
    let t = Timing::load(&run).unwrap().unwrap();
    assert_eq!(t.step, 3000);
    assert!(t.train_seconds <= t2.elapsed().as_secs_f64(), "{t:?}");
    // ... and says from which step it counted: the checkpoint's (2400).
    assert_eq!(t.from_step, 2400);
    // So does a resume that finds no file (a run begun before them); a
    // later resume keeps that step.
    std::fs::remove_file(run.join(TIMING_FILE)).unwrap();
    train_cacc(
        None,
        &RunOptions {
            steps: Some(3600),
            ..opts(true)
        },
        &mut (),
    )
    .unwrap();
    assert_eq!(Timing::load(&run).unwrap().unwrap().from_step, 3000);
    train_cacc(
        None,
        &RunOptions {
            steps: Some(4200),
            ..opts(true)
        },
        &mut (),
    )
    .unwrap();
    let t = Timing::load(&run).unwrap().unwrap();
    assert_eq!((t.step, t.from_step), (4200, 3000));
}

#[test]
fn the_default_channel_is_not_simulated_and_long_flights_are_refused() {
    let mut cfg = small(Algorithm::Macacc, 3, 1000);
    let env = CaccEnv::new(&cfg.env);
    assert_eq!(team_spec(&cfg, &env).unwrap().channel, None);
    cfg.channel.loss = crate::comm::channel::Loss::Independent { p: 0.1 };
    let ch = team_spec(&cfg, &env).unwrap().channel.unwrap();
    // The platoon's tick: dt = 0.1 s; a round is n_step = 60 steps.
    assert_eq!(ch.step_seconds, 0.1);
    assert!((ch.round_seconds - 6.0).abs() < 1e-12);
    cfg.channel.delay_rounds = 60;
    cfg.channel.jitter_rounds = 5;
    let e = team_spec(&cfg, &env).unwrap_err().to_string();
    assert!(
        e.contains("channel.delay_rounds") && e.contains("= 65") && e.contains("at most 64"),
        "{e}"
    );
}
