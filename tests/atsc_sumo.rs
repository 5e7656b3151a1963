//! Integration tests of the traffic-signal environment against the real
//! `sumo` / `netconvert` (Debian's SUMO 1.15; scripts/components/20-sumo.sh
//! installs it in CI). Short episodes (120-300 s of simulated time).
//! Without SUMO they skip with a message, except under CI=true, where they
//! fail.

use std::path::{Path, PathBuf};
use std::time::Duration;

use macacc::env::atsc::network::{self, NetworkSettings};
use macacc::env::atsc::process::{Sumo, SumoOptions};
use macacc::env::atsc::traci::{Domain, Var};
use macacc::env::atsc::{AtscConfig, AtscEnv, N_AGENTS, OBS_DIM, PHASES};
use macacc::env::{EnvError, MultiAgentEnv};

fn on_path(bin: &str) -> bool {
    std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join(bin).is_file()))
        .unwrap_or(false)
}

/// Whether SUMO is installed; under CI=true its absence is a failure.
fn sumo_present(test: &str) -> bool {
    if on_path("sumo") && on_path("netconvert") {
        return true;
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "{test}: sumo/netconvert missing under CI=true (scripts/components/20-sumo.sh installs them)"
        );
    }
    eprintln!("{test}: SKIPPED, sumo/netconvert not installed (apt-get install sumo)");
    false
}

/// A cache shared by the tests of this file (one netconvert run).
fn cache() -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join("atsc-cache")
}

fn short(steps: usize) -> AtscConfig {
    AtscConfig {
        episode_steps: steps,
        ..Default::default()
    }
}

fn run(env: &mut AtscEnv, seed: u64, actions: impl Fn(usize, usize) -> usize) -> Vec<f64> {
    env.reset(seed).unwrap();
    let mut all = Vec::new();
    let mut r = vec![0.0; N_AGENTS];
    let mut o = vec![0.0; OBS_DIM];
    let mut a = vec![0; N_AGENTS];
    loop {
        for (i, x) in a.iter_mut().enumerate() {
            *x = actions(env.t(), i);
        }
        let done = env.step(&a, &mut r).unwrap();
        all.extend_from_slice(&r);
        for i in 0..N_AGENTS {
            env.observe(i, &mut o);
            all.extend_from_slice(&o);
        }
        if done {
            return all;
        }
    }
}

fn alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

