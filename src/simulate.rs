//! `macacc simulate`: run the platoon on a given action sequence or a
//! trained policy and record its trajectory in the CSV layout of issue 2:
//! `step, h_1..h_N, v_1..v_N, u_1..u_N, r_1..r_N, o_1_1..o_N_5[, a_1..a_N]`;
//! or the traffic grid on an action sequence or a trained policy
//! ([`crate::env::atsc::simulate`]), headless or replayed in sumo-gui.
//! [`run`] carries out a [`SimulateRequest`].

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use thiserror::Error;

use crate::config::{Config, Environment};
use crate::env::MultiAgentEnv;
use crate::env::atsc::gui::GuiOptions;
use crate::env::atsc::simulate::{QueueMatrix, Recorded, Replay};
use crate::env::atsc::{AtscEnv, default_cache_dir, simulate as grid};
use crate::env::cacc::{CaccConfig, CaccEnv, N_ACTIONS, OBS_DIM, Scenario};
use crate::eval::request::MAX_INIT_FACTOR;
use crate::io::{push_f64, write_atomic};
use crate::report::figures::{self, Figure, Kind, Panel};
use crate::request::{MAX_SUMO_SEED, Spelling, check_output};
use crate::run::{RunDir, load_team};
use crate::train::atsc_cache_dir;

/// What chooses the actions.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// An actions file (see [`parse_actions`]).
    Actions(PathBuf),
    /// A trained run directory, whose greedy policy chooses.
    Policy(PathBuf),
}

/// What to simulate.
#[derive(Debug, Clone)]
pub struct SimulateRequest {
    pub environment: Environment,
    /// The configuration (a file's, or the defaults): the platoon of an
    /// actions file, the traffic grid's `[atsc]` table. A policy brings its
    /// run's own.
    pub config: Config,
    /// The platoon: a scenario replacing the configuration's (or the run's).
    pub scenario: Option<Scenario>,
    /// The platoon: a number of vehicles replacing the configuration's (a
    /// policy's run must have as many).
    pub vehicles: Option<usize>,
    pub source: Source,
    /// The platoon: the initial-condition factor, in (0, 1e6].
    pub init_factor: Option<f64>,
    /// The traffic grid: SUMO's seed, in 0..=2147483647.
    pub seed: Option<u64>,
    /// The CSV file (written atomically).
    pub output: PathBuf,
    /// Also draw the episode to this `.png` or `.svg` file: the platoon's
    /// trajectory (headway, speed and acceleration against time), the
    /// traffic grid's queue heatmap.
    pub plot: Option<PathBuf>,
    /// The traffic grid: replay the episode in sumo-gui.
    pub gui: Option<GuiReplay>,
    pub spelling: Spelling,
}

/// How to replay the traffic grid in sumo-gui: the same simulation as the
/// headless run (same network, routes, seed and actions, hence the same
/// CSV), shown on the display `DISPLAY` names.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GuiReplay {
    /// A pause after each 5 s control step, to watch.
    pub delay_ms: u64,
    /// A screenshot of the view, taken while the last step is drawn
    /// (a `.png` file).
    pub screenshot: Option<PathBuf>,
}

/// The longest `gui_delay` [ms] (a minute per step).
pub const MAX_GUI_DELAY_MS: u64 = 60_000;

/// A request that cannot be run.
#[derive(Debug, Error, PartialEq)]
pub enum SimulateError {
    #[error("{arg} is required for the {env}")]
    Missing { arg: String, env: &'static str },
    #[error("{arg} is a platoon setting; the traffic grid (atsc) {what}")]
    PlatoonOnly { arg: String, what: &'static str },
    #[error(
        "{arg} is a traffic-grid (atsc) setting; the platoon starts from its initial-condition factor"
    )]
    GridOnly { arg: String },
    #[error("{arg} {value} is out of range: allowed a number in (0, {MAX_INIT_FACTOR:e}]")]
    InitFactor { arg: String, value: f64 },
    #[error("{arg} {value} is out of range: SUMO takes seeds in 0..={MAX_SUMO_SEED}")]
    SumoSeed { arg: String, value: u64 },
    #[error("{arg} {path}: allowed a file ending in .png or .svg")]
    PlotFormat { arg: String, path: String },
    #[error("{arg} {value} is out of range: allowed 0..={MAX_GUI_DELAY_MS} milliseconds")]
    GuiDelay { arg: String, value: u64 },
    #[error("{arg} {path}: sumo-gui's screenshot is written as PNG: allowed a file ending in .png")]
    ScreenshotFormat { arg: String, path: String },
    #[error("{arg} is a traffic-grid (atsc) setting: the platoon has no GUI")]
    GuiGridOnly { arg: String },
    #[error(
        "the run {dir} is a run of environment \"{run}\", not \"{asked}\": simulate it with {arg} {run}"
    )]
    RunEnvironment {
        arg: String,
        dir: String,
        run: Environment,
        asked: Environment,
    },
    #[error(
        "{arg} {value} differs from the run's platoon ({run} vehicles); the policy has one agent per vehicle"
    )]
    Vehicles {
        arg: String,
        value: usize,
        run: usize,
    },
}

