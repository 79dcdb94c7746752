//! `stance`: the Stance command line.
//!
//! - `stance rollout`: the Raibert baseline on one robot, with its energy report beside the
//!   thesis's values, an optional CSV trace and PNG plots.
//!
//! The gRPC service (`stance serve`) and benchmarks (`stance bench`) join as later
//! subcommands; all physics stays in `stance-env`.

mod plots;
mod report;
mod rollout_cmd;

use clap::{Parser, Subcommand};

/// Stance: energy-aware RL environments for planar running robots.
#[derive(Parser, Debug)]
#[command(name = "stance", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the Raibert baseline controller and report its energetics.
    Rollout(rollout_cmd::RolloutArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Rollout(args) => rollout_cmd::run(args),
    }
}
