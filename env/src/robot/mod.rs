//! The two machines (SPEC §1): the 5-DOF monopod and the 7-DOF biped, their state, and
//! the physics step that advances them (SPEC §2–§5). Their parameters and kinematic trees
//! are in [`crate::model`], re-exported here.
//!
//! A substep is a short list of stages, each stage's equations in its concept's module:
//! contact forces ([`crate::ground`]) → passive forces (leg springs in
//! [`crate::actuator`], [`crate::stops`]) → actuator advance ([`crate::actuator`], through
//! a drivetrain chosen once per control tick) → accelerations ([`crate::dynamics`]) →
//! metering at mid-step velocities ([`crate::energy`]) → integration.

mod drivetrain;
mod lanes;

use nalgebra::{SVector, Vector2};
use serde::{Deserialize, Serialize};
use serde_with::serde_as;

use crate::actuator::{
    ActuationMode, CurrentStepper, DriveConstants, ImplicitDamper, LegSpringForce,
};
use crate::dynamics::{AbaWorkspace, Tree};
use crate::energy::{EnergyMeters, StoredEnergy};
use crate::error::{Error, Result};
use crate::ground::{ContactForce, ContactState};
use crate::model::whole_multiple;
use crate::trig;
use drivetrain::{DcMotors, Drivetrain, IdealEfforts};
pub use lanes::{LaneState, RobotLanes};

pub use crate::model::{
    BodyParams, Gravity, HipParams, LegParams, RobotParams, TimingParams, hip_index, leg_index,
};
pub use crate::stops::StopParams;

/// Commands held over a control tick: volts (DC-motor mode) or N·m / N (ideal mode); of
/// several robots in lanes at a lane type `T` (see [`RobotLanes`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Drive<const L: usize, T = f64> {
    /// Per hip.
    pub hip: [T; L],
    /// Per leg.
    pub leg: [T; L],
}

impl<const L: usize> Default for Drive<L> {
    fn default() -> Self {
        Self {
            hip: [0.0; L],
            leg: [0.0; L],
        }
    }
}

/// Everything that evolves in one robot (SPEC §2–§6). `Copy`: a snapshot is a copy.
#[serde_as]
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotState<const N: usize, const L: usize> {
    /// Generalised coordinates.
    pub q: SVector<f64, N>,
    /// Generalised velocities.
    pub qd: SVector<f64, N>,
    /// Hip motor currents (A).
    #[serde_as(as = "[_; L]")]
    pub hip_current: [f64; L],
    /// Leg motor currents (A).
    #[serde_as(as = "[_; L]")]
    pub leg_current: [f64; L],
    /// Leg rotor angles (rad); nut position `s = rho · angle`.
    #[serde_as(as = "[_; L]")]
    pub rotor_angle: [f64; L],
    /// Leg rotor speeds (rad/s).
    #[serde_as(as = "[_; L]")]
    pub rotor_speed: [f64; L],
    /// Hip joint accelerations of the last substep (rad/s²): the hip motors' back-EMF is
    /// taken at the predicted mid-step speed `θ̇ + ½ h θ̈`.
    #[serde_as(as = "[_; L]")]
    pub hip_acceleration: [f64; L],
    /// Contact internal states, per foot.
    #[serde_as(as = "[_; L]")]
    pub contact: [ContactState; L],
    /// Contact internal states of the body beam's ends, at body-frame `(∓width/2, 0)`.
    pub body_contact: [ContactState; 2],
    /// Contact internal states of each hip's lower end.
    #[serde_as(as = "[_; L]")]
    pub hip_contact: [ContactState; L],
    /// Simulated time since reset (s).
    pub time: f64,
    /// Energy meters since reset.
    pub energy: EnergyMeters<L>,
}

/// Position and velocity of one foot in world coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Foot {
    /// Position (m).
    pub position: Vector2<f64>,
    /// Velocity (m/s).
    pub velocity: Vector2<f64>,
}