/// What [`run`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Simulated {
    pub output: PathBuf,
    /// Steps simulated (rows after the initial one) and agents.
    pub steps: usize,
    pub agents: usize,
    /// Action lines of the file left unused because the episode ended.
    pub unused_lines: usize,
}

impl SimulateRequest {
    /// Check the arguments against the environment before any work.
    pub fn check(&self) -> Result<(), SimulateError> {
        let sp = self.spelling;
        if let Some(p) = &self.plot
            && PlotFormat::of(p).is_none()
        {
            return Err(SimulateError::PlotFormat {
                arg: sp.arg("plot"),
                path: p.display().to_string(),
            });
        }
        match self.environment {
            Environment::Atsc => {
                if let Some(g) = &self.gui {
                    if g.delay_ms > MAX_GUI_DELAY_MS {
                        return Err(SimulateError::GuiDelay {
                            arg: sp.arg("gui_delay"),
                            value: g.delay_ms,
                        });
                    }
                    if let Some(p) = &g.screenshot
                        && PlotFormat::of(p) != Some(PlotFormat::Png)
                    {
                        return Err(SimulateError::ScreenshotFormat {
                            arg: sp.arg("screenshot"),
                            path: p.display().to_string(),
                        });
                    }
                }
                let given = [
                    ("init_factor", self.init_factor.is_some()),
                    ("scenario", self.scenario.is_some()),
                    ("vehicles", self.vehicles.is_some()),
                ];
                if let Some((k, _)) = given.iter().find(|(_, on)| *on) {
                    return Err(SimulateError::PlatoonOnly {
                        arg: sp.arg(k),
                        what: "has 25 intersections and starts from its own state",
                    });
                }
                match self.seed {
                    None => {
                        return Err(SimulateError::Missing {
                            arg: sp.arg("seed"),
                            env: "traffic grid (atsc)",
                        });
                    }
                    Some(s) if s > MAX_SUMO_SEED => {
                        return Err(SimulateError::SumoSeed {
                            arg: sp.arg("seed"),
                            value: s,
                        });
                    }
                    Some(_) => {}
                }
            }
            Environment::Cacc => {
                let Some(f) = self.init_factor else {
                    return Err(SimulateError::Missing {
                        arg: sp.arg("init_factor"),
                        env: "platoon (cacc)",
                    });
                };
                if !(f.is_finite() && f > 0.0 && f <= MAX_INIT_FACTOR) {
                    return Err(SimulateError::InitFactor {
                        arg: sp.arg("init_factor"),
                        value: f,
                    });
                }
                if self.seed.is_some() {
                    return Err(SimulateError::GridOnly {
                        arg: sp.arg("seed"),
                    });
                }
                if self.gui.is_some() {
                    return Err(SimulateError::GuiGridOnly { arg: sp.arg("gui") });
                }
            }
        }
        Ok(())
    }
}

/// The run in `dir`, refused (naming the `--env` to use) when it is a run
/// of another environment than `asked`.
fn open_run_of(req: &SimulateRequest, dir: &Path, asked: Environment) -> Result<RunDir> {
    let run = RunDir::open(dir)?;
    if run.config.environment != asked {
        return Err(SimulateError::RunEnvironment {
            arg: req.spelling.arg("env"),
            dir: dir.display().to_string(),
            run: run.config.environment,
            asked,
        }
        .into());
    }
    Ok(run)
}

fn read_actions(path: &Path) -> Result<String> {
    std::fs::read_to_string(path)
        .with_context(|| format!("cannot read actions file {}", path.display()))
}

