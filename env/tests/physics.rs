//! Physics checks of the whole robot (SPEC §3–§6): conservation, convergence, the ledger,
//! back-driving, and parameter validation.

use nalgebra::SVector;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::ground::{CoulombParams, FrictionModel, Ground, GroundPreset, NormalModel};
use stance_env::{Biped, Drive, Error, Hopper, Robot, RobotParams};

/// A hopper dropped from 0.6 m with some tilt and forward speed.
fn dropped<const N: usize, const L: usize>(robot: &Robot<N, L>) -> stance_env::RobotState<N, L> {
    let mut q = SVector::<f64, N>::zeros();
    let mut qd = SVector::<f64, N>::zeros();
    q[1] = 0.6;
    q[2] = 0.05;
    qd[0] = 0.3;
    for k in 0..L {
        q[3 + 2 * k] = 0.1 * (k as f64 * 2.0 - 1.0);
    }
    robot.state_at(q, qd)
}

#[test]
fn conservative_machine_keeps_its_energy_over_10_s() {
    // Motors disconnected (ideal, zero effort), every damper zero, elastic frictionless ground.
    let mut p = RobotParams::default();
    p.actuators.mode = ActuationMode::Ideal;
    p.leg_spring.damping = 0.0;
    p.stops.damping = 0.0;
    p.ground = Ground {
        normal: NormalModel::HERTZ,
        friction: FrictionModel::Coulomb(CoulombParams {
            mu_c: 0.0,
            sigma: 0.0,
            v_reg: 0.05,
        }),
    };
    let robot = Hopper::new(p).unwrap();
    // Upright, moving forward at 0.5 m/s: on frictionless ground it bounces without tipping.
    let mut state = robot.state_at(
        SVector::from([0.0, 0.6, 0.0, 0.0, 0.0]),
        SVector::from([0.5, 0.0, 0.0, 0.0, 0.0]),
    );
    let e0 = robot.stored_energy(&state).total();
    let mut contacts = 0;
    let mut was_in_contact = false;
    let mut worst: f64 = 0.0;
    for _ in 0..1000 {
        robot.step(&mut state, &Drive::default());
        let e = robot.stored_energy(&state).total();
        worst = worst.max((e - e0).abs() / e0.abs());
        let in_contact = robot.foot(&state, 0).position.y < 0.0;
        contacts += (in_contact && !was_in_contact) as usize;
        was_in_contact = in_contact;
    }
    assert!(contacts >= 3, "only {contacts} bounces");
    assert!(worst < 0.005, "energy drifted by {:.3} %", worst * 100.0);
}

fn drop_and_bounce(substep: f64) -> SVector<f64, 5> {
    let mut p = RobotParams::default();
    p.timing.substep = substep;
    let robot = Hopper::new(p).unwrap();
    let mut state = dropped(&robot);
    for _ in 0..100 {
        robot.step(&mut state, &Drive::default());
    }
    state.q
}

#[test]
fn drop_and_bounce_converges_as_the_step_shrinks() {
    // 1 s with the default ground (Hunt–Crossley + Bliman–Sorine) and idle DC motors.
    let q1 = drop_and_bounce(1e-4);
    let q2 = drop_and_bounce(5e-5);
    let q4 = drop_and_bounce(2.5e-5);
    let e1 = (q1 - q2).norm();
    let e2 = (q2 - q4).norm();
    // Stated tolerance: h and h/2 agree to 5 mm / 5 mrad in every coordinate…
    assert!(
        (q1 - q2).amax() < 5e-3,
        "h vs h/2 differ by {:e}",
        (q1 - q2).amax()
    );
    // …and the difference shrinks with h (first order: about halves).
    assert!(e2 < 0.75 * e1, "no convergence: {e1:e} then {e2:e}");
}

