//! The lane path (issue 13) against the scalar path: every lane of a lane step is the
//! scalar step of its own robot, bit for bit, over thousands of control ticks through
//! flight, touch-down, stance, soft stops and falls, with parameters that differ lane by
//! lane as domain randomisation makes them.

use nalgebra::SVector;
use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::ground::{FrictionModel, Ground, GroundPreset, NormalModel};
use stance_env::robot::RobotLanes;
use stance_env::{Drive, Robot, RobotParams, RobotState};

/// Lane `j`'s robot: the base with its masses, ground stiffness, friction and motor
/// resistance scaled differently.
fn varied(base: RobotParams, j: usize) -> RobotParams {
    let f = 1.0 + 0.06 * j as f64 - 0.1;
    let mut p = base;
    p.body.mass *= f;
    p.leg.mass *= 2.0 - f;
    p.actuators.hip_motor.resistance *= f;
    p.actuators.leg_motor.resistance *= 2.0 - f;
    match &mut p.ground.normal {
        NormalModel::HuntCrossley(n) => {
            n.stiffness *= f;
            n.damping *= f;
        }
        NormalModel::Linear(n) => n.stiffness *= f,
        NormalModel::Hertz(n) => n.stiffness *= f,
        NormalModel::DoubleState(n) => {
            n.k1 *= f;
            n.k2 *= 2.0 - f;
        }
    }
    match &mut p.ground.friction {
        FrictionModel::BlimanSorine(b) => b.f_k *= 2.0 - f,
        FrictionModel::LuGre(g) => {
            g.mu_c *= f;
            g.mu_s *= f;
        }
        FrictionModel::Coulomb(c) => c.mu_c *= f,
        FrictionModel::Stribeck(s) => {
            s.mu_c *= f;
            s.mu_s *= f;
            s.k_stick *= 2.0 - f;
        }
        FrictionModel::DoubleState(d) => d.mu_c *= f,
        FrictionModel::Dahl(d) => d.mu_c *= 2.0 - f,
    }
    p
}

/// A state's every number, exactly (JSON keeps the bits, `-0.0` included).
fn bits<const N: usize, const L: usize>(s: &RobotState<N, L>) -> String {
    serde_json::to_string(s).unwrap()
}

/// What the run went through, counted over ticks.
#[derive(Default, Debug)]
struct Coverage {
    /// Some lanes' feet in the ground, others' not.
    mixed_foot_contact: usize,
    /// A leg beyond its soft stop.
    leg_stop: usize,
    /// A body-beam end in contact.
    beam_contact: usize,
    /// Some lanes' feet sliding (Stribeck), others' stuck or clear.
    mixed_sliding: usize,
}

fn run<const N: usize, const L: usize, const W: usize>(
    base: RobotParams,
    ticks: usize,
) -> Coverage {
    let robots: [Robot<N, L>; W] = std::array::from_fn(|j| Robot::new(varied(base, j)).unwrap());
    let lanes = RobotLanes::<N, L, _>::gather(std::array::from_fn(|j| &robots[j]))
        .expect("the lane path covers these robots");
    let mut scalar: [RobotState<N, L>; W] = std::array::from_fn(|j| {
        let mut q = SVector::<f64, N>::zeros();
        q[1] = 0.55 + 0.03 * j as f64;
        q[2] = 0.05 * (j as f64 - 1.5);
        let mut qd = SVector::<f64, N>::zeros();
        qd[0] = 0.3 * j as f64;
        robots[j].state_at(q, qd)
    });
    let initial = scalar;
    let mut lane_state = RobotLanes::<N, L, _>::gather_states(std::array::from_fn(|j| &scalar[j]));
    let mut coverage = Coverage::default();
    for tick in 0..ticks {
        let t = tick as f64 * 1e-3;
        let drives: [Drive<L>; W] = std::array::from_fn(|j| {
            let phase = 1.3 * j as f64;
            robots[j].saturate(&Drive {
                hip: std::array::from_fn(|k| 30.0 * (9.0 * t + phase + k as f64).sin()),
                leg: std::array::from_fn(|k| 30.0 * (17.0 * t + phase - k as f64).sin()),
            })
        });
        for j in 0..W {
            robots[j].control_tick(&mut scalar[j], &drives[j]);
        }
        let lane_drive = RobotLanes::<N, L, _>::gather_drives(std::array::from_fn(|j| &drives[j]));
        lanes.control_tick(&mut lane_state, &lane_drive);
        // Scattered over the initial states: a field the lanes failed to write would show.
        let mut out: [RobotState<N, L>; W] = initial;
        RobotLanes::<N, L, _>::scatter_states(&lane_state, out.each_mut());
        for j in 0..W {
            assert_eq!(
                bits(&out[j]),
                bits(&scalar[j]),
                "lane {j} differs after tick {tick}"
            );
        }
        let in_ground: Vec<bool> = (0..W)
            .map(|j| robots[j].foot(&scalar[j], 0).position.y < 0.0)
            .collect();
        coverage.mixed_foot_contact +=
            usize::from(in_ground.contains(&true) && in_ground.contains(&false));
        coverage.leg_stop += usize::from((0..W).any(|j| {
            let range = robots[j].params().stops.leg;
            let l = scalar[j].q[4];
            l < range[0] || l > range[1]
        }));
        let sliding: Vec<bool> = scalar
            .iter()
            .map(|s| s.contact[0].friction.sliding)
            .collect();
        coverage.mixed_sliding += usize::from(sliding.contains(&true) && sliding.contains(&false));
        coverage.beam_contact += usize::from(scalar.iter().any(|s| {
            s.body_contact
                .iter()
                .any(|c| c.normal_y != 0.0 || c.friction.z != 0.0)
        }));
    }
    coverage
}

