//! The `macacc` command line.

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use macacc::algo::Algorithm;
use macacc::config::{Config, Environment};
use macacc::env::atsc::simulate::{self as atsc_simulate, EnvKind};
use macacc::env::cacc::validate_init_range;
use macacc::env::cacc::{CaccEnv, Scenario};
use macacc::eval;
use macacc::io::write_atomic;
use macacc::run::{RunDir, load_team};
use macacc::simulate;
use macacc::train::{self, EpisodeRow, Observer, RunOptions};

#[derive(Parser)]
#[command(
    name = "macacc",
    version,
    about = "Decentralised multi-agent RL for cooperative adaptive cruise control"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a team of agents; writes a run directory.
    Train(TrainArgs),
    /// Evaluate a trained run (greedy, test-mode reward, unseen seeds).
    Evaluate(EvaluateArgs),
    /// Run the platoon on an action sequence or a trained policy; write its trajectory as CSV.
    Simulate(SimulateArgs),
    /// Measure training speed (steps/s) without writing files.
    Bench(BenchArgs),
    /// Print the full configuration (defaults, or a file with flags applied) as TOML.
    Config(ConfigArgs),
    /// Plan and run sweeps of many runs (here, on Slurm or Kubernetes).
    Sweep(macacc::sweep::SweepArgs),
    /// The paper's CACC experiments: plan, run and report them.
    Reproduce(macacc::sweep::reproduce::ReproduceArgs),
    /// Tables and figures (Markdown, HTML, CSV, PNG, SVG) from run directories.
    Report(macacc::report::ReportArgs),
}

/// Settings shared by the commands; flags override `--config`.
#[derive(Args)]
struct EnvArgs {
    /// TOML configuration file (see `macacc config`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Traffic scenario.
    #[arg(long, value_parser = parse_scenario)]
    scenario: Option<Scenario>,
    /// Number of vehicles (agents), >= 1.
    #[arg(long, value_name = "N")]
    vehicles: Option<usize>,
}

/// Training settings shared by `train`, `bench` and `config`.
#[derive(Args)]
struct AlgoArgs {
    /// Environment: the platoon (cacc, the default) or the 5x5 traffic-signal grid in SUMO (atsc).
    #[arg(long = "env", value_enum)]
    environment: Option<Environment>,
    /// Learning algorithm.
    #[arg(long, value_parser = parse_algorithm)]
    algorithm: Option<Algorithm>,
    /// Total training steps.
    #[arg(long)]
    steps: Option<u64>,
    /// Seed of the run.
    #[arg(long)]
    seed: Option<u64>,
    /// QMACACC(n): quantize the consensus messages to n levels (0: full precision).
    #[arg(long, value_name = "N")]
    quantize: Option<u32>,
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    env: EnvArgs,
    #[command(flatten)]
    algo: AlgoArgs,
    /// Run directory to create.
    #[arg(long, value_name = "DIR", default_value = "runs/latest")]
    output: PathBuf,
    /// Continue the run in DIR from its last checkpoint (with its own
    /// configuration; only --steps may change).
    #[arg(long, value_name = "DIR", conflicts_with = "output")]
    resume: Option<PathBuf>,
}

#[derive(Args)]
struct EvaluateArgs {
    /// Run directory (written by `macacc train`).
    #[arg(long, value_name = "DIR")]
    run: PathBuf,
    /// Number of episodes (platoon: seeds 2000, 2010, ..., default 50;
    /// atsc: seeds 10000, 20000, ..., default 10).
    #[arg(long)]
    episodes: Option<usize>,
    /// ATSC: greedy actions instead of sampled ones (the reference samples).
    #[arg(long)]
    greedy: bool,
    /// Explicit comma-separated seeds (overrides --episodes).
    #[arg(long, value_delimiter = ',', value_name = "S1,S2,...")]
    seeds: Option<Vec<u64>>,
    /// Initial-condition factor range, e.g. 2.5,3.5 (unseen catchup).
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "LO,HI",
        allow_negative_numbers = true
    )]
    init_range: Option<Vec<f64>>,
    /// Write per-episode results and the summary as JSON.
    #[arg(long, value_name = "FILE")]
    output: Option<PathBuf>,
}