/// A validated robot model with `N = 3 + 2L` coordinates and `L` legs. It serialises as its
/// parameters and deserialises by validating them again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RobotParams", into = "RobotParams")]
pub struct Robot<const N: usize, const L: usize> {
    params: RobotParams,
    tree: Tree<N>,
    substeps_per_tick: usize,
    ticks_per_step: usize,
    /// The hip motor's exact current update over one substep.
    hip_current: CurrentStepper,
    /// The drivetrain's parameter-only quantities for one substep.
    drive_constants: DriveConstants,
}

/// The monopod hopper (5 DOF, SPEC §1.1).
pub type Hopper = Robot<5, 1>;
/// The bipedal runner (7 DOF, SPEC §1.2).
pub type Biped = Robot<7, 2>;

/// One foot's contact over a substep: its leg angle and the ground's force, if touching.
#[derive(Clone, Copy, Debug, Default)]
struct FootContact {
    /// `(sin, cos)` of the leg angle `phi + theta`.
    trig: (f64, f64),
    contact: Option<ContactForce>,
}

/// One leg's passive forces over a substep, kept to meter their damping.
#[derive(Clone, Copy, Debug, Default)]
struct PassiveForces {
    /// Nut position `s` and speed `sd` (m, m/s).
    nut: (f64, f64),
    spring: LegSpringForce,
    /// The hip and leg stops' damping forces: at the start-of-substep speed until the
    /// substep's accelerations are known, then at its end (the dampers are implicit).
    hip_stop_damping: f64,
    leg_stop_damping: f64,
    /// `h` times the hip and leg stops' implicit damping (N·m·s²/rad, N·s²/m).
    hip_stop_implicit: f64,
    leg_stop_implicit: f64,
    /// The leg damper, implicit across the screw.
    damper: ImplicitDamper,
}

/// A point of the body or of a hip that can touch the ground (SPEC §1: the beam's ends,
/// the hips' lower ends), with the ground's force on it over a substep.
#[derive(Clone, Copy, Debug, Default)]
struct PointContact {
    /// World offset of the point from the body's centre of mass (m).
    offset: Vector2<f64>,
    /// The ground's force, if touching.
    contact: Option<ContactForce>,
}

impl PointContact {
    /// Velocity of the point for base velocity `(vx, vy)` and angular velocity `omega` of
    /// the body it is fixed to.
    #[inline]
    fn velocity(&self, vx: f64, vy: f64, omega: f64) -> Vector2<f64> {
        Vector2::new(vx - omega * self.offset.y, vy + omega * self.offset.x)
    }

    /// Moment of the force `c` about the body's centre of mass.
    #[inline]
    fn moment(&self, c: &ContactForce) -> f64 {
        self.offset.x * c.normal - self.offset.y * c.tangential
    }
}

/// One leg's record of a substep.
#[derive(Clone, Copy, Debug, Default)]
struct LegSubstep<A> {
    foot: FootContact,
    hip_end: PointContact,
    passive: PassiveForces,
    actuators: A,
}

impl<const N: usize, const L: usize> TryFrom<RobotParams> for Robot<N, L> {
    type Error = Error;

    fn try_from(params: RobotParams) -> Result<Self> {
        Self::new(params)
    }
}

impl<const N: usize, const L: usize> From<Robot<N, L>> for RobotParams {
    fn from(robot: Robot<N, L>) -> Self {
        robot.params
    }
}

impl<const N: usize, const L: usize> Robot<N, L> {
    /// Builds and validates a robot; the error names the offending field.
    pub fn new(params: RobotParams) -> Result<Self> {
        const {
            assert!(
                N == 3 + 2 * L,
                "a robot with L legs has N = 3 + 2L coordinates"
            )
        };
        params.validate()?;
        let t = &params.timing;
        let substeps_per_tick = whole_multiple("timing.control_tick", t.control_tick, t.substep)?;
        let ticks_per_step = whole_multiple("timing.env_step", t.env_step, t.control_tick)?;
        Ok(Self {
            params,
            tree: params.tree::<N, L>()?,
            substeps_per_tick,
            ticks_per_step,
            hip_current: params.actuators.hip_motor.current_stepper(t.substep),
            drive_constants: DriveConstants::new(&params.actuators, t.substep),
        })
    }

