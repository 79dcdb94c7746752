//! `stance sweep`: the Raibert baseline over the whole configuration matrix, in parallel,
//! as a table with a progress bar, a CSV and PNGs of cost of transport against speed.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use stance_env::sweep::{self, SweepCase, SweepResult};

use crate::plots;

/// Flags of `stance sweep`.
#[derive(Args, Debug)]
#[command(after_long_help = AFTER_HELP)]
pub struct SweepArgs {
    /// Seed of the reset noise of every run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write one row per run as CSV to this file.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Write cost of transport against speed as PNGs (one per robot and actuation) into
    /// this folder.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

const AFTER_HELP: &str = "\
The matrix: robot (hopper, biped) × ground preset (experiment-1, experiment-2) × leg
configuration (1 series, 2 half parallel) × actuation (dc-motor, ideal) × foot-placement
input (step, trajectory) × commanded speed (0.5, 1.0, 1.5 m/s) at 0.6 m apex: 96 runs of
30 s, each with the Raibert gains scheduled from its configuration
(RaibertParams::scheduled). A run holds when it does not fall and, from 15 s on, its mean
speed is within 0.05 m/s and its mean apex within 0.03 m of the command. Cost of transport
is E_in/(M g d) over that window (mechanical work in ideal mode). The exit status is
non-zero if any run does not hold.";

const COLUMNS: [&str; 16] = [
    "robot",
    "ground",
    "leg_configuration",
    "actuation",
    "foot_placement",
    "command_speed",
    "holds",
    "fell_at",
    "speed",
    "apex",
    "hops",
    "cost_of_transport",
    "hip_input",
    "leg_input",
    "hip_output",
    "leg_output",
];

/// Runs `stance sweep`.
pub fn run(args: SweepArgs) -> Result<()> {
    let cases = SweepCase::matrix();
    let bar = ProgressBar::new(cases.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} sweeping [{bar:40}] {pos}/{len} runs (eta {eta})")
            .expect("static template")
            .progress_chars("=> "),
    );
    let results = sweep::run_all(&cases, args.seed, |_| bar.inc(1))
        .context("a sweep configuration was rejected")?;
    bar.finish_and_clear();
    let mut out = std::io::stdout().lock();
    print_table(&mut out, &results)?;
    if let Some(path) = &args.csv {
        write_csv(path, &results).with_context(|| format!("writing {}", path.display()))?;
        writeln!(out, "csv: {}", path.display())?;
    }
    if let Some(dir) = &args.plot {
        for file in plots::cost_of_transport_vs_speed(dir, &results)
            .with_context(|| format!("writing plots into {}", dir.display()))?
        {
            writeln!(out, "plot: {}", file.display())?;
        }
    }
    let failing = results.iter().filter(|r| !r.holds()).count();
    if failing > 0 {
        bail!("{failing} of {} runs did not hold", results.len());
    }
    Ok(())
}

fn optional(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "–".into(), |v| format!("{v:.digits$}"))
}

fn print_table(out: &mut impl Write, results: &[SweepResult]) -> Result<()> {
    writeln!(
        out,
        "{:<7} {:<13} {:>3} {:<9} {:<11} {:>5}  {:<5} {:>7} {:>6} {:>6} {:>7} {:>8} {:>8}",
        "robot",
        "ground",
        "leg",
        "actuation",
        "placement",
        "cmd",
        "holds",
        "fell at",
        "speed",
        "apex",
        "COT",
        "hip in",
        "leg in"
    )?;
    for r in results {
        let [robot, ground, configuration, actuation, placement] = r.case.labels();
        writeln!(
            out,
            "{robot:<7} {ground:<13} {configuration:>3} {actuation:<9} {placement:<11} {:>5.2}  {:<5} {:>7} {:>6.3} {:>6.3} {:>7} {:>8.1} {:>8.1}",
            r.case.speed,
            if r.holds() { "yes" } else { "NO" },
            optional(r.fell_at, 2),
            r.report.speed,
            r.report.apex,
            optional(r.report.cost_of_transport, 3),
            r.report.hip.input,
            r.report.leg.input,
        )?;
    }
    let holding = results.iter().filter(|r| r.holds()).count();
    let standing = results.iter().filter(|r| r.fell_at.is_none()).count();
    writeln!(
        out,
        "{holding} of {} runs hold (within {} m/s and {} m of the command from {} s on); {standing} ran {} s without falling",
        results.len(),
        sweep::SPEED_TOLERANCE,
        sweep::APEX_TOLERANCE,
        sweep::SETTLE_TIME,
        sweep::DURATION,
    )?;
    Ok(())
}

fn write_csv(path: &Path, results: &[SweepResult]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let mut w = BufWriter::new(File::create(path)?);
    writeln!(w, "{}", COLUMNS.join(","))?;
    let field = |v: Option<f64>| v.map_or_else(String::new, |v| v.to_string());
    for r in results {
        let labels = r.case.labels();
        let report = &r.report;
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            labels[0],
            labels[1],
            labels[2],
            labels[3],
            labels[4],
            r.case.speed,
            r.holds(),
            field(r.fell_at),
            report.speed,
            report.apex,
            report.hops,
            field(report.cost_of_transport),
            report.hip.input,
            report.leg.input,
            report.hip.output,
            report.leg.output,
        )?;
    }
    w.flush()?;
    Ok(())
}