/// Carry out `req`: check it, simulate, write the CSV.
pub fn run(req: &SimulateRequest) -> Result<Simulated> {
    req.check()?;
    check_output(req.spelling.arg("output"), &req.output)?;
    if let Some(p) = &req.plot {
        check_output(req.spelling.arg("plot"), p)?;
    }
    if let Some(p) = req.gui.as_ref().and_then(|g| g.screenshot.as_ref()) {
        check_output(req.spelling.arg("screenshot"), p)?;
    }
    let (csv, steps, agents, unused_lines) = match (&req.source, req.environment) {
        (Source::Actions(path), Environment::Atsc) => {
            let text = read_actions(path)?;
            let acts =
                grid::parse_actions(&text).with_context(|| format!("in {}", path.display()))?;
            let mut env = AtscEnv::new(&req.config.atsc_config(), &default_cache_dir())?;
            let (replay, seed) = grid_replay(req, &mut env)?;
            let rec = grid::run_replay(&mut env, seed, &acts, &replay)?;
            grid_plot(req, &rec, &env, seed, "actions file")?;
            (rec.csv, acts.len(), env.n_agents(), 0)
        }
        (Source::Policy(dir), Environment::Atsc) => {
            let run = open_run_of(req, dir, Environment::Atsc)?;
            let mut env = AtscEnv::new(&run.config.atsc_config(), &atsc_cache_dir(&run.dir))?;
            let mut policy = load_team(&run, &env)?;
            let (replay, seed) = grid_replay(req, &mut env)?;
            policy.reset();
            let steps = env.episode_steps();
            let rec = grid::record(&mut env, seed, steps, &replay, |e, _, a| {
                policy.choose(e, a);
                Ok(())
            })?;
            let what = run.config.train.algorithm.to_string();
            grid_plot(req, &rec, &env, seed, &what)?;
            (rec.csv, steps, env.n_agents(), 0)
        }
        (Source::Actions(path), Environment::Cacc) => {
            let mut cfg = req.config.clone();
            if let Some(s) = req.scenario {
                cfg.env.scenario = s;
            }
            if let Some(n) = req.vehicles {
                cfg.env.vehicles = n;
            }
            cfg.validate()?;
            let text = read_actions(path)?;
            let actions = parse_actions(&text, cfg.env.vehicles)
                .with_context(|| format!("in {}", path.display()))?;
            let mut env = CaccEnv::new(&cfg.env);
            env.reset_with_factor(req.init_factor.unwrap_or(1.0));
            let traj = run_actions(&mut env, &actions)?;
            let used = traj.len() - 1;
            if let Some(p) = &req.plot {
                let title = format!("{} (actions file), N = {}", cfg.env.scenario, traj.n);
                write_plot(p, &trajectory_figure(&traj, &cfg.env, &title))?;
            }
            (traj.to_csv(), used, traj.n, actions.len() - used)
        }
        (Source::Policy(dir), Environment::Cacc) => {
            let run = open_run_of(req, dir, Environment::Cacc)?;
            let mut cfg = run.config.clone();
            if let Some(s) = req.scenario {
                cfg.env.scenario = s;
            }
            if let Some(n) = req.vehicles.filter(|&n| n != cfg.env.vehicles) {
                return Err(SimulateError::Vehicles {
                    arg: req.spelling.arg("vehicles"),
                    value: n,
                    run: cfg.env.vehicles,
                }
                .into());
            }
            let mut env = CaccEnv::new(&cfg.env);
            let mut team = load_team(&run, &env)?;
            env.reset_with_factor(req.init_factor.unwrap_or(1.0));
            team.reset();
            let traj = record(&mut env, true, |e, acts| {
                team.choose(e, acts);
                Ok(true)
            })?;
            if let Some(p) = &req.plot {
                let title = format!(
                    "{} ({}), N = {}",
                    cfg.env.scenario, cfg.train.algorithm, traj.n
                );
                write_plot(p, &trajectory_figure(&traj, &cfg.env, &title))?;
            }
            (traj.to_csv(), traj.len() - 1, traj.n, 0)
        }
    };
    write_atomic(&req.output, csv.as_bytes())?;
    Ok(Simulated {
        output: req.output.clone(),
        steps,
        agents,
        unused_lines,
    })
}

