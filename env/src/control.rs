//! The Raibert hopping controller (SPEC §8, thesis §3 and §6.2): the baseline policy.
//!
//! A six-state machine (Table 3.1) runs every control tick on the robot's own signals
//! (encoders, IMU, foot switch) and decides set-points; position loops on each motor turn
//! them into voltages (DC-motor mode) or efforts (ideal mode). Height is controlled by the
//! thrust stroke of the ball-screw nut, updated at each top (3.1); speed by foot placement
//! in flight (3.2) with the last measured stance time; attitude by a hip PD on the body
//! pitch in Compression and Thrust only (3.4).
//!
//! The biped uses leg sequencing (§3.2): one leg at a time is the *active* leg and runs
//! the monopod controller; the other is retracted (its nut pulled up) and, once its foot
//! has cleared the ground, swung ahead to an angle at which its foot clears the ground
//! through the other leg's stance (not Raibert's mirror of the active leg, which the short
//! nut travel cannot retract past the stance leg's compression). The legs swap at each
//! lift-off.

use serde::{Deserialize, Serialize};

use crate::actuator::ActuationMode;
use crate::energy::MotorEnergy;
use crate::error::{Result, check};
use crate::robot::{Drive, Robot, RobotParams, RobotState, hip_index, leg_index};
use crate::task::Command;

/// The states of the hopping cycle (thesis Table 3.1, Figure 3.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// The first milliseconds after touch-down: the leg motor resists back-driving, the hip is free.
    Loading,
    /// The spring compresses: the hip servos the body attitude, the nut holds.
    Compression,
    /// From maximum compression: the nut drives the thrust stroke; attitude servo continues.
    Thrust,
    /// The spring nears its natural length: the hip stops servoing.
    Unloading,
    /// Off the ground, foot still lower than `escape_height`: the leg returns to zero.
    Escape,
    /// Off the ground and clear: foot placement.
    Flight,
}

/// How the foot-placement angle is commanded in flight (SPEC §8).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FootPlacementInput {
    /// A step to the target angle at the start of flight (the thesis's baseline).
    #[default]
    Step,
    /// A minimum-jerk reference from the lift-off angle to the target over a fraction of
    /// the expected flight time (§6.4 "Improved Control", Figure 6.15).
    Trajectory,
}