#[derive(Args)]
struct SimulateArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Initial-condition factor: catchup a (leader headway h* a) or slowdown
    /// b (all speeds v* b); finite and > 0.
    #[arg(
        long,
        value_name = "F",
        allow_negative_numbers = true,
        required_if_eq("env_kind", "cacc")
    )]
    init_factor: Option<f64>,
    /// Environment: the platoon (cacc) or the 5x5 traffic-signal grid in SUMO (atsc).
    #[arg(long = "env", value_enum, default_value_t = EnvKind::Cacc)]
    env_kind: EnvKind,
    /// SUMO's seed (atsc only), 0..=2147483647.
    #[arg(long, required_if_eq("env_kind", "atsc"))]
    seed: Option<u64>,
    /// Actions file: one line per step, N comma-separated integers in 0..=3
    /// (atsc: 25 phases in 0..=4 per 5 s step).
    #[arg(long, value_name = "FILE", required_unless_present = "policy")]
    actions: Option<PathBuf>,
    /// A trained run directory whose greedy policy chooses the actions.
    #[arg(long, value_name = "DIR", conflicts_with = "actions")]
    policy: Option<PathBuf>,
    /// Output CSV (written atomically).
    #[arg(long, value_name = "OUT.csv")]
    output: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    env: EnvArgs,
    #[command(flatten)]
    algo: AlgoArgs,
    /// Timed repetitions (a fresh run each).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
}

#[derive(Args)]
struct ConfigArgs {
    #[command(flatten)]
    env: EnvArgs,
    #[command(flatten)]
    algo: AlgoArgs,
}

fn parse_scenario(s: &str) -> Result<Scenario, String> {
    s.parse()
}

fn parse_algorithm(s: &str) -> Result<Algorithm, String> {
    s.parse()
}

impl EnvArgs {
    /// The configuration file (or defaults) with the flags applied.
    fn load(&self) -> Result<Config> {
        let mut cfg = match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::default(),
        };
        if let Some(s) = self.scenario {
            cfg.env.scenario = s;
        }
        if let Some(n) = self.vehicles {
            cfg.env.vehicles = n;
        }
        Ok(cfg)
    }

    fn resolve(&self) -> Result<Config> {
        let cfg = self.load()?;
        cfg.validate()?;
        Ok(cfg)
    }
}

impl AlgoArgs {
    fn apply(&self, cfg: &mut Config) {
        if let Some(e) = self.environment {
            cfg.environment = e;
        }
        if let Some(a) = self.algorithm {
            cfg.train.algorithm = a;
        }
        if let Some(s) = self.steps {
            cfg.train.steps = s;
        }
        if let Some(s) = self.seed {
            cfg.train.seed = s;
        }
        if let Some(n) = self.quantize {
            cfg.consensus.quantize = n;
        }
    }
}

fn full_config(env: &EnvArgs, algo: &AlgoArgs) -> Result<Config> {
    let mut cfg = env.load()?;
    algo.apply(&mut cfg);
    if cfg.environment == Environment::Atsc && (env.scenario.is_some() || env.vehicles.is_some()) {
        bail!(
            "--scenario and --vehicles are platoon settings; the traffic grid (--env atsc) has 25 intersections (set its [atsc] table with --config)"
        );
    }
    cfg.validate()?;
    Ok(cfg)
}

fn read_text(path: &Path, what: &str) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {what} {}", path.display()))
}

/// Progress of a training run: a bar on a terminal, log lines otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    /// ATSC: steps and simulated seconds of one episode (the bar then
    /// shows episodes and simulated time).
    atsc: Option<(u64, u64)>,
    start: Instant,
    next_log: u64,
    log_every: u64,
}

impl Progress {
    fn new(total: u64, done: u64, atsc: Option<(u64, u64)>) -> Self {
        let template = if atsc.is_some() {
            "{bar:40} {msg}  eta {eta}"
        } else {
            "{bar:40} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}"
        };
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = indicatif::ProgressBar::new(total);
            b.set_style(
                indicatif::ProgressStyle::with_template(template)
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            b.set_position(done);
            b
        });
        let log_every = (total / 20).max(1);
        Progress {
            bar,
            atsc,
            start: Instant::now(),
            next_log: done + log_every,
            log_every,
        }
    }
}

