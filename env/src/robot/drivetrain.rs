//! The two drivetrains (SPEC §3): DC motors behind their transmissions, or ideal efforts.
//! The actuation mode is matched once per control tick; the substep is monomorphised over
//! the drivetrain, so neither path re-tests the mode.

use nalgebra::SVector;

use super::{Drive, PassiveForces, Robot, RobotState};
use crate::actuator::{HipMotorStep, LegMotorPrediction, LegMotorStep};
use crate::energy::EnergyMeters;
use crate::model::{hip_index, leg_index};

/// How the joints of a robot are driven over one substep.
pub(super) trait Drivetrain {
    /// What one leg's actuators did over a substep, kept for metering.
    type Leg: Copy + Default;

    /// Nut position and speed of leg `k` (m, m/s).
    fn nut<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
        k: usize,
    ) -> (f64, f64);

    /// Advances leg `k`'s actuators over the substep as far as the rigid bodies' solve
    /// needs, and adds their joint efforts to `tau`.
    fn advance<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        state: &mut RobotState<N, L>,
        drive: &Drive<L>,
        k: usize,
        passive: &PassiveForces,
        tau: &mut SVector<f64, N>,
    ) -> Self::Leg;

    /// The nut's predicted end-of-substep speed with the series spring's force `elastic`
    /// (N) and no damper, and how much it falls per newton of damper force (m/s, m/s/N;
    /// see [`implicit_damper`]).
    ///
    /// [`implicit_damper`]: crate::actuator::LegSpringParams::implicit_damper
    fn nut_response(leg: &Self::Leg, elastic: f64) -> (f64, f64);

    /// Closes leg `k`'s substep once the leg's series force `series_force` (N) is known.
    fn finish<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        state: &mut RobotState<N, L>,
        k: usize,
        leg: &mut Self::Leg,
        series_force: f64,
    );

    /// Meters what needs no body velocity: electrical flows and the rotor side.
    fn meter_rotor<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        meters: &mut EnergyMeters<L>,
        k: usize,
        passive: &PassiveForces,
        leg: &Self::Leg,
    );

    /// Meters the joint side at the mid-step velocity `qd_mid`.
    fn meter_joint<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        meters: &mut EnergyMeters<L>,
        k: usize,
        leg: &Self::Leg,
        qd_mid: &SVector<f64, N>,
    );
}

/// Voltages to brushed DC motors: the hip through the harmonic drive (rotor inertia is
/// armature in `H`), the leg through the ball screw pushing the series spring.
pub(super) struct DcMotors;

/// One leg's motors over a substep.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct DcLeg {
    hip: HipMotorStep,
    prediction: LegMotorPrediction,
    leg: LegMotorStep,
}

impl Drivetrain for DcMotors {
    type Leg = DcLeg;