/// Gains and thresholds of the controller. Voltage gains apply in DC-motor mode, torque
/// and force gains in ideal mode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RaibertParams {
    /// Foot-placement input. Default `step`.
    pub foot_placement: FootPlacementInput,
    /// Duration of Loading after touch-down (s). Default 0.005.
    pub loading_time: f64,
    /// `d_escape`: foot clearance that ends Escape (m); also the clearance the biped's idle
    /// foot keeps from the ground. Default 0.02.
    pub escape_height: f64,
    /// Thrust ends (Unloading) when the spring deflection `l - s` is above `-this` (m). Default 0.005.
    pub unloading_deflection: f64,
    /// Loss of contact in Loading or Compression counts as lift-off only after this long:
    /// the unsprung leg bounces at impact (§6.1); in Thrust and Unloading too while the
    /// spring is still loaded (s). Default 0.03.
    pub bounce_time: f64,
    /// Height gain `k_p` of (3.1) (m of stroke per m of apex error). Default 0.2.
    pub height_gain: f64,
    /// Thrust stroke at the first hop (m). Default 0.016 (thesis §4.3).
    pub initial_thrust: f64,
    /// Largest thrust stroke (m). Default 0.04 (from `nut_rest`, the nut's upper stop).
    pub max_thrust: f64,
    /// Set-point of the active leg's nut outside Thrust (m); the thrust drives it to
    /// `nut_rest + stroke`. Default 0.
    pub nut_rest: f64,
    /// Drive the thrust stroke from the end of Loading, through Compression, instead of
    /// from maximum compression. Default false.
    pub thrust_in_compression: bool,
    /// Speed gain `k_xd` of (3.2) (s). Default 0.06.
    pub speed_gain: f64,
    /// The speed reference follows the command at most this fast (m/s²). Default 0.5.
    pub max_acceleration: f64,
    /// Per-hop integral adaptation of the neutral point against steady-state speed error:
    /// `offset += this · (hop speed - reference)` (m per m/s). Default 0.02. (The thesis
    /// notes Raibert's law leaves a steady-state error "remedied by an adaptive control
    /// algorithm", §6.2.)
    pub speed_adaptation: f64,
    /// Stance time assumed before the first measured stance (s). Default 0.2.
    pub initial_stance_time: f64,
    /// Flight time assumed before the first measured flight (s). Default 0.3.
    pub initial_flight_time: f64,
    /// Trajectory input: fraction of the expected flight time the reference takes. Default 0.3.
    pub trajectory_fraction: f64,
    /// Largest commanded leg angle from vertical (rad). Default 0.5.
    pub max_leg_angle: f64,
    /// Biped: retraction of the inactive leg's nut (m). Default 0.07.
    pub swing_retraction: f64,
    /// Hip angle loop, DC mode: proportional (V/rad). Default 120 (with the back-EMF's
    /// `N² K² / R ≈ 2.3 N·m·s/rad` and the derivative term: ζ ≈ 0.7 on the swinging leg).
    pub hip_kp_volts: f64,
    /// Hip angle loop, DC mode: derivative (V·s/rad). Default 2.5.
    pub hip_kd_volts: f64,
    /// Attitude loop (3.4), DC mode: proportional (V/rad). Default 200.
    pub attitude_kp_volts: f64,
    /// Attitude loop, DC mode: derivative (V·s/rad). Default 15.
    pub attitude_kd_volts: f64,
    /// Nut position loop, DC mode: proportional (V/m). Default 3000.
    pub nut_kp_volts: f64,
    /// Nut position loop, DC mode: derivative (V·s/m). Default 15.
    pub nut_kd_volts: f64,
    /// Hip angle loop, ideal mode: proportional (N·m/rad). Default 120 (the DC loop's
    /// effective stiffness, `120 V/rad × N K e / R`).
    pub hip_kp_torque: f64,
    /// Hip angle loop, ideal mode: derivative (N·m·s/rad). Default 5.
    pub hip_kd_torque: f64,
    /// Attitude loop, ideal mode: proportional (N·m/rad). Default 100 (200, the DC loop's
    /// value, over-corrects the biped's pitch without the motor's lag: it fell within 15 s
    /// at 1 m/s, and the hopper settled 3 % slow).
    pub attitude_kp_torque: f64,
    /// Attitude loop, ideal mode: derivative (N·m·s/rad). Default 16.
    pub attitude_kd_torque: f64,
}

impl Default for RaibertParams {
    fn default() -> Self {
        Self {
            foot_placement: FootPlacementInput::Step,
            loading_time: 0.005,
            escape_height: 0.02,
            unloading_deflection: 0.005,
            bounce_time: 0.03,
            height_gain: 0.2,
            initial_thrust: 0.016,
            max_thrust: 0.04,
            nut_rest: 0.0,
            thrust_in_compression: false,
            speed_gain: 0.06,
            max_acceleration: 0.5,
            speed_adaptation: 0.02,
            initial_stance_time: 0.2,
            initial_flight_time: 0.3,
            trajectory_fraction: 0.3,
            max_leg_angle: 0.5,
            swing_retraction: 0.07,
            hip_kp_volts: 120.0,
            hip_kd_volts: 2.5,
            attitude_kp_volts: 200.0,
            attitude_kd_volts: 15.0,
            nut_kp_volts: 3000.0,
            nut_kd_volts: 15.0,
            hip_kp_torque: 120.0,
            hip_kd_torque: 5.0,
            attitude_kp_torque: 100.0,
            attitude_kd_torque: 16.0,
        }
    }
}

