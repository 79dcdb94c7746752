//! The physics substep of several robots at once, in lanes (issue 13).
//!
//! [`RobotLanes`] holds `W` robots' parameters side by side (each lane its own robot:
//! domain randomisation makes them differ) and [`LaneState`] their states as
//! struct-of-arrays; [`RobotLanes::control_tick`] advances all of them with the stages of
//! [`Robot::substep`] in the same order, each equation with the same operations in the
//! same order, so every lane is bit-identical to the scalar path for its robot. The
//! kinematic tree and the ABA are [`crate::dynamics`]'s own, generic over the lane type.
//!
//! Per-robot branches become masks: a contact is evaluated for every lane and blended in
//! where the point touches (or its contact state is not at rest), soft stops where a
//! coordinate is out of range, the motor current's sign crossing where it crosses, the
//! transmission's driving or back-driven slope by the sign of its power. A stage whose
//! mask is clear in every lane is skipped, as the scalar path skips it.
//!
//! Covered: DC-motor actuation; Hunt–Crossley and linear normal forces; Coulomb,
//! double-state, Dahl, LuGre and Bliman–Sorine friction. [`RobotLanes::gather`] answers
//! `None` for anything else (ideal actuation, the double-state normal model, Stribeck
//! friction, robots whose structure or timing differ), and the caller steps those robots
//! on the scalar path.

use nalgebra::{SVector, Vector2};

use super::{Drive, Robot, RobotState, hip_index, leg_index};
use crate::actuator::ActuationMode;
use crate::dynamics::Tree;
use crate::ground::{FrictionModel, NormalModel};
use crate::lane::{LanePath, Lanes, Real};

/// One lane value per robot, `f(j)` for lane `j`.
#[inline]
fn lanes<const W: usize>(f: impl Fn(usize) -> f64) -> Lanes<W> {
    Lanes(std::array::from_fn(f))
}

/// `x^n` with the integer exponents on the fast path, as [`NormalModel`] computes it; `n`
/// is shared by all lanes.
#[inline]
fn pow<T: Real>(x: T, n: f64) -> T {
    if n == 1.0 {
        x
    } else if n == 2.0 {
        x * x
    } else {
        x.powf(T::splat(n))
    }
}

/// A normal-force law with each lane's parameters (exponents shared).
#[derive(Clone, Copy, Debug)]
enum LaneNormal<T> {
    Linear {
        stiffness: T,
        damping: T,
    },
    HuntCrossley {
        stiffness: T,
        damping: T,
        exponents: [f64; 3],
    },
}

/// A friction law with each lane's parameters.
#[derive(Clone, Copy, Debug)]
enum LaneFriction<T> {
    Coulomb {
        mu_c: T,
        sigma: T,
        v_reg: T,
    },
    DoubleState {
        stiffness: T,
        damping: T,
        mu_c: T,
    },
    Dahl {
        sigma0: T,
        mu_c: T,
    },
    LuGre {
        sigma0: T,
        sigma1: T,
        sigma2: T,
        mu_c: T,
        mu_s: T,
        v_s: T,
    },
    BlimanSorine {
        f_k: T,
        s_p: T,
    },
}

impl<const W: usize> LaneNormal<Lanes<W>> {
    fn gather(models: [NormalModel; W]) -> Option<Self> {
        match models[0] {
            NormalModel::Linear(_) => {
                let p = models.map(|m| match m {
                    NormalModel::Linear(p) => Some(p),
                    _ => None,
                });
                let p: [_; W] = std::array::from_fn(|j| p[j]);
                if p.iter().any(Option::is_none) {
                    return None;
                }
                let p = p.map(Option::unwrap);
                Some(LaneNormal::Linear {
                    stiffness: lanes(|j| p[j].stiffness),
                    damping: lanes(|j| p[j].damping),
                })
            }
            NormalModel::HuntCrossley(first) => {
                let exponents = |p: &crate::ground::HuntCrossleyParams| {
                    [p.stiffness_exponent, p.damping_exponent, p.rate_exponent]
                };
                let mut p = [first; W];
                for (out, m) in p.iter_mut().zip(models) {
                    match m {
                        NormalModel::HuntCrossley(q) if exponents(&q) == exponents(&first) => {
                            *out = q
                        }
                        _ => return None,
                    }
                }
                Some(LaneNormal::HuntCrossley {
                    stiffness: lanes(|j| p[j].stiffness),
                    damping: lanes(|j| p[j].damping),
                    exponents: exponents(&first),
                })
            }
            _ => None,
        }
    }
}

impl<const W: usize> LaneFriction<Lanes<W>> {
    fn gather(models: [FrictionModel; W]) -> Option<Self> {
        let kind = std::mem::discriminant(&models[0]);
        if models.iter().any(|m| std::mem::discriminant(m) != kind) {
            return None;
        }
        // Same variant in every lane: read lane j's parameters.
        macro_rules! field {
            ($variant:ident, $name:ident) => {
                lanes(|j| match models[j] {
                    FrictionModel::$variant(p) => p.$name,
                    _ => unreachable!("every lane has the same friction model"),
                })
            };
        }
        Some(match models[0] {
            FrictionModel::Coulomb(_) => LaneFriction::Coulomb {
                mu_c: field!(Coulomb, mu_c),
                sigma: field!(Coulomb, sigma),
                v_reg: field!(Coulomb, v_reg),
            },
            FrictionModel::DoubleState(_) => LaneFriction::DoubleState {
                stiffness: field!(DoubleState, stiffness),
                damping: field!(DoubleState, damping),
                mu_c: field!(DoubleState, mu_c),
            },
            FrictionModel::Dahl(_) => LaneFriction::Dahl {
                sigma0: field!(Dahl, sigma0),
                mu_c: field!(Dahl, mu_c),
            },
            FrictionModel::LuGre(_) => LaneFriction::LuGre {
                sigma0: field!(LuGre, sigma0),
                sigma1: field!(LuGre, sigma1),
                sigma2: field!(LuGre, sigma2),
                mu_c: field!(LuGre, mu_c),
                mu_s: field!(LuGre, mu_s),
                v_s: field!(LuGre, v_s),
            },
            FrictionModel::BlimanSorine(_) => LaneFriction::BlimanSorine {
                f_k: field!(BlimanSorine, f_k),
                s_p: field!(BlimanSorine, s_p),
            },
            FrictionModel::Stribeck(_) => return None,
        })
    }
}

