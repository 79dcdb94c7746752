//! Baseline rollouts: the Raibert controller driving one robot for a while, with a
//! command schedule, a full time series, per-hop records and the energy report of
//! thesis §6.3 (SPEC §6, §9), beside the thesis's published values.

use serde::{Deserialize, Serialize};

use crate::config::ValidConfig;
use crate::control::{HopRecord, Phase, Raibert, RaibertParams};
use crate::energy::MotorEnergy;
use crate::error::{Error, Result};
use crate::robot::{hip_index, leg_index};
use crate::task::{Command, Env, EnvConfig, EpisodeReport, per_distance};

/// A command that takes effect at `time`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommandChange {
    /// When (s from reset).
    pub time: f64,
    /// The new command.
    pub command: Command,
}

/// What to run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RolloutSpec {
    /// Physics and task (the task's episode length is ignored: `duration` rules).
    pub env: EnvConfig,
    /// Controller gains.
    pub raibert: RaibertParams,
    /// Simulated time (s).
    pub duration: f64,
    /// Command at time 0, then changes in time order.
    pub schedule: Vec<CommandChange>,
    /// Seed of the reset noise.
    pub seed: u64,
    /// The energy report covers `[report_from, duration]` (s), the steady part of the run.
    pub report_from: f64,
    /// Whether to keep the per-tick [`TraceRow`]s (`Rollout::trace`; ~180 B per control
    /// tick, 650 MB an hour): for trace files and plots, not for the energy report. Off
    /// when a serialised spec leaves it out.
    #[serde(default)]
    pub trace: bool,
}

/// The longest rollout (s of simulated time; a day: minutes of wall time).
pub const MAX_DURATION: f64 = 86_400.0;
/// The longest rollout that keeps its trace (s; an hour, ~650 MB of rows).
pub const MAX_TRACED_DURATION: f64 = 3_600.0;

/// One row of the time series, sampled every control tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TraceRow {
    /// Time (s).
    pub t: f64,
    /// Controller phase (0 Loading … 5 Flight, Table 3.1 order).
    pub phase: u8,
    /// Active leg.
    pub leg: u8,
    /// Body horizontal position (m).
    pub x: f64,
    /// Body height (m).
    pub y: f64,
    /// Body pitch (rad).
    pub phi: f64,
    /// Forward speed (m/s).
    pub xd: f64,
    /// Vertical speed (m/s).
    pub yd: f64,
    /// Active hip angle (rad).
    pub theta: f64,
    /// Active leg extension (m).
    pub l: f64,
    /// Active nut position (m).
    pub nut: f64,
    /// Active foot horizontal position (m).
    pub foot_x: f64,
    /// Active foot height (m).
    pub foot_y: f64,
    /// Active foot horizontal speed (m/s).
    pub foot_vx: f64,
    /// Active foot vertical speed (m/s).
    pub foot_vy: f64,
    /// Active hip motor command (V, or N·m in ideal mode).
    pub hip_command: f64,
    /// Active leg motor command (V, or N in ideal mode).
    pub leg_command: f64,
    /// Active hip motor current (A).
    pub hip_current: f64,
    /// Active leg motor current (A).
    pub leg_current: f64,
    /// Commanded speed (m/s).
    pub command_speed: f64,
    /// Commanded apex height (m).
    pub command_height: f64,
    /// Cumulative hip-motor input energy, all hips (J).
    pub hip_input: f64,
    /// Cumulative leg-motor input energy, all legs (J).
    pub leg_input: f64,
}

/// Column names of [`TraceRow`], in CSV order.
pub const TRACE_COLUMNS: [&str; 23] = [
    "t",
    "phase",
    "leg",
    "x",
    "y",
    "phi",
    "xd",
    "yd",
    "theta",
    "l",
    "nut",
    "foot_x",
    "foot_y",
    "foot_vx",
    "foot_vy",
    "hip_command",
    "leg_command",
    "hip_current",
    "leg_current",
    "command_speed",
    "command_height",
    "hip_input",
    "leg_input",
];