/// The greedy episode of the run in `dir` from the initial condition
/// evaluation seed `seed` draws (the report's example episodes), with the
/// run's platoon settings.
pub fn policy_episode(dir: &Path, seed: u64) -> Result<(Trajectory, CaccConfig)> {
    let run = RunDir::open(dir)?;
    let cfg = run.config.env.clone();
    let mut env = CaccEnv::new(&cfg);
    let mut team = load_team(&run, &env)?;
    env.set_train_mode(false);
    env.reset(seed)?;
    team.reset();
    let traj = record(&mut env, true, |e, acts| {
        team.choose(e, acts);
        Ok(true)
    })?;
    Ok((traj, cfg))
}

/// [`policy_episode`] of an archived run (`macacc archive`), which has no
/// model but the greedy actions of that episode in `actions`: the same
/// initial condition and actions replay the same episode, bit for bit.
pub fn replay_episode(dir: &Path, actions: &Path, seed: u64) -> Result<(Trajectory, CaccConfig)> {
    let text = crate::io::read_bounded(&dir.join("config.toml"), 1 << 20)
        .with_context(|| format!("cannot read {}/config.toml", dir.display()))?;
    let text = String::from_utf8(text).context("config.toml is not UTF-8")?;
    let config = Config::from_toml(&text, "config.toml")?;
    let cfg = config.env.clone();
    let actions = read_actions(actions)?;
    let actions = parse_actions(&actions, cfg.vehicles)?;
    let mut env = CaccEnv::new(&cfg);
    env.set_train_mode(false);
    env.reset(seed)?;
    let traj = run_actions(&mut env, &actions)?;
    Ok((traj, cfg))
}

/// The OVM controller's episode (every vehicle on `action`) on `cfg` from
/// the initial condition `seed` draws.
pub fn fixed_episode(cfg: &CaccConfig, seed: u64, action: usize) -> Result<Trajectory> {
    let mut env = CaccEnv::new(cfg);
    env.set_train_mode(false);
    env.reset(seed)?;
    record(&mut env, true, |_, acts| {
        acts.fill(action);
        Ok(true)
    })
}

/// The image formats `--plot` writes, by file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlotFormat {
    Png,
    Svg,
}

impl PlotFormat {
    /// The format of `path` by its extension (case-insensitive).
    pub fn of(path: &Path) -> Option<Self> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "png" => Some(Self::Png),
            "svg" => Some(Self::Svg),
            _ => None,
        }
    }
}

/// Draw `fig` to `path` (PNG or SVG by its extension), atomically.
pub fn write_plot(path: &Path, fig: &Figure) -> Result<()> {
    let bytes = match PlotFormat::of(path) {
        Some(PlotFormat::Png) => figures::png(fig)?,
        Some(PlotFormat::Svg) => figures::svg(fig)?.into_bytes(),
        None => bail!("{}: allowed a file ending in .png or .svg", path.display()),
    };
    write_atomic(path, &bytes).with_context(|| format!("cannot write the plot {}", path.display()))
}

/// The trajectory as three stacked panels against time: headway (with
/// h* and the safe headway h_c), speed (with v*) and acceleration (with
/// the limits), one line per vehicle coloured by platoon position.
pub fn trajectory_figure(traj: &Trajectory, cfg: &CaccConfig, title: &str) -> Figure {
    let n = traj.n;
    let line = |get: &dyn Fn(&Row) -> &[f64], i: usize| {
        let pts = traj
            .rows
            .iter()
            .enumerate()
            .map(|(t, r)| (t as f64 * cfg.dt, get(r)[i]))
            .collect();
        (format!("vehicle {}", i + 1), pts)
    };
    // The acceleration at t = 0 is no applied one: its panel starts at t = 1.
    let accel = |i: usize| {
        let pts = traj
            .rows
            .iter()
            .enumerate()
            .skip(1)
            .map(|(t, r)| (t as f64 * cfg.dt, r.u[i]))
            .collect();
        (format!("vehicle {}", i + 1), pts)
    };
    let panels = vec![
        Panel {
            y_label: "Headway [m]".into(),
            lines: (0..n).map(|i| line(&|r: &Row| &r.h, i)).collect(),
            refs: vec![
                (format!("target h* = {} m", cfg.h_star), cfg.h_star),
                (format!("safe headway h_c = {} m", cfg.h_c), cfg.h_c),
            ],
        },
        Panel {
            y_label: "Speed [m/s]".into(),
            lines: (0..n).map(|i| line(&|r: &Row| &r.v, i)).collect(),
            refs: vec![(format!("target v* = {} m/s", cfg.v_star), cfg.v_star)],
        },
        Panel {
            y_label: "Acceleration [m/s^2]".into(),
            lines: (0..n).map(accel).collect(),
            refs: vec![],
        },
    ];
    Figure {
        id: "trajectory".into(),
        title: title.into(),
        caption: String::new(),
        x_label: "Time [s]".into(),
        y_label: String::new(),
        kind: Kind::Panels { panels },
    }
}