/// Each lane's scalar parameters of the substep (names as in [`crate::model`] and
/// [`crate::actuator`]).
#[derive(Clone, Copy, Debug)]
struct LaneParams<T> {
    h: T,
    gravity: T,
    foot_offset: T,
    hip_length: T,
    body_width: T,
    k_series: T,
    k_parallel: T,
    spring_damping: T,
    stop_stiffness: T,
    stop_damping: T,
    hip_range: [T; 2],
    leg_range: [T; 2],
    nut_range: [T; 2],
    /// The hip motor's exact current update: `h`, `tau`, `decay`, its integral and its
    /// square's integral, `R`, `K` (see [`crate::actuator::CurrentStepper`]).
    hip_stepper: [T; 7],
    hip_torque_constant: T,
    hip_resistance: T,
    hip_viscous: T,
    gear_ratio: T,
    gear_efficiency: T,
    gear_blend: T,
    gear_blend_speed: T,
    leg_inductance: T,
    leg_resistance: T,
    leg_rotor_inertia: T,
    leg_torque_constant: T,
    leg_viscous: T,
    rho: T,
    screw_efficiency: T,
    screw_blend: T,
}

/// One point's contact state in lanes (see [`crate::ground::ContactState`]).
#[derive(Clone, Copy, Debug)]
pub struct LaneContact<T: Real> {
    normal_y: T,
    z: T,
    sliding: T::Mask,
}

/// One motor's energy meter in lanes (see [`crate::energy::MotorEnergy`]).
#[derive(Clone, Copy, Debug)]
struct LaneMotorEnergy<T> {
    input: T,
    input_signed: T,
    output: T,
}

/// The sinks in lanes (see [`crate::energy::Sinks`]).
#[derive(Clone, Copy, Debug)]
struct LaneSinks<T> {
    copper: T,
    motor_viscous: T,
    transmission: T,
    leg_damper: T,
    stops: T,
    ground_normal_absorbed: T,
    friction_absorbed: T,
}

/// What the substep changes of `W` robots' states, struct-of-arrays.
#[derive(Clone, Copy, Debug)]
pub struct LaneState<const N: usize, const L: usize, T: Real> {
    q: SVector<T, N>,
    qd: SVector<T, N>,
    hip_current: [T; L],
    leg_current: [T; L],
    rotor_angle: [T; L],
    rotor_speed: [T; L],
    hip_acceleration: [T; L],
    contact: [LaneContact<T>; L],
    body_contact: [LaneContact<T>; 2],
    hip_contact: [LaneContact<T>; L],
    time: T,
    hip_energy: [LaneMotorEnergy<T>; L],
    leg_energy: [LaneMotorEnergy<T>; L],
    sinks: LaneSinks<T>,
}

/// `W` robots of one structure and timing, their parameters in lanes.
#[derive(Clone, Debug)]
pub struct RobotLanes<const N: usize, const L: usize, T: Real> {
    tree: Tree<N, T>,
    p: LaneParams<T>,
    normal: LaneNormal<T>,
    friction: LaneFriction<T>,
    substeps_per_tick: usize,
}