    /// The parameters the robot was built from.
    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    /// The kinematic tree.
    pub fn tree(&self) -> &Tree<N> {
        &self.tree
    }

    /// Total mass `M` (kg).
    pub fn total_mass(&self) -> f64 {
        self.params.total_mass(L)
    }

    /// Physics substeps per control tick.
    pub fn substeps_per_tick(&self) -> usize {
        self.substeps_per_tick
    }

    /// Control ticks per environment step.
    pub fn ticks_per_step(&self) -> usize {
        self.ticks_per_step
    }

    /// Duration of one environment step (s).
    pub fn step_duration(&self) -> f64 {
        (self.substeps_per_tick * self.ticks_per_step) as f64 * self.params.timing.substep
    }

    /// Joint-space inertia `H(q)` (CRBA, with hip armature).
    pub fn mass_matrix(&self, state: &RobotState<N, L>) -> nalgebra::SMatrix<f64, N, N> {
        self.tree.mass_matrix(&state.q)
    }

    /// Bias forces `C(q, qd)` including gravity (RNEA).
    pub fn bias_forces(&self, state: &RobotState<N, L>) -> SVector<f64, N> {
        self.tree
            .bias_forces(&state.q, &state.qd, self.params.gravity.0)
    }

    /// `qdd` for joint forces `tau` (ABA).
    pub fn forward_dynamics(
        &self,
        state: &RobotState<N, L>,
        tau: &SVector<f64, N>,
    ) -> SVector<f64, N> {
        self.tree
            .forward_dynamics(&state.q, &state.qd, tau, self.params.gravity.0)
    }

    /// A robot at rest at `q`, with idle motors and relaxed contacts; meters zeroed.
    pub fn state_at(&self, q: SVector<f64, N>, qd: SVector<f64, N>) -> RobotState<N, L> {
        let mut state = RobotState {
            q,
            qd,
            hip_current: [0.0; L],
            leg_current: [0.0; L],
            rotor_angle: [0.0; L],
            rotor_speed: [0.0; L],
            hip_acceleration: [0.0; L],
            contact: [ContactState::default(); L],
            body_contact: [ContactState::default(); 2],
            hip_contact: [ContactState::default(); L],
            time: 0.0,
            energy: EnergyMeters::new(StoredEnergy::default()),
        };
        self.reset_meters(&mut state);
        state
    }

    /// Zeroes the energy meters, taking the present stored energy as the ledger's start.
    pub fn reset_meters(&self, state: &mut RobotState<N, L>) {
        state.energy = EnergyMeters::new(self.stored_energy(state));
    }

    /// Nut position `s` and speed `sd` of leg `k` (m, m/s); zero in ideal mode.
    pub fn nut(&self, state: &RobotState<N, L>, k: usize) -> (f64, f64) {
        match self.params.actuators.mode {
            ActuationMode::DcMotor => {
                let rho = self.drive_constants.rho;
                (rho * state.rotor_angle[k], rho * state.rotor_speed[k])
            }
            ActuationMode::Ideal => (0.0, 0.0),
        }
    }

    /// World position and velocity of foot `k`.
    pub fn foot(&self, state: &RobotState<N, L>, k: usize) -> Foot {
        self.foot_with(&state.q, &state.qd, k)
    }

    fn foot_with(&self, q: &SVector<f64, N>, qd: &SVector<f64, N>, k: usize) -> Foot {
        self.foot_from_trig(q, qd, k, trig::sin_cos(q[2] + q[hip_index(k)]))
    }