/// The grid's replay settings (turning the GUI on in `env` if asked for)
/// and SUMO's seed ([`SimulateRequest::check`] made sure of one).
fn grid_replay(req: &SimulateRequest, env: &mut AtscEnv) -> Result<(Replay, u64)> {
    let mut replay = Replay::default();
    if let Some(g) = &req.gui {
        env.set_gui(Some(GuiOptions::default()))?;
        replay.delay = std::time::Duration::from_millis(g.delay_ms);
        // sumo-gui runs in our working directory, but an absolute path
        // keeps the file where the user meant whatever it does.
        replay.screenshot =
            match &g.screenshot {
                Some(p) => Some(std::path::absolute(p).with_context(|| {
                    format!("cannot resolve the screenshot path {}", p.display())
                })?),
                None => None,
            };
    }
    Ok((replay, req.seed.unwrap_or_default()))
}

/// Draw the grid's queue heatmap if `--plot` asks for it.
fn grid_plot(
    req: &SimulateRequest,
    rec: &Recorded,
    env: &AtscEnv,
    seed: u64,
    what: &str,
) -> Result<()> {
    if let Some(p) = &req.plot {
        let m = QueueMatrix::from_rewards(&rec.rewards, f64::from(env.config().control_interval_s));
        write_plot(p, &queue_figure(&m, &queue_title(seed, what)))?;
    }
    Ok(())
}

/// The queue heatmap's title: the seed and what chose the actions (an
/// algorithm's name or "actions file").
pub fn queue_title(seed: u64, what: &str) -> String {
    format!("Traffic grid, SUMO seed {seed} ({what}): queue per intersection")
}

/// The traffic grid's queue heatmap: one row per intersection (nt1 at the
/// top), one column per control step (its end time), colour the halting
/// vehicles of `m`.
pub fn queue_figure(m: &QueueMatrix, title: &str) -> Figure {
    Figure {
        id: "queue".into(),
        title: title.into(),
        caption: String::new(),
        x_label: "Time [s]".into(),
        y_label: "Intersection".into(),
        kind: Kind::Heatmap {
            rows: (1..=m.queue.len()).map(|i| format!("nt{i}")).collect(),
            x: m.time_s.clone(),
            values: m.queue.clone(),
            value_label: "Halting vehicles (minus the reward)".into(),
        },
    }
}

/// Parse an actions file: one line per step, `n` comma-separated integers in
/// `0..N_ACTIONS`. Errors name the (1-based) line. Trailing blank lines are
/// ignored; a blank line before the last action line is an error.
pub fn parse_actions(text: &str, n: usize) -> Result<Vec<Vec<usize>>> {
    let lines: Vec<&str> = text.lines().collect();
    let last = lines.iter().rposition(|l| !l.trim().is_empty());
    let Some(last) = last else {
        bail!(
            "the actions file has no action lines (expected {n} comma-separated actions per line)"
        );
    };
    let mut out = Vec::with_capacity(last + 1);
    for (k, line) in lines[..=last].iter().enumerate() {
        let lineno = k + 1;
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != n || fields.iter().any(|f| f.is_empty()) {
            let got = if line.trim().is_empty() {
                0
            } else {
                fields.len()
            };
            bail!(
                "actions line {lineno}: expected {n} comma-separated actions (one per vehicle), got {got}"
            );
        }
        let mut row = Vec::with_capacity(n);
        for f in fields {
            match parse_action(f) {
                Some(a) if a < N_ACTIONS => row.push(a),
                _ => bail!(
                    "actions line {lineno}: {f:?} is not an action: allowed integers 0..={} (plain digits)",
                    N_ACTIONS - 1
                ),
            }
        }
        out.push(row);
    }
    Ok(out)
}

/// An action written as plain decimal digits without a sign or leading
/// zeros (`0`, `3`; not `+1` or `007`).
pub fn parse_action(f: &str) -> Option<usize> {
    let plain =
        !f.is_empty() && f.bytes().all(|b| b.is_ascii_digit()) && (f == "0" || !f.starts_with('0'));
    if plain { f.parse().ok() } else { None }
}

