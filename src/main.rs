//! The `macacc` command line: clap's parsing (in [`cli`], a module of
//! this binary only) onto the library's requests, which check their own
//! values and do the work.

use clap::{Parser, Subcommand};

mod cli;

use cli::args::{AlgoArgs, EnvArgs};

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
    Train(cli::train::TrainArgs),
    /// Evaluate a trained run (greedy, test-mode reward, unseen seeds).
    Evaluate(cli::evaluate::EvaluateArgs),
    /// Run the platoon on an action sequence or a trained policy; write its trajectory as CSV.
    Simulate(cli::simulate::SimulateArgs),
    /// Measure training speed (steps/s) without writing files.
    Bench(cli::bench::BenchArgs),
    /// Print the full configuration (defaults, or a file with flags applied) as TOML.
    Config(ConfigArgs),
    /// Plan and run sweeps of many runs (here, on Slurm or Kubernetes).
    Sweep(cli::sweep::SweepArgs),
    /// The paper's CACC experiments: plan, run and report them.
    Reproduce(cli::sweep::ReproduceArgs),
    /// Tables and figures (Markdown, HTML, CSV, PNG, SVG) from run directories.
    Report(cli::sweep::ReportArgs),
    /// Copy what a report reads of every finished run (no checkpoints or models) into a folder small enough to commit.
    Archive(cli::sweep::ArchiveArgs),
}

#[derive(clap::Args)]
struct ConfigArgs {
    #[command(flatten)]
    env: EnvArgs,
    #[command(flatten)]
    algo: AlgoArgs,
}

fn main() {
    let cli = Cli::parse();
    if matches!(cli.command, Command::Train(_) | Command::Evaluate(_)) {
        // They may start SUMO: a SIGTERM removes its temporary directories.
        macacc::procs::install_cleanup_on_signal();
    }
    let result = match &cli.command {
        Command::Train(a) => cli::train::run(a),
        Command::Evaluate(a) => cli::evaluate::run(a),
        Command::Simulate(a) => cli::simulate::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Sweep(a) => cli::sweep::sweep(a),
        Command::Reproduce(a) => cli::sweep::reproduce(a),
        Command::Report(a) => cli::sweep::report(a),
        Command::Archive(a) => cli::sweep::archive(a),
        Command::Config(a) => cli::args::print_config(&a.env, &a.algo),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