/// Random bounded voltages held for 50 ms each, or (`bang_bang`) ±24 V switched every
/// 10 ms, for 10 s from a drop; returns the ledger closure against the mechanical flow.
fn ledger_closure<const N: usize, const L: usize>(
    params: RobotParams,
    seed: u64,
    bang_bang: bool,
) -> f64 {
    let robot = Robot::<N, L>::new(params).unwrap();
    let mut state = dropped(&robot);
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut drive = Drive::<L>::default();
    for step in 0..1000 {
        for k in 0..L {
            if bang_bang {
                let sign = if step % 2 == 0 { 24.0 } else { -24.0 };
                (drive.hip[k], drive.leg[k]) = (sign, -sign);
            } else if step % 5 == 0 {
                drive.hip[k] = rng.random_range(-24.0..24.0);
                drive.leg[k] = rng.random_range(-24.0..24.0);
            }
        }
        robot.step(&mut state, &drive);
    }
    let ledger = state.energy.ledger(&robot.stored_energy(&state));
    assert!(
        ledger.mechanical_flow > 100.0,
        "too little energy flowed: {ledger:?}"
    );
    assert!(ledger.copper > 0.0 && ledger.transmission > 0.0 && ledger.leg_damper > 0.0);
    ledger.closure()
}

#[test]
fn energy_ledger_closes_within_0_1_percent_of_the_mechanical_flow_for_every_configuration() {
    for preset in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
        for configuration in [LegConfiguration::Series, LegConfiguration::SeriesParallel] {
            let mut p = RobotParams {
                ground: preset.ground(),
                ..Default::default()
            };
            p.leg_spring.configuration = configuration;
            for bang_bang in [false, true] {
                let hopper = ledger_closure::<5, 1>(p, 7, bang_bang);
                let biped = ledger_closure::<7, 2>(p, 8, bang_bang);
                for (robot, closure) in [("hopper", hopper), ("biped", biped)] {
                    assert!(
                        closure < 1e-3,
                        "{robot} {preset:?} {configuration:?} bang-bang {bang_bang}: \
                         closure {:.4} %",
                        closure * 100.0
                    );
                }
            }
        }
    }
}

#[test]
fn unpowered_leg_motor_is_back_driven_by_the_spring() {
    let robot = Hopper::new(RobotParams::default()).unwrap();
    let mut state = robot.state_at(SVector::from([0.0, 2.0, 0.0, 0.0, 0.0]), SVector::zeros());
    // Nut wound 2 cm down: the spring is compressed by 2 cm and pushes the nut back.
    let rho = robot.params().actuators.leg_screw.rho();
    state.rotor_angle[0] = 0.02 / rho;
    robot.reset_meters(&mut state);
    let initial = robot.nut(&state, 0).0 - state.q[4];
    for _ in 0..20 {
        robot.step(&mut state, &Drive::default()); // 0 V: the motor is short-circuited
    }
    let (s, _) = robot.nut(&state, 0);
    let now = s - state.q[4];
    assert!(
        now.abs() < 0.5 * initial,
        "spring deflection {initial} -> {now}: not back-driven"
    );
    // Back-driving generates: the motor's signed electrical input is negative (regeneration
    // into the short) or zero, never a net draw.
    assert!(state.energy.leg[0].input_signed <= 1e-12);
}

#[test]
fn biped_and_hopper_run_bit_identically_from_the_same_state() {
    let robot = Biped::new(RobotParams::default()).unwrap();
    let mut a = dropped(&robot);
    let mut b = a;
    let drive = Drive {
        hip: [3.0, -2.0],
        leg: [5.0, 1.0],
    };
    for _ in 0..50 {
        robot.step(&mut a, &drive);
        robot.step(&mut b, &drive);
    }
    assert_eq!(a, b);
}

#[test]
fn bad_parameters_are_rejected_naming_the_field() {
    let cases: Vec<(RobotParams, &str)> = vec![
        (
            RobotParams {
                body: stance_env::robot::BodyParams {
                    mass: -1.0,
                    ..Default::default()
                },
                ..Default::default()
            },
            "body.mass",
        ),
        (
            {
                let mut p = RobotParams::default();
                p.timing.substep = 0.0;
                p
            },
            "timing.substep",
        ),
        (
            {
                let mut p = RobotParams::default();
                p.actuators.leg_motor.resistance = f64::NAN;
                p
            },
            "actuators.leg_motor.resistance",
        ),
        (
            {
                let mut p = RobotParams::default();
                p.timing.control_tick = 1.5e-4;
                p
            },
            "timing.control_tick",
        ),
        (
            {
                let mut p = RobotParams::default();
                p.ground.normal = NormalModel::Hertz(stance_env::ground::HertzParams {
                    stiffness: 1e7,
                    exponent: f64::INFINITY,
                });
                p
            },
            "ground.normal.hertz.exponent",
        ),
    ];
    for (params, field) in cases {
        match Hopper::new(params) {
            Err(Error::InvalidParameter { field: got, .. }) => assert_eq!(got, field),
            other => panic!("expected an error naming {field}, got {other:?}"),
        }
    }
}

