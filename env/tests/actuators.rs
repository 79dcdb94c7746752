//! DC motor and ball-screw checks against the datasheet (SPEC §3.1–3.2, thesis Table 4.1).

use stance_env::actuator::{ActuatorParams, BallScrewParams, DcMotorParams, DriveConstants};

/// Free-shaft motor at constant voltage: exact current update, semi-implicit rotor.
fn spin_up(motor: &DcMotorParams, v: f64, h: f64, t: f64) -> (f64, f64) {
    let (mut i, mut w) = (0.0, 0.0);
    for _ in 0..(t / h) as usize {
        let step = motor.advance_current(i, v, w, h);
        i = step.end;
        let torque = motor.torque_constant * step.integral / h - motor.viscous_friction * w;
        w += h * torque / motor.rotor_inertia;
        assert!(w.is_finite() && i.is_finite());
    }
    (i, w)
}

#[test]
fn no_load_speed_is_5900_rpm_at_24_v() {
    let motor = DcMotorParams::default();
    let (_, w) = spin_up(&motor, 24.0, 1e-5, 0.2);
    let rpm = w * 60.0 / std::f64::consts::TAU;
    assert!(
        (rpm - 5900.0).abs() < 0.02 * 5900.0,
        "no-load speed {rpm} rpm"
    );
    assert!((motor.no_load_speed(24.0) - w).abs() < 1e-3 * w);
}

#[test]
fn stall_torque_is_k_times_24_over_r() {
    let motor = DcMotorParams::default();
    let mut i = 0.0;
    for _ in 0..1000 {
        i = motor.advance_current(i, 24.0, 0.0, 1e-5).end; // locked rotor
    }
    let torque = motor.torque_constant * i;
    assert!(
        (torque - 0.0385 * 24.0 / 1.63).abs() < 1e-6,
        "stall torque {torque}"
    );
    assert!((motor.stall_torque(24.0) - torque).abs() < 1e-6);
}

#[test]
fn current_step_response_has_time_constant_l_over_r() {
    let motor = DcMotorParams::default();
    let tau = 0.27e-3 / 1.63;
    let h = tau / 100.0;
    let final_current = 24.0 / 1.63;
    let mut i = 0.0;
    let mut t = 0.0;
    while i < (1.0 - (-1.0f64).exp()) * final_current {
        i = motor.advance_current(i, 24.0, 0.0, h).end;
        t += h;
    }
    assert!(
        (t - tau).abs() < 0.02 * tau,
        "63 % rise after {t} s, L/R = {tau} s"
    );
}

#[test]
fn motor_is_stable_with_a_1_ms_step() {
    let motor = DcMotorParams::default();
    let (i, w) = spin_up(&motor, 24.0, 1e-3, 0.5);
    assert!(
        (w - motor.no_load_speed(24.0)).abs() < 0.01 * w,
        "settles at {w}"
    );
    assert!(i.abs() < 1.0);
}

/// Rotor speed after 50 ms holding a static load `force` on the nut with motor torque `torque`.
fn nut_speed(screw: &BallScrewParams, force: f64, torque: f64) -> f64 {
    let (inertia, h) = (4.1e-6, 1e-6);
    let actuators = ActuatorParams {
        leg_screw: *screw,
        ..ActuatorParams::default()
    };
    let drive = DriveConstants::new(&actuators, h);
    let mut w: f64 = 0.0;
    for _ in 0..50_000 {
        let sd = screw.rho() * w;
        w += h * (torque - drive.counter_torque(force, sd)) / inertia;
    }
    screw.rho() * w
}

#[test]
fn holding_a_static_load_needs_a_torque_between_rho_f_e_and_rho_f_over_e() {
    let screw = BallScrewParams::default();
    let (force, rho, e) = (268.0, screw.rho(), 0.9);
    // Inside the band the nut barely creeps; outside, it runs away.
    for torque in [rho * force * e * 1.01, rho * force, rho * force / e * 0.99] {
        let v = nut_speed(&screw, force, torque);
        assert!(v.abs() < 1e-3, "torque {torque}: nut creeps at {v} m/s");
    }
    assert!(
        nut_speed(&screw, force, rho * force * e * 0.9) < -0.01,
        "below rho F e the load back-drives"
    );
    assert!(
        nut_speed(&screw, force, rho * force / e * 1.1) > 0.01,
        "above rho F / e the motor drives"
    );
}
