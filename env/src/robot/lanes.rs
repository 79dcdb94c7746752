//! The physics substep of several robots at once, in lanes (issue 13).
//!
//! [`RobotLanes`] holds `W` robots' parameters side by side (each lane its own robot:
//! domain randomisation makes them differ) and [`LaneState`] their states as
//! struct-of-arrays; [`RobotLanes::control_tick`] advances all of them with the stages of
//! [`Robot::substep`] in the same order. The equations are the scalar path's own, generic
//! over [`Real`]: the kinematic tree and the ABA ([`crate::dynamics`]), the ground's
//! normal and friction laws ([`Ground::touching_contact`]), the leg spring, soft stops and
//! DC motors ([`crate::actuator`], [`crate::stops`]) and the energy meters
//! ([`crate::energy`]); this module only assembles them for `W` robots, so every lane is
//! bit-identical to the scalar path for its robot.
//!
//! Per-robot branches are masks inside those equations: a contact is evaluated for every
//! lane and blended in where the point touches (or its contact state is not at rest), soft
//! stops where a coordinate is out of range, the motor current's sign crossing where it
//! crosses, friction regimes and the transmission's driving or back-driven slope lane by
//! lane. A stage whose mask is clear in every lane is skipped, as the scalar path skips it.
//!
//! Covered: DC-motor actuation with every ground law. [`RobotLanes::gather`] answers
//! `None` for ideal actuation and for robots whose structure, timing, leg-spring
//! arrangement or ground laws (law, or Hunt–Crossley/Hertz exponents) differ; the caller
//! steps those robots on the scalar path.

use nalgebra::{SVector, Vector2};

use super::{Drive, Robot, RobotState, hip_index, leg_index};
use crate::actuator::{
    ActuationMode, ActuatorParams, CurrentStepper, DriveConstants, HipMotorStep, ImplicitDamper,
    LegMotorPrediction, LegMotorStep, LegSpringForce, LegSpringParams,
};
use crate::dynamics::{AbaWorkspace, Tree};
use crate::energy::{MotorEnergy, Sinks};
use crate::ground::{ContactState, Ground, Touch};
use crate::lane::{Gather, LanePath, Lanes, Real};
use crate::model::RobotParams;
use crate::stops::StopParams;

/// Each lane's parameters of the substep (names as in [`RobotParams`]).
#[derive(Clone, Copy, Debug)]
struct LaneParams<T: Real> {
    h: T,
    gravity: T,
    foot_offset: T,
    hip_length: T,
    body_width: T,
    ground: Ground<T>,
    leg_spring: LegSpringParams<T>,
    stops: StopParams<T>,
    actuators: ActuatorParams<T>,
    /// The hip motor's exact current update over one substep.
    hip_current: CurrentStepper<T>,
    /// The drivetrain's parameter-only quantities for one substep.
    drive_constants: DriveConstants<T>,
}

/// What the substep changes of `W` robots' states, struct-of-arrays (the fields of
/// [`RobotState`], lane `j` robot `j`'s).
#[derive(Clone, Copy, Debug)]
pub struct LaneState<const N: usize, const L: usize, T: Real> {
    q: SVector<T, N>,
    qd: SVector<T, N>,
    hip_current: [T; L],
    leg_current: [T; L],
    rotor_angle: [T; L],
    rotor_speed: [T; L],
    hip_acceleration: [T; L],
    contact: [ContactState<T>; L],
    body_contact: [ContactState<T>; 2],
    hip_contact: [ContactState<T>; L],
    time: T,
    hip_energy: [MotorEnergy<T>; L],
    leg_energy: [MotorEnergy<T>; L],
    sinks: Sinks<T>,
}

/// `W` robots of one structure and timing, their parameters in lanes.
#[derive(Clone, Debug)]
pub struct RobotLanes<const N: usize, const L: usize, T: Real> {
    tree: Tree<N, T>,
    p: LaneParams<T>,
    substeps_per_tick: usize,
}