impl<const N: usize, const L: usize, const W: usize> RobotLanes<N, L, Lanes<W>> {
    /// `robots` side by side, or `None` when the lane path does not cover them (see the
    /// module docs): not all DC-motor driven, timings or tree structures that differ,
    /// ground models that differ in kind or exponents, or a model it does not cover.
    pub fn gather(robots: [&Robot<N, L>; W]) -> Option<Self> {
        let first = robots[0];
        if robots.iter().any(|r| {
            r.params.actuators.mode != ActuationMode::DcMotor
                || r.params.timing != first.params.timing
                || r.substeps_per_tick != first.substeps_per_tick
        }) {
            return None;
        }
        let tree = Tree::gather(robots.map(|r| &r.tree))?;
        let normal = LaneNormal::gather(robots.map(|r| r.params.ground.normal))?;
        let friction = LaneFriction::gather(robots.map(|r| r.params.ground.friction))?;
        let at = |f: &dyn Fn(&Robot<N, L>) -> f64| lanes::<W>(|j| f(robots[j]));
        let split = |r: &Robot<N, L>| r.params.leg_spring.split();
        let stepper = |r: &Robot<N, L>| {
            let s = &r.hip_current;
            [
                s.h,
                s.tau,
                s.decay,
                s.decay_integral,
                s.decay_square_integral,
                s.resistance,
                s.torque_constant,
            ]
        };
        let p = LaneParams {
            h: at(&|r| r.params.timing.substep),
            gravity: at(&|r| r.params.gravity.0),
            foot_offset: at(&|r| r.params.leg.foot_offset),
            hip_length: at(&|r| r.params.hip.length),
            body_width: at(&|r| r.params.body.width),
            k_series: at(&|r| split(r).0),
            k_parallel: at(&|r| split(r).1),
            spring_damping: at(&|r| r.params.leg_spring.damping),
            stop_stiffness: at(&|r| r.params.stops.stiffness),
            stop_damping: at(&|r| r.params.stops.damping),
            hip_range: std::array::from_fn(|e| at(&|r| r.params.stops.hip[e])),
            leg_range: std::array::from_fn(|e| at(&|r| r.params.stops.leg[e])),
            nut_range: std::array::from_fn(|e| at(&|r| r.params.stops.nut[e])),
            hip_stepper: std::array::from_fn(|e| at(&|r| stepper(r)[e])),
            hip_torque_constant: at(&|r| r.params.actuators.hip_motor.torque_constant),
            hip_resistance: at(&|r| r.params.actuators.hip_motor.resistance),
            hip_viscous: at(&|r| r.params.actuators.hip_motor.viscous_friction),
            gear_ratio: at(&|r| r.params.actuators.hip_gear.ratio),
            gear_efficiency: at(&|r| r.params.actuators.hip_gear.efficiency.efficiency),
            gear_blend: at(&|r| r.params.actuators.hip_gear.efficiency.blend_power),
            gear_blend_speed: at(&|r| r.params.actuators.hip_gear.blend_speed),
            leg_inductance: at(&|r| r.params.actuators.leg_motor.inductance),
            leg_resistance: at(&|r| r.params.actuators.leg_motor.resistance),
            leg_rotor_inertia: at(&|r| r.params.actuators.leg_motor.rotor_inertia),
            leg_torque_constant: at(&|r| r.params.actuators.leg_motor.torque_constant),
            leg_viscous: at(&|r| r.params.actuators.leg_motor.viscous_friction),
            rho: at(&|r| r.params.actuators.leg_screw.rho()),
            screw_efficiency: at(&|r| r.params.actuators.leg_screw.efficiency.efficiency),
            screw_blend: at(&|r| r.params.actuators.leg_screw.efficiency.blend_power),
        };
        Some(Self {
            tree,
            p,
            normal,
            friction,
            substeps_per_tick: first.substeps_per_tick,
        })
    }

    /// The states of `W` robots, lane `j` holding `states[j]`.
    pub fn gather_states(states: [&RobotState<N, L>; W]) -> LaneState<N, L, Lanes<W>> {
        let at = |f: &dyn Fn(&RobotState<N, L>) -> f64| lanes::<W>(|j| f(states[j]));
        let contact = |f: &dyn Fn(&RobotState<N, L>) -> crate::ground::ContactState| LaneContact {
            normal_y: at(&|s| f(s).normal_y),
            z: at(&|s| f(s).friction.z),
            sliding: std::array::from_fn(|j| f(states[j]).friction.sliding),
        };
        let meter = |f: &dyn Fn(&RobotState<N, L>) -> crate::energy::MotorEnergy| LaneMotorEnergy {
            input: at(&|s| f(s).input),
            input_signed: at(&|s| f(s).input_signed),
            output: at(&|s| f(s).output),
        };
        LaneState {
            q: SVector::from_fn(|i, _| at(&|s| s.q[i])),
            qd: SVector::from_fn(|i, _| at(&|s| s.qd[i])),
            hip_current: std::array::from_fn(|k| at(&|s| s.hip_current[k])),
            leg_current: std::array::from_fn(|k| at(&|s| s.leg_current[k])),
            rotor_angle: std::array::from_fn(|k| at(&|s| s.rotor_angle[k])),
            rotor_speed: std::array::from_fn(|k| at(&|s| s.rotor_speed[k])),
            hip_acceleration: std::array::from_fn(|k| at(&|s| s.hip_acceleration[k])),
            contact: std::array::from_fn(|k| contact(&|s| s.contact[k])),
            body_contact: std::array::from_fn(|e| contact(&|s| s.body_contact[e])),
            hip_contact: std::array::from_fn(|k| contact(&|s| s.hip_contact[k])),
            time: at(&|s| s.time),
            hip_energy: std::array::from_fn(|k| meter(&|s| s.energy.hip[k])),
            leg_energy: std::array::from_fn(|k| meter(&|s| s.energy.leg[k])),
            sinks: {
                let sink = |f: &dyn Fn(&crate::energy::Sinks) -> f64| at(&|s| f(&s.energy.sinks));
                LaneSinks {
                    copper: sink(&|s| s.copper),
                    motor_viscous: sink(&|s| s.motor_viscous),
                    transmission: sink(&|s| s.transmission),
                    leg_damper: sink(&|s| s.leg_damper),
                    stops: sink(&|s| s.stops),
                    ground_normal_absorbed: sink(&|s| s.ground_normal_absorbed),
                    friction_absorbed: sink(&|s| s.friction_absorbed),
                }
            },
        }
    }