impl TraceRow {
    /// The row's values in [`TRACE_COLUMNS`] order.
    pub fn values(&self) -> [f64; 23] {
        [
            self.t,
            f64::from(self.phase),
            f64::from(self.leg),
            self.x,
            self.y,
            self.phi,
            self.xd,
            self.yd,
            self.theta,
            self.l,
            self.nut,
            self.foot_x,
            self.foot_y,
            self.foot_vx,
            self.foot_vy,
            self.hip_command,
            self.leg_command,
            self.hip_current,
            self.leg_current,
            self.command_speed,
            self.command_height,
            self.hip_input,
            self.leg_input,
        ]
    }
}

fn phase_code(phase: Phase) -> u8 {
    match phase {
        Phase::Loading => 0,
        Phase::Compression => 1,
        Phase::Thrust => 2,
        Phase::Unloading => 3,
        Phase::Escape => 4,
        Phase::Flight => 5,
    }
}

/// The energetics of the steady window (thesis §4.3, §6.3, Table 6.1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EnergyReport {
    /// Hops that ended inside the window.
    pub hops: usize,
    /// Mean forward speed over the window (m/s).
    pub speed: f64,
    /// Mean apex height (m).
    pub apex: f64,
    /// Mean stance time (s).
    pub stance_time: f64,
    /// Mean thrust time (s).
    pub thrust_time: f64,
    /// Mean nut stroke achieved during thrust (m).
    pub thrust_compression: f64,
    /// Largest ball-screw load (N).
    pub peak_screw_load: f64,
    /// All hip motors over the window.
    pub hip: MotorEnergy,
    /// All leg motors over the window.
    pub leg: MotorEnergy,
    /// Leg motor efficiency `output / input` (Table 6.1); `None` in ideal mode (not
    /// applicable) or when nothing went in.
    pub leg_efficiency: Option<f64>,
    /// Hip motor efficiency, as `leg_efficiency`.
    pub hip_efficiency: Option<f64>,
    /// Cost of transport over the window, `E_in / (M g d)` (6.8); `None` when `d` is under
    /// [`MIN_TRANSPORT_DISTANCE`](crate::task::MIN_TRANSPORT_DISTANCE) ([`per_distance`]).
    pub cost_of_transport: Option<f64>,
    /// Specific resistance over the window, `E_out / (M g d)` (6.9); `None` as the cost of
    /// transport.
    pub specific_resistance: Option<f64>,
    /// Energy-ledger closure over the whole run (SPEC §6).
    pub ledger_closure: f64,
}

/// A rollout in which no hop finishes for this long (s) has stopped hopping (e.g. the
/// robot settled into a crouch on its legs) and counts as a fall.
pub const STALL_TIME: f64 = 2.0;

/// Forward speeds a rollout may command (m/s): the thesis hopped at up to 1.5 m/s; beyond
/// ±2.5 m/s the 0.2 s stance needs touchdown angles past the hip's reach.
pub const COMMAND_SPEED_RANGE: [f64; 2] = [-2.5, 2.5];

/// Apex heights a rollout may command (m): the foot hangs 0.5 m below the hip, so the
/// apex must clear it; above 1 m the 4 cm nut stroke cannot inject the energy per hop.
pub const COMMAND_HEIGHT_RANGE: [f64; 2] = [0.5, 1.0];

/// Thesis values to compare against (SPEC §9): monopod, configuration 1, 0.6 m, 1 m/s.
pub const THESIS: EnergyReport = EnergyReport {
    hops: 0,
    speed: 1.0,
    apex: 0.6,
    stance_time: 0.2,
    thrust_time: 0.07,
    thrust_compression: 0.016,
    peak_screw_load: 268.0,
    hip: MotorEnergy {
        input: 0.0,
        input_signed: 0.0,
        output: 0.0,
    },
    leg: MotorEnergy {
        input: 0.0,
        input_signed: 0.0,
        output: 0.0,
    },
    leg_efficiency: Some(0.62),
    hip_efficiency: Some(0.58),
    cost_of_transport: Some(0.5037),
    specific_resistance: Some(0.4202),
    ledger_closure: 0.0,
};