impl Observer for Progress {
    fn episode(&mut self, row: &EpisodeRow, total: u64) {
        let msg = match self.atsc {
            Some((steps, secs)) => format!(
                "episode {}/{}  simulated {:.1} h  train reward {:.2}",
                row.episode,
                total.div_ceil(steps.max(1)),
                (row.episode * secs) as f64 / 3600.0,
                row.reward
            ),
            None => format!("test reward {:.2}", row.reward),
        };
        if let Some(b) = &self.bar {
            b.set_length(total);
            b.set_position(row.step.min(total));
            b.set_message(msg);
        } else if row.step >= self.next_log || row.step >= total {
            let secs = self.start.elapsed().as_secs_f64();
            if self.atsc.is_some() {
                eprintln!("step {}/{} {msg} ({secs:.0} s)", row.step, total);
            } else {
                eprintln!(
                    "step {}/{} episode {} {msg} ({secs:.0} s)",
                    row.step, total, row.episode
                );
            }
            self.next_log = row.step + self.log_every;
        }
    }
}

fn cmd_train(a: &TrainArgs) -> Result<()> {
    let start = Instant::now();
    let (cfg, opts) = match &a.resume {
        Some(dir) => {
            let given: Vec<&str> = [
                ("--config", a.env.config.is_some()),
                ("--scenario", a.env.scenario.is_some()),
                ("--vehicles", a.env.vehicles.is_some()),
                ("--algorithm", a.algo.algorithm.is_some()),
                ("--seed", a.algo.seed.is_some()),
                ("--quantize", a.algo.quantize.is_some()),
                ("--env", a.algo.environment.is_some()),
            ]
            .into_iter()
            .filter_map(|(flag, on)| on.then_some(flag))
            .collect();
            if !given.is_empty() {
                bail!(
                    "--resume continues a run with its own configuration: only --steps may be given with it, not {}",
                    given.join(", ")
                );
            }
            let opts = RunOptions {
                dir: dir.clone(),
                resume: true,
                steps: a.algo.steps,
            };
            (None, opts)
        }
        None => {
            let cfg = full_config(&a.env, &a.algo)?;
            let opts = RunOptions {
                dir: a.output.clone(),
                resume: false,
                steps: None,
            };
            (Some(cfg), opts)
        }
    };
    let total = cfg
        .as_ref()
        .map_or(a.algo.steps.unwrap_or(0), |c| c.train.steps);
    // The environment of a resumed run is its config.toml's.
    let run_cfg = match &cfg {
        Some(c) => Some(c.clone()),
        None => Config::load(&opts.dir.join(train::CONFIG_FILE)).ok(),
    };
    let atsc = run_cfg
        .filter(|c| c.environment == Environment::Atsc)
        .map(|c| {
            let a = c.atsc_config();
            (a.episode_steps as u64, a.episode_s())
        });
    let mut progress = Progress::new(total, 0, atsc);
    let t = train::train_run(cfg, &opts, &mut progress)?;
    if let Some(b) = &progress.bar {
        b.finish_and_clear();
    }
    let secs = start.elapsed().as_secs_f64();
    let last = t.rows().last().map_or(f64::NAN, |r| r.reward);
    let kind = match t.config().environment {
        Environment::Cacc => "test",
        Environment::Atsc => "training",
    };
    eprintln!(
        "trained {} for {} steps ({} episodes) in {:.1} s; last {kind} reward {:.2}; run in {}",
        t.config().train.algorithm,
        t.step(),
        t.episode(),
        secs,
        last,
        opts.dir.display()
    );
    Ok(())
}

/// Check before any work that `path` can be written: its directory exists
/// and it is not itself a directory.
fn check_output(path: &Path) -> Result<()> {
    if path.is_dir() {
        bail!(
            "--output {} is a directory; give a file name",
            path.display()
        );
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        bail!(
            "--output {}: the directory {} does not exist",
            path.display(),
            dir.display()
        );
    }
    Ok(())
}

/// The largest initial-condition factor accepted (catchup: the leader
/// starts up to 10^6 h* behind; slowdown: speeds up to 10^6 v*), so that
/// every reward stays finite.
const MAX_INIT_FACTOR: f64 = 1e6;

/// The most evaluation episodes in one call.
const MAX_EPISODES: usize = 1_000_000;

