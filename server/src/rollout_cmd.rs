//! `stance rollout`: parse flags into a validated [`RolloutSpec`], run it with a progress
//! bar, print the energy report, write the trace and the plots.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::control::{FootPlacementInput, RaibertParams};
use stance_env::ground::GroundPreset;
use stance_env::rollout::{
    self, CommandChange, MAX_DURATION, MAX_TRACED_DURATION, Rollout, RolloutSpec, TRACE_COLUMNS,
};
use stance_env::task::{Command, EnvConfig};

use crate::robot::{ForRobot, RobotKind};
use crate::{plots, report};

/// Which policy acts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Policy {
    /// The Raibert hopping controller (SPEC §8).
    Raibert,
}

/// Flags of `stance rollout`.
#[derive(Args, Debug)]
#[command(allow_negative_numbers = true)]
pub struct RolloutArgs {
    /// Robot to simulate.
    #[arg(long, value_enum, default_value_t = RobotKind::Hopper)]
    pub robot: RobotKind,
    /// Policy that drives the motors.
    #[arg(long, value_enum, default_value_t = Policy::Raibert)]
    pub policy: Policy,
    /// Commanded forward speed from the start (m/s).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Commanded apex height of the body from the start (m).
    #[arg(long, default_value_t = 0.6)]
    pub height: f64,
    /// Command changes as TIME:SPEED:HEIGHT (s, m/s, m); repeat for several.
    /// Example: --schedule 20:1.0:0.6 --schedule 40:1.5:0.6
    #[arg(long, value_parser = parse_change)]
    pub schedule: Vec<CommandChange>,
    /// Simulated duration (s): at most 86400, or 3600 with --trace or --plot (which keep
    /// every control tick in memory).
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// The energy report covers the run from this time on (s); default: the second half.
    #[arg(long)]
    pub report_from: Option<f64>,
    /// Ground model preset: experiment-1 (Hunt–Crossley + Bliman–Sorine) or
    /// experiment-2 (double-state visco-elastic + double-state friction).
    #[arg(long, value_enum, default_value_t = Ground::Experiment1)]
    pub ground: Ground,
    /// Leg spring configuration: 1 (series) or 2 (half parallel, half series).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub leg_config: u8,
    /// Foot-placement input in flight.
    #[arg(long, value_enum, default_value_t = Placement::Step)]
    pub foot_placement: Placement,
    /// Actuators: DC motors through their transmissions, or ideal joint efforts.
    #[arg(long, value_enum, default_value_t = Actuation::DcMotor)]
    pub actuation: Actuation,
    /// Seed of the reset noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the full time series (one row per 1 ms control tick) as CSV to this file.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Write PNG plots (height, speed, per-hop energy, foot phase portrait) into this folder.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write the energy report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Ground presets as flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Ground {
    /// Hunt–Crossley (Marhefka–Orin) + Bliman–Sorine.
    #[value(name = "experiment-1", alias = "experiment1")]
    Experiment1,
    /// Double-state visco-elastic + double-state friction.
    #[value(name = "experiment-2", alias = "experiment2")]
    Experiment2,
}

/// Foot-placement inputs as flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Placement {
    /// A step to the target angle (thesis baseline).
    Step,
    /// A smooth minimum-jerk reference (§6.4).
    Trajectory,
}

/// Actuation modes as flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Actuation {
    /// Brushed DC motors, ball screw, harmonic drive.
    DcMotor,
    /// Ideal joint efforts.
    Ideal,
}

fn parse_change(text: &str) -> Result<CommandChange, String> {
    let parts: Vec<&str> = text.split(':').collect();
    let [time, speed, height] = parts.as_slice() else {
        return Err(format!("expected TIME:SPEED:HEIGHT, got {text:?}"));
    };
    let number = |s: &str, what: &str| {
        s.trim()
            .parse::<f64>()
            .map_err(|_| format!("{what} {s:?} is not a number"))
    };
    Ok(CommandChange {
        time: number(time, "time")?,
        command: Command {
            speed: number(speed, "speed")?,
            height: number(height, "height")?,
        },
    })
}