impl<const N: usize, const L: usize, const W: usize> RobotLanes<N, L, Lanes<W>> {
    /// `robots` side by side, or `None` when the lane path does not cover them (see the
    /// module docs): not all DC-motor driven, timings, tree structures or leg-spring
    /// arrangements that differ, or ground laws that differ in kind or exponents.
    pub fn gather(robots: [&Robot<N, L>; W]) -> Option<Self> {
        let first = robots[0];
        if robots.iter().any(|r| {
            r.params.actuators.mode != ActuationMode::DcMotor
                || r.params.timing != first.params.timing
                || r.substeps_per_tick != first.substeps_per_tick
        }) {
            return None;
        }
        let params = robots.map(|r| &r.params);
        let at = |f: fn(&RobotParams) -> f64| Lanes(params.map(f));
        let p = LaneParams {
            h: at(|p| p.timing.substep),
            gravity: at(|p| p.gravity.0),
            foot_offset: at(|p| p.leg.foot_offset),
            hip_length: at(|p| p.hip.length),
            body_width: at(|p| p.body.width),
            ground: Ground::gather(params.map(|p| &p.ground))?,
            leg_spring: LegSpringParams::gather(params.map(|p| &p.leg_spring))?,
            stops: StopParams::gather(params.map(|p| &p.stops)),
            actuators: ActuatorParams::gather(params.map(|p| &p.actuators))?,
            hip_current: CurrentStepper::gather(robots.map(|r| &r.hip_current)),
            drive_constants: DriveConstants::gather(robots.map(|r| &r.drive_constants)),
        };
        Some(Self {
            tree: Tree::gather(robots.map(|r| &r.tree))?,
            p,
            substeps_per_tick: first.substeps_per_tick,
        })
    }

    /// The states of `W` robots, lane `j` holding `states[j]`.
    pub fn gather_states(states: [&RobotState<N, L>; W]) -> LaneState<N, L, Lanes<W>> {
        let at = |f: &dyn Fn(&RobotState<N, L>) -> f64| Lanes(states.map(f));
        LaneState {
            q: SVector::from_fn(|i, _| at(&|s| s.q[i])),
            qd: SVector::from_fn(|i, _| at(&|s| s.qd[i])),
            hip_current: std::array::from_fn(|k| at(&|s| s.hip_current[k])),
            leg_current: std::array::from_fn(|k| at(&|s| s.leg_current[k])),
            rotor_angle: std::array::from_fn(|k| at(&|s| s.rotor_angle[k])),
            rotor_speed: std::array::from_fn(|k| at(&|s| s.rotor_speed[k])),
            hip_acceleration: std::array::from_fn(|k| at(&|s| s.hip_acceleration[k])),
            contact: std::array::from_fn(|k| ContactState::gather(states.map(|s| &s.contact[k]))),
            body_contact: std::array::from_fn(|e| {
                ContactState::gather(states.map(|s| &s.body_contact[e]))
            }),
            hip_contact: std::array::from_fn(|k| {
                ContactState::gather(states.map(|s| &s.hip_contact[k]))
            }),
            time: at(&|s| s.time),
            hip_energy: std::array::from_fn(|k| {
                MotorEnergy::gather(states.map(|s| &s.energy.hip[k]))
            }),
            leg_energy: std::array::from_fn(|k| {
                MotorEnergy::gather(states.map(|s| &s.energy.leg[k]))
            }),
            sinks: Sinks::gather(states.map(|s| &s.energy.sinks)),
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
                s.contact[k] = lanes.contact[k].lane(j);
                s.hip_contact[k] = lanes.hip_contact[k].lane(j);
                s.energy.hip[k] = lanes.hip_energy[k].lane(j);
                s.energy.leg[k] = lanes.leg_energy[k].lane(j);
            }
            for e in 0..2 {
                s.body_contact[e] = lanes.body_contact[e].lane(j);
            }
            s.time = lanes.time.0[j];
            s.energy.sinks = lanes.sinks.lane(j);
        }
    }

    /// The saturated drives of `W` robots, in lanes.
    pub fn gather_drives(drives: [&Drive<L>; W]) -> Drive<L, Lanes<W>> {
        Drive {
            hip: std::array::from_fn(|k| Lanes(drives.map(|d| d.hip[k]))),
            leg: std::array::from_fn(|k| Lanes(drives.map(|d| d.leg[k]))),
        }
    }
}

/// One leg's record of a substep, for metering (the scalar path's `LegSubstep` with
/// `DcLeg`).
#[derive(Clone, Copy, Debug, Default)]
struct LaneLeg<T: Real> {
    /// `(sin, cos)` of the leg angle.
    trig: (T, T),
    foot: Touch<T>,
    /// The hip's lower end: its offset from the body's centre of mass, and its contact.
    hip_end: (Vector2<T>, Touch<T>),
    /// Nut position and speed.
    nut: (T, T),
    spring: LegSpringForce<T>,
    hip_stop_damping: T,
    leg_stop_damping: T,
    hip_stop_implicit: T,
    leg_stop_implicit: T,
    damper: ImplicitDamper<T>,
    hip: HipMotorStep<T>,
    prediction: LegMotorPrediction<T>,
    leg: LegMotorStep<T>,
}