impl RaibertParams {
    /// The gains for a robot with parameters `robot`: the defaults (tuned on configuration
    /// 1), with the thrust rescheduled for the spring layout and the height gain for how
    /// strongly a stroke lifts the apex.
    ///
    /// Let `σ = k / k_series` (1 in configuration 1, 2 in configuration 2; 1 in ideal mode,
    /// where with no nut both layouts are one spring of stiffness `k` and the thrust force is
    /// `k × set-point`). A nut stroke does `1/σ` of configuration 1's work on the softer
    /// series element, so the stroke's scale grows by `σ`: height gain (3.1), initial and
    /// largest stroke are `σ` times the defaults, the largest stroke bounded by the nut's
    /// travel, and the nut rests low enough (`nut_rest = top stop − max_thrust`) that the
    /// stroke ends at the top stop. The motor's no-load speed limits the nut to about
    /// 0.39 m/s, too slow for the longer stroke in the 0.1 s from maximum compression, so
    /// with `σ > 1` the stroke is driven from the end of Loading
    /// (`thrust_in_compression`).
    ///
    /// The height loop (3.1) is a per-hop integrator: with `G = ∂h_apex/∂Δl` (m of apex per
    /// m of stroke, in steady hopping) its error shrinks by `1 − k_p G` per hop. Measured
    /// hopping in place at 0.6 m (configuration 1, strokes of 12 and 16 mm), `G` is 11.5 on
    /// the DC hopper and 15 on the DC biped, but 21 and 23 in ideal mode, whose set-point
    /// force acts from the first instant of the thrust instead of through a nut that needs
    /// ~0.05 s to travel the stroke; with the default gain the ideal hopper's apex swung
    /// ±0.1 m hop to hop at 1.5 m/s until it fell, and the ideal biped's ±0.05 m. Ideal mode
    /// therefore gets half the height gain, on either robot (the biped's stance leg carries
    /// the load alone since its idle leg swings clear, see `Raibert::act`, so both robots'
    /// `G` agree). Configuration 1 on DC motors gets exactly the defaults. Every field can be
    /// overridden afterwards (`RaibertParams { x, ..scheduled(..) }`).
    pub fn scheduled(robot: &RobotParams) -> Self {
        let defaults = Self::default();
        let spring = &robot.leg_spring;
        let sigma = match robot.actuators.mode {
            ActuationMode::DcMotor => spring.stiffness / spring.split().0,
            ActuationMode::Ideal => 1.0,
        };
        let nut_top = robot.stops.nut[1];
        let max_thrust = (sigma * defaults.max_thrust).min(nut_top - robot.stops.nut[0]);
        let instant_thrust = match robot.actuators.mode {
            ActuationMode::Ideal => 0.5,
            ActuationMode::DcMotor => 1.0,
        };
        Self {
            height_gain: instant_thrust * sigma * defaults.height_gain,
            initial_thrust: sigma * defaults.initial_thrust,
            max_thrust,
            nut_rest: (nut_top - max_thrust).min(0.0),
            thrust_in_compression: sigma > 1.0,
            ..defaults
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        for (field, value) in [
            ("raibert.loading_time", self.loading_time),
            ("raibert.escape_height", self.escape_height),
            ("raibert.unloading_deflection", self.unloading_deflection),
            ("raibert.bounce_time", self.bounce_time),
            ("raibert.max_thrust", self.max_thrust),
            ("raibert.initial_stance_time", self.initial_stance_time),
            ("raibert.initial_flight_time", self.initial_flight_time),
            ("raibert.trajectory_fraction", self.trajectory_fraction),
            ("raibert.max_leg_angle", self.max_leg_angle),
        ] {
            check::positive(field, value)?;
        }
        for (field, value) in [
            ("raibert.height_gain", self.height_gain),
            ("raibert.initial_thrust", self.initial_thrust),
            ("raibert.speed_gain", self.speed_gain),
            ("raibert.max_acceleration", self.max_acceleration),
            ("raibert.speed_adaptation", self.speed_adaptation),
            ("raibert.swing_retraction", self.swing_retraction),
            ("raibert.hip_kp_volts", self.hip_kp_volts),
            ("raibert.hip_kd_volts", self.hip_kd_volts),
            ("raibert.attitude_kp_volts", self.attitude_kp_volts),
            ("raibert.attitude_kd_volts", self.attitude_kd_volts),
            ("raibert.nut_kp_volts", self.nut_kp_volts),
            ("raibert.nut_kd_volts", self.nut_kd_volts),
            ("raibert.hip_kp_torque", self.hip_kp_torque),
            ("raibert.hip_kd_torque", self.hip_kd_torque),
            ("raibert.attitude_kp_torque", self.attitude_kp_torque),
            ("raibert.attitude_kd_torque", self.attitude_kd_torque),
        ] {
            check::non_negative(field, value)?;
        }
        check::within("raibert.nut_rest", self.nut_rest, -1.0, 1.0)?;
        check::within("raibert.max_leg_angle", self.max_leg_angle, 0.0, 1.2)
    }
}

/// What the hip of one leg is asked to do this tick.
#[derive(Clone, Copy, Debug, PartialEq)]
enum HipTarget {
    /// Servo the hip angle to this value (rad).
    Angle(f64),
    /// Servo the body pitch to zero (3.4).
    Attitude,
    /// No servo: zero voltage (the motor is short-circuited) or zero torque.
    Free,
}

/// One hop's measurements, recorded at lift-off (for reports and plots).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HopRecord {
    /// Touch-down time (s).
    pub touchdown: f64,
    /// Stance duration (s).
    pub stance_time: f64,
    /// Thrust duration (s).
    pub thrust_time: f64,
    /// Nut stroke commanded for the thrust (m).
    pub thrust_stroke: f64,
    /// Nut stroke achieved during thrust, `max s` over the thrust (m): the thesis's
    /// "compression of the spring during the thrust phase" (§4.3).
    pub thrust_compression: f64,
    /// Largest load on the ball-screw nut during stance (N).
    pub peak_screw_load: f64,
    /// Apex height of the flight before this stance (m); 0 before the first apex.
    pub apex: f64,
    /// Mean forward speed over the hop (m/s).
    pub speed: f64,
    /// World leg angle `phi + theta` at touch-down (rad; positive = foot ahead).
    pub touchdown_angle: f64,
    /// Forward speed at touch-down (m/s).
    pub touchdown_speed: f64,
    /// Energy through the hip motors over the hop, lift-off to lift-off (J).
    pub hip_energy: MotorEnergy,
    /// Energy through the leg motors over the hop (J).
    pub leg_energy: MotorEnergy,
}