#[test]
fn network_is_cached_and_rebuilt_when_settings_change() {
    if !sumo_present("network_is_cached_and_rebuilt_when_settings_change") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let s = NetworkSettings {
        peak_flow1: 1100.0,
        peak_flow2: 925.0,
        end_s: 3600,
    };
    let a = network::build(dir.path(), &s, "netconvert").unwrap();
    assert!(a.built && a.dir.join("exp.net.xml").is_file());
    let net = std::fs::read_to_string(a.dir.join("exp.net.xml")).unwrap();
    // 25 signals and the 12-link program netconvert derives for each.
    assert_eq!(net.matches("<tlLogic ").count(), 25);
    let b = network::build(dir.path(), &s, "netconvert").unwrap();
    assert!(!b.built);
    assert_eq!(a.dir, b.dir);
    let c = network::build(
        dir.path(),
        &NetworkSettings {
            peak_flow1: 1000.0,
            ..s
        },
        "netconvert",
    )
    .unwrap();
    assert!(c.built);
    assert_ne!(a.dir, c.dir);
    // Only the two built directories, no temporary leftovers.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}

#[test]
fn short_episode_facts() {
    if !sumo_present("short_episode_facts") {
        return;
    }
    let mut env = AtscEnv::new(&short(24), &cache()).unwrap();
    assert_eq!(env.neighbors(0), &[1, 5]);
    assert_eq!(env.neighbors(12), &[7, 11, 13, 17]);
    assert_eq!(env.distance(0, 24), 8);
    env.reset(12).unwrap();
    // nt7 (row 1, column 1): links N, E, S, W as docs/model.md section 9 lists them.
    assert_eq!(
        env.controlled_lanes(6),
        [
            "nt12_nt7_0",
            "nt12_nt7_0",
            "nt12_nt7_0",
            "nt8_nt7_0",
            "nt8_nt7_0",
            "nt8_nt7_1",
            "nt2_nt7_0",
            "nt2_nt7_0",
            "nt2_nt7_0",
            "nt6_nt7_0",
            "nt6_nt7_0",
            "nt6_nt7_1",
        ]
    );
    let mut o = [1.0; OBS_DIM];
    for i in 0..N_AGENTS {
        env.observe(i, &mut o);
        assert_eq!(o, [0.0; OBS_DIM], "observation before any step");
    }
    let mut r = [0.0; N_AGENTS];
    let mut seen_traffic = false;
    for t in 0..24 {
        let a = [(t / 3) % 5; N_AGENTS];
        let done = env.step(&a, &mut r).unwrap();
        assert_eq!(done, t == 23);
        // The green part holds at the end of the step.
        assert_eq!(env.tl_state(0).unwrap(), PHASES[a[0]]);
        for &x in &r {
            assert!(x <= 0.0 && x.fract() == 0.0, "reward {x}");
        }
        for i in 0..N_AGENTS {
            env.observe(i, &mut o);
            for &x in &o {
                // Waves are vehicle counts / 5, clipped to [0, 2].
                assert!(
                    (0.0..=2.0).contains(&x) && (x * 5.0).fract().abs() < 1e-9,
                    "{x}"
                );
                seen_traffic |= x > 0.0;
            }
        }
    }
    assert!(seen_traffic, "no vehicle reached a detector in 120 s");
    assert!(matches!(
        env.step(&[0; N_AGENTS], &mut r),
        Err(EnvError::EpisodeOver)
    ));
    assert_eq!(env.t(), 24);
}

#[test]
fn same_seed_same_episode_other_seed_differs() {
    if !sumo_present("same_seed_same_episode_other_seed_differs") {
        return;
    }
    let mut env = AtscEnv::new(&short(36), &cache()).unwrap();
    let pattern = |t: usize, i: usize| (t / 4 + i) % 5;
    let a = run(&mut env, 12, pattern);
    let b = run(&mut env, 12, pattern);
    let c = run(&mut env, 13, pattern);
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn yellow_part_is_sent_with_a_one_second_step() {
    if !sumo_present("yellow_part_is_sent_with_a_one_second_step") {
        return;
    }
    // The client driven by hand: the yellow state set with the first
    // second is what SUMO shows then; the green after the yellow part.
    let env = AtscEnv::new(&short(4), &cache()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut s = Sumo::start(&SumoOptions {
        binary: "sumo".into(),
        sumocfg: env.network().sumocfg(),
        seed: 1,
        time_to_teleport: 600,
        end_s: 3600,
        tripinfo: None,
        additional: Vec::new(),
        log: dir.path().join("sumo.log"),
        connect_timeout: Duration::from_secs(30),
        read_timeout: Duration::from_secs(30),
        port_attempts: 3,
    })
    .unwrap();
    assert!(s.version.contains("1.15"), "{}", s.version);
    s.client.set_tl_state("nt1", "yyyrrryyyrrr");
    s.client.set_phase_duration("nt1", 2.0);
    s.client.step(1.0).unwrap();
    assert_eq!(s.client.tl_state("nt1").unwrap(), "yyyrrryyyrrr");
    s.client.step(2.0).unwrap();
    s.client.set_tl_state("nt1", PHASES[1]);
    s.client.set_phase_duration("nt1", 3.0);
    s.client.step(3.0).unwrap();
    assert_eq!(s.client.tl_state("nt1").unwrap(), PHASES[1]);
    // Queued commands with a multi-second step are refused (SUMO would
    // drop their answers).
    s.client.set_tl_state("nt1", PHASES[2]);
    assert!(s.client.step(5.0).is_err());
    s.client.step(4.0).unwrap();
    assert_eq!(s.client.tl_state("nt1").unwrap(), PHASES[2]);
    // A multi-second step with queued commands: SUMO drops their answers
    // (even an error's), which is why the environment checks the
    // subscribed signal states instead.
    let tl = s
        .client
        .subscribe(Domain::TrafficLight, vec!["nt1".into()], vec![Var::TlState])
        .unwrap();
    s.client.set_tl_state("nt1", PHASES[3]);
    s.client.set_tl_state("nt99", PHASES[3]);
    s.client.step_unconfirmed(7.0).unwrap();
    assert_eq!(s.client.subscription(tl).text(0, 0), PHASES[3]);
    // An unknown signal is SUMO's error, with its message.
    s.client.set_tl_state("nt99", PHASES[0]);
    let e = s.client.step(8.0).unwrap_err().to_string();
    assert!(e.contains("nt99"), "{e}");
    drop(s);
}

#[test]
fn sumo_is_gone_after_drop_and_after_finish() {
    if !sumo_present("sumo_is_gone_after_drop_and_after_finish") {
        return;
    }
    let mut env = AtscEnv::new(&short(60), &cache()).unwrap();
    env.set_record_metrics(true);
    let _ = run(&mut env, 5, |t, _| (t / 6) % 5);
    let pid = env.sumo_pid().unwrap();
    assert!(alive(pid));
    let m = env.finish_episode().unwrap().unwrap();
    assert!(!alive(pid), "sumo {pid} still there after finish_episode");
    // 300 s: vehicles have crossed the 1 km grid; measures are sane.
    assert_eq!(m.seconds, 300);
    assert!(m.arrived > 0, "{m:?}");
    assert!(m.avg_queue >= 0.0 && m.avg_wait_s >= 0.0);
    assert!(
        m.avg_trip_duration_s >= m.avg_trip_delay_s && m.avg_trip_delay_s > 0.0,
        "{m:?}"
    );
    env.reset(6).unwrap();
    let pid = env.sumo_pid().unwrap();
    assert!(alive(pid));
    // A new episode replaces the old SUMO.
    env.reset(7).unwrap();
    assert!(!alive(pid));
    let pid = env.sumo_pid().unwrap();
    drop(env);
    assert!(!alive(pid), "sumo {pid} still there after drop");
}

#[test]
fn errors_for_missing_binaries_and_big_seeds() {
    // netconvert missing: no SUMO needed to see this one.
    let cfg = AtscConfig {
        netconvert: "/nonexistent/netconvert".into(),
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let e = AtscEnv::new(&cfg, dir.path()).err().unwrap().to_string();
    assert!(
        e.contains("/nonexistent/netconvert") && e.contains("apt-get install sumo"),
        "{e}"
    );
    if !sumo_present("errors_for_missing_binaries_and_big_seeds") {
        return;
    }
    let cfg = AtscConfig {
        sumo: "/nonexistent/sumo".into(),
        ..short(4)
    };
    let mut env = AtscEnv::new(&cfg, &cache()).unwrap();
    let e = env.reset(1).unwrap_err().to_string();
    assert!(
        e.contains("/nonexistent/sumo") && e.contains("apt-get install sumo"),
        "{e}"
    );
    let mut env = AtscEnv::new(&short(4), &cache()).unwrap();
    let e = env.reset(1 << 31).unwrap_err().to_string();
    assert!(e.contains("2147483647"), "{e}");
    env.reset(i32::MAX as u64).unwrap();
}

#[test]
fn simulate_command_writes_the_csv_layout() {
    if !sumo_present("simulate_command_writes_the_csv_layout") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let actions = dir.path().join("a.txt");
    let line = |p: usize| vec![p.to_string(); N_AGENTS].join(",");
    std::fs::write(&actions, format!("{}\n{}\n{}\n", line(0), line(1), line(1))).unwrap();
    let out = dir.path().join("out.csv");
    let cache_home = Path::new(env!("CARGO_TARGET_TMPDIR")).join("atsc-xdg");
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_macacc"))
            .args(args)
            .env("XDG_CACHE_HOME", &cache_home)
            .output()
            .unwrap()
    };
    let a = actions.to_str().unwrap();
    let o = out.to_str().unwrap();
    let r = run(&[
        "simulate",
        "--env",
        "atsc",
        "--seed",
        "12",
        "--actions",
        a,
        "--output",
        o,
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let csv = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 1 + 4);
    let head: Vec<&str> = rows[0].split(',').collect();
    assert_eq!(head.len(), 1 + N_AGENTS + N_AGENTS * OBS_DIM);
    assert_eq!(
        (head[1], head[25], head[26], head[37], head[38]),
        ("r_1", "r_25", "o_1_1", "o_1_12", "o_2_1")
    );
    assert_eq!(*head.last().unwrap(), "o_25_12");
    // Row 0: the observation before any step, rewards 0.
    let row0: Vec<&str> = rows[1].split(',').collect();
    assert_eq!(row0[0], "0");
    assert!(row0[1..].iter().all(|x| *x == "0"), "{}", rows[1]);
    assert!(rows[4].starts_with("3,"));
    // A bad phase names its line; a seed SUMO cannot take is refused.
    std::fs::write(
        &actions,
        format!("{}\n{}5\n", line(0), &line(0)[..line(0).len() - 1]),
    )
    .unwrap();
    let r = run(&[
        "simulate",
        "--env",
        "atsc",
        "--seed",
        "12",
        "--actions",
        a,
        "--output",
        o,
    ]);
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && e.contains("line 2") && e.contains("0..=4"),
        "{e}"
    );
    std::fs::write(&actions, format!("{}\n", line(2))).unwrap();
    let r = run(&[
        "simulate",
        "--env",
        "atsc",
        "--seed",
        "3000000000",
        "--actions",
        a,
        "--output",
        o,
    ]);
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && e.contains("2147483647"), "{e}");
    let r = run(&["simulate", "--env", "atsc", "--actions", a, "--output", o]);
    assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains("--seed"));
}

/// Plain `sumo` with the programs `replay_programs` writes for an
/// episode's actions simulates that episode: the same vehicles arrive with
/// the same trip durations and delays (SUMO's trip information), so the
/// speed target's baseline runs the same signal timings.
#[test]
fn replay_programs_reproduce_an_episode_in_plain_sumo() {
    use macacc::env::atsc::{parse_tripinfo, replay_programs, time_plain_sumo_with};
    if !sumo_present("replay_programs_reproduce_an_episode_in_plain_sumo") {
        return;
    }
    let cfg = short(60);
    let mut env = AtscEnv::new(&cfg, &cache()).unwrap();
    env.set_record_metrics(true);
    // Phases that change often (yellows) and sometimes hold (none).
    let phase = |t: usize, i: usize| ((t / 3) * 7 + i * 3 + (t % 2) * (i % 2)) % 5;
    let mut actions = Vec::new();
    env.reset(31).unwrap();
    let mut r = vec![0.0; N_AGENTS];
    for t in 0..60 {
        let a: Vec<usize> = (0..N_AGENTS).map(|i| phase(t, i)).collect();
        env.step(&a, &mut r).unwrap();
        actions.push(a);
    }
    let m = env.finish_episode().unwrap().unwrap();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("replay");
    std::fs::create_dir_all(&dir).unwrap();
    let programs = dir.join("replay.xml");
    std::fs::write(&programs, replay_programs(&cfg, &actions).unwrap()).unwrap();
    let trips_path = dir.join("tripinfo.xml");
    time_plain_sumo_with(&cfg, &cache(), 31, Some(&programs), Some(&trips_path)).unwrap();
    let trips = parse_tripinfo(&std::fs::read_to_string(&trips_path).unwrap()).unwrap();
    assert!(m.arrived > 20, "too little traffic to compare: {m:?}");
    assert_eq!(trips.len(), m.arrived);
    let mean = |f: &dyn Fn(&macacc::env::atsc::Trip) -> f64| {
        trips.iter().map(f).sum::<f64>() / trips.len() as f64
    };
    assert_eq!(mean(&|t| t.duration), m.avg_trip_duration_s);
    assert_eq!(mean(&|t| t.time_loss), m.avg_trip_delay_s);
    // The network's own programs give another simulation.
    let own = dir.join("own.xml");
    time_plain_sumo_with(&cfg, &cache(), 31, None, Some(&own)).unwrap();
    let own = parse_tripinfo(&std::fs::read_to_string(&own).unwrap()).unwrap();
    assert_ne!(
        own.iter().map(|t| t.time_loss).sum::<f64>(),
        trips.iter().map(|t| t.time_loss).sum::<f64>()
    );
    // A bad joint action is refused.
    assert!(replay_programs(&cfg, &[vec![5; N_AGENTS]]).is_err());
    assert!(replay_programs(&cfg, &[vec![0; 3]]).is_err());
}