    /// Foot `k` given `(sin, cos)` of its leg angle `phi + theta_k`.
    #[inline]
    fn foot_from_trig(
        &self,
        q: &SVector<f64, N>,
        qd: &SVector<f64, N>,
        k: usize,
        (sa, ca): (f64, f64),
    ) -> Foot {
        let (h, l) = (hip_index(k), leg_index(k));
        let r = self.params.leg.foot_offset + q[l];
        let w = qd[2] + qd[h];
        Foot {
            position: Vector2::new(q[0] + r * sa, q[1] - r * ca),
            velocity: Vector2::new(
                qd[0] + r * ca * w + qd[l] * sa,
                qd[1] + r * sa * w - qd[l] * ca,
            ),
        }
    }

    /// Height (m) at `q` of the lowest point that can touch the ground: a foot, a hip's
    /// lower end or an end of the body beam (the points [`Robot::stored_energy`] prices in
    /// the ground).
    pub fn lowest_point(&self, q: &SVector<f64, N>) -> f64 {
        let p = &self.params;
        let beam = q[1] - 0.5 * p.body.width * q[2].sin().abs();
        (0..L)
            .flat_map(|k| {
                let cos = (q[2] + q[hip_index(k)]).cos();
                let foot = q[1] - (p.leg.foot_offset + q[leg_index(k)]) * cos;
                let hip_end = q[1] - p.hip.length * cos;
                [foot, hip_end]
            })
            .fold(beam, f64::min)
    }

    /// World position of the centre of mass (m).
    pub fn center_of_mass(&self, state: &RobotState<N, L>) -> Vector2<f64> {
        let p = &self.params;
        let q = &state.q;
        let mut sum = Vector2::new(q[0], q[1]) * p.body.mass;
        for k in 0..L {
            let (sa, ca) = trig::sin_cos(q[2] + q[hip_index(k)]);
            let u = Vector2::new(sa, -ca);
            let hip_com = 0.5 * p.hip.length;
            let leg_com = p.leg.foot_offset - 0.5 * p.leg.length + q[leg_index(k)];
            sum += (Vector2::new(q[0], q[1]) + u * hip_com) * p.hip.mass;
            sum += (Vector2::new(q[0], q[1]) + u * leg_com) * p.leg.mass;
        }
        sum / self.total_mass()
    }

    /// Energy stored in the machine and the ground (J).
    pub fn stored_energy(&self, state: &RobotState<N, L>) -> StoredEnergy {
        let p = &self.params;
        let a = &p.actuators;
        let (k_series, k_parallel) = p.leg_spring.split();
        let mut e = StoredEnergy {
            kinetic: self.tree.kinetic_energy(&state.q, &state.qd),
            gravitational: self.total_mass() * p.gravity.0 * self.center_of_mass(state).y,
            ..StoredEnergy::default()
        };
        for k in 0..L {
            let (h, l) = (hip_index(k), leg_index(k));
            let (s, sd) = self.nut(state, k);
            let leg = state.q[l];
            e.spring += 0.5 * k_series * (leg - s).powi(2) + 0.5 * k_parallel * leg * leg;
            e.spring += p.stops.force(state.q[h], 0.0, p.stops.hip).energy;
            e.spring += p.stops.force(leg, 0.0, p.stops.leg).energy;
            let foot = self.foot(state, k);
            e.ground_normal += p
                .ground
                .normal
                .stored_energy(-foot.position.y, state.contact[k].normal_y);
            e.ground_friction += p.ground.friction.stored_energy(&state.contact[k].friction);
            let hip_end = state.q[1] - p.hip.length * (state.q[2] + state.q[h]).cos();
            e.ground_normal += p
                .ground
                .normal
                .stored_energy(-hip_end, state.hip_contact[k].normal_y);
            e.ground_friction += p
                .ground
                .friction
                .stored_energy(&state.hip_contact[k].friction);
            if a.mode == ActuationMode::DcMotor {
                e.spring += p.stops.force(s, sd, p.stops.nut).energy;
                e.kinetic += 0.5 * a.leg_motor.rotor_inertia * state.rotor_speed[k].powi(2);
                e.magnetic += 0.5 * a.hip_motor.inductance * state.hip_current[k].powi(2);
                e.magnetic += 0.5 * a.leg_motor.inductance * state.leg_current[k].powi(2);
            }
        }
        let half = 0.5 * p.body.width;
        for (d, contact) in [-half, half].iter().zip(&state.body_contact) {
            let end = state.q[1] + d * state.q[2].sin();
            e.ground_normal += p.ground.normal.stored_energy(-end, contact.normal_y);
            e.ground_friction += p.ground.friction.stored_energy(&contact.friction);
        }
        e
    }

