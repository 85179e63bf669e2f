//! `hotgp-tool`: the model library from the command line.
//!
//! Subcommands exchange JSON so that Python tests can drive the Rust math against
//! independent oracles (GPyTorch, scipy) and so a newcomer can see the model work.

use clap::{Parser, Subcommand};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod truncnorm;

#[derive(Parser)]
#[command(name = "hotgp-tool", version, about = "HOT-GP model library tool")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Draw from the truncated normal and report its quantiles (JSON in, JSON out).
    Truncnorm(truncnorm::Args),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Truncnorm(args) => truncnorm::run(args),
    }
}