#[test]
fn hopper_lanes_of_four_equal_the_scalar_path_bit_for_bit() {
    let coverage = run::<5, 1, 4>(RobotParams::default(), 4000);
    assert!(coverage.mixed_foot_contact > 0, "{coverage:?}");
    assert!(coverage.leg_stop > 0, "{coverage:?}");
    assert!(coverage.beam_contact > 0, "{coverage:?}");
}

#[test]
fn hopper_lanes_of_eight_on_stiff_ground_equal_the_scalar_path() {
    let base = RobotParams {
        ground: Ground::STIFF,
        ..Default::default()
    };
    let coverage = run::<5, 1, 8>(base, 2000);
    assert!(coverage.mixed_foot_contact > 0, "{coverage:?}");
}

#[test]
fn biped_lanes_equal_the_scalar_path_on_several_grounds() {
    for ground in [
        Ground::default(),
        Ground {
            normal: NormalModel::LINEAR,
            friction: FrictionModel::COULOMB,
        },
        Ground {
            normal: NormalModel::MARHEFKA_ORIN,
            friction: FrictionModel::DOUBLE_STATE,
        },
        Ground {
            normal: NormalModel::WIGHT,
            friction: FrictionModel::DAHL,
        },
        Ground {
            normal: NormalModel::HERTZ,
            friction: FrictionModel::STRIBECK,
        },
        GroundPreset::Experiment2.ground(),
    ] {
        let base = RobotParams {
            ground,
            ..Default::default()
        };
        let coverage = run::<7, 2, 4>(base, 1500);
        assert!(coverage.mixed_foot_contact > 0, "{ground:?}: {coverage:?}");
    }
}

#[test]
fn hopper_lanes_on_stick_slip_ground_equal_the_scalar_path() {
    // Stribeck friction's stick and slip regimes and the double-state normal law's taut
    // and slack series spring, lane by lane.
    let base = RobotParams {
        ground: Ground {
            normal: NormalModel::DOUBLE_STATE,
            friction: FrictionModel::STRIBECK,
        },
        ..Default::default()
    };
    let coverage = run::<5, 1, 4>(base, 3000);
    assert!(coverage.mixed_foot_contact > 0, "{coverage:?}");
    assert!(coverage.mixed_sliding > 0, "{coverage:?}");
}

#[test]
fn robots_the_lane_path_does_not_cover_are_refused() {
    let mut ideal = RobotParams::default();
    ideal.actuators.mode = ActuationMode::Ideal;
    // Lanes share a law (each with its own parameters), not a mix of laws.
    let stribeck = RobotParams {
        ground: Ground {
            normal: NormalModel::MARHEFKA_ORIN,
            friction: FrictionModel::STRIBECK,
        },
        ..Default::default()
    };
    let wight = RobotParams {
        ground: Ground {
            normal: NormalModel::WIGHT,
            friction: FrictionModel::BLIMAN_SORINE,
        },
        ..Default::default()
    };
    let mut configuration_2 = RobotParams::default();
    configuration_2.leg_spring.configuration = LegConfiguration::SeriesParallel;
    for odd in [ideal, stribeck, wight, configuration_2] {
        let plain = Robot::<5, 1>::new(RobotParams::default()).unwrap();
        let odd = Robot::<5, 1>::new(odd).unwrap();
        assert!(RobotLanes::<5, 1, _>::gather([&plain, &plain, &plain, &plain]).is_some());
        assert!(RobotLanes::<5, 1, _>::gather([&plain, &odd, &plain, &plain]).is_none());
    }
}