    /// Writes lane `j` of `lanes` back into `states[j]`.
    pub fn scatter_states(lanes: &LaneState<N, L, Lanes<W>>, states: [&mut RobotState<N, L>; W]) {
        for (j, s) in states.into_iter().enumerate() {
            for i in 0..N {
                s.q[i] = lanes.q[i].0[j];
                s.qd[i] = lanes.qd[i].0[j];
            }
            for k in 0..L {
                s.hip_current[k] = lanes.hip_current[k].0[j];
                s.leg_current[k] = lanes.leg_current[k].0[j];
                s.rotor_angle[k] = lanes.rotor_angle[k].0[j];
                s.rotor_speed[k] = lanes.rotor_speed[k].0[j];
                s.hip_acceleration[k] = lanes.hip_acceleration[k].0[j];
                let meter = |m: &LaneMotorEnergy<Lanes<W>>| crate::energy::MotorEnergy {
                    input: m.input.0[j],
                    input_signed: m.input_signed.0[j],
                    output: m.output.0[j],
                };
                s.energy.hip[k] = meter(&lanes.hip_energy[k]);
                s.energy.leg[k] = meter(&lanes.leg_energy[k]);
            }
            let contact = |c: &LaneContact<Lanes<W>>| crate::ground::ContactState {
                normal_y: c.normal_y.0[j],
                friction: crate::ground::FrictionState {
                    z: c.z.0[j],
                    sliding: c.sliding[j],
                },
            };
            for k in 0..L {
                s.contact[k] = contact(&lanes.contact[k]);
                s.hip_contact[k] = contact(&lanes.hip_contact[k]);
            }
            for e in 0..2 {
                s.body_contact[e] = contact(&lanes.body_contact[e]);
            }
            s.time = lanes.time.0[j];
            let k = &lanes.sinks;
            s.energy.sinks = crate::energy::Sinks {
                copper: k.copper.0[j],
                motor_viscous: k.motor_viscous.0[j],
                transmission: k.transmission.0[j],
                leg_damper: k.leg_damper.0[j],
                stops: k.stops.0[j],
                ground_normal_absorbed: k.ground_normal_absorbed.0[j],
                friction_absorbed: k.friction_absorbed.0[j],
            };
        }
    }

    /// The saturated drives of `W` robots, in lanes.
    pub fn gather_drives(drives: [&Drive<L>; W]) -> Drive<L, Lanes<W>> {
        Drive {
            hip: std::array::from_fn(|k| lanes(|j| drives[j].hip[k])),
            leg: std::array::from_fn(|k| lanes(|j| drives[j].leg[k])),
        }
    }
}

/// A point's contact over a substep: where it applies (the mask) and the force.
#[derive(Clone, Copy, Debug)]
struct LaneForce<T: Real> {
    touching: T::Mask,
    normal: T,
    tangential: T,
}

/// One leg's record of a substep, for metering.
#[derive(Clone, Copy, Debug)]
struct LaneLeg<T: Real> {
    trig: (T, T),
    foot: LaneForce<T>,
    hip_end: (Vector2<T>, LaneForce<T>),
    nut_position: T,
    nut_speed: T,
    damper: T,
    series: T,
    hip_stop_damping: T,
    leg_stop_damping: T,
    nut_stop_damping: T,
    hip_voltage: T,
    hip_rotor_speed: T,
    hip_integral: T,
    hip_square_integral: T,
    hip_positive_integral: T,
    hip_ideal_torque: T,
    hip_joint_torque: T,
    hip_viscous_torque: T,
    leg_voltage: T,
    leg_rotor_speed: T,
    leg_rotor_speed_next: T,
    leg_current_mid: T,
    leg_counter_torque: T,
}

impl<const N: usize, const L: usize, T: Real> RobotLanes<N, L, T> {
    /// One control tick of every lane: `drive` (saturated, per lane) held over the
    /// substeps, as [`Robot::control_tick`] after saturation.
    #[inline(always)]
    pub fn control_tick(&self, state: &mut LaneState<N, L, T>, drive: &Drive<L, T>) {
        for _ in 0..self.substeps_per_tick {
            self.substep(state, drive);
        }
    }

    /// The stages of [`Robot::substep`] (DC motors) for every lane.
    #[inline(always)]
    fn substep(&self, state: &mut LaneState<N, L, T>, drive: &Drive<L, T>) {
        let p = &self.p;
        let h = p.h;
        let mut tau = SVector::<T, N>::zeros();
        let mut legs: [LaneLeg<T>; L] = std::array::from_fn(|_| LaneLeg::default());
        for (k, leg) in legs.iter_mut().enumerate() {
            let (f, trig) = self.foot_contact(state, k, &mut tau);
            leg.foot = f;
            leg.trig = trig;
        }
        let beam_ends = self.beam_contact(state, &mut tau);
        for (k, leg) in legs.iter_mut().enumerate() {
            leg.hip_end = self.hip_contact(state, k, leg.trig, &mut tau);
        }
        for (k, leg) in legs.iter_mut().enumerate() {
            self.passive(state, k, leg, &mut tau);
        }
        for (k, leg) in legs.iter_mut().enumerate() {
            self.advance_motors(state, drive, k, leg, &mut tau);
        }
        let qdd = self
            .tree
            .forward_dynamics(&state.q, &state.qd, &tau, p.gravity);
        let qd_next = state.qd + qdd * h;
        let qd_mid = (state.qd + qd_next) * T::splat(0.5);
        self.meter(state, &legs, &beam_ends, &qd_mid);
        for k in 0..L {
            state.hip_acceleration[k] = qdd[hip_index(k)];
        }
        state.qd = qd_next;
        state.q += qd_next * h;
        state.time += h;
    }

    /// Foot position and velocity from `(sin, cos)` of the leg angle (`Robot::foot_from_trig`).
    #[inline(always)]
    fn foot(&self, q: &SVector<T, N>, qd: &SVector<T, N>, k: usize, (sa, ca): (T, T)) -> [T; 4] {
        let (h, l) = (hip_index(k), leg_index(k));
        let r = self.p.foot_offset + q[l];
        let w = qd[2] + qd[h];
        [
            q[0] + r * sa,
            q[1] - r * ca,
            qd[0] + r * ca * w + qd[l] * sa,
            qd[1] + r * sa * w - qd[l] * ca,
        ]
    }