impl<const N: usize, const L: usize, T: Real> RobotLanes<N, L, T> {
    /// One control tick of every lane: `drive` (saturated, per lane) held over the
    /// substeps, as [`Robot::control_tick`] after saturation.
    #[inline(always)]
    pub fn control_tick(&self, state: &mut LaneState<N, L, T>, drive: &Drive<L, T>) {
        self.control_ticks(state, drive, 1, &|| true);
    }

    /// `ticks` control ticks of every lane under one `drive` (an env step's), as many
    /// [`control_tick`](Self::control_tick)s, the same bits; `keep_going` is asked before
    /// each tick, and the call stops (returning `false`) at the first `false`, leaving
    /// `state` part-way through the step (the batch then discards it).
    #[inline(always)]
    pub fn control_ticks(
        &self,
        state: &mut LaneState<N, L, T>,
        drive: &Drive<L, T>,
        ticks: usize,
        keep_going: &dyn Fn() -> bool,
    ) -> bool {
        // The ABA's workspace and the legs' records: each substep writes every field it
        // reads before reading it, so one set serves all the ticks. Built per tick, they
        // were assembled on the stack and copied into place, ~1 % of a batch step.
        let mut aba = AbaWorkspace::new();
        let mut legs = [LaneLeg::<T>::default(); L];
        for _ in 0..ticks {
            if !keep_going() {
                return false;
            }
            for _ in 0..self.substeps_per_tick {
                self.substep(state, drive, &mut aba, &mut legs);
            }
        }
        true
    }

    /// The stages of [`Robot::substep`] (DC motors) for every lane.
    #[inline(always)]
    fn substep(
        &self,
        state: &mut LaneState<N, L, T>,
        drive: &Drive<L, T>,
        aba: &mut AbaWorkspace<N, T>,
        legs: &mut [LaneLeg<T>; L],
    ) {
        let h = self.p.h;
        let mut tau = SVector::<T, N>::zeros();
        for (k, leg) in legs.iter_mut().enumerate() {
            (leg.foot, leg.trig) = self.foot_contact(state, k, &mut tau);
        }
        // (sin, cos) of the body angle: the beam's ends and the floating base's rotation.
        let base_trig = state.q[2].sin_cos();
        let beam_ends = self.beam_contact(state, base_trig, &mut tau);
        for (k, leg) in legs.iter_mut().enumerate() {
            leg.hip_end = self.hip_contact(state, k, leg.trig, &mut tau);
        }
        let mut implicit_damping = SVector::<T, N>::zeros();
        for (k, leg) in legs.iter_mut().enumerate() {
            self.passive(state, k, leg, &mut tau, &mut implicit_damping);
        }
        for (k, leg) in legs.iter_mut().enumerate() {
            self.advance_motors(state, drive, k, leg, &mut tau);
            self.leg_damper(state, k, leg, &mut tau, &mut implicit_damping);
        }
        let qdd = self.tree.forward_dynamics_in(
            aba,
            &state.q,
            &state.qd,
            &tau,
            &implicit_damping,
            self.p.gravity,
            base_trig,
        );
        for (k, leg) in legs.iter_mut().enumerate() {
            let (hi, li) = (hip_index(k), leg_index(k));
            leg.hip_stop_damping -= leg.hip_stop_implicit * qdd[hi];
            leg.leg_stop_damping -= leg.leg_stop_implicit * qdd[li];
            leg.spring.damper = leg.damper.force(qdd[li]);
            leg.spring.series = leg.spring.elastic + leg.spring.damper;
            self.finish_leg_motor(state, k, leg);
        }
        let qd_next = state.qd + qdd * h;
        let qd_mid = (state.qd + qd_next) * T::splat(0.5);
        self.meter(state, legs, &beam_ends, &qd_mid);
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

    /// `tau[i] += f` in the lanes of `mask` (elsewhere `tau[i]` keeps its bits, `-0.0`
    /// included, as the scalar path leaves it).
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
    ) -> (Touch<T>, (T, T)) {
        let (hi, li) = (hip_index(k), leg_index(k));
        let trig = (state.q[2] + state.q[hi]).sin_cos();
        let [_, y, vx, vy] = self.foot(&state.q, &state.qd, k, trig);
        let c = self
            .p
            .ground
            .touching_contact(y, vx, vy, &mut state.contact[k], self.p.h);
        if T::any(c.touching) {
            let (sa, ca) = trig;
            let f = c.force;
            let r = self.p.foot_offset + state.q[li];
            let moment = r * (ca * f.tangential + sa * f.normal);
            let m = c.touching;
            Self::add_where(tau, 0, m, f.tangential);
            Self::add_where(tau, 1, m, f.normal);
            Self::add_where(tau, 2, m, moment);
            Self::add_where(tau, hi, m, moment);
            Self::add_where(tau, li, m, sa * f.tangential - ca * f.normal);
        }
        (c, trig)
    }