/// One recorded time index.
#[derive(Debug, Clone)]
struct Row {
    h: Vec<f64>,
    v: Vec<f64>,
    u: Vec<f64>,
    r: Vec<f64>,
    o: Vec<f64>,
    a: Option<Vec<usize>>,
}

/// A recorded episode, row t = 0 being the initial state.
#[derive(Debug, Clone)]
pub struct Trajectory {
    n: usize,
    rows: Vec<Row>,
    with_actions: bool,
}

impl Trajectory {
    fn record(env: &CaccEnv, r: &[f64], a: Option<&[usize]>) -> Row {
        let n = env.n_agents();
        let mut o = vec![0.0; n * OBS_DIM];
        for (i, chunk) in o.chunks_exact_mut(OBS_DIM).enumerate() {
            env.observe(i, chunk);
        }
        Row {
            h: env.headways().to_vec(),
            v: env.speeds().to_vec(),
            u: env.accelerations().to_vec(),
            r: r.to_vec(),
            o,
            a: a.map(<[usize]>::to_vec),
        }
    }

    /// Number of rows (initial state included).
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there are no rows (never, once recorded).
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Training-mode reward vector of row `t` (zeros at t = 0).
    pub fn rewards(&self, t: usize) -> &[f64] {
        &self.rows[t].r
    }

    /// The actions of every step as an actions file ([`parse_actions`]'s
    /// form); `None` when they were not recorded.
    pub fn actions_text(&self) -> Option<String> {
        use std::fmt::Write;
        let mut s = String::new();
        for row in self.rows.iter().skip(1) {
            let a = row.a.as_ref()?;
            for (i, x) in a.iter().enumerate() {
                let _ = write!(s, "{}{x}", if i == 0 { "" } else { "," });
            }
            s.push('\n');
        }
        (!s.is_empty()).then_some(s)
    }

    /// The trajectory as CSV text, numbers in shortest round-trip form.
    pub fn to_csv(&self) -> String {
        use std::fmt::Write;
        let n = self.n;
        let mut s = String::from("step");
        for p in ["h", "v", "u", "r"] {
            for i in 1..=n {
                let _ = write!(s, ",{p}_{i}");
            }
        }
        for i in 1..=n {
            for k in 1..=OBS_DIM {
                let _ = write!(s, ",o_{i}_{k}");
            }
        }
        if self.with_actions {
            for i in 1..=n {
                let _ = write!(s, ",a_{i}");
            }
        }
        s.push('\n');
        for (t, row) in self.rows.iter().enumerate() {
            let _ = write!(s, "{t}");
            for x in row
                .h
                .iter()
                .chain(&row.v)
                .chain(&row.u)
                .chain(&row.r)
                .chain(&row.o)
            {
                s.push(',');
                push_f64(&mut s, *x);
            }
            if self.with_actions {
                match &row.a {
                    Some(a) => a.iter().for_each(|a| {
                        let _ = write!(s, ",{a}");
                    }),
                    None => s.push_str(&",".repeat(n)),
                }
            }
            s.push('\n');
        }
        s
    }
}

/// Run `env` (already reset to its initial state, training mode) choosing
/// each step's actions with `choose`, until the episode ends or `choose`
/// returns `false` (no more actions). `with_actions` adds the `a_i` columns.
pub fn record(
    env: &mut CaccEnv,
    with_actions: bool,
    mut choose: impl FnMut(&CaccEnv, &mut [usize]) -> Result<bool>,
) -> Result<Trajectory> {
    let n = env.n_agents();
    let mut r = vec![0.0; n];
    let mut a = vec![0; n];
    let mut rows = vec![Trajectory::record(env, &r, None)];
    while choose(env, &mut a)? {
        let done = env.step(&a, &mut r)?;
        rows.push(Trajectory::record(env, &r, Some(&a)));
        if done {
            break;
        }
    }
    Ok(Trajectory {
        n,
        rows,
        with_actions,
    })
}