    /// Clamps commands to what the actuators can give: the supply voltage, or the ideal limits.
    pub fn saturate(&self, drive: &Drive<L>) -> Drive<L> {
        let a = &self.params.actuators;
        match a.mode {
            ActuationMode::DcMotor => Drive {
                hip: drive.hip.map(|v| a.hip_motor.saturate(v)),
                leg: drive.leg.map(|v| a.leg_motor.saturate(v)),
            },
            ActuationMode::Ideal => Drive {
                hip: drive
                    .hip
                    .map(|t| t.clamp(-a.ideal_hip_torque, a.ideal_hip_torque)),
                leg: drive
                    .leg
                    .map(|f| f.clamp(-a.ideal_leg_force, a.ideal_leg_force)),
            },
        }
    }

    /// One environment step: `ticks_per_step` control ticks with `drive` held.
    pub fn step(&self, state: &mut RobotState<N, L>, drive: &Drive<L>) {
        for _ in 0..self.ticks_per_step {
            self.control_tick(state, drive);
        }
    }

    /// One control tick: `drive` (saturated) held over `substeps_per_tick` substeps.
    pub fn control_tick(&self, state: &mut RobotState<N, L>, drive: &Drive<L>) {
        let drive = self.saturate(drive);
        match self.params.actuators.mode {
            ActuationMode::DcMotor => self.substeps::<DcMotors>(state, &drive),
            ActuationMode::Ideal => self.substeps::<IdealEfforts>(state, &drive),
        }
    }

    fn substeps<D: Drivetrain>(&self, state: &mut RobotState<N, L>, drive: &Drive<L>) {
        let mut aba = AbaWorkspace::new();
        for _ in 0..self.substeps_per_tick {
            self.substep_with::<D>(state, drive, &mut aba);
        }
    }

    /// One physics substep with `drive` already saturated.
    ///
    /// Order: contact forces and internal states; passive forces; actuators (hip motor
    /// currents by their exact update with rotor speeds held, the leg motors' solve
    /// predicted); the leg dampers, implicit across the screws; the rigid bodies'
    /// accelerations; the leg motors' solve closed with the series force; metering of
    /// every mechanical force's work at the mid-step velocity `(qd + qd') / 2`;
    /// semi-implicit Euler (`qd += h qdd`, `q += h qd`).
    pub fn substep(&self, state: &mut RobotState<N, L>, drive: &Drive<L>) {
        let aba = &mut AbaWorkspace::new();
        match self.params.actuators.mode {
            ActuationMode::DcMotor => self.substep_with::<DcMotors>(state, drive, aba),
            ActuationMode::Ideal => self.substep_with::<IdealEfforts>(state, drive, aba),
        }
    }