/// The Raibert controller's state for a robot with `L` legs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Raibert<const L: usize> {
    params: RaibertParams,
    command: Command,
    phase: Phase,
    active: usize,
    phase_start: f64,
    touchdown: f64,
    liftoff: f64,
    stance_time: f64,
    flight_time: f64,
    thrust: f64,
    rising: bool,
    last_apex: f64,
    liftoff_angle: f64,
    thrust_start: f64,
    hop: HopRecord,
    hop_x: f64,
    last_contact: f64,
    hop_meters: (MotorEnergy, MotorEnergy),
    last_tick: f64,
    speed_reference: f64,
    neutral_offset: f64,
    finished_hop: Option<HopRecord>,
    /// Lowest body height of the stance in progress (m).
    #[serde(default)]
    stance_min: f64,
    /// Lowest body height of the last stance (m); 0 before the first.
    #[serde(default)]
    stance_low: f64,
    /// Whether the idle legs have swung forward since their lift-off.
    #[serde(default)]
    idle_swung: bool,
}

/// The idle leg's hip is servoed no closer than this to its stops (rad).
const IDLE_STOP_MARGIN: f64 = 0.2;

/// The leg spring's load as a deflection of the whole spring (m, negative when it pushes the
/// foot down): `(k_series (l - s) + k_parallel l) / k`. In configuration 1 this is `l - s`;
/// in configuration 2 the parallel half holds the unloaded leg at `l = s/2`, where `l - s`
/// alone still reads `-s/2` (Thrust would never end on the deflection).
fn spring_deflection<const N: usize, const L: usize>(robot: &Robot<N, L>, l: f64, s: f64) -> f64 {
    let spring = &robot.params().leg_spring;
    match spring.split() {
        (_, 0.0) => l - s,
        (series, parallel) => (series * (l - s) + parallel * l) / spring.stiffness,
    }
}

/// A foot off the ground is bouncing, not lifting off, while its spring holds more than
/// this fraction of the robot's weight (see `Raibert::advance_phase`). On the presets
/// the feet leave the ground with the spring at 0–25 % of it (deflections of −7 mm at
/// most, the biped at 2 m/s, against 29–34 mm for the whole weight); on an undamped
/// ground a foot bouncing through the stance leaves it under up to twice the weight.
/// Lower fractions hold more of the Hertz ground's runs (0.5: 111, 0.25: 148 of 288)
/// but would start delaying the presets' lift-offs.
const BOUNCE_LOAD_FRACTION: f64 = 0.25;

/// The spring deflection (m) that holds the robot's whole weight on one leg.
fn weight_deflection<const N: usize, const L: usize>(robot: &Robot<N, L>) -> f64 {
    let p = robot.params();
    robot.total_mass() * p.gravity.0 / p.leg_spring.stiffness
}

