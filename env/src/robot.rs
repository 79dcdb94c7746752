//! The two machines (SPEC §1): the 5-DOF monopod and the 7-DOF biped, their parameters,
//! their state, and the physics step that advances them (SPEC §2–§5).
//!
//! A robot with `L` legs has `N = 3 + 2L` coordinates
//! `q = [x, y, phi, theta_0, l_0, …, theta_{L-1}, l_{L-1}]`. As a kinematic tree it is
//! `px → py → body (revolute)`, then per leg `hip (revolute) → leg (prismatic along the
//! hip's −y axis)`; bodies 0 and 1 are massless. Hips sit at the body COM.

use nalgebra::{SVector, Vector2};
use serde::{Deserialize, Serialize};
use serde_with::serde_as;

use crate::actuator::{ActuationMode, ActuatorParams, CurrentStepper, LegSpringParams};
use crate::dynamics::{Joint, Tree};
use crate::energy::{EnergyMeters, StoredEnergy};
use crate::error::{Error, Result, check};
use crate::ground::{ContactForce, ContactState, Ground};
use crate::spatial::{Transform, inertia};

/// The body (SPEC §1.1): a beam with the hip joint at its centre of mass.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BodyParams {
    /// Mass (kg). Default 5.0 (Table 2.1).
    pub mass: f64,
    /// Inertia about the COM (kg·m²). Default 0.6.
    pub inertia: f64,
    /// Beam width; its ends at body-frame `(±width/2, 0)` (m). Default 0.8.
    pub width: f64,
}

impl Default for BodyParams {
    fn default() -> Self {
        Self {
            mass: 5.0,
            inertia: 0.6,
            width: 0.8,
        }
    }
}

/// The hip (SPEC §1.1): a cylinder hanging from the hip joint, COM at half its length along `u`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HipParams {
    /// Mass (kg). Default 0.5.
    pub mass: f64,
    /// Inertia about the COM (kg·m²). Default 0.004.
    pub inertia: f64,
    /// Length (m). Default 0.3.
    pub length: f64,
}

impl Default for HipParams {
    fn default() -> Self {
        Self {
            mass: 0.5,
            inertia: 0.004,
            length: 0.3,
        }
    }
}

/// The leg (SPEC §1.1): a rod sliding in the hip; its lower end is the foot at
/// `r = foot_offset + l` from the hip joint, its COM at `foot_offset - length/2 + l`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LegParams {
    /// Mass (kg). Default 0.5.
    pub mass: f64,
    /// Inertia about the COM (kg·m²). Default 0.05.
    pub inertia: f64,
    /// Rod length (m). Default 0.6.
    pub length: f64,
    /// Hip-to-foot distance at `l = 0`, `r0` (m). Default 0.5.
    pub foot_offset: f64,
}

impl Default for LegParams {
    fn default() -> Self {
        Self {
            mass: 0.5,
            inertia: 0.05,
            length: 0.6,
            foot_offset: 0.5,
        }
    }
}

/// Soft joint and nut stops (SPEC §1.3): spring–dampers acting only beyond a limit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StopParams {
    /// Stiffness (N/m or N·m/rad). Default 1e5.
    pub stiffness: f64,
    /// Damping (N·s/m or N·m·s/rad). Default 200.
    pub damping: f64,
    /// Hip angle range (rad). Default [-1.2, 1.2].
    pub hip: [f64; 2],
    /// Leg extension range (m). Default [-0.20, 0.05].
    pub leg: [f64; 2],
    /// Ball-screw nut range (m). Default [-0.08, 0.04].
    pub nut: [f64; 2],
}

impl Default for StopParams {
    fn default() -> Self {
        Self {
            stiffness: 1e5,
            damping: 200.0,
            hip: [-1.2, 1.2],
            leg: [-0.20, 0.05],
            nut: [-0.08, 0.04],
        }
    }
}

