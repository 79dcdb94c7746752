//! `stance`: the Stance command line.
//!
//! - `stance serve`: the `stance.v1` gRPC service (proto/stance/v1/stance.proto).
//! - `stance rollout`: the Raibert baseline on one robot, with its energy report beside the
//!   thesis's values, an optional CSV trace and PNG plots.
//! - `stance sweep`: the Raibert baseline over the configuration matrix, as a table, CSV
//!   and PNGs of cost of transport against speed.
//! - `stance bench`: env-steps/s in-process and over gRPC, side by side.
//!
//! All physics and task logic stays in `stance-env`; the service only decodes, validates,
//! schedules onto the rayon pool and encodes.

mod bench_cmd;
mod bench_physics;
mod convert;
mod frames;
mod inflight;
mod listen;
mod placement;
mod plots;
mod raw_step;
mod registry;
mod report;
mod request;
mod robot;
mod rollout_cmd;
mod seal;
mod serve_cmd;
mod served;
mod service;
mod status;
mod step_stream;
mod sweep_cmd;
mod tensor;
mod transport;

use clap::{Parser, Subcommand};

/// Most simulation threads `--threads` takes. Each pool thread reserves a 16 MiB stack and
/// `serve` starts two pools; a typo such as `--threads 100000` would otherwise spend minutes
/// spawning threads before serving anything, and past the cores they only add switching.
pub const MAX_THREADS: usize = 1024;

/// Parses `--threads`: a count in `[1, MAX_THREADS]`.
fn thread_count(text: &str) -> Result<usize, String> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    match text.parse::<usize>() {
        Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
        _ => Err(format!(
            "must be a whole number in [1, {MAX_THREADS}] (this machine has {cores} cores; \
             leave --threads out for one per core)"
        )),
    }
}

/// Stance: energy-aware RL environments for planar running robots.
#[derive(Parser, Debug)]
#[command(name = "stance", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Serve vectorised hopper and biped environments over gRPC (stance.v1).
    Serve(serve_cmd::ServeArgs),
    /// Run the Raibert baseline controller and report its energetics.
    Rollout(rollout_cmd::RolloutArgs),
    /// Run the Raibert baseline over the whole configuration matrix (96 runs of 30 s) and
    /// print which hold their command, with cost of transport and apex; CSV and PNG output.
    Sweep(sweep_cmd::SweepArgs),
    /// Measure env-steps/s in-process and through the service at several batch sizes
    /// (and, with --physics, the simulator alone).
    Bench(bench_cmd::BenchArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Serve(args) => serve_cmd::run(args),
        Command::Rollout(args) => rollout_cmd::run(args),
        Command::Sweep(args) => sweep_cmd::run(args),
        Command::Bench(args) => bench_cmd::run(args),
    }
}
