//! The Raibert baseline across the configuration space: robot × ground preset × leg
//! configuration × actuation × foot-placement input × commanded speed, each run for a
//! fixed time and judged by whether it *holds* the command.
//!
//! A run holds when it does not fall (or stop hopping) and, over the settled window
//! (from [`SETTLE_TIME`] on), its mean forward speed is within [`SPEED_TOLERANCE`] of the
//! command and its mean apex height within [`APEX_TOLERANCE`]. Every run uses the gains
//! [`RaibertParams::scheduled`] derives from its configuration.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::actuator::{ActuationMode, LegConfiguration};
use crate::control::{FootPlacementInput, RaibertParams};
use crate::error::Result;
use crate::ground::GroundPreset;
use crate::rollout::{self, CommandChange, EnergyReport, RolloutSpec};
use crate::task::{Command, EnvConfig};

/// Commanded speeds of the matrix (m/s).
pub const SPEEDS: [f64; 3] = [0.5, 1.0, 1.5];
/// Commanded apex height of every run (m).
pub const HEIGHT: f64 = 0.6;
/// Simulated time of one run (s).
pub const DURATION: f64 = 30.0;
/// The settled window starts here (s).
pub const SETTLE_TIME: f64 = 15.0;
/// Largest error of the settled window's mean speed (m/s).
pub const SPEED_TOLERANCE: f64 = 0.05;
/// Largest error of the settled window's mean apex height (m).
pub const APEX_TOLERANCE: f64 = 0.03;

/// Which machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RobotKind {
    /// The 5-DOF monopod.
    Hopper,
    /// The 7-DOF biped.
    Biped,
}

impl RobotKind {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            RobotKind::Hopper => "hopper",
            RobotKind::Biped => "biped",
        }
    }

    /// Legs of the machine.
    pub fn legs(self) -> usize {
        match self {
            RobotKind::Hopper => 1,
            RobotKind::Biped => 2,
        }
    }
}

/// One point of the matrix.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepCase {
    /// Machine.
    pub robot: RobotKind,
    /// Ground preset.
    pub ground: GroundPreset,
    /// Leg spring configuration.
    pub configuration: LegConfiguration,
    /// DC motors or ideal efforts.
    pub actuation: ActuationMode,
    /// Foot-placement input.
    pub placement: FootPlacementInput,
    /// Commanded forward speed (m/s).
    pub speed: f64,
}

impl SweepCase {
    /// The whole matrix (96 cases), speeds innermost.
    pub fn matrix() -> Vec<SweepCase> {
        let mut cases = Vec::with_capacity(96);
        for robot in [RobotKind::Hopper, RobotKind::Biped] {
            for ground in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
                for configuration in [LegConfiguration::Series, LegConfiguration::SeriesParallel] {
                    for actuation in [ActuationMode::DcMotor, ActuationMode::Ideal] {
                        for placement in [FootPlacementInput::Step, FootPlacementInput::Trajectory]
                        {
                            for speed in SPEEDS {
                                cases.push(SweepCase {
                                    robot,
                                    ground,
                                    configuration,
                                    actuation,
                                    placement,
                                    speed,
                                });
                            }
                        }
                    }
                }
            }
        }
        cases
    }

    /// The rollout of this case with reset-noise seed `seed`, gains scheduled from the
    /// configuration ([`RaibertParams::scheduled`]).
    pub fn spec(&self, seed: u64) -> RolloutSpec {
        let mut env = EnvConfig::default_for_legs(self.robot.legs());
        env.robot.ground = self.ground.ground();
        env.robot.leg_spring.configuration = self.configuration;
        env.robot.actuators.mode = self.actuation;
        let command = Command {
            speed: self.speed,
            height: HEIGHT,
        };
        RolloutSpec {
            raibert: RaibertParams {
                foot_placement: self.placement,
                ..RaibertParams::scheduled(&env.robot)
            },
            env,
            duration: DURATION,
            schedule: vec![CommandChange { time: 0.0, command }],
            seed,
            report_from: SETTLE_TIME,
            trace: false,
        }
    }

    /// Short labels of the configuration (robot, ground, leg configuration, actuation,
    /// placement), for tables.
    pub fn labels(&self) -> [&'static str; 5] {
        [
            self.robot.name(),
            match self.ground {
                GroundPreset::Experiment1 => "experiment-1",
                GroundPreset::Experiment2 => "experiment-2",
            },
            match self.configuration {
                LegConfiguration::Series => "1",
                LegConfiguration::SeriesParallel => "2",
            },
            match self.actuation {
                ActuationMode::DcMotor => "dc-motor",
                ActuationMode::Ideal => "ideal",
            },
            match self.placement {
                FootPlacementInput::Step => "step",
                FootPlacementInput::Trajectory => "trajectory",
            },
        ]
    }
}

/// What one run of the matrix did.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepResult {
    /// The case.
    pub case: SweepCase,
    /// Time of the fall (or of hopping stopping), if any (s).
    pub fell_at: Option<f64>,
    /// The settled window's report.
    pub report: EnergyReport,
}

impl SweepResult {
    /// Error of the settled mean speed (m/s).
    pub fn speed_error(&self) -> f64 {
        self.report.speed - self.case.speed
    }

    /// Error of the settled mean apex (m).
    pub fn apex_error(&self) -> f64 {
        self.report.apex - HEIGHT
    }

    /// Whether the run held its command (see the module docs).
    pub fn holds(&self) -> bool {
        self.fell_at.is_none()
            && self.report.hops > 0
            && self.speed_error().abs() <= SPEED_TOLERANCE
            && self.apex_error().abs() <= APEX_TOLERANCE
    }
}

/// Runs one case.
pub fn run_case(case: &SweepCase, seed: u64) -> Result<SweepResult> {
    let spec = case.spec(seed);
    let r = match case.robot {
        RobotKind::Hopper => rollout::run::<5, 1>(&spec, |_| {})?,
        RobotKind::Biped => rollout::run::<7, 2>(&spec, |_| {})?,
    };
    Ok(SweepResult {
        case: *case,
        fell_at: r.fell_at,
        report: r.report,
    })
}

/// Runs `cases` in parallel (rayon), calling `done` after each; results in case order.
pub fn run_all(
    cases: &[SweepCase],
    seed: u64,
    done: impl Fn(&SweepResult) + Sync,
) -> Result<Vec<SweepResult>> {
    cases
        .par_iter()
        .map(|case| {
            let r = run_case(case, seed)?;
            done(&r);
            Ok(r)
        })
        .collect()
}
