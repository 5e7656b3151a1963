//! `macacc simulate`: the flags onto a [`SimulateRequest`].

use anyhow::{Result, bail};
use clap::Args;
use std::path::PathBuf;

use super::args::{EnvArg, EnvArgs};
use macacc::request::Spelling;
use macacc::simulate::{self, GuiReplay, SimulateRequest, Source};

#[derive(Args)]
pub struct SimulateArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    /// Initial-condition factor (the platoon): catchup a (leader headway
    /// h* a) or slowdown b (all speeds v* b); finite, in (0, 1e6].
    #[arg(long, value_name = "F", allow_negative_numbers = true)]
    pub init_factor: Option<f64>,
    /// Environment: the platoon (cacc) or the 5x5 traffic-signal grid in SUMO (atsc).
    #[arg(long = "env", value_enum, default_value_t = EnvArg::Cacc)]
    pub env_kind: EnvArg,
    /// SUMO's seed (atsc only), 0..=2147483647.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Actions file: one line per step, N comma-separated integers in 0..=3
    /// (atsc: 25 phases in 0..=4 per 5 s step).
    #[arg(long, value_name = "FILE", required_unless_present = "policy")]
    pub actions: Option<PathBuf>,
    /// A trained run directory whose greedy policy chooses the actions
    /// (the platoon's or the traffic grid's, as the run was trained).
    #[arg(long, value_name = "DIR", conflicts_with = "actions")]
    pub policy: Option<PathBuf>,
    /// Output CSV (written atomically).
    #[arg(long, value_name = "OUT.csv")]
    pub output: PathBuf,
    /// Also draw the episode (PNG or SVG by the extension): the platoon's
    /// headway, speed and acceleration of every vehicle against time; the
    /// grid's queue of every intersection over time as a heatmap.
    #[arg(long, value_name = "OUT.png|OUT.svg")]
    pub plot: Option<PathBuf>,
    /// The traffic grid: replay the episode in sumo-gui (needs an X
    /// display: DISPLAY, or `xvfb-run -a`); the CSV is the headless run's.
    #[arg(long)]
    pub gui: bool,
    /// With --gui: pause this long after each 5 s control step, 0..=60000.
    #[arg(long, value_name = "MS", requires = "gui", default_value_t = 200)]
    pub gui_delay: u64,
    /// With --gui: save sumo-gui's view as PNG while the last step is drawn.
    #[arg(long, value_name = "PATH.png", requires = "gui")]
    pub screenshot: Option<PathBuf>,
}

pub fn run(a: &SimulateArgs) -> Result<()> {
    let source = match (&a.actions, &a.policy) {
        (Some(p), _) => Source::Actions(p.clone()),
        (None, Some(d)) => Source::Policy(d.clone()),
        (None, None) => bail!("give --actions FILE or --policy DIR"),
    };
    let req = SimulateRequest {
        environment: a.env_kind.into(),
        // A policy brings its run's configuration; a file is read only
        // when it is used.
        config: match source {
            Source::Actions(_) => a.env.file()?,
            Source::Policy(_) => Default::default(),
        },
        scenario: a.env.scenario,
        vehicles: a.env.vehicles,
        source,
        init_factor: a.init_factor,
        seed: a.seed,
        output: a.output.clone(),
        plot: a.plot.clone(),
        gui: a.gui.then(|| GuiReplay {
            delay_ms: a.gui_delay,
            screenshot: a.screenshot.clone(),
        }),
        spelling: Spelling::Flag,
    };
    let s = simulate::run(&req)?;
    if s.unused_lines > 0 {
        eprintln!(
            "note: the episode ended after {} steps; the last {} of the {} action lines were not used",
            s.steps,
            s.unused_lines,
            s.steps + s.unused_lines
        );
    }
    eprintln!(
        "wrote {} steps of {} agents to {}",
        s.steps,
        s.agents,
        s.output.display()
    );
    Ok(())
}