    #[inline]
    fn substep_with<D: Drivetrain>(
        &self,
        state: &mut RobotState<N, L>,
        drive: &Drive<L>,
        aba: &mut AbaWorkspace<N>,
    ) {
        let h = self.params.timing.substep;
        let mut tau = SVector::<f64, N>::zeros();
        let mut legs = [LegSubstep::<D::Leg>::default(); L];
        for (k, leg) in legs.iter_mut().enumerate() {
            leg.foot = self.contact_forces(state, k, &mut tau);
        }
        // (sin, cos) of the body angle: the beam's ends and the floating base's rotation.
        let base_trig = trig::sin_cos(state.q[2]);
        let beam_ends = self.beam_contact_forces(state, base_trig, &mut tau);
        for (k, leg) in legs.iter_mut().enumerate() {
            leg.hip_end = self.hip_contact_forces(state, k, leg.foot.trig, &mut tau);
        }
        let mut implicit_damping = SVector::<f64, N>::zeros();
        for (k, leg) in legs.iter_mut().enumerate() {
            leg.passive = self.passive_forces::<D>(state, k, &mut tau, &mut implicit_damping);
        }
        for (k, leg) in legs.iter_mut().enumerate() {
            leg.actuators = D::advance(self, state, drive, k, &leg.passive, &mut tau);
            self.leg_damper::<D>(state, k, leg, &mut tau, &mut implicit_damping);
        }
        let qdd = self.tree.forward_dynamics_in(
            aba,
            &state.q,
            &state.qd,
            &tau,
            &implicit_damping,
            self.params.gravity.0,
            base_trig,
        );
        for (k, leg) in legs.iter_mut().enumerate() {
            // The stops' and the leg's dampers acted at the end-of-substep speed, `-b (qd +
            // h qdd)`; their work is metered at the mid-step speed, as every force's (it is
            // the work the semi-implicit step's kinetic energy change takes, so the ledger
            // closes). The leg motor's substep closes with the series force the leg took.
            let (hi, li) = (hip_index(k), leg_index(k));
            let passive = &mut leg.passive;
            passive.hip_stop_damping -= passive.hip_stop_implicit * qdd[hi];
            passive.leg_stop_damping -= passive.leg_stop_implicit * qdd[li];
            passive.spring.damper = passive.damper.force(qdd[li]);
            passive.spring.series = passive.spring.elastic + passive.spring.damper;
            D::finish(self, state, k, &mut leg.actuators, passive.spring.series);
        }
        let qd_next = state.qd + qdd * h;
        let qd_mid = (state.qd + qd_next) * 0.5;
        self.meter::<D>(state, &legs, &beam_ends, &qd_mid);
        for k in 0..L {
            state.hip_acceleration[k] = qdd[hip_index(k)];
        }
        state.qd = qd_next;
        state.q += qd_next * h;
        state.time += h;
    }

    /// Contact stage: the ground's force on foot `k` (SPEC §4), advancing its contact state, as
    /// joint forces `Jᵀ f` added to `tau`.
    #[inline]
    fn contact_forces(
        &self,
        state: &mut RobotState<N, L>,
        k: usize,
        tau: &mut SVector<f64, N>,
    ) -> FootContact {
        let p = &self.params;
        let (hi, li) = (hip_index(k), leg_index(k));
        let trig = trig::sin_cos(state.q[2] + state.q[hi]);
        let foot = self.foot_from_trig(&state.q, &state.qd, k, trig);
        let touch = p.ground.touching_contact(
            foot.position.y,
            foot.velocity.x,
            foot.velocity.y,
            &mut state.contact[k],
            p.timing.substep,
        );
        let contact = touch.touching.then(|| {
            let c = touch.force;
            let (sa, ca) = trig;
            let r = p.leg.foot_offset + state.q[li];
            let moment = r * (ca * c.tangential + sa * c.normal);
            tau[0] += c.tangential;
            tau[1] += c.normal;
            tau[2] += moment;
            tau[hi] += moment;
            tau[li] += sa * c.tangential - ca * c.normal;
            c
        });
        FootContact { trig, contact }
    }