/// Everything a rollout produced.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// One row per control tick.
    pub trace: Vec<TraceRow>,
    /// One record per hop.
    pub hops: Vec<HopRecord>,
    /// The steady-window report.
    pub report: EnergyReport,
    /// The whole run's episode report (its `divergence` names why the run diverged, if
    /// it did).
    pub episode: EpisodeReport<1>,
    /// Time of the fall, if the robot fell or stopped hopping (no hop finished for
    /// [`STALL_TIME`] s); the rollout stops there.
    pub fell_at: Option<f64>,
}

impl RolloutSpec {
    /// The command in force at `time`.
    pub fn command_at(&self, time: f64) -> Command {
        self.schedule
            .iter()
            .take_while(|c| c.time <= time)
            .last()
            .map_or(
                Command {
                    speed: 0.0,
                    height: 0.6,
                },
                |c| c.command,
            )
    }

    fn validate(&self) -> Result<()> {
        let invalid = |field: &str, reason: &str| Error::InvalidParameter {
            field: field.into(),
            reason: reason.into(),
        };
        if !(self.duration > 0.0 && self.duration <= MAX_DURATION) {
            return Err(invalid(
                "duration",
                &format!("must lie in (0, {MAX_DURATION}] s"),
            ));
        }
        if self.trace && self.duration > MAX_TRACED_DURATION {
            return Err(invalid(
                "duration",
                &format!(
                    "a rollout that keeps its trace may last at most {MAX_TRACED_DURATION} s \
                     (every control tick is kept in memory)"
                ),
            ));
        }
        if !(0.0..self.duration).contains(&self.report_from) {
            return Err(invalid("report_from", "must be in [0, duration)"));
        }
        match self.schedule.first() {
            Some(first) if first.time == 0.0 => {}
            _ => return Err(invalid("schedule", "must start with a command at time 0")),
        }
        if self.schedule.windows(2).any(|w| w[1].time < w[0].time) {
            return Err(invalid("schedule", "times must not decrease"));
        }
        let [slowest, fastest] = COMMAND_SPEED_RANGE;
        if self
            .schedule
            .iter()
            .any(|c| !(slowest..=fastest).contains(&c.command.speed))
        {
            return Err(invalid(
                "schedule.speed",
                &format!("commanded speeds must lie in [{slowest}, {fastest}] m/s"),
            ));
        }
        let [lowest, highest] = COMMAND_HEIGHT_RANGE;
        if self
            .schedule
            .iter()
            .any(|c| !(lowest..=highest).contains(&c.command.height))
        {
            return Err(invalid(
                "schedule.height",
                &format!("commanded apex heights must lie in [{lowest}, {highest}] m"),
            ));
        }
        self.raibert.validate()
    }
}