    /// The contact of a point at `offset` from the body's centre of mass, on a body
    /// turning at `omega` (`Robot::point_contact`), its force added to the base
    /// coordinates of `tau`; returns the force's moment about the centre of mass.
    #[inline(always)]
    fn point_contact(
        &self,
        q: &SVector<T, N>,
        qd: &SVector<T, N>,
        offset: Vector2<T>,
        omega: T,
        contact: &mut ContactState<T>,
        tau: &mut SVector<T, N>,
    ) -> (Touch<T>, T) {
        let y = q[1] + offset.y;
        let vx = qd[0] - omega * offset.y;
        let vy = qd[1] + omega * offset.x;
        let c = self.p.ground.touching_contact(y, vx, vy, contact, self.p.h);
        let f = c.force;
        let moment = offset.x * f.normal - offset.y * f.tangential;
        if T::any(c.touching) {
            Self::add_where(tau, 0, c.touching, f.tangential);
            Self::add_where(tau, 1, c.touching, f.normal);
        }
        (c, moment)
    }

    /// `Robot::beam_contact_forces`: each end's offset and contact, each built where it
    /// is returned (an array `map` built them on the stack and copied them out, ~1 % of a
    /// lane substep).
    #[inline(always)]
    fn beam_contact(
        &self,
        state: &mut LaneState<N, L, T>,
        trig: (T, T),
        tau: &mut SVector<T, N>,
    ) -> [(Vector2<T>, Touch<T>); 2] {
        let half = T::splat(0.5) * self.p.body_width;
        let [back, front] = &mut state.body_contact;
        let (q, qd) = (&state.q, &state.qd);
        [
            self.beam_end(q, qd, -half, trig, back, tau),
            self.beam_end(q, qd, half, trig, front, tau),
        ]
    }

    /// The beam's end at `d` along it from the centre of mass, the body turned by
    /// `(sin, cos)`: its offset and contact, the contact's moment added to `tau`.
    #[inline(always)]
    fn beam_end(
        &self,
        q: &SVector<T, N>,
        qd: &SVector<T, N>,
        d: T,
        (sp, cp): (T, T),
        contact: &mut ContactState<T>,
        tau: &mut SVector<T, N>,
    ) -> (Vector2<T>, Touch<T>) {
        let offset = Vector2::new(d * cp, d * sp);
        let (c, moment) = self.point_contact(q, qd, offset, qd[2], contact, tau);
        if T::any(c.touching) {
            Self::add_where(tau, 2, c.touching, moment);
        }
        (offset, c)
    }

    /// `Robot::hip_contact_forces`: the hip's lower end's offset and contact.
    #[inline(always)]
    fn hip_contact(
        &self,
        state: &mut LaneState<N, L, T>,
        k: usize,
        (sa, ca): (T, T),
        tau: &mut SVector<T, N>,
    ) -> (Vector2<T>, Touch<T>) {
        let hi = hip_index(k);
        let length = self.p.hip_length;
        let offset = Vector2::new(length * sa, -length * ca);
        let omega = state.qd[2] + state.qd[hi];
        let contact = &mut state.hip_contact[k];
        let (c, moment) = self.point_contact(&state.q, &state.qd, offset, omega, contact, tau);
        if T::any(c.touching) {
            Self::add_where(tau, 2, c.touching, moment);
            Self::add_where(tau, hi, c.touching, moment);
        }
        (offset, c)
    }

