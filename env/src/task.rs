//! The running task (SPEC §7): commands, observation, energy-penalised reward,
//! termination and seeded reset, for one environment.

use std::sync::Arc;

use nalgebra::SVector;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use serde_with::serde_as;

use crate::actuator::ActuationMode;
use crate::config::{FieldRange, ValidConfig};
use crate::energy::{
    Ledger, MotorEnergy, PASSIVITY_FLOOR_HEIGHT, PASSIVITY_STEP_FLOOR_HEIGHT, Sink,
};
use crate::error::{Error, Result, check};
use crate::randomise::Randomisation;
use crate::robot::{Drive, Robot, RobotParams, RobotState, hip_index, leg_index};

/// Largest magnitude of a reward weight or bonus.
pub const MAX_WEIGHT: f64 = 1e6;
/// Largest fall penalty: a bonus of [`MAX_WEIGHT`] over a thousand steps.
pub const MAX_FALL_PENALTY: f64 = 1e9;
/// Highest reset height (m).
pub const MAX_RESET_HEIGHT: f64 = 10.0;
/// Largest reset speed (m/s).
pub const MAX_RESET_SPEED: f64 = 100.0;
/// Largest reset noise half-width (m, rad, m/s).
pub const MAX_RESET_NOISE: f64 = 0.5;

/// Task parameters (SPEC §7). Every weight is configurable per environment.
///
/// The reward's defaults are the ones that train Raibert's task (issue 12), not SPEC §7's
/// first `1 / 0.5 / 0`: with those, a policy that stands still or falls slowly out-earned one
/// that hops, and nothing asked for the commanded height or a level body, so a learned
/// policy's cost of transport compared a different task with Raibert's. The defaults ask
/// for what Raibert does — the commanded speed, apex height and a level body — and price
/// a fall at a whole default episode's survival bonus (see [`RewardTerms`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskParams {
    /// Reward per step for not having fallen. Default 12.
    pub healthy_bonus: f64,
    /// Weight of `P_in_mean / (M g)` (s/m; 1 = cost of transport × speed). Default 4 for
    /// the hopper, [`BIPED_ENERGY_WEIGHT`] for the biped (see
    /// [`TaskParams::default_for_legs`]): at 2 (3 M steps), PPO's hopper spent
    /// 0.85–1.03 × Raibert's input energy per metre on Raibert's task; at 4 (6 M steps, so
    /// not weight alone) 0.56–0.67 × on the same task (README "Energy against speed").
    pub energy_weight: f64,
    /// Weight of `(xd_mean - v_cmd)²` (s²/m²). Default 40: with the forward term the best
    /// speed is `v_cmd + 1 / (2 w)`, 0.0125 m/s above the command.
    pub tracking_weight: f64,
    /// Weight of `(apex - h_cmd)²` (1/m²), `apex` the body's last apex height. Default
    /// 1000: 3 cm off the command costs 0.9 per step.
    pub height_weight: f64,
    /// Weight of `phi²` (1/rad²), `phi` the body pitch after the step. Default 50: 0.2 rad
    /// costs 2 per step.
    pub attitude_weight: f64,
    /// Reward subtracted on the step that ends the episode by a fall or divergence.
    /// Default 12 000: the survival bonus of a whole default episode (12 × 1000 steps).
    pub fall_penalty: f64,
    /// Steps before truncation. Default 1000 (10 s).
    pub episode_steps: u32,
    /// Reset body height `y0` (m), raised where a foot would start in the ground (see
    /// [`Env::reset`]). Default 0.6.
    pub reset_height: f64,
    /// Reset forward speed (m/s). Default 0.
    pub reset_speed: f64,
    /// Half-width of the uniform reset noise on each reset coordinate. Default 0.01.
    pub reset_noise: f64,
    /// Pitch beyond which the episode terminates (rad). Default 1.0.
    pub max_pitch: f64,
    /// Commanded speed range, sampled per episode (m/s). Default [1, 1].
    pub speed_command: [f64; 2],
    /// Commanded apex height range, sampled per episode (m). Default [0.6, 0.6].
    pub height_command: [f64; 2],
}

/// The hopper's default task; a biped's is [`TaskParams::default_for_legs`]`(2)`.
impl Default for TaskParams {
    fn default() -> Self {
        Self {
            healthy_bonus: 12.0,
            energy_weight: 4.0,
            tracking_weight: 40.0,
            height_weight: 1000.0,
            attitude_weight: 50.0,
            fall_penalty: 12_000.0,
            episode_steps: 1000,
            reset_height: 0.6,
            reset_speed: 0.0,
            reset_noise: 0.01,
            max_pitch: 1.0,
            speed_command: [1.0, 1.0],
            height_command: [0.6, 0.6],
        }
    }
}

/// The biped's default energy weight (s/m). Its shipped policy trained under it. Under the
/// hopper's 4 the biped held Raibert's task only up to 1.25 m/s: fine-tuned at 4, it fell in
/// 2 of 10 30-s episodes at 1.5 m/s (README "Energy against speed"). Per robot, as Gymnasium's
/// MuJoCo robots each have their own `ctrl_cost_weight`.
pub const BIPED_ENERGY_WEIGHT: f64 = 2.0;

impl TaskParams {
    /// The default task of a robot with `legs` legs: the biped's for two legs (the
    /// hopper's with [`BIPED_ENERGY_WEIGHT`]), else [`TaskParams::default`], the hopper's.
    /// ListRobots reports each robot's.
    pub fn default_for_legs(legs: usize) -> Self {
        let hopper = Self::default();
        match legs {
            2 => Self {
                energy_weight: BIPED_ENERGY_WEIGHT,
                ..hopper
            },
            _ => hopper,
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        // Magnitudes are bounded so that no reward, return or observation can overflow
        // (found by the service's property tests: a 1e300 m reset height was accepted).
        check::within(
            "task.healthy_bonus",
            self.healthy_bonus,
            -MAX_WEIGHT,
            MAX_WEIGHT,
        )?;
        check::within("task.energy_weight", self.energy_weight, 0.0, MAX_WEIGHT)?;
        check::within(
            "task.tracking_weight",
            self.tracking_weight,
            0.0,
            MAX_WEIGHT,
        )?;
        check::within("task.height_weight", self.height_weight, 0.0, MAX_WEIGHT)?;
        check::within(
            "task.attitude_weight",
            self.attitude_weight,
            0.0,
            MAX_WEIGHT,
        )?;
        check::within(
            "task.fall_penalty",
            self.fall_penalty,
            0.0,
            MAX_FALL_PENALTY,
        )?;
        if self.episode_steps == 0 {
            return Err(Error::InvalidParameter {
                field: "task.episode_steps".into(),
                reason: "must be >= 1".into(),
            });
        }
        check::positive("task.reset_height", self.reset_height)?;
        check::within(
            "task.reset_height",
            self.reset_height,
            0.0,
            MAX_RESET_HEIGHT,
        )?;
        check::within(
            "task.reset_speed",
            self.reset_speed,
            -MAX_RESET_SPEED,
            MAX_RESET_SPEED,
        )?;
        check::within("task.reset_noise", self.reset_noise, 0.0, MAX_RESET_NOISE)?;
        check::positive("task.max_pitch", self.max_pitch)?;
        check::ordered("task.speed_command", self.speed_command)?;
        check::ordered("task.height_command", self.height_command)?;
        for speed in self.speed_command {
            check::within("task.speed_command", speed, -DIVERGED, DIVERGED)?;
        }
        for height in self.height_command {
            check::within("task.height_command", height, 0.0, DIVERGED)?;
        }
        check::positive("task.height_command", self.height_command[0])
    }
}

/// Physics and task configuration of one environment.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Physical parameters.
    pub robot: RobotParams,
    /// Task parameters.
    pub task: TaskParams,
    /// Physical parameters resampled per episode.
    pub randomisation: Randomisation,
}