    /// [`crate::ground::Ground::contact`] where `touching`: normal law, then friction on
    /// `max(F_n, 0)`, the contact state advanced in those lanes only.
    #[inline(always)]
    fn contact(&self, y: T, vx: T, vy: T, c: &mut LaneContact<T>) -> LaneForce<T> {
        let zero = T::zero();
        let at_rest = T::and(
            T::and(c.normal_y.eq_mask(zero), c.z.eq_mask(zero)),
            T::not(c.sliding),
        );
        let touching = T::or(y.lt(zero), T::not(at_rest));
        if !T::any(touching) {
            return LaneForce {
                touching,
                normal: zero,
                tangential: zero,
            };
        }
        let h = self.p.h;
        // Normal law (HC and linear keep no internal state).
        let (x, xd) = ((-y).max(zero), -vy);
        let inside = zero.lt(x);
        let normal = match self.normal {
            LaneNormal::Linear { stiffness, damping } => {
                T::select(inside, stiffness * x + damping * xd, zero)
            }
            LaneNormal::HuntCrossley {
                stiffness,
                damping,
                exponents: [n, pe, qe],
            } => {
                let rate = xd.signum() * pow(xd.abs(), qe);
                let damping = damping * pow(x, pe) * rate;
                T::select(inside, (stiffness * pow(x, n) + damping).max(zero), zero)
            }
        };
        // Friction on max(F_n, 0); with no normal force its state is released.
        let friction_normal = normal.max(zero);
        let loaded = T::not(friction_normal.le(zero));
        let n = T::select(loaded, friction_normal, T::one());
        let v = vx;
        let (force, z) = self.friction(n, v, c.z, h);
        let tangential = T::select(loaded, force, zero);
        c.z = T::select(touching, T::select(loaded, z, zero), c.z);
        c.sliding = T::and(c.sliding, T::or(T::not(touching), loaded));
        LaneForce {
            touching,
            normal: T::select(touching, normal, zero),
            tangential: T::select(touching, tangential, zero),
        }
    }

    /// [`FrictionModel::force`] for normal force `normal > 0`: `(force, new z)`.
    #[inline(always)]
    fn friction(&self, normal: T, v: T, z: T, h: T) -> (T, T) {
        let relax = |z: T, z_ss: T, a: T| z_ss + (z - z_ss) * (-a * h).exp();
        let bristle = |z: T, sigma0: T, g: T| {
            let positive = T::not(g.le(T::zero()));
            let g_safe = T::select(positive, g, T::one());
            let z = relax(z, g_safe * v.signum() / sigma0, sigma0 * v.abs() / g_safe);
            let z = z.clamp(-g_safe / sigma0, g_safe / sigma0);
            T::select(positive, z, T::zero())
        };
        match self.friction {
            LaneFriction::Coulomb { mu_c, sigma, v_reg } => {
                (-mu_c * normal * (v / v_reg).tanh() - sigma * v, z)
            }
            LaneFriction::DoubleState {
                stiffness,
                damping,
                mu_c,
            } => {
                let limit = mu_c * normal;
                let bound = limit / stiffness;
                let z = (z + v * h).clamp(-bound, bound);
                ((-stiffness * z - damping * v).clamp(-limit, limit), z)
            }
            LaneFriction::Dahl { sigma0, mu_c } => {
                let f_c = mu_c * normal;
                let z = bristle(z, sigma0, f_c);
                (-sigma0 * z, z)
            }
            LaneFriction::LuGre {
                sigma0,
                sigma1,
                sigma2,
                mu_c,
                mu_s,
                v_s,
            } => {
                let (f_c, f_s) = (mu_c * normal, mu_s * normal);
                let g = f_c + (f_s - f_c) * (-(v / v_s).powi(2)).exp();
                let z = bristle(z, sigma0, g);
                let zd = v - sigma0 * v.abs() * z / g;
                let limit = f_s + sigma2 * v.abs();
                let force = (-(sigma0 * z + sigma1 * zd + sigma2 * v)).clamp(-limit, limit);
                (force, z)
            }
            LaneFriction::BlimanSorine { f_k, s_p } => {
                let a = T::splat(3.0) * v.abs() / s_p;
                let z = relax(z, f_k * v.signum(), a);
                (-z * normal, z)
            }
        }
    }

    /// `tau[i] += f` in the lanes of `mask`.
    #[inline(always)]
    fn add_where(tau: &mut SVector<T, N>, i: usize, mask: T::Mask, f: T) {
        tau[i] = T::select(mask, tau[i] + f, tau[i]);
    }

    /// The foot stage of `Robot::contact_forces`; also gives the leg angle's `(sin, cos)`.
    #[inline(always)]
    fn foot_contact(
        &self,
        state: &mut LaneState<N, L, T>,
        k: usize,
        tau: &mut SVector<T, N>,
    ) -> (LaneForce<T>, (T, T)) {
        let (hi, li) = (hip_index(k), leg_index(k));
        let trig = (state.q[2] + state.q[hi]).sin_cos();
        let [_, y, vx, vy] = self.foot(&state.q, &state.qd, k, trig);
        let c = self.contact(y, vx, vy, &mut state.contact[k]);
        if T::any(c.touching) {
            let (sa, ca) = trig;
            let r = self.p.foot_offset + state.q[li];
            let moment = r * (ca * c.tangential + sa * c.normal);
            let m = c.touching;
            Self::add_where(tau, 0, m, c.tangential);
            Self::add_where(tau, 1, m, c.normal);
            Self::add_where(tau, 2, m, moment);
            Self::add_where(tau, hi, m, moment);
            Self::add_where(tau, li, m, sa * c.tangential - ca * c.normal);
        }
        (c, trig)
    }