    /// The ground's force on a point of the machine at `position` moving at `velocity`,
    /// advancing its contact state; `None` while it is clear of the ground.
    #[inline]
    fn point_contact(
        &self,
        position: Vector2<f64>,
        velocity: Vector2<f64>,
        state: &mut ContactState,
    ) -> Option<ContactForce> {
        let touch = self.params.ground.touching_contact(
            position.y,
            velocity.x,
            velocity.y,
            state,
            self.params.timing.substep,
        );
        touch.touching.then_some(touch.force)
    }

    /// Contact stage, body: the ground's force on each end of the body beam (SPEC §1.1,
    /// body-frame `(∓width/2, 0)`), as joint forces added to `tau`; `(sp, cp)` is `(sin,
    /// cos)` of the body angle.
    #[inline]
    fn beam_contact_forces(
        &self,
        state: &mut RobotState<N, L>,
        (sp, cp): (f64, f64),
        tau: &mut SVector<f64, N>,
    ) -> [PointContact; 2] {
        let (q, qd) = (&state.q, &state.qd);
        let half = 0.5 * self.params.body.width;
        let mut ends = [-half, half].map(|d| PointContact {
            offset: Vector2::new(d * cp, d * sp),
            contact: None,
        });
        for (end, contact_state) in ends.iter_mut().zip(&mut state.body_contact) {
            let position = Vector2::new(q[0], q[1]) + end.offset;
            let velocity = end.velocity(qd[0], qd[1], qd[2]);
            end.contact = self.point_contact(position, velocity, contact_state);
            if let Some(c) = &end.contact {
                tau[0] += c.tangential;
                tau[1] += c.normal;
                tau[2] += end.moment(c);
            }
        }
        ends
    }

    /// Contact stage, hips: the ground's force on hip `k`'s lower end (SPEC §1.1, at the
    /// hip's length along the leg axis), with `(sin, cos)` of its angle `phi + theta_k`.
    #[inline]
    fn hip_contact_forces(
        &self,
        state: &mut RobotState<N, L>,
        k: usize,
        (sa, ca): (f64, f64),
        tau: &mut SVector<f64, N>,
    ) -> PointContact {
        let (q, qd) = (&state.q, &state.qd);
        let hi = hip_index(k);
        let length = self.params.hip.length;
        let mut end = PointContact {
            offset: Vector2::new(length * sa, -length * ca),
            contact: None,
        };
        let position = Vector2::new(q[0], q[1]) + end.offset;
        let velocity = end.velocity(qd[0], qd[1], qd[2] + qd[hi]);
        end.contact = self.point_contact(position, velocity, &mut state.hip_contact[k]);
        if let Some(c) = &end.contact {
            let moment = end.moment(c);
            tau[0] += c.tangential;
            tau[1] += c.normal;
            tau[2] += moment;
            tau[hi] += moment;
        }
        end
    }

    /// Passive stage: leg `k`'s spring and damper (SPEC §3.2) and its hip and leg stops
    /// (§1.3), the stops' dampers implicit (their `h·b` added to `implicit_damping`).
    #[inline]
    fn passive_forces<D: Drivetrain>(
        &self,
        state: &RobotState<N, L>,
        k: usize,
        tau: &mut SVector<f64, N>,
        implicit_damping: &mut SVector<f64, N>,
    ) -> PassiveForces {
        let p = &self.params;
        let (hi, li) = (hip_index(k), leg_index(k));
        let (leg, legd) = (state.q[li], state.qd[li]);
        let (s, sd) = D::nut(self, state, k);
        let spring = p.leg_spring.forces(leg, legd, s, sd);
        let hip_stop = p.stops.force(state.q[hi], state.qd[hi], p.stops.hip);
        let leg_stop = p.stops.force(leg, legd, p.stops.leg);
        tau[hi] += hip_stop.force;
        tau[li] += spring.elastic + spring.parallel + leg_stop.force;
        let h = p.timing.substep;
        let (hip_stop_implicit, leg_stop_implicit) = (h * hip_stop.rate, h * leg_stop.rate);
        implicit_damping[hi] = hip_stop_implicit;
        implicit_damping[li] = leg_stop_implicit;
        PassiveForces {
            nut: (s, sd),
            spring,
            hip_stop_damping: hip_stop.damping,
            leg_stop_damping: leg_stop.damping,
            hip_stop_implicit,
            leg_stop_implicit,
            damper: ImplicitDamper::default(),
        }
    }