impl EnvConfig {
    /// The default configuration of a robot with `legs` legs ([`EnvConfig::default`] is the
    /// hopper's; the biped's task differs, see [`TaskParams::default_for_legs`]).
    pub fn default_for_legs(legs: usize) -> Self {
        Self {
            task: TaskParams::default_for_legs(legs),
            ..Self::default()
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        self.robot.validate()?;
        self.task.validate()?;
        self.randomisation.validate()
    }
}

/// What the robot is asked to do this episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Command {
    /// Forward speed (m/s).
    pub speed: f64,
    /// Apex height of the body (m).
    pub height: f64,
}

/// The reward of one step split into its terms (SPEC §7, extended by issue 12), each as it
/// adds to the reward: `reward = survive + forward + ctrl + tracking + height + attitude +
/// fall`. Named as Gymnasium's Hopper-v5 names its `info` entries (`reward_survive`,
/// `reward_forward`, `reward_ctrl`), with Stance's own beside them.
///
/// Falling never pays: a falling episode of `k` steps earns at most `healthy_bonus · k`
/// of survival bonus and loses `fall_penalty`, which by default is the bonus of a whole
/// episode, so its return is at most what its other terms earned, while a hopping episode
/// keeps `healthy_bonus · episode_steps` on top of its own. Standing still or falling
/// slowly earns the tracking penalty of the whole command speed on every step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RewardTerms {
    /// `healthy_bonus` on a step that does not end the episode by termination, else 0: a
    /// fall earns nothing for the step that falls (as Hopper-v5 pays its healthy reward only
    /// while healthy). Units of reward per step.
    pub survive: f64,
    /// `xd_mean`: the step's mean forward speed of the body (m/s).
    pub forward: f64,
    /// `-energy_weight * P_in_mean / (M g)`, `P_in_mean` the step's mean electrical input
    /// power without regeneration (W), `M g` the robot's weight (N): m/s, ≤ 0.
    pub ctrl: f64,
    /// `-tracking_weight * (xd_mean - v_cmd)²` ((m/s)²), ≤ 0.
    pub tracking: f64,
    /// `-height_weight * (apex - h_cmd)²` (m²), ≤ 0: `apex` is the body's last apex (see
    /// [`Env::apex`]), held until the next one, the height Raibert's controller regulates
    /// (thesis eq. 3.1).
    pub height: f64,
    /// `-attitude_weight * phi²` (rad²), ≤ 0, `phi` the body pitch after the step.
    pub attitude: f64,
    /// `-fall_penalty` on the step that ends the episode by termination (a fall, or a state
    /// that diverged), else 0.
    pub fall: f64,
}

impl RewardTerms {
    /// The step's reward: the sum of the terms.
    pub fn total(&self) -> f64 {
        self.survive
            + self.forward
            + self.ctrl
            + self.tracking
            + self.height
            + self.attitude
            + self.fall
    }
}

/// Why a step diverged (see [`StepOutcome::diverged`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Divergence {
    /// The state stopped being finite or left the divergence bound.
    State,
    /// The return, or an energy statistic, would have left its bound.
    Statistics,
    /// A joint was driven through its soft stop, past it by more than [`STOP_OVERRUN`]
    /// allows: more load or actuator force than the stop's stiffness holds (a supply
    /// voltage, ideal leg force or hip torque at its range's top; a heavy body, strong
    /// gravity, a high drop), where the model no longer describes the machine (the foot
    /// above the hip).
    StopOverrun,
    /// A passive element returned energy it never absorbed, beyond
    /// [`PASSIVITY_TOLERANCE`](crate::energy::PASSIVITY_TOLERANCE): over the episode, or
    /// over the step alone ([`Ledger::returning_sink`]). A stiff law at too coarse a
    /// substep; a smaller `timing.substep` keeps it stable.
    Returned(Sink),
}

/// What keeps a stiff law stable, for the divergences it causes.
const SUBSTEP_ADVICE: &str = "a stiff parameter at too coarse a substep, most often: a smaller timing.substep keeps it \
     stable";

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Divergence::State => write!(
                f,
                "the state stopped being finite or left its bound ({SUBSTEP_ADVICE})"
            ),
            Divergence::Statistics => {
                f.write_str("the return or an energy statistic would have left its bound")
            }
            Divergence::StopOverrun => f.write_str(
                "a joint was driven through its soft stop (more actuator force or load than \
                 the stop holds: a lower mechanics.supply_voltage, ideal_leg_force or \
                 ideal_hip_torque, or a lighter body, weaker gravity or lower drop, keeps it \
                 within)",
            ),
            Divergence::Returned(sink) => write!(
                f,
                "the {} sink returned energy it never absorbed ({SUBSTEP_ADVICE})",
                sink.name()
            ),
        }
    }
}

/// Result of one environment step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome<const L: usize> {
    /// Reward (SPEC §7): `terms.total()`.
    pub reward: f64,
    /// The reward's terms.
    pub terms: RewardTerms,
    /// Forward position of the body after the step (m, from where the episode started).
    pub x_position: f64,
    /// The robot fell, or the state diverged.
    pub terminated: bool,
    /// The episode reached its length.
    pub truncated: bool,
    /// The step diverged and was undone: the state stopped being finite or left the
    /// bounds, the statistics would have, a passive element returned energy it never
    /// absorbed ([`Ledger::is_passive`]), or a joint was driven through its stop
    /// ([`STOP_OVERRUN`]); the ended episode's report says which ([`Divergence`]). The
    /// observation is that of the last good state.
    pub diverged: bool,
    /// Energy through each hip motor this step.
    pub hip_energy: [MotorEnergy; L],
    /// Energy through each leg motor this step.
    pub leg_energy: [MotorEnergy; L],
}

impl<const L: usize> Default for StepOutcome<L> {
    fn default() -> Self {
        Self {
            reward: 0.0,
            terms: RewardTerms::default(),
            x_position: 0.0,
            terminated: false,
            truncated: false,
            diverged: false,
            hip_energy: [MotorEnergy::default(); L],
            leg_energy: [MotorEnergy::default(); L],
        }
    }
}