    #[inline]
    fn nut<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        state: &RobotState<N, L>,
        k: usize,
    ) -> (f64, f64) {
        let rho = robot.drive_constants.rho;
        (rho * state.rotor_angle[k], rho * state.rotor_speed[k])
    }

    #[inline]
    fn advance<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        state: &mut RobotState<N, L>,
        drive: &Drive<L>,
        k: usize,
        passive: &PassiveForces,
        tau: &mut SVector<f64, N>,
    ) -> DcLeg {
        let p = &robot.params;
        let a = &p.actuators;
        let h = p.timing.substep;
        let hi = hip_index(k);
        let hip = a.advance_hip(
            &robot.hip_current,
            &robot.drive_constants,
            state.hip_current[k],
            drive.hip[k],
            state.qd[hi],
            state.qd[hi] + 0.5 * h * state.hip_acceleration[k],
            h,
        );
        state.hip_current[k] = hip.current.end;
        tau[hi] += hip.joint_torque + hip.viscous_torque;

        let (s, sd) = passive.nut;
        let nut_stop = p.stops.force(s, sd, p.stops.nut);
        let prediction = a.predict_leg(
            &robot.drive_constants,
            state.leg_current[k],
            drive.leg[k],
            state.rotor_speed[k],
            passive.spring.series,
            sd,
            &nut_stop,
        );
        DcLeg {
            hip,
            prediction,
            leg: LegMotorStep::default(),
        }
    }

    #[inline]
    fn nut_response(leg: &DcLeg, elastic: f64) -> (f64, f64) {
        let prediction = &leg.prediction;
        (
            prediction.nut_speed_next(elastic),
            prediction.nut_compliance(),
        )
    }

    #[inline]
    fn finish<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        state: &mut RobotState<N, L>,
        k: usize,
        leg: &mut DcLeg,
        series_force: f64,
    ) {
        leg.leg = leg.prediction.finish(series_force);
        state.leg_current[k] = leg.leg.current_next;
        state.rotor_speed[k] = leg.leg.rotor_speed_next;
        state.rotor_angle[k] += robot.params.timing.substep * leg.leg.rotor_speed_mid();
    }

    #[inline]
    fn meter_rotor<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        meters: &mut EnergyMeters<L>,
        k: usize,
        passive: &PassiveForces,
        leg: &DcLeg,
    ) {
        let a = &robot.params.actuators;
        let DcLeg { hip, leg, .. } = leg;
        meters.hip[k].meter_dc(
            hip.voltage,
            &hip.current,
            hip.rotor_speed,
            a.hip_motor.torque_constant,
        );
        meters.sinks.meter_hip_motor(&a.hip_motor, hip);
        meters.sinks.meter_leg_rotor(
            &a.leg_motor,
            robot.drive_constants.rho,
            leg,
            passive.spring.series,
            passive.spring.damper,
            robot.params.timing.substep,
        );
        meters.leg[k].meter_dc_midpoint(
            leg.voltage,
            leg.current_mid,
            leg.rotor_speed_mid(),
            a.leg_motor.torque_constant,
            robot.params.timing.substep,
        );
    }

    #[inline]
    fn meter_joint<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        meters: &mut EnergyMeters<L>,
        k: usize,
        leg: &DcLeg,
        qd_mid: &SVector<f64, N>,
    ) {
        meters
            .sinks
            .meter_hip_joint(&leg.hip, qd_mid[hip_index(k)], robot.params.timing.substep);
    }
}

/// Joint efforts directly (SPEC §3.4): hip torque and leg force, energy mechanical only.
pub(super) struct IdealEfforts;

/// One leg's ideal efforts over a substep (N·m, N).
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct IdealLeg {
    hip_torque: f64,
    leg_force: f64,
}

impl Drivetrain for IdealEfforts {
    type Leg = IdealLeg;

    #[inline]
    fn nut<const N: usize, const L: usize>(
        _robot: &Robot<N, L>,
        _state: &RobotState<N, L>,
        _k: usize,
    ) -> (f64, f64) {
        (0.0, 0.0)
    }

    #[inline]
    fn advance<const N: usize, const L: usize>(
        _robot: &Robot<N, L>,
        _state: &mut RobotState<N, L>,
        drive: &Drive<L>,
        k: usize,
        _passive: &PassiveForces,
        tau: &mut SVector<f64, N>,
    ) -> IdealLeg {
        tau[hip_index(k)] += drive.hip[k];
        tau[leg_index(k)] += drive.leg[k];
        IdealLeg {
            hip_torque: drive.hip[k],
            leg_force: drive.leg[k],
        }
    }

    /// No nut: the damper acts between hip and leg.
    #[inline]
    fn nut_response(_leg: &IdealLeg, _elastic: f64) -> (f64, f64) {
        (0.0, 0.0)
    }

    #[inline]
    fn finish<const N: usize, const L: usize>(
        _robot: &Robot<N, L>,
        _state: &mut RobotState<N, L>,
        _k: usize,
        _leg: &mut IdealLeg,
        _series_force: f64,
    ) {
    }

    #[inline]
    fn meter_rotor<const N: usize, const L: usize>(
        _robot: &Robot<N, L>,
        _meters: &mut EnergyMeters<L>,
        _k: usize,
        _passive: &PassiveForces,
        _leg: &IdealLeg,
    ) {
    }

    #[inline]
    fn meter_joint<const N: usize, const L: usize>(
        robot: &Robot<N, L>,
        meters: &mut EnergyMeters<L>,
        k: usize,
        leg: &IdealLeg,
        qd_mid: &SVector<f64, N>,
    ) {
        let h = robot.params.timing.substep;
        let hip_work = leg.hip_torque * qd_mid[hip_index(k)] * h;
        let leg_work = leg.leg_force * qd_mid[leg_index(k)] * h;
        meters.hip[k].meter_ideal(hip_work);
        meters.leg[k].meter_ideal(leg_work);
    }
}