impl RolloutArgs {
    /// The validated specification these flags describe.
    pub fn spec(&self) -> Result<RolloutSpec> {
        let mut env = EnvConfig::default_for_legs(self.robot.legs());
        env.robot.ground = match self.ground {
            Ground::Experiment1 => GroundPreset::Experiment1,
            Ground::Experiment2 => GroundPreset::Experiment2,
        }
        .ground();
        env.robot.leg_spring.configuration = match self.leg_config {
            1 => LegConfiguration::Series,
            _ => LegConfiguration::SeriesParallel,
        };
        env.robot.actuators.mode = match self.actuation {
            Actuation::DcMotor => ActuationMode::DcMotor,
            Actuation::Ideal => ActuationMode::Ideal,
        };
        let raibert = RaibertParams {
            foot_placement: match self.foot_placement {
                Placement::Step => FootPlacementInput::Step,
                Placement::Trajectory => FootPlacementInput::Trajectory,
            },
            ..RaibertParams::scheduled(&env.robot)
        };
        let mut schedule = vec![CommandChange {
            time: 0.0,
            command: Command {
                speed: self.speed,
                height: self.height,
            },
        }];
        if !(self.duration > 0.0 && self.duration <= MAX_DURATION) {
            bail!(
                "--duration must lie in (0, {MAX_DURATION}] s, got {}",
                self.duration
            );
        }
        if (self.trace.is_some() || self.plot.is_some()) && self.duration > MAX_TRACED_DURATION {
            bail!(
                "--trace and --plot keep every control tick in memory: with them --duration \
                 may be at most {MAX_TRACED_DURATION} s, got {}",
                self.duration
            );
        }
        let mut changes = self.schedule.clone();
        changes.sort_by(|a, b| a.time.total_cmp(&b.time));
        if changes
            .iter()
            .any(|c| c.time < 0.0 || c.time >= self.duration)
        {
            bail!(
                "--schedule times must lie in [0, --duration = {} s)",
                self.duration
            );
        }
        schedule.extend(changes);
        let report_from = self.report_from.unwrap_or(self.duration / 2.0);
        if !(0.0..self.duration).contains(&report_from) {
            bail!(
                "--report-from must lie in [0, --duration = {} s), got {report_from}",
                self.duration
            );
        }
        Ok(RolloutSpec {
            env,
            raibert,
            duration: self.duration,
            schedule,
            seed: self.seed,
            report_from,
            trace: self.trace.is_some() || self.plot.is_some(),
        })
    }
}

/// A rollout of `spec` on either robot, reporting progress.
struct RunRollout<'a, F> {
    spec: &'a RolloutSpec,
    progress: F,
}

impl<F: FnMut(f64)> ForRobot for RunRollout<'_, F> {
    type Output = stance_env::Result<Rollout>;
    fn run<const N: usize, const L: usize>(self, _: RobotKind) -> Self::Output {
        rollout::run::<N, L>(self.spec, self.progress)
    }
}

/// Runs `stance rollout`.
pub fn run(args: RolloutArgs) -> Result<()> {
    let spec = args.spec()?;
    let bar = ProgressBar::new((spec.duration * 1000.0).round() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} simulating [{bar:40}] {msg} ({per_sec}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    let progress = |t: f64| {
        bar.set_position((t * 1000.0).round() as u64);
        bar.set_message(format!("{t:.1} / {:.0} s", spec.duration));
    };
    let result = args
        .robot
        .dispatch(RunRollout {
            spec: &spec,
            progress,
        })
        .context("the rollout's configuration was rejected")?;
    bar.finish_and_clear();
    let mut out = std::io::stdout().lock();
    report::print(&mut out, &args, &spec, &result)?;
    if let Some(path) = &args.trace {
        write_trace(path, &result)
            .with_context(|| format!("writing the trace to {}", path.display()))?;
        writeln!(
            out,
            "trace: {} ({} rows)",
            path.display(),
            result.trace.len()
        )?;
    }
    if let Some(dir) = &args.plot {
        let files = plots::write_all(dir, &spec, &result)
            .with_context(|| format!("writing plots into {}", dir.display()))?;
        for file in files {
            writeln!(out, "plot: {}", file.display())?;
        }
    }
    if let Some(path) = &args.json {
        create_parent(path)?;
        let json = serde_json::json!({
            "report": result.report,
            "fell_at": result.fell_at,
            "divergence": result.episode.divergence.map(|d| d.to_string()),
            "hops": result.hops,
        });
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
        writeln!(out, "report: {}", path.display())?;
    }
    match (result.fell_at, result.episode.divergence) {
        (Some(t), Some(divergence)) => bail!("the run diverged at t = {t:.2} s: {divergence}"),
        (Some(t), None) => bail!("the robot fell or stopped hopping at t = {t:.2} s"),
        (None, _) => {}
    }
    Ok(())
}

/// CSV with a header row; columns in [`TRACE_COLUMNS`] order, SI units.
fn write_trace(path: &Path, result: &Rollout) -> Result<()> {
    create_parent(path)?;
    let mut w = BufWriter::new(File::create(path)?);
    writeln!(w, "{}", TRACE_COLUMNS.join(","))?;
    for row in &result.trace {
        let values = row.values().map(|v| v.to_string());
        writeln!(w, "{}", values.join(","))?;
    }
    w.flush()?;
    Ok(())
}

/// Creates the folder an output file goes into, so `--trace out/run/trace.csv` just works.
fn create_parent(path: &Path) -> Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the folder {}", dir.display())),
        _ => Ok(()),
    }
}