    /// Leg damper stage, once the actuators have predicted the nut's end speed: the damper
    /// implicit across the screw (SPEC §3.2, [`implicit_damper`]), its held force added to
    /// `tau` and its `h·b` to `implicit_damping`.
    ///
    /// [`implicit_damper`]: crate::actuator::LegSpringParams::implicit_damper
    #[inline]
    fn leg_damper<D: Drivetrain>(
        &self,
        state: &RobotState<N, L>,
        k: usize,
        leg: &mut LegSubstep<D::Leg>,
        tau: &mut SVector<f64, N>,
        implicit_damping: &mut SVector<f64, N>,
    ) {
        let li = leg_index(k);
        let (nut_speed_next, compliance) =
            D::nut_response(&leg.actuators, leg.passive.spring.elastic);
        let damper = self.params.leg_spring.implicit_damper(
            state.qd[li],
            nut_speed_next,
            compliance,
            self.params.timing.substep,
        );
        tau[li] += damper.held;
        implicit_damping[li] += damper.implicit;
        leg.passive.damper = damper;
    }

    /// Metering stage: every sink's work over the substep. The actuators' rotor sides first (they
    /// need no body velocity), then each force's work at the mid-step velocity `qd_mid`.
    #[inline]
    fn meter<D: Drivetrain>(
        &self,
        state: &mut RobotState<N, L>,
        legs: &[LegSubstep<D::Leg>; L],
        beam_ends: &[PointContact; 2],
        qd_mid: &SVector<f64, N>,
    ) {
        let h = self.params.timing.substep;
        let sinks = &mut state.energy.sinks;
        let mut meter_point = |point: &PointContact, omega: f64| {
            if let Some(c) = point.contact {
                let v = point.velocity(qd_mid[0], qd_mid[1], omega);
                let normal_work = c.normal * v.y * h;
                sinks.ground_normal_absorbed -= normal_work;
                sinks.ground_normal_exchanged += normal_work.abs();
                sinks.friction_absorbed -= c.tangential * v.x * h;
            }
        };
        for end in beam_ends {
            meter_point(end, qd_mid[2]);
        }
        for (k, leg) in legs.iter().enumerate() {
            meter_point(&leg.hip_end, qd_mid[2] + qd_mid[hip_index(k)]);
        }
        for (k, leg) in legs.iter().enumerate() {
            D::meter_rotor(self, &mut state.energy, k, &leg.passive, &leg.actuators);
        }
        for (k, leg) in legs.iter().enumerate() {
            let (hi, li) = (hip_index(k), leg_index(k));
            let sinks = &mut state.energy.sinks;
            if let Some(c) = leg.foot.contact {
                let v = self
                    .foot_from_trig(&state.q, qd_mid, k, leg.foot.trig)
                    .velocity;
                let normal_work = c.normal * v.y * h;
                sinks.ground_normal_absorbed -= normal_work;
                sinks.ground_normal_exchanged += normal_work.abs();
                sinks.friction_absorbed -= c.tangential * v.x * h;
            }
            let passive = &leg.passive;
            sinks.leg_damper -= passive.spring.damper * qd_mid[li] * h;
            sinks.stops -=
                (passive.hip_stop_damping * qd_mid[hi] + passive.leg_stop_damping * qd_mid[li]) * h;
            D::meter_joint(self, &mut state.energy, k, &leg.actuators, qd_mid);
        }
    }
}