    /// `Robot::beam_contact_forces`: each end's offset and force.
    #[inline(always)]
    fn beam_contact(
        &self,
        state: &mut LaneState<N, L, T>,
        tau: &mut SVector<T, N>,
    ) -> [(Vector2<T>, LaneForce<T>); 2] {
        let (sp, cp) = state.q[2].sin_cos();
        let half = T::splat(0.5) * self.p.body_width;
        let mut out = [-half, half].map(|d| {
            (
                Vector2::new(d * cp, d * sp),
                LaneForce {
                    touching: T::zero().lt(T::zero()),
                    normal: T::zero(),
                    tangential: T::zero(),
                },
            )
        });
        for (end, c) in out.iter_mut().zip(&mut state.body_contact) {
            let (q, qd) = (&state.q, &state.qd);
            let offset = end.0;
            let y = q[1] + offset.y;
            let vx = qd[0] - qd[2] * offset.y;
            let vy = qd[1] + qd[2] * offset.x;
            end.1 = self.contact(y, vx, vy, c);
            let f = &end.1;
            if T::any(f.touching) {
                Self::add_where(tau, 0, f.touching, f.tangential);
                Self::add_where(tau, 1, f.touching, f.normal);
                let moment = offset.x * f.normal - offset.y * f.tangential;
                Self::add_where(tau, 2, f.touching, moment);
            }
        }
        out
    }

    /// `Robot::hip_contact_forces`.
    #[inline(always)]
    fn hip_contact(
        &self,
        state: &mut LaneState<N, L, T>,
        k: usize,
        (sa, ca): (T, T),
        tau: &mut SVector<T, N>,
    ) -> (Vector2<T>, LaneForce<T>) {
        let hi = hip_index(k);
        let length = self.p.hip_length;
        let offset = Vector2::new(length * sa, -length * ca);
        let (q, qd) = (&state.q, &state.qd);
        let y = q[1] + offset.y;
        let omega = qd[2] + qd[hi];
        let vx = qd[0] - omega * offset.y;
        let vy = qd[1] + omega * offset.x;
        let f = self.contact(y, vx, vy, &mut state.hip_contact[k]);
        if T::any(f.touching) {
            let moment = offset.x * f.normal - offset.y * f.tangential;
            Self::add_where(tau, 0, f.touching, f.tangential);
            Self::add_where(tau, 1, f.touching, f.normal);
            Self::add_where(tau, 2, f.touching, moment);
            Self::add_where(tau, hi, f.touching, moment);
        }
        (offset, f)
    }

    /// [`crate::stops::StopParams::force`]: `(force, damping part)`, zero within range.
    #[inline(always)]
    fn stop(&self, q: T, qd: T, range: [T; 2]) -> (T, T) {
        let zero = T::zero();
        let above = range[1].lt(q);
        let below = q.lt(range[0]);
        let active = T::or(above, below);
        if !T::any(active) {
            return (zero, zero);
        }
        let depth = T::select(above, q - range[1], q - range[0]);
        let spring = -self.p.stop_stiffness * depth;
        let raw = spring - self.p.stop_damping * qd;
        let force = T::select(zero.lt(depth), raw.min(zero), raw.max(zero));
        (
            T::select(active, force, zero),
            T::select(active, force - spring, zero),
        )
    }

    /// [`crate::actuator::TransmissionEfficiency::factor`].
    #[inline(always)]
    fn efficiency(power: T, efficiency: T, blend: T) -> T {
        let one = T::one();
        let x = power / blend;
        let t = x / (one + x * x).sqrt();
        let slope = T::select(T::zero().le(t), one - efficiency, one / efficiency - one);
        one - slope * t
    }

    /// `Robot::passive_forces` (DC motors: the nut from the rotor angle).
    #[inline(always)]
    fn passive(
        &self,
        state: &LaneState<N, L, T>,
        k: usize,
        leg: &mut LaneLeg<T>,
        tau: &mut SVector<T, N>,
    ) {
        let p = &self.p;
        let (hi, li) = (hip_index(k), leg_index(k));
        let (l, ld) = (state.q[li], state.qd[li]);
        let (s, sd) = (p.rho * state.rotor_angle[k], p.rho * state.rotor_speed[k]);
        let damper = -p.spring_damping * (ld - sd);
        let series = -p.k_series * (l - s) + damper;
        let parallel = -(p.k_parallel * l);
        let (hip_stop, hip_stop_damping) = self.stop(state.q[hi], state.qd[hi], p.hip_range);
        let (leg_stop, leg_stop_damping) = self.stop(l, ld, p.leg_range);
        tau[hi] += hip_stop;
        tau[li] += series + parallel + leg_stop;
        leg.nut_position = s;
        leg.nut_speed = sd;
        leg.damper = damper;
        leg.series = series;
        leg.hip_stop_damping = hip_stop_damping;
        leg.leg_stop_damping = leg_stop_damping;
    }