    /// `Robot::passive_forces` (DC motors: the nut from the rotor angle).
    #[inline(always)]
    fn passive(
        &self,
        state: &LaneState<N, L, T>,
        k: usize,
        leg: &mut LaneLeg<T>,
        tau: &mut SVector<T, N>,
        implicit_damping: &mut SVector<T, N>,
    ) {
        let p = &self.p;
        let (hi, li) = (hip_index(k), leg_index(k));
        let (l, ld) = (state.q[li], state.qd[li]);
        let rho = p.drive_constants.rho;
        let (s, sd) = (rho * state.rotor_angle[k], rho * state.rotor_speed[k]);
        let spring = p.leg_spring.forces(l, ld, s, sd);
        let hip_stop = p.stops.force(state.q[hi], state.qd[hi], p.stops.hip);
        let leg_stop = p.stops.force(l, ld, p.stops.leg);
        tau[hi] += hip_stop.force;
        tau[li] += spring.elastic + spring.parallel + leg_stop.force;
        leg.hip_stop_implicit = p.h * hip_stop.rate;
        leg.leg_stop_implicit = p.h * leg_stop.rate;
        implicit_damping[hi] = leg.hip_stop_implicit;
        implicit_damping[li] = leg.leg_stop_implicit;
        leg.nut = (s, sd);
        leg.spring = spring;
        leg.hip_stop_damping = hip_stop.damping;
        leg.leg_stop_damping = leg_stop.damping;
    }

    /// `Robot::leg_damper` with `DcMotors`' nut response.
    #[inline(always)]
    fn leg_damper(
        &self,
        state: &LaneState<N, L, T>,
        k: usize,
        leg: &mut LaneLeg<T>,
        tau: &mut SVector<T, N>,
        implicit_damping: &mut SVector<T, N>,
    ) {
        let li = leg_index(k);
        let prediction = &leg.prediction;
        let damper = self.p.leg_spring.implicit_damper(
            state.qd[li],
            prediction.nut_speed_next(leg.spring.elastic),
            prediction.nut_compliance(),
            self.p.h,
        );
        tau[li] += damper.held;
        implicit_damping[li] += damper.implicit;
        leg.damper = damper;
    }

    /// `DcMotors::advance`: the hip motor's exact current update through the gear, the
    /// nut stop, the leg motor and rotor's implicit midpoint solve predicted.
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
        let (a, h) = (&p.actuators, p.h);
        let hi = hip_index(k);
        let hip = a.advance_hip(
            &p.hip_current,
            &p.drive_constants,
            state.hip_current[k],
            drive.hip[k],
            state.qd[hi],
            state.qd[hi] + T::splat(0.5) * h * state.hip_acceleration[k],
            h,
        );
        state.hip_current[k] = hip.current.end;
        tau[hi] += hip.joint_torque + hip.viscous_torque;