/// Energetics of an episode so far (SPEC §6).
#[serde_as]
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport<const L: usize> {
    /// Sum of rewards.
    pub episode_return: f64,
    /// Steps taken.
    pub length: u32,
    /// Forward distance of the body COM (m).
    pub distance: f64,
    /// Per hip motor.
    #[serde_as(as = "[_; L]")]
    pub hip_energy: [MotorEnergy; L],
    /// Per leg motor.
    #[serde_as(as = "[_; L]")]
    pub leg_energy: [MotorEnergy; L],
    /// Cost of transport `E_in / (M g d)` (6.8); undefined (`None`) when `d` is under
    /// [`MIN_TRANSPORT_DISTANCE`] or when it or the specific resistance is beyond
    /// [`MAX_MAGNITUDE`] ([`per_distance`]): the two are defined together.
    pub cost_of_transport: Option<f64>,
    /// Specific resistance `E_out / (M g d)` (6.9); defined exactly when the cost of
    /// transport is.
    pub specific_resistance: Option<f64>,
    /// How the joints were driven: efficiencies apply to DC motors only.
    pub actuation: ActuationMode,
    /// The energy ledger.
    pub ledger: Ledger,
    /// Why the episode ended diverged; `None` for one that did not, and for a running
    /// episode's report.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub divergence: Option<Divergence>,
}

/// `numerator / denominator` as a figure of an episode (cost of transport, efficiency):
/// defined when the denominator is positive and the ratio within [`MAX_MAGNITUDE`]. Over
/// a distance of a nanometre, or a femtojoule of input, the ratio means nothing and could
/// overflow any statistics.
pub fn bounded_ratio(numerator: f64, denominator: f64) -> Option<f64> {
    let ratio = numerator / denominator;
    (denominator > 0.0 && ratio.abs() <= MAX_MAGNITUDE).then_some(ratio)
}

/// Shortest travel (m), forward or backward, over which the cost of transport and the
/// specific resistance are defined. Below it the robot stood, hopped in place or
/// drifted: `E / (M g d)` would measure the drift (a hopper hopping in place drifts by
/// micrometres, giving ~1e7), not transport, and its size would follow rounding. A
/// centimetre is a millimetre per second over the shortest report window (10 s).
pub const MIN_TRANSPORT_DISTANCE: f64 = 0.01;

/// `energy / (M g |d|)` (6.8, 6.9) for a robot of weight `weight` (N) whose body moved
/// `distance` (m) forward: defined from [`MIN_TRANSPORT_DISTANCE`] of travel either way
/// on, within [`MAX_MAGNITUDE`]. **[decided]** SPEC §6's `d` is the forward distance; a
/// robot commanded backward (the speed command reaches −100 m/s, and Raibert tracks
/// −1 m/s) transports itself as far, so the figures take the distance travelled.
pub fn per_distance(energy: f64, weight: f64, distance: f64) -> Option<f64> {
    let travelled = distance.abs();
    if travelled >= MIN_TRANSPORT_DISTANCE {
        bounded_ratio(energy, weight * travelled)
    } else {
        None
    }
}

impl<const L: usize> EpisodeReport<L> {
    /// Every motor's energy: the hips, then the legs.
    fn motors(&self) -> impl Iterator<Item = &MotorEnergy> + '_ {
        self.hip_energy.iter().chain(&self.leg_energy)
    }

    /// Whether every number these statistics hold, and the totals over motors, is finite
    /// and within [`MAX_MAGNITUDE`]: what a step guarantees (beyond it the step diverged)
    /// and the server checks before sending any.
    pub fn is_bounded(&self) -> bool {
        let motors: MotorEnergy = self.motors().copied().sum();
        let l = &self.ledger;
        let per_motor = self
            .motors()
            .chain([&motors])
            .flat_map(|m| [m.input, m.input_signed, m.output]);
        [
            self.episode_return,
            self.distance,
            l.input,
            l.stored_change,
            l.copper,
            l.motor_viscous,
            l.transmission,
            l.leg_damper,
            l.stops,
            l.ground_normal,
            l.friction,
            l.residual,
            l.mechanical_flow,
        ]
        .into_iter()
        .chain(per_motor)
        .chain(self.ratios())
        .all(|v| v.is_finite() && v.abs() <= MAX_MAGNITUDE)
    }

    /// The defined ratios: cost of transport, specific resistance, every motor's
    /// efficiency and all together, and the ledger's closure.
    fn ratios(&self) -> impl Iterator<Item = f64> + '_ {
        let efficiencies = self.motors().map(|m| self.efficiency_of(m));
        [
            self.cost_of_transport,
            self.specific_resistance,
            self.efficiency(),
        ]
        .into_iter()
        .chain(efficiencies)
        .flatten()
        .chain([self.ledger.closure()])
    }

    /// Efficiency `output / input` of one motor's energy `motor`: not applicable (`None`)
    /// in ideal mode, undefined (`None`) when nothing went in.
    pub fn efficiency_of(&self, motor: &MotorEnergy) -> Option<f64> {
        match self.actuation {
            ActuationMode::DcMotor => motor.efficiency(),
            ActuationMode::Ideal => None,
        }
    }

    /// Efficiency of all motors together (see [`EpisodeReport::efficiency_of`]).
    pub fn efficiency(&self) -> Option<f64> {
        let all: MotorEnergy = self.motors().copied().sum();
        self.efficiency_of(&all)
    }
}

/// One environment: a robot, its task, and everything that evolves. It serialises whole
/// (parameters, state, RNG, counters), so a snapshot restores exactly.
///
/// The robot model and the parameters randomisation draws from never change while it
/// steps, so they are shared (`Arc`) between the environments of a batch
/// ([`with_seed`](Self::with_seed)) until a reset with randomisation on draws this
/// environment a robot of its own: a hopper's robot is ~1.3 KiB and its parameters ~0.5
/// KiB, most of what an environment would otherwise hold.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Env<const N: usize, const L: usize> {
    robot: Arc<Robot<N, L>>,
    /// The configured physical parameters that randomisation varies around.
    base: Arc<RobotParams>,
    randomisation: Randomisation,
    task: TaskParams,
    state: RobotState<N, L>,
    rng: Pcg64Mcg,
    command: Command,
    /// The body's last apex height (m): see [`Env::apex`].
    apex: f64,
    steps: u32,
    episode_return: f64,
    x_start: f64,
    needs_reset: bool,
    started: bool,
    last_episode: Option<EpisodeReport<L>>,
}