/// Runs the spec for a robot with `N` coordinates and `L` legs. `progress` is called
/// with the simulated time after every environment step.
pub fn run<const N: usize, const L: usize>(
    spec: &RolloutSpec,
    mut progress: impl FnMut(f64),
) -> Result<Rollout> {
    spec.validate()?;
    let mut config = spec.env;
    config.task.episode_steps = u32::MAX;
    let mut env = Env::<N, L>::new(&ValidConfig::new(config)?, spec.seed)?;
    env.reset(None)?;
    let mut controller = Raibert::<L>::new(spec.raibert, spec.command_at(0.0))?;
    let steps = (spec.duration / env.robot().step_duration()).round() as usize;
    let mut trace = Vec::with_capacity(if spec.trace {
        steps * env.robot().ticks_per_step()
    } else {
        0
    });
    let mut hops = Vec::new();
    let mut window_start = None;
    let mut fell_at = None;
    let mut divergence = None;
    let mut last_hop = 0.0;
    for _ in 0..steps {
        let command = spec.command_at(env.state().time);
        controller.set_command(command)?;
        env.set_command(command)?;
        if window_start.is_none() && env.state().time >= spec.report_from {
            window_start = Some((env.state().energy, env.state().q[0], env.state().time));
        }
        let outcome = env.step_with(|robot, state| {
            let drive = controller.act(robot, state);
            let k = controller.active_leg();
            if !spec.trace {
                return drive;
            }
            let foot = robot.foot(state, k);
            trace.push(TraceRow {
                t: state.time,
                phase: phase_code(controller.phase()),
                leg: k as u8,
                x: state.q[0],
                y: state.q[1],
                phi: state.q[2],
                xd: state.qd[0],
                yd: state.qd[1],
                theta: state.q[hip_index(k)],
                l: state.q[leg_index(k)],
                nut: robot.nut(state, k).0,
                foot_x: foot.position.x,
                foot_y: foot.position.y,
                foot_vx: foot.velocity.x,
                foot_vy: foot.velocity.y,
                hip_command: drive.hip[k],
                leg_command: drive.leg[k],
                hip_current: state.hip_current[k],
                leg_current: state.leg_current[k],
                command_speed: controller.command().speed,
                command_height: controller.command().height,
                hip_input: state.energy.hip.iter().map(|m| m.input).sum(),
                leg_input: state.energy.leg.iter().map(|m| m.input).sum(),
            });
            drive
        });
        let now = env.state().time;
        if let Some(hop) = controller.take_finished_hop() {
            last_hop = now;
            hops.push(hop);
        }
        progress(now);
        if outcome.terminated || now - last_hop > STALL_TIME {
            fell_at = Some(env.state().time);
            divergence = env.last_episode().and_then(|e| e.divergence);
            break;
        }
    }
    let episode = env.episode_report();
    let (meters, x0, t0) =
        window_start.unwrap_or((env.state().energy, env.state().q[0], env.state().time));
    let in_window: Vec<&HopRecord> = hops.iter().filter(|h| h.touchdown >= t0).collect();
    let mean = |f: fn(&HopRecord) -> f64| {
        if in_window.is_empty() {
            0.0
        } else {
            in_window.iter().map(|h| f(h)).sum::<f64>() / in_window.len() as f64
        }
    };
    let e = &env.state().energy;
    let hip: MotorEnergy = e
        .hip
        .iter()
        .zip(&meters.hip)
        .map(|(now, then)| now.since(then))
        .sum();
    let leg: MotorEnergy = e
        .leg
        .iter()
        .zip(&meters.leg)
        .map(|(now, then)| now.since(then))
        .sum();
    let distance = env.state().q[0] - x0;
    let weight = env.robot().total_mass() * env.robot().params().gravity.0;
    let elapsed = env.state().time - t0;
    let report = EnergyReport {
        hops: in_window.len(),
        speed: if elapsed > 0.0 {
            distance / elapsed
        } else {
            0.0
        },
        apex: mean(|h| h.apex),
        stance_time: mean(|h| h.stance_time),
        thrust_time: mean(|h| h.thrust_time),
        thrust_compression: mean(|h| h.thrust_compression),
        peak_screw_load: in_window
            .iter()
            .map(|h| h.peak_screw_load)
            .fold(0.0, f64::max),
        hip,
        leg,
        leg_efficiency: episode.efficiency_of(&leg),
        hip_efficiency: episode.efficiency_of(&hip),
        cost_of_transport: per_distance(hip.input + leg.input, weight, distance),
        specific_resistance: per_distance(hip.output + leg.output, weight, distance),
        ledger_closure: episode.ledger.closure(),
    };
    Ok(Rollout {
        trace,
        hops,
        report,
        episode: EpisodeReport {
            episode_return: episode.episode_return,
            length: episode.length,
            distance: episode.distance,
            hip_energy: [episode.hip_energy.iter().copied().sum()],
            leg_energy: [episode.leg_energy.iter().copied().sum()],
            cost_of_transport: episode.cost_of_transport,
            specific_resistance: episode.specific_resistance,
            actuation: episode.actuation,
            ledger: episode.ledger,
            divergence,
        },
        fell_at,
    })
}