fn cmd_evaluate(a: &EvaluateArgs) -> Result<()> {
    if let Some(out) = &a.output {
        check_output(out)?;
    }
    let run = RunDir::open(&a.run)?;
    if run.config.environment == Environment::Atsc {
        return evaluate_atsc(a, &run);
    }
    if a.greedy {
        bail!("--greedy is for the traffic grid; the platoon's evaluation is always greedy");
    }
    let episodes = a.episodes.unwrap_or(50);
    let mut cfg = run.config.clone();
    if let Some(r) = &a.init_range {
        let [lo, hi] = r[..] else {
            bail!("--init-range takes two numbers LO,HI, got {}", r.len());
        };
        validate_init_range("--init-range", [lo, hi])?;
        if hi > MAX_INIT_FACTOR {
            bail!(
                "--init-range {lo},{hi} is out of range: allowed factors up to {MAX_INIT_FACTOR:e}"
            );
        }
        cfg.env.init_range = [lo, hi];
    }
    check_episodes(a, episodes)?;
    let seeds = a
        .seeds
        .clone()
        .unwrap_or_else(|| eval::default_seeds(episodes));
    check_seeds(&run, &seeds)?;
    let mut env = CaccEnv::new(&cfg.env);
    let mut team = load_team(&run, &env)?;
    let report = eval::evaluate(&mut env, &mut *team, &seeds)?;
    let s = &report.summary;
    if !s.reward.is_finite() {
        bail!(
            "the evaluation reward is not finite ({}): the initial conditions are outside what the platoon model can represent",
            s.reward
        );
    }
    let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
    println!(
        "{:<10} {:<9} {:>10} {:>12} {:>13} {:>11}",
        "algorithm", "scenario", "reward", "avg_headway", "avg_velocity", "collisions"
    );
    println!(
        "{:<10} {:<9} {:>10.2} {:>12} {:>13} {:>11}",
        cfg.train.algorithm.name(),
        cfg.env.scenario.to_string(),
        s.reward,
        fmt(s.avg_headway),
        fmt(s.avg_velocity),
        format!("{}/{}", s.collisions, s.episodes)
    );
    if let Some(out) = &a.output {
        let json = serde_json::to_string_pretty(&report)?;
        write_atomic(out, json.as_bytes())?;
    }
    Ok(())
}

/// `--episodes` within bounds (when no explicit seeds are given).
fn check_episodes(a: &EvaluateArgs, episodes: usize) -> Result<()> {
    if a.seeds.is_none() && !(1..=MAX_EPISODES).contains(&episodes) {
        bail!("--episodes {episodes} is out of range: allowed 1..={MAX_EPISODES}");
    }
    if a.seeds.as_ref().is_some_and(|s| s.len() > MAX_EPISODES) {
        bail!("--seeds gives more than {MAX_EPISODES} seeds");
    }
    Ok(())
}

/// At least one seed; a warning for seeds the run trained on.
fn check_seeds(run: &RunDir, seeds: &[u64]) -> Result<()> {
    if seeds.is_empty() {
        bail!("--seeds needs at least one seed");
    }
    if let Some(s) = run.overlapping_training_seed(seeds) {
        eprintln!("warning: evaluation seed {s} was also a training seed of this run");
    }
    Ok(())
}