/// What a step changes in an [`Env`]: everything but the robot, the parameters it is
/// drawn from, the randomisation and the task. Of those, a reset changes only the robot
/// (when randomisation is on), and a snapshot restore replaces them all. [`Env::progress`]
/// copies it out and [`Env::restore_progress`] back, so a batch can undo a step without
/// copying the robot and its parameters, most of an environment's size.
#[derive(Clone, Debug)]
pub(crate) struct Progress<const N: usize, const L: usize> {
    state: RobotState<N, L>,
    rng: Pcg64Mcg,
    command: Command,
    apex: f64,
    steps: u32,
    episode_return: f64,
    x_start: f64,
    needs_reset: bool,
    started: bool,
    last_episode: Option<EpisodeReport<L>>,
}

/// Number of observation entries for a robot with `L` legs.
pub const fn observation_len(legs: usize) -> usize {
    5 + 9 * legs + 2
}

/// Names of the observation entries, in order (SPEC §7).
pub fn observation_names(legs: usize) -> Vec<String> {
    let mut names: Vec<String> = [
        "body_height",
        "body_pitch",
        "body_vx",
        "body_vy",
        "body_pitch_rate",
    ]
    .map(String::from)
    .to_vec();
    for k in 0..legs {
        for entry in [
            "hip_angle",
            "hip_rate",
            "leg_extension",
            "leg_rate",
            "nut_position",
            "nut_velocity",
            "hip_current",
            "leg_current",
            "foot_contact",
        ] {
            let (part, quantity) = entry.split_once('_').unwrap_or((entry, ""));
            names.push(format!("{part}{k}_{quantity}"));
        }
    }
    names.push("command_speed".into());
    names.push("command_height".into());
    names
}

/// Names of the action entries, in order: hips first, then legs (SPEC §7).
pub fn action_names(legs: usize) -> Vec<String> {
    (0..legs)
        .map(|k| format!("hip{k}"))
        .chain((0..legs).map(|k| format!("leg{k}")))
        .collect()
}

/// How far past its soft stop a joint may go before the step counts as diverged
/// ([`Divergence::StopOverrun`]): two fifths of the default stops' ranges, whatever the
/// configured ones (so a zero-width range has room too); stops of zero stiffness, which
/// are none, are not checked.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StopOverrun {
    /// Past the hip's stops (rad): 0.96, of the default ±1.2.
    pub hip: f64,
    /// Past the leg's stops (m): 0.10, of the default [-0.20, 0.05].
    pub leg: f64,
    /// Past the nut's stops (m): 0.048, of the default [-0.08, 0.04].
    pub nut: f64,
}

/// The allowance of [`StopOverrun`]. Every ground preset of both robots in both actuations,
/// bang-bang at full scale and under Raibert, at the published masses and ×0.1 and ×10 of
/// them, stays within 31 % of it (the ideal leg, bang-bang, ×10: 3.1 cm); the ideal leg at
/// 3 000 N full scale goes 6 cm past (not flagged), at 1e4 N 14 cm, at 1e5 N 1.1 m; DC
/// motors at 100 V put the nut 3.8 cm past (not flagged), at 1000 V 0.37 m.
pub const STOP_OVERRUN: StopOverrun = StopOverrun {
    hip: 0.96,
    leg: 0.10,
    nut: 0.048,
};

/// Magnitude beyond which a state counts as diverged, so every observation fits in `f32`.
const DIVERGED: f64 = 1e6;

/// Largest magnitude of any quantity a restored snapshot may carry (energies in J,
/// returns, controller times): far beyond what a bounded episode accumulates, far below
/// what could overflow a sum.
pub const MAX_MAGNITUDE: f64 = 1e12;

/// Closed per-entry bounds of the observation, in [`observation_names`] order: every
/// observation an environment produces lies within them. State entries are bounded by the
/// divergence threshold (a step that would leave it is reported diverged and restored),
/// foot contact is 0 or 1, and commands are validated into the same range.
pub fn observation_bounds(legs: usize) -> (Vec<f64>, Vec<f64>) {
    let names = observation_names(legs);
    let lower = names
        .iter()
        .map(|n| {
            if n.ends_with("_contact") {
                0.0
            } else {
                -DIVERGED
            }
        })
        .collect();
    let upper = names
        .iter()
        .map(|n| {
            if n.ends_with("_contact") {
                1.0
            } else {
                DIVERGED
            }
        })
        .collect();
    (lower, upper)
}

/// Checks a command a caller gives (at a reset, in a snapshot, to a controller) against
/// the ranges published for the configuration's commands (`task.speed_command`,
/// `task.height_command`), so that no way in accepts a command the configuration refuses.
pub fn check_command(field: &str, command: Command) -> Result<()> {
    // Looked up once: `range_of` matches paths segment by segment, and a reset checks a
    // command per environment.
    static RANGES: std::sync::LazyLock<[FieldRange; 2]> = std::sync::LazyLock::new(|| {
        ["task.speed_command", "task.height_command"]
            .map(|path| *crate::config::range_of(path).expect("commands have published ranges"))
    });
    let [speed, height] = &*RANGES;
    check::within(
        check::Field(&field, "speed"),
        command.speed,
        speed.low,
        speed.high,
    )?;
    check::within(
        check::Field(&field, "height"),
        command.height,
        height.low,
        height.high,
    )
}

impl<const N: usize, const L: usize> Env<N, L> {
    /// A copy of what a step changes (see [`Progress`]). Both this and
    /// [`restore_progress`](Self::restore_progress) name every field of `Env`, so a field
    /// added to it does not compile until it is sorted into the progress or the setup.
    pub(crate) fn progress(&self) -> Progress<N, L> {
        let Self {
            robot: _,
            base: _,
            randomisation: _,
            task: _,
            state,
            rng,
            command,
            apex,
            steps,
            episode_return,
            x_start,
            needs_reset,
            started,
            last_episode,
        } = self;
        Progress {
            state: *state,
            rng: rng.clone(),
            command: *command,
            apex: *apex,
            steps: *steps,
            episode_return: *episode_return,
            x_start: *x_start,
            needs_reset: *needs_reset,
            started: *started,
            last_episode: *last_episode,
        }
    }

    /// Whether a reset changes more than the [`Progress`]: with randomisation on it draws
    /// a new robot ([`reset_with`](Self::reset_with)).
    pub(crate) fn resets_redraw_the_robot(&self) -> bool {
        self.randomisation.is_active()
    }

    /// Gives the environment back the robot of `params` that a reset replaced (a batch's
    /// rollback), rebuilt as a snapshot's robot is: the same parameters build the same
    /// robot, bit for bit.
    pub(crate) fn put_back_robot(&mut self, params: &RobotParams) {
        let robot =
            Robot::new(*params).expect("the parameters of a robot the environment had build");
        self.replace_robot(robot);
    }

    /// Makes `robot` the environment's, in place once the environment has a robot of its
    /// own (not shared with its batch): after its first reset with randomisation on,
    /// resets allocate nothing.
    fn replace_robot(&mut self, robot: Robot<N, L>) {
        match Arc::get_mut(&mut self.robot) {
            Some(own) => *own = robot,
            None => self.robot = Arc::new(robot),
        }
    }