/// Force of one soft stop.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct StopForce {
    /// Total force (pushes back into range, never pulls).
    force: f64,
    /// The damping part of `force`.
    damping: f64,
    /// Elastic energy (J).
    energy: f64,
}

impl StopParams {
    fn validate(&self, field: &str) -> Result<()> {
        check::non_negative(&format!("{field}.stiffness"), self.stiffness)?;
        check::non_negative(&format!("{field}.damping"), self.damping)?;
        check::ordered(&format!("{field}.hip"), self.hip)?;
        check::ordered(&format!("{field}.leg"), self.leg)?;
        check::ordered(&format!("{field}.nut"), self.nut)
    }

    fn force(&self, q: f64, qd: f64, range: [f64; 2]) -> StopForce {
        let depth = if q > range[1] {
            q - range[1]
        } else if q < range[0] {
            q - range[0]
        } else {
            return StopForce::default();
        };
        let spring = -self.stiffness * depth;
        let raw = spring - self.damping * qd;
        let force = if depth > 0.0 {
            raw.min(0.0)
        } else {
            raw.max(0.0)
        };
        StopForce {
            force,
            damping: force - spring,
            energy: 0.5 * self.stiffness * depth * depth,
        }
    }
}

/// Time stepping (SPEC §5).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TimingParams {
    /// Physics substep `h` (s). Default 1e-4.
    pub substep: f64,
    /// Control tick: motor commands are held over it (s). Default 1e-3.
    pub control_tick: f64,
    /// Environment step: one `step` call (s). Default 1e-2.
    pub env_step: f64,
}

impl Default for TimingParams {
    fn default() -> Self {
        Self {
            substep: 1e-4,
            control_tick: 1e-3,
            env_step: 1e-2,
        }
    }
}

/// `whole / part` as an integer, or an error naming `field`.
fn whole_multiple(field: &str, whole: f64, part: f64) -> Result<usize> {
    let ratio = whole / part;
    let n = ratio.round();
    if n >= 1.0 && (ratio - n).abs() < 1e-6 * n {
        Ok(n as usize)
    } else {
        Err(Error::InvalidParameter {
            field: field.to_owned(),
            reason: format!("{whole} s is not a whole multiple of {part} s"),
        })
    }
}

/// All physical parameters of a robot. Serde-serialisable; every field has a default.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotParams {
    /// Body.
    pub body: BodyParams,
    /// Each hip.
    pub hip: HipParams,
    /// Each leg.
    pub leg: LegParams,
    /// Motors and transmissions, or ideal actuators.
    pub actuators: ActuatorParams,
    /// Leg spring and damper.
    pub leg_spring: LegSpringParams,
    /// Soft stops.
    pub stops: StopParams,
    /// Ground models.
    pub ground: Ground,
    /// Time stepping.
    pub timing: TimingParams,
    /// Gravitational acceleration (m/s²). Default 9.81.
    pub gravity: Gravity,
}

/// Gravitational acceleration (m/s²), default 9.81.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Gravity(pub f64);

impl Default for Gravity {
    fn default() -> Self {
        Gravity(9.81)
    }
}

impl RobotParams {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        check::positive("body.mass", self.body.mass)?;
        check::positive("body.inertia", self.body.inertia)?;
        check::positive("body.width", self.body.width)?;
        check::positive("hip.mass", self.hip.mass)?;
        check::positive("hip.inertia", self.hip.inertia)?;
        check::positive("hip.length", self.hip.length)?;
        check::positive("leg.mass", self.leg.mass)?;
        check::positive("leg.inertia", self.leg.inertia)?;
        check::positive("leg.length", self.leg.length)?;
        check::positive("leg.foot_offset", self.leg.foot_offset)?;
        self.actuators.validate("actuators")?;
        self.leg_spring.validate("leg_spring")?;
        self.stops.validate("stops")?;
        self.ground.validate("ground")?;
        check::positive("timing.substep", self.timing.substep)?;
        check::positive("timing.control_tick", self.timing.control_tick)?;
        check::positive("timing.env_step", self.timing.env_step)?;
        whole_multiple(
            "timing.control_tick",
            self.timing.control_tick,
            self.timing.substep,
        )?;
        whole_multiple(
            "timing.env_step",
            self.timing.env_step,
            self.timing.control_tick,
        )?;
        check::non_negative("gravity", self.gravity.0)
    }
}