    /// `DcMotors::advance`: the hip motor's exact current update through the gear, the
    /// leg motor and rotor by the implicit midpoint rule.
    #[inline(always)]
    fn advance_motors(
        &self,
        state: &mut LaneState<N, L, T>,
        drive: &Drive<L, T>,
        k: usize,
        leg: &mut LaneLeg<T>,
        tau: &mut SVector<T, N>,
    ) {
        let p = &self.p;
        let h = p.h;
        let two = T::splat(2.0);
        let zero = T::zero();
        let hi = hip_index(k);
        // ActuatorParams::advance_hip.
        let (i0, v) = (state.hip_current[k], drive.hip[k]);
        let joint_speed = state.qd[hi];
        let joint_speed_mid = state.qd[hi] + T::splat(0.5) * h * state.hip_acceleration[k];
        let n = p.gear_ratio;
        let w = n * joint_speed_mid;
        // CurrentStepper::advance.
        let [
            sh,
            st,
            decay,
            decay_integral,
            decay_square_integral,
            resistance,
            constant,
        ] = p.hip_stepper;
        let i_ss = (v - constant * w) / resistance;
        let d = i0 - i_ss;
        let integral = i_ss * sh + d * decay_integral;
        let square_integral =
            i_ss * i_ss * sh + two * i_ss * d * decay_integral + d * d * decay_square_integral;
        let end = i_ss + d * decay;
        let positive = T::and(zero.le(i0), zero.le(end));
        let negative = T::and(i0.le(zero), end.le(zero));
        let crossing = T::not(T::or(positive, negative));
        let crossed = if T::any(crossing) {
            let t_star = st * (d / -i_ss).ln();
            let head = i_ss * t_star + d * st * (T::one() - (-t_star / st).exp());
            T::select(zero.lt(i0), head, integral - head)
        } else {
            zero
        };
        let positive_integral = T::select(positive, integral, T::select(negative, zero, crossed));
        let motor_torque = p.hip_torque_constant * integral / h;
        let ideal = n * motor_torque;
        // [`crate::actuator::GearParams::joint_torque`]: the blend spans a joint-speed band.
        let gear_blend = p.gear_blend.max(ideal.abs() * p.gear_blend_speed);
        let joint_torque =
            ideal * Self::efficiency(ideal * joint_speed_mid, p.gear_efficiency, gear_blend);
        let viscous_torque = -n * n * p.hip_viscous * joint_speed;
        state.hip_current[k] = end;
        tau[hi] += joint_torque + viscous_torque;
        leg.hip_voltage = v;
        leg.hip_rotor_speed = w;
        leg.hip_integral = integral;
        leg.hip_square_integral = square_integral;
        leg.hip_positive_integral = positive_integral;
        leg.hip_ideal_torque = n * motor_torque;
        leg.hip_joint_torque = joint_torque;
        leg.hip_viscous_torque = viscous_torque;

        // The nut stop, then ActuatorParams::advance_leg.
        let (s, sd) = (leg.nut_position, leg.nut_speed);
        let (nut_stop, nut_stop_damping) = self.stop(s, sd, p.nut_range);
        let (i0, v, w0) = (state.leg_current[k], drive.leg[k], state.rotor_speed[k]);
        let force = leg.series;
        let counter_torque =
            p.rho * force / Self::efficiency(force * sd, p.screw_efficiency, p.screw_blend);
        let load = counter_torque - p.rho * nut_stop;
        let (a, c, kt) = (
            two * p.leg_inductance / h,
            two * p.leg_rotor_inertia / h,
            p.leg_torque_constant,
        );
        let (rhs_i, rhs_w) = (v + a * i0, c * w0 - load);
        let (d_i, d_w) = (a + p.leg_resistance, c + p.leg_viscous);
        let det = d_i * d_w + kt * kt;
        let current_mid = (rhs_i * d_w - kt * rhs_w) / det;
        let speed_mid = (d_i * rhs_w + kt * rhs_i) / det;
        let speed_next = two * speed_mid - w0;
        state.leg_current[k] = two * current_mid - i0;
        state.rotor_speed[k] = speed_next;
        state.rotor_angle[k] += h * (T::splat(0.5) * (w0 + speed_next));
        leg.nut_stop_damping = nut_stop_damping;
        leg.leg_voltage = v;
        leg.leg_rotor_speed = w0;
        leg.leg_rotor_speed_next = speed_next;
        leg.leg_current_mid = current_mid;
        leg.leg_counter_torque = counter_torque;
    }