    /// Puts back what [`progress`](Self::progress) copied: on an environment that no
    /// restore and no reset that redrew its robot has changed since, the environment as it
    /// was then.
    pub(crate) fn restore_progress(&mut self, progress: &Progress<N, L>) {
        let Self {
            robot: _,
            base: _,
            randomisation: _,
            task: _,
            state,
            rng,
            command,
            apex,
            steps,
            episode_return,
            x_start,
            needs_reset,
            started,
            last_episode,
        } = self;
        *state = progress.state;
        *rng = progress.rng.clone();
        *command = progress.command;
        *apex = progress.apex;
        *steps = progress.steps;
        *episode_return = progress.episode_return;
        *x_start = progress.x_start;
        *needs_reset = progress.needs_reset;
        *started = progress.started;
        *last_episode = progress.last_episode;
    }

    /// A new environment with its RNG seeded by `seed`; it must be [`reset`](Self::reset)
    /// before it steps.
    pub fn new(config: &ValidConfig, seed: u64) -> Result<Self> {
        let config = config.get();
        let robot = Robot::new(config.robot)?;
        let state = robot.state_at(SVector::zeros(), SVector::zeros());
        Ok(Self {
            robot: Arc::new(robot),
            base: Arc::new(config.robot),
            randomisation: config.randomisation,
            task: config.task,
            state,
            rng: Pcg64Mcg::seed_from_u64(seed),
            command: Command {
                speed: config.task.speed_command[0],
                height: config.task.height_command[0],
            },
            apex: config.task.reset_height,
            steps: 0,
            episode_return: 0.0,
            x_start: 0.0,
            needs_reset: true,
            started: false,
            last_episode: None,
        })
    }

    /// An environment as [`new`](Self::new) would build it from this one's configuration
    /// with `seed`, sharing this one's robot and parameters: on an environment that has
    /// not been reset, exactly `Env::new(config, seed)`.
    pub(crate) fn with_seed(&self, seed: u64) -> Self {
        Self {
            rng: Pcg64Mcg::seed_from_u64(seed),
            ..self.clone()
        }
    }

    /// The robot model.
    pub fn robot(&self) -> &Robot<N, L> {
        &self.robot
    }

    /// The physical state.
    pub fn state(&self) -> &RobotState<N, L> {
        &self.state
    }

    /// The current command.
    pub fn command(&self) -> Command {
        self.command
    }

    /// The body's last apex height (m), the height the reward's `height` term compares with
    /// the command. An apex is the end of a step over which the body's vertical speed went
    /// from rising to not rising; its height is the ballistic peak `y + ẏ² / (2 g)` of the
    /// state there, exact in flight (the body then moves on a parabola). At reset it is the
    /// drop height: the body starts at rest. A robot that never leaves the ground still
    /// bobs on its spring, so its apex follows its crouched height.
    pub fn apex(&self) -> f64 {
        self.apex
    }

    /// Replaces the command mid-episode. Refuses a command outside the published ranges
    /// ([`check_command`](crate::task::check_command)), keeping the old one: the same
    /// ranges a reset and a snapshot are held to.
    pub fn set_command(&mut self, command: Command) -> Result<()> {
        crate::task::check_command("command", command)?;
        self.command = command;
        Ok(())
    }

    /// Whether the environment has been reset at least once.
    pub fn started(&self) -> bool {
        self.started
    }

    /// Whether the environment must be reset before stepping.
    pub fn needs_reset(&self) -> bool {
        self.needs_reset
    }

    /// Observation length.
    pub const fn observation_len() -> usize {
        observation_len(L)
    }