/// Run a fixed action sequence (see [`parse_actions`]) from the current state.
pub fn run_actions(env: &mut CaccEnv, actions: &[Vec<usize>]) -> Result<Trajectory> {
    let mut next = actions.iter();
    record(env, false, |_, a| match next.next() {
        Some(row) => {
            a.copy_from_slice(row);
            Ok(true)
        }
        None => Ok(false),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::cacc::CaccConfig;
    use crate::env::cacc::Scenario;

    #[test]
    fn parses_actions_and_names_bad_lines() {
        assert_eq!(
            parse_actions("0,1\n 3 , 2 \n\n", 2).unwrap(),
            vec![vec![0, 1], vec![3, 2]]
        );
        let e = |t: &str| parse_actions(t, 2).unwrap_err().to_string();
        assert!(e("0,1\n0,1,2\n").contains("line 2"));
        assert!(e("0,1\n0,4\n").contains("line 2"));
        assert!(e("0,-1\n").contains("line 1"));
        assert!(e("0,x\n").contains("allowed"));
        assert!(e("0,+1\n").contains("\"+1\""));
        assert!(e("007,1\n").contains("\"007\""));
        // Invisible characters are shown escaped.
        assert!(e("\u{feff}1,1\n").contains("\\u{feff}"));
        assert!(e("1,\u{0}1\n").contains("\\0"));
        assert!(e("0,1\n\n0,1\n").contains("line 2"));
        assert!(e("0,\n").contains("line 1"));
        assert!(e("").contains("no action lines"));
    }

    #[test]
    fn trajectory_rows_and_columns() {
        let cfg = CaccConfig {
            vehicles: 2,
            ..CaccConfig::default()
        };
        let mut env = CaccEnv::new(&cfg);
        env.reset_with_factor(2.0);
        let traj = run_actions(&mut env, &[vec![3, 0], vec![0, 0]]).unwrap();
        assert_eq!(traj.len(), 3);
        let csv = traj.to_csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "step,h_1,h_2,v_1,v_2,u_1,u_2,r_1,r_2,o_1_1,o_1_2,o_1_3,o_1_4,o_1_5,o_2_1,o_2_2,o_2_3,o_2_4,o_2_5"
        );
        // t = 0: initial state, zero acceleration and reward; leader obs by
        // hand. The follower's vh term is (vh(20) - 15)/5 with
        // vh(20) = 15 (1 - cos(pi/2)), a rounding error away from 0.
        let vh_term = (15.0 * (1.0 - (std::f64::consts::PI * 15.0 / 30.0).cos()) - 15.0) / 5.0;
        assert!(vh_term != 0.0 && vh_term.abs() < 1e-14);
        assert_eq!(
            lines[1],
            format!("0,40,20,15,15,0,0,0,0,0,0,2,1,0,0,0,{vh_term:e},0,0")
        );
        let row1: Vec<f64> = lines[2].split(',').map(|x| x.parse().unwrap()).collect();
        assert_eq!(row1.len(), 19);
        assert_eq!(row1[0], 1.0);
        assert!((row1[1] - 39.9875).abs() < 1e-12);
        assert!((row1[3] - 15.25).abs() < 1e-12);
        assert_eq!(lines.len(), 4);
    }

    #[test]
    fn numbers_round_trip() {
        for x in [
            0.0,
            -0.0,
            1.0,
            0.1,
            39.9875,
            -1.0658141036401502e-15,
            1e20,
            123456.789,
            3e-300,
        ] {
            let mut s = String::new();
            push_f64(&mut s, x);
            assert_eq!(s.parse::<f64>().unwrap().to_bits(), x.to_bits(), "{s}");
        }
        let mut s = String::new();
        push_f64(&mut s, 1e-7);
        assert_eq!(s, "1e-7");
    }

    #[test]
    fn the_trajectory_figure_draws_the_csv_numbers() {
        let cfg = CaccConfig {
            vehicles: 2,
            ..CaccConfig::default()
        };
        let mut env = CaccEnv::new(&cfg);
        env.reset_with_factor(2.0);
        let traj = run_actions(&mut env, &[vec![3, 0], vec![3, 3]]).unwrap();
        let csv = traj.to_csv();
        let rows: Vec<Vec<f64>> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
            .collect();
        let f = trajectory_figure(&traj, &cfg, "t");
        let Kind::Panels { panels } = &f.kind else {
            panic!("not panels: {:?}", f.kind)
        };
        // Columns: step, h_1, h_2, v_1, v_2, u_1, u_2.
        for (p, col) in [(0, 1), (1, 3)] {
            for i in 0..2 {
                let want: Vec<(f64, f64)> = rows.iter().map(|r| (r[0] * 0.1, r[col + i])).collect();
                assert_eq!(panels[p].lines[i].1, want, "panel {p}, vehicle {}", i + 1);
            }
        }
        // Accelerations from t = 1 (none is applied at t = 0).
        let want: Vec<(f64, f64)> = rows[1..].iter().map(|r| (r[0] * 0.1, r[6])).collect();
        assert_eq!(panels[2].lines[1].1, want);
        assert_eq!(panels[0].refs[0].1, 20.0);
        assert_eq!(panels[0].refs[1].1, 10.0);
        assert_eq!(panels[1].refs[0].1, 15.0);
        assert_eq!(panels[0].lines[1].0, "vehicle 2");
    }

    fn grid_request(gui: Option<GuiReplay>) -> SimulateRequest {
        SimulateRequest {
            environment: Environment::Atsc,
            config: Config::default(),
            scenario: None,
            vehicles: None,
            source: Source::Policy(PathBuf::from("run")),
            init_factor: None,
            seed: Some(1),
            output: PathBuf::from("out.csv"),
            plot: None,
            gui,
            spelling: Spelling::Flag,
        }
    }

    #[test]
    fn gui_settings_are_checked_before_any_work() {
        let gui = |delay_ms, shot: Option<&str>| {
            Some(GuiReplay {
                delay_ms,
                screenshot: shot.map(PathBuf::from),
            })
        };
        // A policy on the grid, with or without the GUI, and a plot.
        let mut r = grid_request(gui(0, Some("a/shot.PNG")));
        r.plot = Some(PathBuf::from("q.svg"));
        assert_eq!(r.check(), Ok(()));
        assert_eq!(grid_request(gui(60_000, None)).check(), Ok(()));
        assert_eq!(
            grid_request(gui(60_001, None))
                .check()
                .unwrap_err()
                .to_string(),
            "--gui-delay 60001 is out of range: allowed 0..=60000 milliseconds"
        );
        let e = grid_request(gui(0, Some("shot.jpg"))).check().unwrap_err();
        assert!(
            e.to_string().starts_with("--screenshot shot.jpg:") && e.to_string().contains(".png"),
            "{e}"
        );
        // The platoon has no GUI.
        let mut r = grid_request(gui(0, None));
        r.environment = Environment::Cacc;
        r.seed = None;
        r.init_factor = Some(1.0);
        assert_eq!(
            r.check(),
            Err(SimulateError::GuiGridOnly {
                arg: "--gui".into()
            })
        );
    }

    #[test]
    fn the_queue_figure_is_a_heatmap_of_the_matrix() {
        let mut r = [0.0; 25];
        r[1] = -4.0;
        let m = QueueMatrix::from_rewards(&[r, [0.0; 25]], 5.0);
        let f = queue_figure(&m, "t");
        let Kind::Heatmap {
            rows,
            x,
            values,
            value_label,
        } = &f.kind
        else {
            panic!("not a heatmap: {:?}", f.kind)
        };
        assert_eq!(rows.len(), 25);
        assert_eq!((rows[0].as_str(), rows[1].as_str()), ("nt1", "nt2"));
        assert_eq!(x, &vec![5.0, 10.0]);
        assert_eq!(values[1], vec![4.0, 0.0]);
        assert_eq!(values[0], vec![0.0, 0.0]);
        assert!(value_label.contains("Halting"));
        assert_eq!(
            (f.x_label.as_str(), f.y_label.as_str()),
            ("Time [s]", "Intersection")
        );
        // 25 rows: 22 px each plus 140.
        assert_eq!(figures::size(&f), (900, 690));
    }

    #[test]
    fn plot_formats_by_extension() {
        assert_eq!(PlotFormat::of(Path::new("a/b.PNG")), Some(PlotFormat::Png));
        assert_eq!(PlotFormat::of(Path::new("b.svg")), Some(PlotFormat::Svg));
        assert_eq!(PlotFormat::of(Path::new("b.jpg")), None);
        assert_eq!(PlotFormat::of(Path::new("png")), None);
    }

    #[test]
    fn stops_at_episode_end() {
        let cfg = CaccConfig {
            vehicles: 1,
            episode_steps: 3,
            scenario: Scenario::Slowdown,
            ..CaccConfig::default()
        };
        let mut env = CaccEnv::new(&cfg);
        env.reset_with_factor(1.5);
        let traj = run_actions(&mut env, &vec![vec![1]; 10]).unwrap();
        assert_eq!(traj.len(), 4);
    }
}
