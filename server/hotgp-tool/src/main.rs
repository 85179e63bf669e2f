//! `hotgp-tool`: the model library from the command line.
//!
//! Subcommands exchange JSON so that Python tests can drive the Rust math against
//! independent oracles (GPyTorch, scipy) and so a newcomer can see the model work.

use clap::{Parser, Subcommand};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod bench;
mod demo;
mod fit_predict;
mod io;
mod oracle;
mod truncnorm;

#[derive(Parser)]
#[command(name = "hotgp-tool", version, about = "HOT-GP model library tool")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fit on a synthetic task and show what each rollout rule does.
    Demo(demo::Args),
    /// Draw from the truncated normal and report its quantiles (JSON in, JSON out).
    Truncnorm(truncnorm::Args),
    /// Evaluate the residual GP from explicit parameters (JSON), for oracle tests.
    Oracle(oracle::Args),
    /// Timings at HalfCheetah sizes (JSON on stdout).
    Bench(bench::Args),
    /// Fit the full model on transitions and predict at test inputs (JSON in, JSON out).
    FitPredict(fit_predict::Args),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Truncnorm(args) => truncnorm::run(args),
        Command::FitPredict(args) => fit_predict::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Oracle(args) => oracle::run(args),
    }
}