/// `macacc evaluate` of a traffic-grid run: seeds 10000, 20000, ...,
/// sampled actions unless `--greedy`, traffic metrics from SUMO.
fn evaluate_atsc(a: &EvaluateArgs, run: &RunDir) -> Result<()> {
    use macacc::env::atsc::AtscEnv;
    if a.init_range.is_some() {
        bail!("--init-range is a platoon setting; this run is on the traffic grid (atsc)");
    }
    let episodes = a.episodes.unwrap_or(10);
    check_episodes(a, episodes)?;
    let seeds = a
        .seeds
        .clone()
        .unwrap_or_else(|| eval::atsc::default_seeds(episodes));
    if let Some(&s) = seeds.iter().find(|&&s| s > i32::MAX as u64) {
        bail!("seed {s} is out of range: SUMO takes seeds in 0..=2147483647");
    }
    check_seeds(run, &seeds)?;
    let cfg = &run.config;
    let mut env = AtscEnv::new(&cfg.atsc_config(), &train::atsc_cache_dir(&run.dir))?;
    let policy = load_team(run, &env)?;
    let report = eval::atsc::evaluate(&mut env, policy, &seeds, a.greedy)?;
    let s = &report.summary;
    println!(
        "{:<10} {:>8} {:>10} {:>10} {:>11} {:>14} {:>9}",
        "algorithm", "actions", "reward", "avg_queue", "avg_wait_s", "trip_delay_s", "arrived"
    );
    println!(
        "{:<10} {:>8} {:>10.2} {:>10.3} {:>11.2} {:>14.2} {:>9.1}",
        cfg.train.algorithm.name(),
        if s.sampled { "sampled" } else { "greedy" },
        s.reward,
        s.avg_queue,
        s.avg_wait_s,
        s.avg_trip_delay_s,
        s.arrived
    );
    if let Some(out) = &a.output {
        write_atomic(out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    }
    Ok(())
}

fn cmd_simulate(a: &SimulateArgs) -> Result<()> {
    if a.env_kind == EnvKind::Atsc {
        let (Some(seed), Some(actions)) = (a.seed, &a.actions) else {
            bail!("--env atsc needs --seed S and --actions FILE");
        };
        let atsc = match &a.env.config {
            Some(p) => Config::load(p)?.atsc_config(),
            None => Default::default(),
        };
        return atsc_simulate::cmd(&atsc, seed, actions, &a.output);
    }
    let init_factor = a.init_factor.context("--init-factor is required")?;
    if !(init_factor.is_finite() && init_factor > 0.0 && init_factor <= MAX_INIT_FACTOR) {
        bail!(
            "--init-factor {init_factor} is out of range: allowed a number in (0, {MAX_INIT_FACTOR:e}]"
        );
    }
    check_output(&a.output)?;
    let traj = match (&a.actions, &a.policy) {
        (Some(path), _) => {
            let cfg = a.env.resolve()?;
            let text = read_text(path, "actions file")?;
            let actions = simulate::parse_actions(&text, cfg.env.vehicles)
                .with_context(|| format!("in {}", path.display()))?;
            let mut env = CaccEnv::new(&cfg.env);
            env.reset_with_factor(init_factor);
            let traj = simulate::run_actions(&mut env, &actions)?;
            let used = traj.len() - 1;
            if used < actions.len() {
                eprintln!(
                    "note: the episode ended after {used} steps; the last {} of the {} action lines were not used",
                    actions.len() - used,
                    actions.len()
                );
            }
            traj
        }
        (None, Some(dir)) => {
            let run = RunDir::open(dir)?;
            let mut cfg = run.config.clone();
            if let Some(s) = a.env.scenario {
                cfg.env.scenario = s;
            }
            if a.env.vehicles.is_some_and(|n| n != cfg.env.vehicles) {
                bail!(
                    "--vehicles differs from the run's platoon ({} vehicles); the policy has one agent per vehicle",
                    cfg.env.vehicles
                );
            }
            let mut env = CaccEnv::new(&cfg.env);
            let mut team = load_team(&run, &env)?;
            env.reset_with_factor(init_factor);
            team.reset();
            simulate::run(&mut env, true, |e, acts| {
                team.choose(e, acts);
                Ok(true)
            })?
        }
        (None, None) => bail!("give --actions FILE or --policy DIR"),
    };
    write_atomic(&a.output, traj.to_csv().as_bytes())?;
    Ok(())
}

fn cmd_bench(a: &BenchArgs) -> Result<()> {
    let mut cfg = full_config(&a.env, &a.algo)?;
    if a.algo.steps.is_none() {
        cfg.train.steps = 100_000;
    }
    if a.repeats == 0 {
        bail!("--repeats must be >= 1");
    }
    if cfg.environment == Environment::Atsc {
        return bench_atsc(cfg, a.repeats);
    }
    let cfg = cfg.resolved();
    let mut rates = Vec::with_capacity(a.repeats);
    for r in 0..a.repeats {
        let env = CaccEnv::new(&cfg.env);
        let mut t = train::Trainer::new(cfg.clone(), env)?;
        let start = Instant::now();
        while !t.finished() {
            t.advance()?;
        }
        t.flush()?;
        let secs = start.elapsed().as_secs_f64();
        let rate = t.step() as f64 / secs;
        eprintln!(
            "run {}: {} steps in {:.2} s = {:.0} steps/s",
            r + 1,
            t.step(),
            secs,
            rate
        );
        rates.push(rate);
    }
    rates.sort_by(f64::total_cmp);
    let med = rates[rates.len() / 2];
    println!(
        "{} {} vehicles={} steps={} threads={}: steps/s min {:.0} median {:.0} max {:.0}; 1M steps ~ {:.1} s",
        cfg.train.algorithm,
        cfg.env.scenario,
        cfg.env.vehicles,
        cfg.train.steps,
        rayon::current_num_threads(),
        rates[0],
        med,
        rates[rates.len() - 1],
        1e6 / med
    );
    Ok(())
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// `macacc bench --env atsc`: per repeat one training episode (the
/// learner on the SUMO grid), then plain `sumo` for the same simulated
/// time and seed twice: with static programs replaying the episode's
/// signal timings (the same simulation: the speed target's baseline) and
/// with the network's own programs; the medians, the ratio and the
/// learner's share of the episode (the time outside SUMO and TraCI).
fn bench_atsc(cfg: Config, repeats: usize) -> Result<()> {
    use macacc::env::atsc::episodes::TrainingEnv;
    use macacc::env::atsc::{
        AtscEnv, default_cache_dir, replay_programs, time_plain_sumo, time_plain_sumo_with,
    };
    use std::sync::atomic::Ordering;
    let mut cfg = cfg.resolved();
    let atsc = cfg.atsc_config();
    cfg.train.steps = atsc.episode_steps as u64;
    let cache = default_cache_dir();
    let seed = cfg.training_seed(0);
    let programs = std::env::temp_dir().join(format!("macacc-replay-{}.xml", std::process::id()));
    let (mut episode, mut replay, mut own, mut share) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for r in 0..repeats {
        let mut env = TrainingEnv::new(AtscEnv::new(&atsc, &cache)?);
        let nanos = env.env_nanos();
        let log = env.action_log();
        let mut t = train::Trainer::without_tests(cfg.clone(), Box::new(env))?;
        let start = Instant::now();
        t.advance()?;
        let secs = start.elapsed().as_secs_f64();
        let env_secs = nanos.load(Ordering::Relaxed) as f64 / 1e9;
        let actions = log
            .lock()
            .map_err(|_| anyhow!("the action log is poisoned"))?;
        std::fs::write(&programs, replay_programs(&atsc, &actions)?)
            .with_context(|| format!("cannot write {}", programs.display()))?;
        let same = time_plain_sumo_with(&atsc, &cache, seed, Some(&programs), None);
        let _ = std::fs::remove_file(&programs);
        let same = same?.as_secs_f64();
        let sumo = time_plain_sumo(&atsc, &cache, seed)?.as_secs_f64();
        let learner = ((secs - env_secs) / secs).max(0.0);
        eprintln!(
            "run {}: training episode {secs:.2} s (environment {env_secs:.2} s, learner {:.1}%), plain sumo with the episode's timings {same:.2} s, with the network's own programs {sumo:.2} s",
            r + 1,
            100.0 * learner
        );
        episode.push(secs);
        replay.push(same);
        own.push(sumo);
        share.push(learner);
    }
    let (e, p, o, l) = (
        median(&mut episode),
        median(&mut replay),
        median(&mut own),
        median(&mut share),
    );
    println!(
        "{} atsc {} s simulated, {} steps, threads={}: median training episode {e:.2} s, plain sumo with its signal timings {p:.2} s, ratio {:.3} (target <= 1.15); learner share {:.1}% (target < 10%); plain sumo with the network's own programs {o:.2} s",
        cfg.train.algorithm,
        atsc.episode_s(),
        atsc.episode_steps,
        rayon::current_num_threads(),
        e / p,
        100.0 * l
    );
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Train(a) => cmd_train(a),
        Command::Evaluate(a) => cmd_evaluate(a),
        Command::Simulate(a) => cmd_simulate(a),
        Command::Bench(a) => cmd_bench(a),
        Command::Sweep(a) => macacc::sweep::run(a),
        Command::Reproduce(a) => macacc::sweep::reproduce(a),
        Command::Report(a) => macacc::report::run(a),
        Command::Config(a) => full_config(&a.env, &a.algo).map(|c| {
            // The traffic grid's reference settings (SPEC 9) in full; the
            // platoon's as before, with the per-algorithm values omitted.
            let c = match c.environment {
                Environment::Atsc => c.resolved(),
                Environment::Cacc => c.with_env_defaults(),
            };
            print!("{}", c.to_toml());
            if c.train.coop_gamma.is_none() && c.train.reward_norm.is_none() {
                println!(
                    "# coop_gamma = ...   (omitted: the algorithm's reference value, SPEC section 3)\n\
                     # reward_norm = ...  (omitted: the algorithm's reference value, SPEC section 3)"
                );
            }
        }),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