/// The body height at the bottom of a stance hopping to apex `height`, estimated from
/// energy: one leg's spring `k` takes the robot's fall from the apex,
/// `½ k x² = M g (height − r₀ + x)`, and the body sits at `r₀ − x` (0.376 m for the biped
/// at 0.6 m, against ~0.39 m measured: the thrust and the losses are left out, so the estimate errs low,
/// towards more clearance).
fn lowest_stance_height<const N: usize, const L: usize>(robot: &Robot<N, L>, height: f64) -> f64 {
    let p = robot.params();
    let k = p.leg_spring.stiffness;
    let weight = robot.total_mass() * p.gravity.0;
    let r0 = p.leg.foot_offset;
    let drop = (height - r0).max(0.0);
    let x = (weight + (weight * weight + 2.0 * k * weight * drop).sqrt()) / k;
    r0 - x
}

/// Minimum-jerk blend `10τ³ - 15τ⁴ + 6τ⁵` on `τ ∈ [0, 1]`.
fn minimum_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

impl<const L: usize> Raibert<L> {
    /// A controller starting in Flight (the robot is dropped), with `command`.
    /// Refuses invalid gains, or a command outside the published ranges
    /// ([`check_command`](crate::task::check_command)).
    pub fn new(params: RaibertParams, command: Command) -> Result<Self> {
        params.validate()?;
        crate::task::check_command("command", command)?;
        Ok(Self::initial(params, command))
    }

    /// Checks a controller read from a snapshot: valid gains, an existing active leg, a
    /// valid command, and every number finite and within
    /// [`MAX_MAGNITUDE`](crate::task::MAX_MAGNITUDE).
    pub(crate) fn check_restored(&self) -> Result<()> {
        self.params.validate()?;
        if self.active >= L {
            return Err(crate::Error::InvalidParameter {
                field: "controller.active".into(),
                reason: format!("leg {} of a robot with {L}", self.active),
            });
        }
        crate::task::check_command("controller.command", self.command)?;
        crate::config::check_magnitudes("controller", self, crate::task::MAX_MAGNITUDE)
    }

    /// Starts over (the robot was reset), keeping the parameters; refuses a command outside
    /// the published ranges and then keeps the controller as it was.
    pub fn restart(&mut self, command: Command) -> Result<()> {
        crate::task::check_command("command", command)?;
        *self = Self::initial(self.params, command);
        Ok(())
    }

