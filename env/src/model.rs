//! The machines' parameters and their kinematic trees (SPEC §1, §5).
//!
//! A robot with `L` legs has `N = 3 + 2L` coordinates
//! `q = [x, y, phi, theta_0, l_0, …, theta_{L-1}, l_{L-1}]`. As a kinematic tree it is
//! `px → py → body (revolute)`, then per leg `hip (revolute) → leg (prismatic along the
//! hip's −y axis)`; bodies 0 and 1 are massless. Hips sit at the body COM.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::actuator::{ActuationMode, ActuatorParams, LegSpringParams};
use crate::dynamics::{Joint, Tree};
use crate::error::{Error, Result, check};
use crate::ground::Ground;
use crate::spatial::{Transform, inertia};
use crate::stops::StopParams;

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
pub(crate) fn whole_multiple(field: &str, whole: f64, part: f64) -> Result<usize> {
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

/// Index of hip `k` in `q`.
pub const fn hip_index(k: usize) -> usize {
    3 + 2 * k
}

/// Index of leg `k` in `q`.
pub const fn leg_index(k: usize) -> usize {
    4 + 2 * k
}

impl RobotParams {
    /// Total mass `M` of a robot with `legs` legs (kg).
    pub fn total_mass(&self, legs: usize) -> f64 {
        self.body.mass + legs as f64 * (self.hip.mass + self.leg.mass)
    }

    /// The kinematic tree of a robot with `N = 3 + 2L` coordinates and `L` legs; in DC-motor
    /// mode each hip carries its rotor's reflected inertia `N_h² I_m` as armature.
    pub fn tree<const N: usize, const L: usize>(&self) -> Result<Tree<N>> {
        let armature = match self.actuators.mode {
            ActuationMode::DcMotor => {
                self.actuators.hip_gear.ratio.powi(2) * self.actuators.hip_motor.rotor_inertia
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
        body_inertia[2] = inertia(self.body.mass, Vector2::zeros(), self.body.inertia);
        for k in 0..L {
            let (h, l) = (hip_index(k), leg_index(k));
            parent[h] = Some(2);
            body_inertia[h] = inertia(
                self.hip.mass,
                down * (0.5 * self.hip.length),
                self.hip.inertia,
            );
            armature_of[h] = armature;
            parent[l] = Some(h);
            joint[l] = Joint::Prismatic { axis: down };
            let com = self.leg.foot_offset - 0.5 * self.leg.length;
            body_inertia[l] = inertia(self.leg.mass, down * com, self.leg.inertia);
        }
        Tree::new(
            parent,
            joint,
            [Transform::IDENTITY; N],
            body_inertia,
            armature_of,
        )
        .map_err(|reason| Error::InvalidParameter {
            field: "tree".into(),
            reason,
        })
    }
}
