//! `macacc bench`: the flags onto a [`BenchRequest`].

use anyhow::Result;
use clap::Args;

use super::args::{AlgoArgs, EnvArgs, full_config};
use macacc::bench::{self, BenchRequest};
use macacc::request::Spelling;

#[derive(Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub env: EnvArgs,
    #[command(flatten)]
    pub algo: AlgoArgs,
    /// Timed repetitions (a fresh run each).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
}

pub fn run(a: &BenchArgs) -> Result<()> {
    let req = BenchRequest {
        config: full_config(&a.env, &a.algo)?,
        steps: a.algo.steps,
        repeats: a.repeats,
        spelling: Spelling::Flag,
    };
    let report = bench::run(&req, &mut |line| eprintln!("{line}"))?;
    println!("{report}");
    Ok(())
}