    /// `Robot::meter` with `DcMotors`' rotor and joint sides, in the same order.
    #[inline(always)]
    fn meter(
        &self,
        state: &mut LaneState<N, L, T>,
        legs: &[LaneLeg<T>; L],
        beam_ends: &[(Vector2<T>, LaneForce<T>); 2],
        qd_mid: &SVector<T, N>,
    ) {
        let p = &self.p;
        let h = p.h;
        let zero = T::zero();
        let sinks = &mut state.sinks;
        let mut meter_point = |(offset, f): &(Vector2<T>, LaneForce<T>), omega: T| {
            if T::any(f.touching) {
                let vx = qd_mid[0] - omega * offset.y;
                let vy = qd_mid[1] + omega * offset.x;
                let m = f.touching;
                let gna = sinks.ground_normal_absorbed;
                sinks.ground_normal_absorbed = T::select(m, gna - f.normal * vy * h, gna);
                let fa = sinks.friction_absorbed;
                sinks.friction_absorbed = T::select(m, fa - f.tangential * vx * h, fa);
            }
        };
        for end in beam_ends {
            meter_point(end, qd_mid[2]);
        }
        for (k, leg) in legs.iter().enumerate() {
            meter_point(&leg.hip_end, qd_mid[2] + qd_mid[hip_index(k)]);
        }
        for (k, leg) in legs.iter().enumerate() {
            // MotorEnergy::meter_dc (hip).
            let e = &mut state.hip_energy[k];
            let v = leg.hip_voltage;
            e.input += T::select(
                zero.le(v),
                v * leg.hip_positive_integral,
                v * (leg.hip_integral - leg.hip_positive_integral),
            );
            e.input_signed += v * leg.hip_integral;
            e.output += p.hip_torque_constant
                * leg.hip_rotor_speed.abs()
                * (T::splat(2.0) * leg.hip_positive_integral - leg.hip_integral);
            // Sinks::meter_hip_motor, Sinks::meter_leg_rotor.
            let s = &mut state.sinks;
            s.copper += p.hip_resistance * leg.hip_square_integral;
            let w_mid = T::splat(0.5) * (leg.leg_rotor_speed + leg.leg_rotor_speed_next);
            s.copper += p.leg_resistance * leg.leg_current_mid * leg.leg_current_mid * h;
            s.motor_viscous += p.leg_viscous * w_mid * w_mid * h;
            s.transmission += (leg.leg_counter_torque - p.rho * leg.series) * w_mid * h;
            s.stops -= p.rho * leg.nut_stop_damping * w_mid * h;
            s.leg_damper += leg.damper * p.rho * w_mid * h;
            // MotorEnergy::meter_dc_midpoint (leg).
            let e = &mut state.leg_energy[k];
            let power = leg.leg_voltage * leg.leg_current_mid;
            e.input += power.max(zero) * h;
            e.input_signed += power * h;
            e.output += (p.leg_torque_constant * leg.leg_current_mid * w_mid).abs() * h;
        }
        for (k, leg) in legs.iter().enumerate() {
            let (hi, li) = (hip_index(k), leg_index(k));
            let s = &mut state.sinks;
            if T::any(leg.foot.touching) {
                let [_, _, vx, vy] = self.foot(&state.q, qd_mid, k, leg.trig);
                let m = leg.foot.touching;
                let gna = s.ground_normal_absorbed;
                s.ground_normal_absorbed = T::select(m, gna - leg.foot.normal * vy * h, gna);
                let fa = s.friction_absorbed;
                s.friction_absorbed = T::select(m, fa - leg.foot.tangential * vx * h, fa);
            }
            s.leg_damper -= leg.damper * qd_mid[li] * h;
            s.stops -= (leg.hip_stop_damping * qd_mid[hi] + leg.leg_stop_damping * qd_mid[li]) * h;
            // Sinks::meter_hip_joint.
            s.motor_viscous -= leg.hip_viscous_torque * qd_mid[hi] * h;
            s.transmission += (leg.hip_ideal_torque - leg.hip_joint_torque) * qd_mid[hi] * h;
        }
    }
}

impl<T: Real> Default for LaneLeg<T> {
    fn default() -> Self {
        let zero = T::zero();
        let none = LaneForce {
            touching: zero.lt(zero),
            normal: zero,
            tangential: zero,
        };
        Self {
            trig: (zero, zero),
            foot: none,
            hip_end: (Vector2::zeros(), none),
            nut_position: zero,
            nut_speed: zero,
            damper: zero,
            series: zero,
            hip_stop_damping: zero,
            leg_stop_damping: zero,
            nut_stop_damping: zero,
            hip_voltage: zero,
            hip_rotor_speed: zero,
            hip_integral: zero,
            hip_square_integral: zero,
            hip_positive_integral: zero,
            hip_ideal_torque: zero,
            hip_joint_torque: zero,
            hip_viscous_torque: zero,
            leg_voltage: zero,
            leg_rotor_speed: zero,
            leg_rotor_speed_next: zero,
            leg_current_mid: zero,
            leg_counter_torque: zero,
        }
    }
}

impl<const N: usize, const L: usize, const W: usize> RobotLanes<N, L, Lanes<W>> {
    /// [`control_tick`](Self::control_tick) compiled for the instruction set `path`
    /// (falling back to the baseline build when the CPU lacks it). The results are the
    /// same bits on every path.
    pub fn control_tick_on(
        &self,
        path: LanePath,
        state: &mut LaneState<N, L, Lanes<W>>,
        drive: &Drive<L, Lanes<W>>,
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if path == LanePath::Avx512 && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F, checked on the line above.
                unsafe { x86::control_tick_avx512(self, state, drive) };
                return;
            }
            if path != LanePath::Baseline && std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked on the line above.
                unsafe { x86::control_tick_avx2(self, state, drive) };
                return;
            }
        }
        let _ = path;
        self.control_tick(state, drive);
    }
}

/// The lane kernel compiled with AVX2 or AVX-512 enabled: the same code, so the compiler
/// may use 256- or 512-bit registers for the lane loops. Only instruction selection
/// changes; Rust does not contract `a * b + c` into an FMA, so the rounding is the same.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Drive, LaneState, Lanes, RobotLanes};

    #[target_feature(enable = "avx2")]
    pub(super) fn control_tick_avx2<const N: usize, const L: usize, const W: usize>(
        lanes: &RobotLanes<N, L, Lanes<W>>,
        state: &mut LaneState<N, L, Lanes<W>>,
        drive: &Drive<L, Lanes<W>>,
    ) {
        lanes.control_tick(state, drive);
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn control_tick_avx512<const N: usize, const L: usize, const W: usize>(
        lanes: &RobotLanes<N, L, Lanes<W>>,
        state: &mut LaneState<N, L, Lanes<W>>,
        drive: &Drive<L, Lanes<W>>,
    ) {
        lanes.control_tick(state, drive);
    }
}