        let (s, sd) = leg.nut;
        let nut_stop = p.stops.force(s, sd, p.stops.nut);
        leg.prediction = a.predict_leg(
            &p.drive_constants,
            state.leg_current[k],
            drive.leg[k],
            state.rotor_speed[k],
            leg.spring.series,
            sd,
            &nut_stop,
        );
        leg.hip = hip;
    }

    /// `DcMotors::finish`: the leg motor's substep closed with the series force.
    #[inline(always)]
    fn finish_leg_motor(&self, state: &mut LaneState<N, L, T>, k: usize, leg: &mut LaneLeg<T>) {
        let step = leg.prediction.finish(leg.spring.series);
        state.leg_current[k] = step.current_next;
        state.rotor_speed[k] = step.rotor_speed_next;
        state.rotor_angle[k] += self.p.h * step.rotor_speed_mid();
        leg.leg = step;
    }

    /// The work of a contact force at mid-step velocity `(vx, vy)`, where it touches
    /// (`Robot::meter`'s contact terms).
    #[inline(always)]
    fn meter_contact(sinks: &mut Sinks<T>, c: &Touch<T>, vx: T, vy: T, h: T) {
        if T::any(c.touching) {
            let (m, f) = (c.touching, c.force);
            let normal_work = f.normal * vy * h;
            let (gna, gne) = (sinks.ground_normal_absorbed, sinks.ground_normal_exchanged);
            sinks.ground_normal_absorbed = T::select(m, gna - normal_work, gna);
            sinks.ground_normal_exchanged = T::select(m, gne + normal_work.abs(), gne);
            let fa = sinks.friction_absorbed;
            sinks.friction_absorbed = T::select(m, fa - f.tangential * vx * h, fa);
        }
    }

    /// `Robot::meter` with `DcMotors`' rotor and joint sides, in the same order.
    #[inline(always)]
    fn meter(
        &self,
        state: &mut LaneState<N, L, T>,
        legs: &[LaneLeg<T>; L],
        beam_ends: &[(Vector2<T>, Touch<T>); 2],
        qd_mid: &SVector<T, N>,
    ) {
        let p = &self.p;
        let (a, h) = (&p.actuators, p.h);
        let point = |sinks: &mut Sinks<T>, (offset, c): &(Vector2<T>, Touch<T>), omega: T| {
            let vx = qd_mid[0] - omega * offset.y;
            let vy = qd_mid[1] + omega * offset.x;
            Self::meter_contact(sinks, c, vx, vy, h);
        };
        for end in beam_ends {
            point(&mut state.sinks, end, qd_mid[2]);
        }
        for (k, leg) in legs.iter().enumerate() {
            point(
                &mut state.sinks,
                &leg.hip_end,
                qd_mid[2] + qd_mid[hip_index(k)],
            );
        }
        for (k, leg) in legs.iter().enumerate() {
            // DcMotors::meter_rotor.
            let hip = &leg.hip;
            state.hip_energy[k].meter_dc(
                hip.voltage,
                &hip.current,
                hip.rotor_speed,
                a.hip_motor.torque_constant,
            );
            state.sinks.meter_hip_motor(&a.hip_motor, hip);
            state.sinks.meter_leg_rotor(
                &a.leg_motor,
                p.drive_constants.rho,
                &leg.leg,
                leg.spring.series,
                leg.spring.damper,
                h,
            );
            state.leg_energy[k].meter_dc_midpoint(
                leg.leg.voltage,
                leg.leg.current_mid,
                leg.leg.rotor_speed_mid(),
                a.leg_motor.torque_constant,
                h,
            );
        }
        for (k, leg) in legs.iter().enumerate() {
            let (hi, li) = (hip_index(k), leg_index(k));
            let sinks = &mut state.sinks;
            if T::any(leg.foot.touching) {
                let [_, _, vx, vy] = self.foot(&state.q, qd_mid, k, leg.trig);
                Self::meter_contact(sinks, &leg.foot, vx, vy, h);
            }
            sinks.leg_damper -= leg.spring.damper * qd_mid[li] * h;
            sinks.stops -=
                (leg.hip_stop_damping * qd_mid[hi] + leg.leg_stop_damping * qd_mid[li]) * h;
            sinks.meter_hip_joint(&leg.hip, qd_mid[hi], h);
        }
    }
}

impl<const N: usize, const L: usize, const W: usize> RobotLanes<N, L, Lanes<W>> {
    /// [`control_ticks`](Self::control_ticks) compiled for the instruction set `path`
    /// (falling back to the baseline build when the CPU lacks it). The results are the
    /// same bits on every path.
    pub fn control_ticks_on(
        &self,
        path: LanePath,
        state: &mut LaneState<N, L, Lanes<W>>,
        drive: &Drive<L, Lanes<W>>,
        ticks: usize,
        keep_going: &dyn Fn() -> bool,
    ) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            if path == LanePath::Avx512 && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F, checked on the line above.
                return unsafe { x86::control_ticks_avx512(self, state, drive, ticks, keep_going) };
            }
            if path != LanePath::Baseline && std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked on the line above.
                return unsafe { x86::control_ticks_avx2(self, state, drive, ticks, keep_going) };
            }
        }
        let _ = path;
        self.control_ticks(state, drive, ticks, keep_going)
    }
}

/// The lane kernel compiled with AVX2 or AVX-512 enabled: the same code, so the compiler
/// may use 256- or 512-bit registers for the lane loops. Only instruction selection
/// changes; Rust does not contract `a * b + c` into an FMA, so the rounding is the same.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Drive, LaneState, Lanes, RobotLanes};

    #[target_feature(enable = "avx2")]
    pub(super) fn control_ticks_avx2<const N: usize, const L: usize, const W: usize>(
        lanes: &RobotLanes<N, L, Lanes<W>>,
        state: &mut LaneState<N, L, Lanes<W>>,
        drive: &Drive<L, Lanes<W>>,
        ticks: usize,
        keep_going: &dyn Fn() -> bool,
    ) -> bool {
        lanes.control_ticks(state, drive, ticks, keep_going)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn control_ticks_avx512<const N: usize, const L: usize, const W: usize>(
        lanes: &RobotLanes<N, L, Lanes<W>>,
        state: &mut LaneState<N, L, Lanes<W>>,
        drive: &Drive<L, Lanes<W>>,
        ticks: usize,
        keep_going: &dyn Fn() -> bool,
    ) -> bool {
        lanes.control_ticks(state, drive, ticks, keep_going)
    }
}