/// Commands held over a control tick: volts (DC-motor mode) or N·m / N (ideal mode).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Drive<const L: usize> {
    /// Per hip.
    pub hip: [f64; L],
    /// Per leg.
    pub leg: [f64; L],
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
    /// Contact internal states, per foot.
    #[serde_as(as = "[_; L]")]
    pub contact: [ContactState; L],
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
    hip_current: CurrentStepper,
    leg_current: CurrentStepper,
}

/// The monopod hopper (5 DOF, SPEC §1.1).
pub type Hopper = Robot<5, 1>;
/// The bipedal runner (7 DOF, SPEC §1.2).
pub type Biped = Robot<7, 2>;

/// Index of hip `k` in `q`.
pub const fn hip_index(k: usize) -> usize {
    3 + 2 * k
}

/// Index of leg `k` in `q`.
pub const fn leg_index(k: usize) -> usize {
    4 + 2 * k
}

/// Per-leg forces of one substep, kept to meter their work at mid-step velocities.
#[derive(Clone, Copy, Debug, Default)]
struct LegForces {
    /// `(sin, cos)` of the leg angle `phi + theta`.
    trig: (f64, f64),
    contact: Option<ContactForce>,
    leg_damper: f64,
    hip_stop_damping: f64,
    leg_stop_damping: f64,
    hip_viscous: f64,
    hip_torque: f64,
    leg_force: f64,
    hip_em_work: f64,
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
        let armature = match params.actuators.mode {
            ActuationMode::DcMotor => {
                params.actuators.hip_gear.ratio.powi(2) * params.actuators.hip_motor.rotor_inertia
            }
            ActuationMode::Ideal => 0.0,
        };
        let down = Vector2::new(0.0, -1.0);
        let mut parent = [None; N];
        let mut joint = [Joint::Revolute; N];
        let mut body_inertia = [nalgebra::Matrix3::zeros(); N];
        let mut armature_of = [0.0; N];
        joint[0] = Joint::Prismatic { axis: Vector2::x() };
        parent[1] = Some(0);
        joint[1] = Joint::Prismatic { axis: Vector2::y() };
        parent[2] = Some(1);
        body_inertia[2] = inertia(params.body.mass, Vector2::zeros(), params.body.inertia);
        for k in 0..L {
            let (h, l) = (hip_index(k), leg_index(k));
            parent[h] = Some(2);
            body_inertia[h] = inertia(
                params.hip.mass,
                down * (0.5 * params.hip.length),
                params.hip.inertia,
            );
            armature_of[h] = armature;
            parent[l] = Some(h);
            joint[l] = Joint::Prismatic { axis: down };
            let com = params.leg.foot_offset - 0.5 * params.leg.length;
            body_inertia[l] = inertia(params.leg.mass, down * com, params.leg.inertia);
        }
        let tree = Tree::new(
            parent,
            joint,
            [Transform::IDENTITY; N],
            body_inertia,
            armature_of,
        )
        .map_err(|reason| Error::InvalidParameter {
            field: "tree".into(),
            reason,
        })?;
        Ok(Self {
            params,
            tree,
            substeps_per_tick,
            ticks_per_step,
            hip_current: params.actuators.hip_motor.current_stepper(t.substep),
            leg_current: params.actuators.leg_motor.current_stepper(t.substep),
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
        let p = &self.params;
        p.body.mass + L as f64 * (p.hip.mass + p.leg.mass)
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
            contact: [ContactState::default(); L],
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
                let rho = self.params.actuators.leg_screw.rho();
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
        self.foot_from_trig(q, qd, k, (q[2] + q[hip_index(k)]).sin_cos())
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

    /// World position of the centre of mass (m).
    pub fn center_of_mass(&self, state: &RobotState<N, L>) -> Vector2<f64> {
        let p = &self.params;
        let q = &state.q;
        let mut sum = Vector2::new(q[0], q[1]) * p.body.mass;
        for k in 0..L {
            let (sa, ca) = (q[2] + q[hip_index(k)]).sin_cos();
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
            if a.mode == ActuationMode::DcMotor {
                e.spring += p.stops.force(s, sd, p.stops.nut).energy;
                e.kinetic += 0.5 * a.leg_motor.rotor_inertia * state.rotor_speed[k].powi(2);
                e.magnetic += 0.5 * a.hip_motor.inductance * state.hip_current[k].powi(2);
                e.magnetic += 0.5 * a.leg_motor.inductance * state.leg_current[k].powi(2);
            }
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
        for _ in 0..self.substeps_per_tick {
            self.substep(state, &drive);
        }
    }

    /// One physics substep with `drive` already saturated.
    ///
    /// Order: contact forces and internal states; motor currents by their exact update
    /// with rotor speeds held; leg rotors; then the rigid bodies by semi-implicit Euler
    /// (`qd += h qdd`, `q += h qd`). Work of every mechanical force is metered at the
    /// mid-step velocity `(qd + qd') / 2`.
    pub fn substep(&self, state: &mut RobotState<N, L>, drive: &Drive<L>) {
        let p = &self.params;
        let a = &p.actuators;
        let h = p.timing.substep;
        let dc = a.mode == ActuationMode::DcMotor;
        let (k_series, k_parallel) = p.leg_spring.split();
        let rho = a.leg_screw.rho();
        let mut tau = SVector::<f64, N>::zeros();
        let mut legs = [LegForces::default(); L];
        for (k, forces) in legs.iter_mut().enumerate() {
            let (hi, li) = (hip_index(k), leg_index(k));
            forces.trig = (state.q[2] + state.q[hi]).sin_cos();
            let foot = self.foot_from_trig(&state.q, &state.qd, k, forces.trig);
            if foot.position.y < 0.0 || state.contact[k] != ContactState::default() {
                let c = p.ground.contact(
                    foot.position.y,
                    foot.velocity.x,
                    foot.velocity.y,
                    &mut state.contact[k],
                    h,
                );
                let (sa, ca) = forces.trig;
                let r = p.leg.foot_offset + state.q[li];
                let moment = r * (ca * c.tangential + sa * c.normal);
                tau[0] += c.tangential;
                tau[1] += c.normal;
                tau[2] += moment;
                tau[hi] += moment;
                tau[li] += sa * c.tangential - ca * c.normal;
                forces.contact = Some(c);
            }
            let (theta, thetad) = (state.q[hi], state.qd[hi]);
            let (leg, legd) = (state.q[li], state.qd[li]);
            let (s, sd) = self.nut(state, k);
            forces.leg_damper = -p.leg_spring.damping * (legd - sd);
            let series = -k_series * (leg - s) + forces.leg_damper;
            let hip_stop = p.stops.force(theta, thetad, p.stops.hip);
            let leg_stop = p.stops.force(leg, legd, p.stops.leg);
            forces.hip_stop_damping = hip_stop.damping;
            forces.leg_stop_damping = leg_stop.damping;
            tau[hi] += hip_stop.force;
            tau[li] += series - k_parallel * leg + leg_stop.force;
            if dc {
                // Hip: motor behind the harmonic drive; rotor inertia is armature in H.
                let m = &a.hip_motor;
                let n = a.hip_gear.ratio;
                let w = n * thetad;
                let (v, i) = (
                    drive.hip[k],
                    m.advance_current(state.hip_current[k], drive.hip[k], w, h),
                );
                state.hip_current[k] = i.end;
                forces.hip_torque = a
                    .hip_gear
                    .joint_torque(m.torque_constant * i.integral / h, thetad);
                forces.hip_viscous = -n * n * m.viscous_friction * thetad;
                forces.hip_em_work = m.torque_constant * w * i.integral;
                tau[hi] += forces.hip_torque + forces.hip_viscous;
                let meter = &mut state.energy.hip[k];
                meter.input += i.positive_power_integral(v);
                meter.input_signed += v * i.integral;
                meter.output += m.torque_constant * w.abs() * i.abs_integral();
                state.energy.input_abs += v.abs() * i.abs_integral();
                state.energy.sinks.copper += m.resistance * i.square_integral;

                // Leg: motor drives the ball screw; the nut pushes the series spring.
                let m = &a.leg_motor;
                let w = state.rotor_speed[k];
                let (v, i) = (
                    drive.leg[k],
                    m.advance_current(state.leg_current[k], drive.leg[k], w, h),
                );
                state.leg_current[k] = i.end;
                let counter = a.leg_screw.counter_torque(series, sd);
                let nut_stop = p.stops.force(s, sd, p.stops.nut);
                let torque = m.torque_constant * i.integral / h - counter - m.viscous_friction * w
                    + rho * nut_stop.force;
                let w_next = w + h * torque / m.rotor_inertia;
                state.rotor_speed[k] = w_next;
                state.rotor_angle[k] += h * w_next;
                let w_mid = 0.5 * (w + w_next);
                let sinks = &mut state.energy.sinks;
                sinks.copper += m.resistance * i.square_integral;
                sinks.motor_viscous += m.viscous_friction * w * w_mid * h;
                sinks.transmission += (counter - rho * series) * w_mid * h;
                sinks.stops -= rho * nut_stop.damping * w_mid * h;
                // The damper's nut side: its force on the nut times the nut's mid speed.
                sinks.leg_damper += forces.leg_damper * rho * w_mid * h;
                let meter = &mut state.energy.leg[k];
                meter.input += i.positive_power_integral(v);
                meter.input_signed += v * i.integral;
                meter.output += m.torque_constant * w.abs() * i.abs_integral();
                state.energy.input_abs += v.abs() * i.abs_integral();
            } else {
                forces.hip_torque = drive.hip[k];
                forces.leg_force = drive.leg[k];
                tau[hi] += drive.hip[k];
                tau[li] += drive.leg[k];
            }
        }

        let qdd = self
            .tree
            .forward_dynamics(&state.q, &state.qd, &tau, p.gravity.0);
        let qd_next = state.qd + qdd * h;
        let qd_mid = (state.qd + qd_next) * 0.5;
        for (k, forces) in legs.iter().enumerate() {
            let (hi, li) = (hip_index(k), leg_index(k));
            let sinks = &mut state.energy.sinks;
            if let Some(c) = forces.contact {
                let v = self
                    .foot_from_trig(&state.q, &qd_mid, k, forces.trig)
                    .velocity;
                sinks.ground_normal_absorbed -= c.normal * v.y * h;
                sinks.friction_absorbed -= c.tangential * v.x * h;
            }
            sinks.leg_damper -= forces.leg_damper * qd_mid[li] * h;
            sinks.stops -=
                (forces.hip_stop_damping * qd_mid[hi] + forces.leg_stop_damping * qd_mid[li]) * h;
            if dc {
                sinks.motor_viscous -= forces.hip_viscous * qd_mid[hi] * h;
                sinks.transmission += forces.hip_em_work - forces.hip_torque * qd_mid[hi] * h;
            } else {
                for (meter, work) in [
                    (&mut state.energy.hip[k], forces.hip_torque * qd_mid[hi] * h),
                    (&mut state.energy.leg[k], forces.leg_force * qd_mid[li] * h),
                ] {
                    meter.input += work.max(0.0);
                    meter.input_signed += work;
                    meter.output += work.abs();
                    state.energy.input_abs += work.abs();
                }
            }
        }
        state.qd = qd_next;
        state.q += qd_next * h;
        state.time += h;
    }
}