    fn initial(params: RaibertParams, command: Command) -> Self {
        Self {
            params,
            command,
            phase: Phase::Flight,
            active: 0,
            phase_start: 0.0,
            touchdown: 0.0,
            liftoff: 0.0,
            stance_time: params.initial_stance_time,
            flight_time: params.initial_flight_time,
            thrust: params.initial_thrust,
            rising: false,
            last_apex: 0.0,
            liftoff_angle: 0.0,
            thrust_start: 0.0,
            hop: HopRecord::default(),
            hop_x: 0.0,
            last_contact: 0.0,
            hop_meters: (MotorEnergy::default(), MotorEnergy::default()),
            last_tick: 0.0,
            speed_reference: 0.0,
            neutral_offset: 0.0,
            finished_hop: None,
            stance_min: 0.0,
            stance_low: 0.0,
            idle_swung: false,
        }
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The active (stance) leg.
    pub fn active_leg(&self) -> usize {
        self.active
    }

    /// The command being tracked.
    pub fn command(&self) -> Command {
        self.command
    }

    /// Changes the command while running. Refuses a command outside the published ranges
    /// ([`check_command`](crate::task::check_command)), keeping the old one: the same
    /// ranges a reset and a snapshot are held to.
    pub fn set_command(&mut self, command: Command) -> Result<()> {
        crate::task::check_command("command", command)?;
        self.command = command;
        Ok(())
    }

    /// Tracks an environment's own command, which its reset or
    /// [`Env::set_command`](crate::task::Env::set_command) has already checked.
    pub(crate) fn follow(&mut self, env_command: Command) {
        self.command = env_command;
    }

    /// The present thrust stroke `Δl` (m).
    pub fn thrust(&self) -> f64 {
        self.thrust
    }

    /// The last measured stance time `T_s` (s).
    pub fn stance_time(&self) -> f64 {
        self.stance_time
    }

    /// The hop that ended at the last lift-off, once: `take` clears it.
    pub fn take_finished_hop(&mut self) -> Option<HopRecord> {
        self.finished_hop.take()
    }

    fn enter(&mut self, phase: Phase, time: f64) {
        self.phase = phase;
        self.phase_start = time;
    }

    /// Advances the state machine on this tick's signals and returns the motor commands
    /// (volts, or N·m / N in ideal mode) to hold over the tick.
    pub fn act<const N: usize>(
        &mut self,
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
    ) -> Drive<L> {
        let dt = (state.time - self.last_tick).max(0.0);
        self.last_tick = state.time;
        let max_change = self.params.max_acceleration * dt;
        self.speed_reference +=
            (self.command.speed - self.speed_reference).clamp(-max_change, max_change);
        self.advance_phase(robot, state);
        let p = self.params;
        let (q, qd) = (&state.q, &state.qd);
        let k = self.active;
        let mut hips = [HipTarget::Free; L];
        let mut nuts = [-p.swing_retraction; L];
        let thrusting = match self.phase {
            Phase::Thrust => true,
            Phase::Compression => p.thrust_in_compression,
            _ => false,
        };
        nuts[k] = if thrusting {
            p.nut_rest + self.thrust
        } else {
            p.nut_rest
        };
        hips[k] = match self.phase {
            Phase::Loading | Phase::Unloading => HipTarget::Free,
            Phase::Compression | Phase::Thrust => HipTarget::Attitude,
            Phase::Escape => HipTarget::Angle(self.liftoff_angle),
            Phase::Flight => HipTarget::Angle(self.placement_reference(robot, state)),
        };
        // The idle hip may swing to within `IDLE_STOP_MARGIN` of its stops.
        let [back, ahead] = robot.params().stops.hip;
        for (i, hip) in hips.iter_mut().enumerate() {
            if i != k {
                let target = self.idle_world_angle(robot, state, i) - q[2];
                *hip = HipTarget::Angle(
                    target.clamp(back + IDLE_STOP_MARGIN, ahead - IDLE_STOP_MARGIN),
                );
            }
        }
        self.servo(robot, state, &hips, &nuts, qd)
    }

    /// World angle the idle leg `i` is servoed to (rad).
    ///
    /// The idle leg must not touch the ground while the other leg is in stance: its nut's
    /// travel retracts it by less than the stance leg compresses (to `l ≈ −0.07` against
    /// ~`−0.10`; in configuration 2 the parallel spring holds it at `l = s/2 ≈ −0.035`), so
    /// a leg that mirrors the stance leg's angle (`α_i = −α_k`, Raibert's rule) passes the
    /// vertical at mid-stance, lands beside the stance foot, carries up to half the load and
    /// its hip servo drives the body's pitch against the attitude servo. The idle foot of
    /// length `r` at world angle `α` clears the ground by `y − r cos α`, so with the body
    /// at most `y_low` high in stance it clears by `d` when
    /// `α ≥ α_clear = acos((y_low − d) / (r + δ))`, `d` = `escape_height`, where
    /// `δ = (m_leg / M)(r₀ − y_low)` is how far the idle leg sags on its spring under the
    /// stance's peak deceleration `k (r₀ − y_low) / M`. The idle leg therefore
    /// holds its angle after lift-off until its foot clears the ground at any angle
    /// (`y − r > d`), then swings ahead to `max(α_clear, α_place)`, where `α_place` is the
    /// active leg's foot-placement angle (3.2): the angle it will itself need at its own
    /// touchdown, so at low clearance it waits there; the hip is kept at least
    /// [`IDLE_STOP_MARGIN`] from its stops. `y_low` is the lowest body height of the last
    /// stance; before the first, the estimate of [`lowest_stance_height`].
    fn idle_world_angle<const N: usize>(
        &mut self,
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
        i: usize,
    ) -> f64 {
        let q = &state.q;
        let clearance = self.params.escape_height;
        let r = robot.params().leg.foot_offset + q[leg_index(i)];
        if !self.idle_swung && q[1] - r > clearance {
            self.idle_swung = true;
        }
        if !self.idle_swung {
            return q[2] + q[hip_index(i)];
        }
        let low = if self.stance_low > 0.0 {
            self.stance_low
        } else {
            lowest_stance_height(robot, self.command.height)
        };
        let sag =
            robot.params().leg.mass / robot.total_mass() * (robot.params().leg.foot_offset - low);
        let clear = ((low - clearance) / (r + sag)).clamp(-1.0, 1.0).acos();
        clear.max(self.placement_world(robot, state))
    }

    /// World leg angle of foot placement (3.2) for the active leg.
    fn placement_world<const N: usize>(
        &self,
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
    ) -> f64 {
        let p = &self.params;
        let (q, qd) = (&state.q, &state.qd);
        let r = robot.params().leg.foot_offset + q[leg_index(self.active)];
        let xd = qd[0];
        let forward = xd * self.stance_time / 2.0
            + p.speed_gain * (xd - self.speed_reference)
            + self.neutral_offset;
        (forward / r)
            .clamp(-0.95, 0.95)
            .asin()
            .clamp(-p.max_leg_angle, p.max_leg_angle)
    }

    /// Foot-placement angle target (3.2), and its smooth reference for the trajectory input.
    fn placement_reference<const N: usize>(
        &self,
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
    ) -> f64 {
        let p = &self.params;
        let q = &state.q;
        let target = self.placement_world(robot, state) - q[2];
        match p.foot_placement {
            FootPlacementInput::Step => target,
            FootPlacementInput::Trajectory => {
                let duration = p.trajectory_fraction * self.flight_time;
                let progress = (state.time - self.phase_start) / duration;
                self.liftoff_angle + (target - self.liftoff_angle) * minimum_jerk(progress)
            }
        }
    }

    /// Position loops on each motor: hip angle or attitude, and nut position.
    fn servo<const N: usize>(
        &self,
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
        hips: &[HipTarget; L],
        nuts: &[f64; L],
        qd: &nalgebra::SVector<f64, N>,
    ) -> Drive<L> {
        let p = &self.params;
        let q = &state.q;
        let dc = robot.params().actuators.mode == ActuationMode::DcMotor;
        let (kp, kd, ap, ad) = if dc {
            (
                p.hip_kp_volts,
                p.hip_kd_volts,
                p.attitude_kp_volts,
                p.attitude_kd_volts,
            )
        } else {
            (
                p.hip_kp_torque,
                p.hip_kd_torque,
                p.attitude_kp_torque,
                p.attitude_kd_torque,
            )
        };
        let mut drive = Drive::default();
        for i in 0..L {
            let h = hip_index(i);
            drive.hip[i] = match hips[i] {
                HipTarget::Angle(target) => kp * (target - q[h]) - kd * qd[h],
                // Hip torque reacts on the body: a positive hip torque pitches the body down.
                HipTarget::Attitude => ap * q[2] + ad * qd[2],
                HipTarget::Free => 0.0,
            };
            drive.leg[i] = if dc {
                let (s, sd) = robot.nut(state, i);
                p.nut_kp_volts * (nuts[i] - s) - p.nut_kd_volts * sd
            } else {
                // Ideal mode: the force a nut displaced by the set-point would add to a
                // spring of the whole stiffness (with no nut, both configurations are
                // the same machine: series and parallel springs both hold the leg to the hip).
                robot.params().leg_spring.stiffness * nuts[i]
            };
        }
        drive
    }

    fn advance_phase<const N: usize>(&mut self, robot: &Robot<N, L>, state: &RobotState<N, L>) {
        let p = self.params;
        let t = state.time;
        let (q, qd) = (&state.q, &state.qd);
        let k = self.active;
        let foot = robot.foot(state, k);
        let contact = foot.position.y <= 0.0;
        let (s, _) = robot.nut(state, k);
        let (l, ld) = (q[leg_index(k)], qd[leg_index(k)]);
        if self.rising && qd[1] <= 0.0 && !contact {
            // Top: update the thrust stroke by (3.1).
            self.rising = false;
            self.last_apex = q[1];
            self.thrust = (self.thrust + p.height_gain * (self.command.height - q[1]))
                .clamp(0.0, p.max_thrust);
        }
        if contact {
            self.last_contact = t;
        }
        let airborne_for = t - self.last_contact;
        // A foot off the ground while its spring still carries a quarter of the robot's
        // weight is bouncing (an undamped ground such as Hertz's (5.3) and the unsprung
        // leg, §6.1): the load drives it back within milliseconds. Lift-off needs the
        // spring unloaded, or the foot off for `bounce_time`.
        let deflection = spring_deflection(robot, l, s);
        let spring_loaded = deflection < -BOUNCE_LOAD_FRACTION * weight_deflection(robot);
        let lifted_off = !contact && (!spring_loaded || airborne_for > p.bounce_time);
        // The hip's speed away from the foot along the leg: `ld` while the foot stands
        // still, but not while it bounces, when the spring stretches with the body still
        // falling.
        let (sa, ca) = (q[2] + q[hip_index(k)]).sin_cos();
        let hip_speed_along_leg = -qd[0] * sa + qd[1] * ca;
        if contact
            && matches!(
                self.phase,
                Phase::Compression | Phase::Thrust | Phase::Loading
            )
        {
            self.stance_min = self.stance_min.min(q[1]);
            let (k_series, _) = robot.params().leg_spring.split();
            let load = k_series * (s - l);
            self.hop.peak_screw_load = self.hop.peak_screw_load.max(load.abs());
            if self.phase == Phase::Thrust {
                self.hop.thrust_compression = self.hop.thrust_compression.max(s);
            }
        }
        match self.phase {
            Phase::Flight if contact => {
                self.flight_time = t - self.liftoff;
                self.touchdown = t;
                self.hop = HopRecord {
                    touchdown: t,
                    touchdown_angle: q[2] + q[hip_index(k)],
                    touchdown_speed: qd[0],
                    apex: self.last_apex,
                    thrust_stroke: self.thrust,
                    ..HopRecord::default()
                };
                self.stance_min = q[1];
                self.enter(Phase::Loading, t);
            }
            Phase::Thrust | Phase::Unloading if lifted_off => self.lift_off(state),
            Phase::Loading | Phase::Compression if airborne_for > p.bounce_time => {
                self.lift_off(state)
            }
            Phase::Loading if t - self.phase_start >= p.loading_time => {
                self.enter(Phase::Compression, t)
            }
            Phase::Compression if ld >= 0.0 && hip_speed_along_leg >= 0.0 => {
                self.thrust_start = t;
                self.enter(Phase::Thrust, t);
            }
            Phase::Thrust
                if deflection > -p.unloading_deflection && t - self.phase_start > 0.01 =>
            {
                self.hop.thrust_time = t - self.thrust_start;
                self.enter(Phase::Unloading, t);
            }
            Phase::Escape if foot.position.y > p.escape_height => self.enter(Phase::Flight, t),
            _ => {}
        }
    }

    fn lift_off<const N: usize>(&mut self, state: &RobotState<N, L>) {
        let t = state.time;
        if self.hop.thrust_time == 0.0 && self.phase == Phase::Thrust {
            self.hop.thrust_time = t - self.thrust_start;
        }
        self.stance_time = t - self.touchdown;
        self.hop.stance_time = self.stance_time;
        let hop_duration = t - self.liftoff;
        self.hop.speed = if hop_duration > 0.0 {
            (state.q[0] - self.hop_x) / hop_duration
        } else {
            0.0
        };
        if self.hop.apex > 0.0 && self.speed_reference == self.command.speed {
            // Adapt only over whole hops (not the drop) at a settled reference (no windup).
            let limit = 0.2 * self.params.max_leg_angle;
            self.neutral_offset = (self.neutral_offset
                + self.params.speed_adaptation * (self.hop.speed - self.speed_reference))
                .clamp(-limit, limit);
        }
        self.hop_x = state.q[0];
        let meters: (MotorEnergy, MotorEnergy) = (
            state.energy.hip.iter().copied().sum(),
            state.energy.leg.iter().copied().sum(),
        );
        self.hop.hip_energy = meters.0.since(&self.hop_meters.0);
        self.hop.leg_energy = meters.1.since(&self.hop_meters.1);
        self.hop_meters = meters;
        self.liftoff = t;
        self.finished_hop = Some(self.hop);
        self.rising = true;
        self.stance_low = self.stance_min;
        self.idle_swung = false;
        self.active = (self.active + 1) % L;
        self.liftoff_angle = state.q[hip_index(self.active)];
        self.enter(Phase::Escape, t);
    }
}