#[test]
fn params_round_trip_through_json() {
    let mut p = RobotParams {
        ground: GroundPreset::Experiment2.ground(),
        ..Default::default()
    };
    p.leg_spring.configuration = LegConfiguration::SeriesParallel;
    let json = serde_json::to_string(&p).unwrap();
    let back: RobotParams = serde_json::from_str(&json).unwrap();
    assert_eq!(p, back);
    // Partial documents fill in defaults; unknown fields are refused.
    let partial: RobotParams = serde_json::from_str(r#"{"body": {"mass": 4.0}}"#).unwrap();
    assert_eq!(partial.body.mass, 4.0);
    assert_eq!(partial.body.inertia, 0.6);
    assert!(serde_json::from_str::<RobotParams>(r#"{"bdy": {}}"#).is_err());
}

/// Tips a robot over from 0.7 m, pitched 0.5 rad, motors at 0 V (termination is a task
/// choice; the bare robot has none) and lets it lie for 8 s. Returns the lowest beam-end
/// or hip-end height seen over the last 4 s, the final kinetic energy, the body's
/// final height, and the residual against the stored energy released.
fn topple<const N: usize, const L: usize>(preset: GroundPreset) -> (f64, f64, f64, f64) {
    let robot = Robot::<N, L>::new(RobotParams {
        ground: preset.ground(),
        ..Default::default()
    })
    .unwrap();
    let mut q = SVector::<f64, N>::zeros();
    q[1] = 0.7;
    q[2] = 0.5;
    let mut state = robot.state_at(q, SVector::zeros());
    let half = 0.5 * robot.params().body.width;
    let mut lowest = f64::MAX;
    for step in 0..800 {
        robot.step(&mut state, &Drive::default());
        if step >= 400 {
            let (y, phi) = (state.q[1], state.q[2]);
            lowest = lowest.min(y - half * phi.sin().abs());
            for k in 0..L {
                let a = phi + state.q[3 + 2 * k];
                lowest = lowest.min(y - robot.params().hip.length * a.cos());
            }
        }
    }
    let stored = robot.stored_energy(&state);
    let ledger = state.energy.ledger(&stored);
    (
        lowest,
        stored.kinetic,
        state.q[1],
        ledger.residual.abs() / ledger.stored_change.abs(),
    )
}

#[test]
fn a_toppling_robot_comes_to_rest_on_the_ground_with_its_ledger_closed() {
    for preset in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
        for (robot, (lowest, kinetic, height, residual)) in [
            ("hopper", topple::<5, 1>(preset)),
            ("biped", topple::<7, 2>(preset)),
        ] {
            let name = format!("{robot} {preset:?}");
            // The body and hips rest on the ground (a few mm of compliance), not below it.
            assert!(
                lowest > -0.002,
                "{name}: a contact point sank to {lowest} m"
            );
            assert!(height > 0.0 && height < 0.4, "{name}: body at {height} m");
            assert!(kinetic < 1e-3, "{name}: still moving ({kinetic} J)");
            assert!(
                residual < 1e-3,
                "{name}: residual {:.4} % of the energy released",
                residual * 100.0
            );
        }
    }
}

/// Hip joint speed over 1000 substeps of a hip motor driven at `volts` into its stop, with
/// gravity off so only the hip, its stop and the gear act: (sign changes of a speed above
/// round-off, largest |θ̇| in rad/s, final hip angle in rad).
fn stalled_hip(volts: f64) -> (usize, f64, f64) {
    let robot = Hopper::new(RobotParams {
        gravity: stance_env::robot::Gravity(0.0),
        ..RobotParams::default()
    })
    .unwrap();
    let mut state = robot.state_at(SVector::from([0.0, 2.0, 0.0, 0.0, 0.0]), SVector::zeros());
    let drive = Drive {
        hip: [volts],
        leg: [0.0],
    };
    for _ in 0..500 {
        robot.control_tick(&mut state, &drive);
    }
    let (mut changes, mut fastest, mut last) = (0, 0.0_f64, state.qd[3]);
    for _ in 0..1000 {
        robot.substep(&mut state, &drive);
        let w = state.qd[3];
        changes += (w * last < 0.0 && w.abs().min(last.abs()) > 1e-9) as usize;
        fastest = fastest.max(w.abs());
        last = w;
    }
    (changes, fastest, state.q[3])
}

#[test]
fn a_hip_motor_stalled_in_its_stop_holds_still() {
    // At full supply the gear transmits ~28 N·m; over a power-only blend band the efficiency
    // switch acted as a ~1700 N·m·s/rad explicit damper and the joint speed flipped sign on
    // every substep (1000 of 1000, |θ̇| ≈ 2e-3 rad/s). Within the speed band it settles.
    for volts in [24.0, -24.0, 6.0] {
        let (changes, fastest, angle) = stalled_hip(volts);
        assert!(
            angle.abs() > 1.19,
            "{volts} V: the hip reached only {angle} rad"
        );
        assert_eq!(
            changes, 0,
            "{volts} V: hip speed changed sign {changes} times"
        );
        assert!(
            fastest < 1e-6,
            "{volts} V: the stalled hip moves at {fastest} rad/s"
        );
    }
}

/// SPEC §6's self-check holds for a robot nobody drives: dropped with its actuators idle
/// (ideal, or DC motors shorted through their drivers), the ledger closes within 1 % of
/// the energy that flowed from the first step on, and within 0.1 % from 0.1 s, on every
/// ground preset and the elastic Hertz law. In free fall the stores' sum barely changes —
/// potential turns into kinetic energy — so the flow is what each store exchanged; the
/// semi-implicit integrator's error there is `h / 2t` of it (0.5 % after the first 10 ms
/// at the 0.1 ms substep). Before the flow counted the stores one by one, a free fall
/// closed to 100 %: its residual against a flow that was the residual itself.
#[test]
fn an_unpowered_drop_closes_its_ledger_in_free_fall_and_after_landing() {
    fn worst_closures<const N: usize, const L: usize>(params: RobotParams) -> (f64, f64) {
        let robot = Robot::<N, L>::new(params).unwrap();
        let mut state = dropped(&robot);
        let (mut first, mut settled) = (0.0f64, 0.0f64);
        for step in 0..300 {
            robot.step(&mut state, &Drive::default());
            let ledger = state.energy.ledger(&robot.stored_energy(&state));
            let closure = ledger.closure();
            first = first.max(closure);
            if step >= 10 {
                settled = settled.max(closure);
            }
        }
        (first, settled)
    }
    let grounds = [
        ("experiment-1", GroundPreset::Experiment1.ground()),
        ("experiment-2", GroundPreset::Experiment2.ground()),
        (
            "hertz",
            Ground {
                normal: NormalModel::HERTZ,
                ..GroundPreset::Experiment1.ground()
            },
        ),
    ];
    for (name, ground) in grounds {
        for mode in [ActuationMode::Ideal, ActuationMode::DcMotor] {
            let mut p = RobotParams {
                ground,
                ..Default::default()
            };
            p.actuators.mode = mode;
            let hopper = worst_closures::<5, 1>(p);
            let biped = worst_closures::<7, 2>(p);
            for (robot, (first, settled)) in [("hopper", hopper), ("biped", biped)] {
                // Measured: 0.50 % at the first step, 0.08 % at worst from 0.1 s.
                assert!(
                    first < 0.01 && settled < 1e-3,
                    "{robot} on {name}, {mode:?}: closure {:.3} % at worst, {:.4} % from 0.1 s",
                    first * 100.0,
                    settled * 100.0
                );
            }
        }
    }
}