    /// Starts an episode (SPEC §7): dropped at `y0` with noise, motors at rest, contacts
    /// relaxed, a command sampled. The noisy joints and nuts are held within their soft
    /// stops (a range that leaves out 0 moves them even without noise), and where `y0` and
    /// the noise would put a foot, hip end or beam end in the ground, the body is raised
    /// until the lowest of them touches the surface. `seed` re-seeds the RNG first. Fails
    /// only as [`reset_with`](Self::reset_with) does.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<()> {
        self.reset_with(seed, None)
    }

    /// [`reset`](Self::reset), with `command` replacing the sampled one when given. With
    /// randomisation on, the physical parameters are resampled first (from the same RNG).
    ///
    /// Positive factors within [`crate::randomise::MAX_FACTOR`] on a validated robot keep
    /// every check of [`Robot::new`] passing (they are signs, and ratios of quantities the
    /// same factor scales), so a [`ValidConfig`]'s robot always builds; should a drawn robot
    /// still be refused, the reset fails with that error, naming the field, and the
    /// environment keeps its previous robot. It never runs on a robot other than the one
    /// drawn.
    pub fn reset_with(&mut self, seed: Option<u64>, command: Option<Command>) -> Result<()> {
        if let Some(seed) = seed {
            self.rng = Pcg64Mcg::seed_from_u64(seed);
        }
        if self.randomisation.is_active() {
            let params = self.randomisation.sample(&self.base, &mut self.rng);
            let robot = Robot::new(params).map_err(|e| match e {
                Error::InvalidParameter { field, reason } => Error::InvalidParameter {
                    field,
                    reason: format!("{reason} (in the robot randomisation drew for this episode)"),
                },
                other => other,
            })?;
            self.replace_robot(robot);
        }
        let t = self.task;
        let mut noise = || {
            if t.reset_noise > 0.0 {
                self.rng.random_range(-t.reset_noise..=t.reset_noise)
            } else {
                0.0
            }
        };
        let mut q = SVector::<f64, N>::zeros();
        let mut qd = SVector::<f64, N>::zeros();
        q[1] = t.reset_height + noise();
        qd[0] = t.reset_speed + noise();
        q[2] = noise();
        // The joints and nuts start within their soft stops, and no point starts in the
        // ground: a start inside a stiff stop or the ground would launch the robot with the
        // energy it stores.
        let stops = self.robot.params().stops;
        let into = |x: f64, [low, high]: [f64; 2]| x.max(low).min(high);
        let dc_motors = self.robot.params().actuators.mode == ActuationMode::DcMotor;
        // With a nut, the leg starts where the nut can follow it too (the spring at its
        // natural length), where the two ranges overlap: clamped to each range on its own,
        // a noise of 0.3 started the spring 0.12 m compressed (240 N) or 1 cm stretched.
        let overlap = [
            stops.leg[0].max(stops.nut[0]),
            stops.leg[1].min(stops.nut[1]),
        ];
        let leg_range = if dc_motors && overlap[0] <= overlap[1] {
            overlap
        } else {
            stops.leg
        };
        let mut leg_noise = [0.0; L];
        for (k, l_noise) in leg_noise.iter_mut().enumerate() {
            q[hip_index(k)] = into(noise(), stops.hip);
            *l_noise = into(noise(), leg_range);
            q[leg_index(k)] = *l_noise;
        }
        q[1] -= self.robot.lowest_point(&q).min(0.0);
        let mut state = self.robot.state_at(q, qd);
        if dc_motors {
            // The spring stays at its natural length, the nut following the leg's noise, as
            // far as the nut's stops allow.
            let rho = self.robot.params().actuators.leg_screw.rho();
            for (angle, l_noise) in state.rotor_angle.iter_mut().zip(leg_noise) {
                *angle = into(l_noise, stops.nut) / rho;
            }
            self.robot.reset_meters(&mut state);
        }
        self.apex = state.q[1];
        self.state = state;
        let sample = |rng: &mut Pcg64Mcg, r: [f64; 2]| {
            if r[1] > r[0] {
                rng.random_range(r[0]..=r[1])
            } else {
                r[0]
            }
        };
        let sampled = Command {
            speed: sample(&mut self.rng, t.speed_command),
            height: sample(&mut self.rng, t.height_command),
        };
        self.command = command.unwrap_or(sampled);
        self.steps = 0;
        self.episode_return = 0.0;
        self.x_start = self.state.q[0];
        self.needs_reset = false;
        self.started = true;
        Ok(())
    }

    /// Converts normalised actions in [-1, 1] (hips then legs) to actuator commands.
    pub fn drive_from_action(&self, action: &[f32]) -> Drive<L> {
        let (hip_scale, leg_scale) = self.action_scale();
        let mut drive = Drive::default();
        for k in 0..L {
            drive.hip[k] = f64::from(action[k]).clamp(-1.0, 1.0) * hip_scale;
            drive.leg[k] = f64::from(action[L + k]).clamp(-1.0, 1.0) * leg_scale;
        }
        drive
    }

    /// Full scale of a normalised action: (hip, leg) supply voltage (V), or ideal-mode
    /// maximum hip torque (N·m) and leg force (N).
    pub fn action_scale(&self) -> (f64, f64) {
        let a = &self.robot.params().actuators;
        match a.mode {
            ActuationMode::DcMotor => (a.hip_motor.supply_voltage, a.leg_motor.supply_voltage),
            ActuationMode::Ideal => (a.ideal_hip_torque, a.ideal_leg_force),
        }
    }

    /// Steps with a normalised action (length `2L`, finite: the batch validates it).
    pub fn step(&mut self, action: &[f32]) -> StepOutcome<L> {
        let drive = self.drive_from_action(action);
        self.step_drive(&drive)
    }

    /// Steps with actuator commands in physical units (V, or N·m / N in ideal mode),
    /// held over the whole step.
    pub fn step_drive(&mut self, drive: &Drive<L>) -> StepOutcome<L> {
        self.step_with(|_, _| *drive)
    }

    /// Steps with commands chosen at every control tick by `policy` from the robot's
    /// state (e.g. [`Raibert::act`](crate::control::Raibert::act)).
    pub fn step_with(
        &mut self,
        policy: impl FnMut(&Robot<N, L>, &RobotState<N, L>) -> Drive<L>,
    ) -> StepOutcome<L> {
        self.step_while(policy, || true)
            .expect("a step that is never abandoned completes")
    }

    /// [`step_with`](Self::step_with), asking `keep_going` before every control tick: when
    /// it answers false the step is abandoned, the state is put back as it was before the
    /// step, and the answer is `None`.
    pub fn step_while(
        &mut self,
        mut policy: impl FnMut(&Robot<N, L>, &RobotState<N, L>) -> Drive<L>,
        keep_going: impl Fn() -> bool,
    ) -> Option<StepOutcome<L>> {
        let before = self.state;
        for _ in 0..self.robot.ticks_per_step() {
            if !keep_going() {
                self.state = before;
                return None;
            }
            let drive = policy(&self.robot, &self.state);
            self.robot.control_tick(&mut self.state, &drive);
        }
        Some(self.finish_step(&before))
    }

    /// The state, for a batch that steps it in lanes (see [`crate::robot::RobotLanes`]).
    pub(crate) fn state_mut(&mut self) -> &mut RobotState<N, L> {
        &mut self.state
    }

    /// The end of a step whose control ticks have run from `before`: the divergence check
    /// (putting `before` back), reward, termination and episode bookkeeping.
    pub(crate) fn finish_step(&mut self, before: &RobotState<N, L>) -> StepOutcome<L> {
        let before = *before;
        if !self.is_sane() {
            return self.diverge(before, Divergence::State);
        }
        let (steps_before, return_before, apex_before) =
            (self.steps, self.episode_return, self.apex);
        let mut outcome = StepOutcome::default();
        let dt = self.robot.step_duration();
        for k in 0..L {
            outcome.hip_energy[k] = self.state.energy.hip[k].since(&before.energy.hip[k]);
            outcome.leg_energy[k] = self.state.energy.leg[k].since(&before.energy.leg[k]);
        }
        let input: f64 = outcome
            .hip_energy
            .iter()
            .chain(&outcome.leg_energy)
            .map(|m| m.input)
            .sum();
        let speed = (self.state.q[0] - before.q[0]) / dt;
        let weight = self.robot.total_mass() * self.robot.params().gravity.0;
        let t = &self.task;
        self.steps += 1;
        outcome.terminated = self.has_fallen();
        outcome.truncated = !outcome.terminated && self.steps >= t.episode_steps;
        let (rise_before, rise_after) = (before.qd[1], self.state.qd[1]);
        if rise_before > 0.0 && rise_after <= 0.0 {
            let g = self.robot.params().gravity.0;
            self.apex = self.state.q[1] + rise_after * rise_after / (2.0 * g);
        }
        let pitch = self.state.q[2];
        outcome.terms = RewardTerms {
            survive: if outcome.terminated {
                0.0
            } else {
                t.healthy_bonus
            },
            forward: speed,
            ctrl: -t.energy_weight * (input / dt) / weight,
            tracking: -t.tracking_weight * (speed - self.command.speed).powi(2),
            height: -t.height_weight * (self.apex - self.command.height).powi(2),
            attitude: -t.attitude_weight * pitch * pitch,
            fall: if outcome.terminated {
                -t.fall_penalty
            } else {
                0.0
            },
        };
        outcome.reward = outcome.terms.total();
        outcome.x_position = self.state.q[0] - self.x_start;
        self.episode_return += outcome.reward;
        // The return keeps room for a terminal fall penalty, so that the divergence of any
        // later step still ends within the bound.
        let room = self.episode_return.abs() + self.task.fall_penalty.abs() <= MAX_MAGNITUDE;
        let report = self.episode_report();
        // A finite state within the bound can still carry a return or energies no
        // statistics may hold, or a damper, stop or ground returning energy it never
        // absorbed (an integrator unstable at stiff published values): that too is
        // divergence.
        let divergence = if !room || !report.is_bounded() {
            Some(Divergence::Statistics)
        } else {
            let episode = report
                .ledger
                .returning_sink(weight * PASSIVITY_FLOOR_HEIGHT);
            let step = || {
                let ledger_before = before.energy.ledger(&self.robot.stored_energy(&before));
                (report.ledger.since(&ledger_before))
                    .returning_sink(weight * PASSIVITY_STEP_FLOOR_HEIGHT)
            };
            // A joint through its stop is named last: an unstable integrator drives joints
            // through their stops too, and what to change is then the substep.
            let overrun = || self.overran_stop().then_some(Divergence::StopOverrun);
            episode
                .or_else(step)
                .map(Divergence::Returned)
                .or_else(overrun)
        };
        if let Some(divergence) = divergence {
            (self.steps, self.episode_return, self.apex) =
                (steps_before, return_before, apex_before);
            return self.diverge(before, divergence);
        }
        if outcome.terminated || outcome.truncated {
            self.end_episode(None);
        }
        outcome
    }

    /// Ends the episode of a step that diverged: the state goes back to `before`, the last
    /// one whose state and statistics were within bounds, and the step is terminal with the
    /// fall penalty, so that divergence is never a way out. The ended episode's report
    /// names `divergence`.
    fn diverge(&mut self, before: RobotState<N, L>, divergence: Divergence) -> StepOutcome<L> {
        self.state = before;
        let mut outcome = StepOutcome {
            diverged: true,
            terminated: true,
            ..StepOutcome::default()
        };
        outcome.terms.fall = -self.task.fall_penalty;
        outcome.reward = outcome.terms.total();
        self.steps += 1;
        self.episode_return += outcome.reward;
        self.end_episode(Some(divergence));
        outcome
    }

    /// Physics substeps in one step of this environment.
    pub fn substeps_per_step(&self) -> u64 {
        (self.robot.ticks_per_step() * self.robot.substeps_per_tick()) as u64
    }

    /// Checks an environment read from a snapshot, field by field: its configuration is a
    /// [`ValidConfig`]; its robot is the configured one, or (with randomisation on) one
    /// within the randomisation factors of the published ranges, on the same timing; its
    /// state is finite and within the divergence bound; its command, counters and episode
    /// statistics are finite and within their bounds.
    pub(crate) fn check_restored(&self) -> Result<()> {
        let config = EnvConfig {
            robot: *self.base,
            task: self.task,
            randomisation: self.randomisation,
        };
        ValidConfig::new(config)?;
        let params = *self.robot.params();
        if params != *self.base {
            if !self.randomisation.is_active() || params.timing != self.base.timing {
                return Err(Error::InvalidParameter {
                    field: "env.robot".into(),
                    reason: "differs from the configured robot".into(),
                });
            }
            let mut unscaled = params;
            crate::randomise::unscale_damping(
                &mut unscaled.ground.normal,
                &self.base.ground.normal,
            )?;
            crate::config::check_ranges_widened(
                &EnvConfig {
                    robot: unscaled,
                    ..config
                },
                crate::randomise::MAX_FACTOR,
            )?;
        }
        if !self.is_sane() {
            return Err(Error::InvalidParameter {
                field: "env.state".into(),
                reason: format!("leaves the divergence bound {DIVERGED:e} or is not finite"),
            });
        }
        crate::config::check_magnitudes("env.state", &self.state, MAX_MAGNITUDE)?;
        check_command("env.command", self.command)?;
        if self.steps > self.task.episode_steps {
            return Err(Error::InvalidParameter {
                field: "env.steps".into(),
                reason: format!("exceeds task.episode_steps {}", self.task.episode_steps),
            });
        }
        check::within(
            "env.episode_return",
            self.episode_return,
            -MAX_MAGNITUDE,
            MAX_MAGNITUDE,
        )?;
        check::within("env.x_start", self.x_start, -DIVERGED, DIVERGED)?;
        check::within("env.apex", self.apex, -DIVERGED, DIVERGED)?;
        crate::config::check_magnitudes("env.last_episode", &self.last_episode, MAX_MAGNITUDE)?;
        crate::config::check_magnitudes("env.episode", &self.episode_report(), MAX_MAGNITUDE)
    }

    fn end_episode(&mut self, divergence: Option<Divergence>) {
        self.needs_reset = true;
        self.last_episode = Some(EpisodeReport {
            divergence,
            ..self.episode_report()
        });
    }

    /// The report of the last episode that ended (terminated, truncated or diverged).
    pub fn last_episode(&self) -> Option<&EpisodeReport<L>> {
        self.last_episode.as_ref()
    }

    /// Whether a hip, leg or (DC motors) nut is past its stop by more than
    /// [`STOP_OVERRUN`] allows (stops of zero stiffness are none: never).
    fn overran_stop(&self) -> bool {
        let stops = &self.robot.params().stops;
        if stops.stiffness <= 0.0 {
            return false;
        }
        let overran =
            |x: f64, [low, high]: [f64; 2], margin: f64| x < low - margin || x > high + margin;
        let dc = self.robot.params().actuators.mode == ActuationMode::DcMotor;
        let m = STOP_OVERRUN;
        (0..L).any(|k| {
            overran(self.state.q[hip_index(k)], stops.hip, m.hip)
                || overran(self.state.q[leg_index(k)], stops.leg, m.leg)
                || (dc && overran(self.robot.nut(&self.state, k).0, stops.nut, m.nut))
        })
    }

    fn is_sane(&self) -> bool {
        let s = &self.state;
        s.q.iter()
            .chain(s.qd.iter())
            .chain(&s.hip_current)
            .chain(&s.leg_current)
            .chain(&s.rotor_angle)
            .chain(&s.rotor_speed)
            .all(|v| v.is_finite() && v.abs() < DIVERGED)
    }

    /// A beam end or the hip joint touches the ground, or the pitch exceeds its limit.
    fn has_fallen(&self) -> bool {
        let q = &self.state.q;
        let half_width = 0.5 * self.robot.params().body.width;
        let lowest_beam_end = q[1] - half_width * q[2].sin().abs();
        q[1] <= 0.0 || lowest_beam_end <= 0.0 || q[2].abs() > self.task.max_pitch
    }

    /// Writes the observation (SPEC §7; names in [`observation_names`]) into `out`.
    pub fn observe(&self, out: &mut [f32]) {
        let s = &self.state;
        let (q, qd) = (&s.q, &s.qd);
        out[..5].copy_from_slice(&[q[1], q[2], qd[0], qd[1], qd[2]].map(|v| v as f32));
        for k in 0..L {
            let (h, l) = (hip_index(k), leg_index(k));
            let (nut, nut_rate) = self.robot.nut(s, k);
            let contact = if self.robot.foot(s, k).position.y < 0.0 {
                1.0
            } else {
                0.0
            };
            let entries = [
                q[h],
                qd[h],
                q[l],
                qd[l],
                nut,
                nut_rate,
                s.hip_current[k],
                s.leg_current[k],
                contact,
            ];
            out[5 + 9 * k..5 + 9 * (k + 1)].copy_from_slice(&entries.map(|v| v as f32));
        }
        let tail = 5 + 9 * L;
        out[tail] = self.command.speed as f32;
        out[tail + 1] = self.command.height as f32;
    }

    /// Energetics of the episode so far.
    pub fn episode_report(&self) -> EpisodeReport<L> {
        let e = &self.state.energy;
        let distance = self.state.q[0] - self.x_start;
        let weight = self.robot.total_mass() * self.robot.params().gravity.0;
        // Both per-distance figures or neither: the statistics flag them together.
        let (cost_of_transport, specific_resistance) = match (
            per_distance(e.total_input(), weight, distance),
            per_distance(e.total_output(), weight, distance),
        ) {
            (Some(cot), Some(sr)) => (Some(cot), Some(sr)),
            _ => (None, None),
        };
        EpisodeReport {
            episode_return: self.episode_return,
            length: self.steps,
            distance,
            hip_energy: e.hip,
            leg_energy: e.leg,
            cost_of_transport,
            specific_resistance,
            actuation: self.robot.params().actuators.mode,
            ledger: e.ledger(&self.robot.stored_energy(&self.state)),
            divergence: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type HopperEnv = Env<5, 1>;

    #[test]
    fn per_distance_figures_and_efficiency_are_undefined_before_anything_happened() {
        let mut env = HopperEnv::new(&ValidConfig::default(), 0).unwrap();
        env.reset(None).unwrap();
        let report = env.episode_report();
        assert_eq!(report.distance, 0.0);
        assert_eq!(report.cost_of_transport, None);
        assert_eq!(report.specific_resistance, None);
        assert_eq!(report.efficiency(), None);
    }

    #[test]
    fn per_distance_figures_start_at_a_centimetre_and_stay_bounded() {
        let weight = 10.0;
        assert_eq!(per_distance(5.0, weight, 0.0), None);
        // Travel either way: a metre backward costs what a metre forward does.
        assert_eq!(per_distance(5.0, weight, -1.0), Some(0.5));
        for sign in [1.0, -1.0] {
            assert_eq!(
                per_distance(5.0, weight, sign * 0.999 * MIN_TRANSPORT_DISTANCE),
                None
            );
        }
        assert_eq!(
            per_distance(5.0, weight, MIN_TRANSPORT_DISTANCE),
            Some(5.0 / (weight * MIN_TRANSPORT_DISTANCE))
        );
        assert_eq!(
            per_distance(1e300, weight, 1.0),
            None,
            "beyond MAX_MAGNITUDE"
        );
    }

    #[test]
    fn a_randomised_robot_that_does_not_build_fails_the_reset_naming_the_field() {
        // A validated configuration cannot draw such a robot; a factor range tampered
        // after validation can, and must not run silently on another robot.
        let mut env = HopperEnv::new(&ValidConfig::default(), 0).unwrap();
        env.randomisation.mass = [-2.0, -1.0];
        let before = *env.robot().params();
        let err = env.reset(Some(1)).unwrap_err().to_string();
        assert!(
            err.contains("body.mass") && err.contains("randomisation drew"),
            "{err}"
        );
        assert_eq!(env.robot().params(), &before, "the robot is unchanged");
        assert!(env.needs_reset());
    }

    #[test]
    fn names_match_lengths() {
        assert_eq!(observation_names(1).len(), observation_len(1));
        assert_eq!(observation_names(2).len(), observation_len(2));
        assert_eq!(observation_names(1)[5], "hip0_angle");
        assert_eq!(action_names(2), ["hip0", "hip1", "leg0", "leg1"]);
    }

    #[test]
    fn reset_is_seeded_and_within_noise() {
        let config = ValidConfig::default();
        let mut a = HopperEnv::new(&config, 3).unwrap();
        let mut b = HopperEnv::new(&config, 99).unwrap();
        a.reset(Some(5)).unwrap();
        b.reset(Some(5)).unwrap();
        assert_eq!(a.state(), b.state());
        assert!((a.state().q[1] - 0.6).abs() <= 0.01);
        b.reset(Some(6)).unwrap();
        assert_ne!(a.state().q, b.state().q);
        // The spring starts at its natural length.
        let (s, _) = a.robot().nut(a.state(), 0);
        assert!((s - a.state().q[4]).abs() < 1e-12);
    }

    #[test]
    fn idle_hopper_falls_and_terminates_with_finite_observations() {
        let mut env = HopperEnv::new(&ValidConfig::default(), 0).unwrap();
        env.reset(None).unwrap();
        let mut obs = vec![0.0f32; HopperEnv::observation_len()];
        let mut ended = false;
        for _ in 0..1000 {
            let out = env.step(&[0.0, 0.0]);
            env.observe(&mut obs);
            assert!(obs.iter().all(|v| v.is_finite()));
            assert!(out.reward.is_finite());
            if out.terminated || out.truncated {
                ended = true;
                break;
            }
        }
        assert!(ended && env.needs_reset());
    }

    #[test]
    fn reward_terms_add_up_and_a_fall_earns_no_survival_bonus_and_pays_the_penalty() {
        let mut config = EnvConfig::default();
        config.task.healthy_bonus = 3.0;
        config.task.energy_weight = 0.7;
        config.task.tracking_weight = 2.0;
        let config = ValidConfig::new(config).unwrap();
        let mut env = HopperEnv::new(&config, 4).unwrap();
        env.reset(None).unwrap();
        let weight = env.robot().total_mass() * env.robot().params().gravity.0;
        let dt = env.robot().step_duration();
        let mut x = 0.0;
        for step in 0..1000 {
            // Full voltage on both motors: energy flows and the robot soon falls.
            let out = env.step(&[1.0, 1.0]);
            let t = out.terms;
            assert_eq!(
                out.reward,
                t.survive + t.forward + t.ctrl + t.tracking + t.height + t.attitude + t.fall
            );
            let pitch = env.state().q[2];
            assert!((t.attitude + 50.0 * pitch * pitch).abs() < 1e-12);
            assert!((t.height + 1000.0 * (env.apex() - 0.6).powi(2)).abs() < 1e-12);
            let input: f64 = out
                .hip_energy
                .iter()
                .chain(&out.leg_energy)
                .map(|m| m.input)
                .sum();
            assert!((t.ctrl + 0.7 * input / dt / weight).abs() < 1e-12);
            assert!((t.forward - (out.x_position - x) / dt).abs() < 1e-9);
            assert!((t.tracking + 2.0 * (t.forward - 1.0).powi(2)).abs() < 1e-12);
            x = out.x_position;
            if out.terminated {
                assert_eq!(t.survive, 0.0, "the falling step {step} earned the bonus");
                assert_eq!(t.fall, -12_000.0, "the falling step {step} paid no penalty");
                return;
            }
            assert_eq!((t.survive, t.fall), (3.0, 0.0));
        }
        panic!("full voltage never toppled the hopper");
    }
}
