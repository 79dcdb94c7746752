//! What keeps a published configuration from gaining energy it was never given: the
//! passivity check that flags an integrator unstable at stiff values as divergence, and a
//! reset that never starts a point in the ground or a joint past its stops.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::control::{Raibert, RaibertParams};
use stance_env::energy::Sink;
use stance_env::energy::{
    PASSIVITY_FLOOR_HEIGHT, PASSIVITY_STEP_FLOOR_HEIGHT, PASSIVITY_TOLERANCE,
};
use stance_env::ground::{
    CoulombParams, FrictionModel, HuntCrossleyParams, LinearParams, LuGreParams, NormalModel,
};
use stance_env::randomise::Randomisation;
use stance_env::robot::{hip_index, leg_index};
use stance_env::stops::StopParams;
use stance_env::task::{Command, STOP_OVERRUN};
use stance_env::{Divergence, Drive, Env, EnvConfig, ValidConfig};

/// How a run drives its robot.
#[derive(Clone, Copy, Debug)]
enum Driver {
    /// Motors idle: a drop.
    Idle,
    /// Uniformly random supply voltages, a new draw every step.
    Random,
    /// Raibert's hopping controller.
    Raibert,
    /// Every actuator at its full scale (the supply voltage, or the ideal torque and
    /// force), a random sign or zero each step.
    BangBang,
}

/// What a run saw.
struct Run {
    /// Why each diverged step diverged.
    diverged: Vec<Divergence>,
    /// Highest body height reached (m).
    highest: f64,
    /// Smallest margin of any dissipative sink against a fifth of the passivity
    /// tolerance (J): over the episode, a fifth of the tolerance of the flow over the
    /// floor; over each step, half the whole step allowance.
    margin: f64,
    /// Farthest any joint went past its stop, as a fraction of what `STOP_OVERRUN` allows.
    overrun: f64,
}

/// Runs `steps` steps of an environment under `config` (no termination on pitch, episodes
/// reset on their end).
fn run<const N: usize, const L: usize>(config: EnvConfig, driver: Driver, steps: usize) -> Run {
    let mut config = config;
    config.task.max_pitch = 3.15;
    let valid = ValidConfig::new(config).unwrap();
    let mut env = Env::<N, L>::new(&valid, 3).unwrap();
    let command = Command {
        speed: 1.0,
        height: 0.6,
    };
    env.reset_with(None, Some(command)).unwrap();
    let mut raibert = Raibert::<L>::new(RaibertParams::default(), command).unwrap();
    let mut rng = Pcg64Mcg::seed_from_u64(11);
    let actuators = config.robot.actuators;
    let supply = actuators.hip_motor.supply_voltage;
    let full_scale = match actuators.mode {
        ActuationMode::DcMotor => [supply, supply],
        ActuationMode::Ideal => [actuators.ideal_hip_torque, actuators.ideal_leg_force],
    };
    let stops = config.robot.stops;
    let overrun =
        |x: f64, [low, high]: [f64; 2], margin: f64| (x - high).max(low - x).max(0.0) / margin;
    let (mut diverged, mut highest, mut margin) = (Vec::new(), f64::MIN, f64::INFINITY);
    let mut worst_overrun = 0.0f64;
    let mut before = env.episode_report().ledger;
    for _ in 0..steps {
        let mut drive = Drive::<L>::default();
        for k in 0..L {
            match driver {
                Driver::Random => {
                    drive.hip[k] = rng.random_range(-supply..supply);
                    drive.leg[k] = rng.random_range(-supply..supply);
                }
                Driver::BangBang => {
                    drive.hip[k] = full_scale[0] * f64::from(rng.random_range(-1..=1));
                    drive.leg[k] = full_scale[1] * f64::from(rng.random_range(-1..=1));
                }
                Driver::Idle | Driver::Raibert => {}
            }
        }
        let outcome = match driver {
            Driver::Raibert => env.step_with(|robot, state| raibert.act(robot, state)),
            _ => env.step_drive(&drive),
        };
        if outcome.diverged {
            let report = env
                .last_episode()
                .expect("a diverged step ends its episode");
            diverged.push(
                report
                    .divergence
                    .expect("the ended episode names its divergence"),
            );
        }
        let state = env.state();
        for k in 0..L {
            worst_overrun = worst_overrun
                .max(overrun(state.q[hip_index(k)], stops.hip, STOP_OVERRUN.hip))
                .max(overrun(state.q[leg_index(k)], stops.leg, STOP_OVERRUN.leg));
            if actuators.mode == ActuationMode::DcMotor {
                let nut = env.robot().nut(state, k).0;
                worst_overrun = worst_overrun.max(overrun(nut, stops.nut, STOP_OVERRUN.nut));
            }
        }
        highest = highest.max(env.state().q[1]);
        let ledger = env.episode_report().ledger;
        let weight = env.robot().total_mass() * config.robot.gravity.0;
        let allowed =
            0.2 * PASSIVITY_TOLERANCE * ledger.mechanical_flow + weight * PASSIVITY_FLOOR_HEIGHT;
        let step = ledger.since(&before);
        let step_allowed = 0.5
            * (PASSIVITY_TOLERANCE * step.mechanical_flow + weight * PASSIVITY_STEP_FLOOR_HEIGHT);
        let episode_and_step = ledger.dissipation().into_iter().zip(step.dissipation());
        for (dissipated, in_step) in episode_and_step {
            margin = margin.min(dissipated + allowed).min(in_step + step_allowed);
        }
        before = ledger;
        if outcome.terminated || outcome.truncated {
            env.reset_with(None, Some(command)).unwrap();
            raibert.restart(command).unwrap();
            before = env.episode_report().ledger;
        }
    }
    Run {
        diverged,
        highest,
        margin,
        overrun: worst_overrun,
    }
}

/// In-range values past the explicit integrator's stability bound at the default substep:
/// without the passivity check, each launched the idle robot metres high (the linear
/// ground to 22 m, Hunt–Crossley at 1e10 to 750 m, Coulomb's viscous term to 31 m) while
/// the ledger closed to 1e-3 or better.
/// Each with the sink that returns the energy.
fn unstable_configurations() -> Vec<(&'static str, Sink, EnvConfig)> {
    let base = EnvConfig::default();
    let with = |f: &dyn Fn(&mut EnvConfig)| {
        let mut config = base;
        f(&mut config);
        config
    };
    let FrictionModel::LuGre(lugre) = FrictionModel::LUGRE else {
        unreachable!()
    };
    vec![
        (
            "linear ground damping 5e4",
            Sink::GroundNormal,
            with(&|c| {
                c.robot.ground.normal = NormalModel::Linear(LinearParams {
                    stiffness: 5e4,
                    damping: 5e4,
                })
            }),
        ),
        (
            "Hunt–Crossley stiffness 1e10",
            Sink::GroundNormal,
            with(&|c| {
                c.robot.ground.normal = NormalModel::HuntCrossley(HuntCrossleyParams {
                    stiffness: 1e10,
                    ..HuntCrossleyParams::MARHEFKA_ORIN
                })
            }),
        ),
        (
            "Coulomb sigma 1e5",
            Sink::Friction,
            with(&|c| {
                c.robot.ground.friction = FrictionModel::Coulomb(CoulombParams {
                    mu_c: 0.5,
                    sigma: 1e5,
                    v_reg: 0.05,
                })
            }),
        ),
        (
            "LuGre sigma2 1e4",
            Sink::Friction,
            with(&|c| {
                c.robot.ground.friction = FrictionModel::LuGre(LuGreParams {
                    sigma2: 1e4,
                    ..lugre
                })
            }),
        ),
    ]
}

#[test]
fn a_sink_that_returns_energy_is_divergence_and_never_launches_the_robot() {
    for (name, sink, config) in unstable_configurations() {
        let mut named = false;
        for driver in [Driver::Idle, Driver::Random] {
            for (
                robot,
                Run {
                    diverged, highest, ..
                },
            ) in [
                ("hopper", run::<5, 1>(config, driver, 300)),
                ("biped", run::<7, 2>(config, driver, 300)),
            ] {
                let what = format!("{name}, {robot}, {driver:?}");
                assert!(!diverged.is_empty(), "{what}: nothing diverged");
                // Dropped from 0.6 m: no step that is kept may lift the body much above it.
                assert!(highest < 0.7, "{what}: the body rose to {highest} m");
                // The episode names the element that returned the energy, a state that
                // left its bound within one step, or a joint the instability drove through
                // its stop.
                let returned = Divergence::Returned(sink);
                let causes = [returned, Divergence::State, Divergence::StopOverrun];
                assert!(
                    diverged.iter().all(|d| causes.contains(d)),
                    "{what}: {diverged:?}"
                );
                named |= diverged.contains(&returned);
            }
        }
        assert!(named, "{name}: no divergence named {}", sink.name());
    }
}

/// An actuator whose full scale is more than its soft stop holds drives the joint through
/// it: each such step is divergence, and no state that is kept is past a stop by more than
/// `STOP_OVERRUN` allows. Before the check, the ideal leg at 1e5 N went 1.1 m past its
/// stop (the foot above the hip) and nothing was flagged.
#[test]
fn a_joint_driven_through_its_stop_is_divergence() {
    let mut ideal = EnvConfig::default();
    ideal.robot.actuators.mode = ActuationMode::Ideal;
    ideal.robot.actuators.ideal_leg_force = 1e5;
    let mut dc = EnvConfig::default();
    dc.robot.actuators.hip_motor.supply_voltage = 1000.0;
    dc.robot.actuators.leg_motor.supply_voltage = 1000.0;
    for (name, config) in [("ideal leg at 1e5 N", ideal), ("DC motors at 1000 V", dc)] {
        for (robot, run) in [
            ("hopper", run::<5, 1>(config, Driver::BangBang, 300)),
            ("biped", run::<7, 2>(config, Driver::BangBang, 300)),
        ] {
            let what = format!("{name}, {robot}");
            assert!(
                run.diverged.contains(&Divergence::StopOverrun),
                "{what}: {:?}",
                run.diverged
            );
            assert!(
                run.overrun <= 1.0,
                "{what}: {} of the allowed overrun",
                run.overrun
            );
        }
    }
    // Stops of zero stiffness are none: nothing to drive through. A zero-width range still
    // has the allowance's room.
    let mut no_stops = ideal;
    no_stops.robot.stops.stiffness = 0.0;
    let free = run::<5, 1>(no_stops, Driver::BangBang, 300);
    assert!(
        !free.diverged.contains(&Divergence::StopOverrun),
        "{:?}",
        free.diverged
    );
    let mut fixed_hip = EnvConfig::default();
    fixed_hip.robot.stops.hip = [0.0, 0.0];
    let fixed = run::<5, 1>(fixed_hip, Driver::Raibert, 300);
    assert!(
        !fixed.diverged.contains(&Divergence::StopOverrun),
        "{:?}",
        fixed.diverged
    );
}

/// The stop-overrun check flags only what the stops cannot hold: every ground preset, both
/// robots and actuations, bang-bang at full scale and under Raibert, at the published
/// masses and a tenth and ten times them, stays within 40 % of the allowed overrun
/// (measured: 31 % at worst, the ideal leg bang-bang at ×10) and never diverges so.
#[test]
fn published_actuators_stay_within_their_stops() {
    let mass = |factor| Randomisation {
        mass: [factor, factor],
        ..Randomisation::default()
    };
    for mode in [ActuationMode::DcMotor, ActuationMode::Ideal] {
        for randomisation in [Randomisation::default(), mass(0.1), mass(10.0)] {
            for normal in NormalModel::PRESETS {
                for friction in FrictionModel::PRESETS {
                    let mut config = EnvConfig::default();
                    config.robot.actuators.mode = mode;
                    config.robot.ground.normal = normal;
                    config.robot.ground.friction = friction;
                    config.randomisation = randomisation;
                    for driver in [Driver::BangBang, Driver::Raibert] {
                        for (robot, run) in [
                            ("hopper", run::<5, 1>(config, driver, 300)),
                            ("biped", run::<7, 2>(config, driver, 300)),
                        ] {
                            let what = format!(
                                "{mode:?}, {:?}, {normal:?} / {friction:?}, {robot}, {driver:?}",
                                randomisation.mass
                            );
                            assert!(!run.diverged.contains(&Divergence::StopOverrun), "{what}");
                            assert!(run.overrun < 0.4, "{what}: {}", run.overrun);
                        }
                    }
                }
            }
        }
    }
}

/// Every normal and friction preset, both robots, idle, random and hopping, at the
/// published masses and ground, and at the randomisation's extremes (links a tenth as
/// heavy on a ground ten times as stiff): no step diverges, and no sink returns more than a
/// fifth of the passivity tolerance (measured: 9 % at worst, the Hertz ground) — except
/// the regularised Coulomb law at the extremes. Its sign regularisation is an explicit
/// damper of slope `mu_c F_n / v_reg`; on the lightened leg it returns up to the whole
/// tolerance and some runs diverge, which the check is for.
#[test]
fn every_ground_preset_stays_passive_within_a_fifth_of_the_tolerance() {
    let extremes = Randomisation {
        mass: [0.1, 0.1],
        ground_stiffness: [10.0, 10.0],
        ..Randomisation::default()
    };
    for normal in NormalModel::PRESETS {
        for friction in FrictionModel::PRESETS {
            let coulomb = matches!(friction, FrictionModel::Coulomb(_));
            for randomisation in [Randomisation::default(), extremes] {
                if coulomb && randomisation == extremes {
                    continue;
                }
                let mut config = EnvConfig::default();
                config.robot.ground.normal = normal;
                config.robot.ground.friction = friction;
                config.randomisation = randomisation;
                for driver in [Driver::Idle, Driver::Random, Driver::Raibert] {
                    for (
                        robot,
                        Run {
                            diverged, margin, ..
                        },
                    ) in [
                        ("hopper", run::<5, 1>(config, driver, 200)),
                        ("biped", run::<7, 2>(config, driver, 200)),
                    ] {
                        let what = format!(
                            "{normal:?} / {friction:?}, {randomisation:?}, {robot}, {driver:?}"
                        );
                        assert_eq!(diverged, [], "{what}");
                        assert!(margin >= 0.0, "{what}: a sink returned {margin} J too much");
                    }
                }
            }
        }
    }
}

/// Every reset of `config` over `seeds`: the lowest ground-touching point and, per leg,
/// the hip angle, leg extension and nut position.
fn resets<const N: usize, const L: usize>(
    config: EnvConfig,
    seeds: u64,
) -> Vec<(f64, Vec<[f64; 3]>)> {
    let valid = ValidConfig::new(config).unwrap();
    let mut env = Env::<N, L>::new(&valid, 0).unwrap();
    (0..seeds)
        .map(|seed| {
            env.reset(Some(seed)).unwrap();
            let (robot, state) = (env.robot(), env.state());
            let q = state.q;
            let joints = (0..L)
                .map(|k| [q[hip_index(k)], q[leg_index(k)], robot.nut(state, k).0])
                .collect();
            (robot.lowest_point(&q), joints)
        })
        .collect()
}

#[test]
fn a_reset_starts_no_point_in_the_ground_and_no_joint_past_its_stops() {
    let mut apart = EnvConfig::default();
    // Leg and nut ranges that do not overlap: each is held to its own.
    apart.robot.stops.leg = [-0.3, -0.1];
    for (mode, stops) in [
        (ActuationMode::DcMotor, EnvConfig::default().robot.stops),
        (ActuationMode::DcMotor, apart.robot.stops),
        (ActuationMode::Ideal, EnvConfig::default().robot.stops),
    ] {
        let mut config = EnvConfig::default();
        config.robot.actuators.mode = mode;
        config.robot.stops = stops;
        config.task.reset_height = 1e-3;
        config.task.reset_noise = 0.5;
        let within = |x: f64, [low, high]: [f64; 2]| (low..=high).contains(&x);
        let mut raised = 0;
        for (lowest, joints) in resets::<7, 2>(config, 50)
            .into_iter()
            .chain(resets::<5, 1>(config, 50))
        {
            // Where 1 mm and the noise would sink a point, raised until it touches the surface.
            assert!(lowest >= -1e-12, "{mode:?}: lowest point at {lowest} m");
            raised += (lowest.abs() < 1e-12) as usize;
            for [hip, leg, nut] in joints {
                assert!(within(hip, stops.hip), "{mode:?}: hip {hip}");
                assert!(within(leg, stops.leg), "{mode:?}: leg {leg}");
                if mode == ActuationMode::DcMotor {
                    assert!(within(nut, stops.nut), "{mode:?}: nut {nut}");
                    // Where the ranges overlap, the nut follows the leg: no preload.
                    if stops == EnvConfig::default().robot.stops {
                        assert!(
                            (leg - nut).abs() < 1e-12,
                            "spring preloaded: {leg} vs {nut}"
                        );
                    }
                }
            }
        }
        assert!(
            raised > 50,
            "{mode:?}: only {raised} of 100 resets were raised"
        );
        // Such a start is a drop from standing height, not a launch.
        for driver in [Driver::Idle, Driver::Raibert] {
            let Run {
                diverged, highest, ..
            } = run::<5, 1>(config, driver, 100);
            assert_eq!(diverged, [], "{mode:?} {driver:?}");
            assert!(
                highest < 1.2,
                "{mode:?} {driver:?}: the body rose to {highest} m"
            );
        }
    }
    // The default start is untouched: the body at 0.6 m within the noise, every foot clear.
    for (lowest, _) in resets::<5, 1>(EnvConfig::default(), 20) {
        assert!(lowest > 0.05, "default reset: lowest point at {lowest} m");
    }
}

/// A robot with nothing to dissipate its energy (ideal actuators idle, no leg or stop damper, an
/// undamped ground, Coulomb friction without its viscous term) dropped from 1 m keeps its
/// energy up to the integrator's error, and no step is flagged. Before the normal law's
/// passivity was judged against the work it exchanged, its metering error on the first
/// landing (~0.1 % of the landing's 57 J, against a floor of a millimetre's drop) ended
/// the episode as `Returned(GroundNormal)` at step 39 on the linear ground.
#[test]
fn a_lossless_robot_bounces_on_an_elastic_ground_unflagged() {
    let undamped_linear = NormalModel::Linear(LinearParams {
        stiffness: 5e4,
        damping: 0.0,
    });
    for normal in [undamped_linear, NormalModel::HERTZ] {
        let mut config = EnvConfig::default();
        config.robot.actuators.mode = ActuationMode::Ideal;
        config.robot.leg_spring.damping = 0.0;
        config.robot.stops.damping = 0.0;
        config.robot.ground.normal = normal;
        config.robot.ground.friction = FrictionModel::Coulomb(CoulombParams {
            mu_c: 0.5,
            sigma: 0.0,
            v_reg: 0.05,
        });
        config.task.reset_height = 1.0;
        config.task.reset_noise = 0.0;
        let mut env = Env::<5, 1>::new(&ValidConfig::new(config).unwrap(), 0).unwrap();
        env.reset(None).unwrap();
        let start = env.robot().stored_energy(env.state()).total();
        let (mut worst, mut highest_after_landing) = (0.0f64, f64::MIN);
        for step in 0..300 {
            let outcome = env.step_drive(&Drive::default());
            assert!(
                !outcome.diverged && !outcome.terminated,
                "{normal:?}: step {step} ended {:?}",
                env.last_episode().and_then(|r| r.divergence)
            );
            let now = env.robot().stored_energy(env.state()).total();
            worst = worst.max((now - start).abs() / start);

            if step >= 100 {
                highest_after_landing = highest_after_landing.max(env.state().q[1]);
            }
        }
        // Measured: 0.15 % (linear) and 0.40 % (Hertz) at worst, inside a landing; the body
        // rises back to 0.987 m and 0.9999 m.
        assert!(
            worst < 0.01,
            "{normal:?}: energy moved by {:.3} %",
            worst * 100.0
        );
        assert!(
            highest_after_landing > 0.95,
            "{normal:?}: bounced back to {highest_after_landing} m"
        );
    }
}

/// The joint stops' dampers are integrated implicitly (their `h·b` joins the joint's
/// diagonal in the ABA), so a policy that drives the joints into their stops at the
/// coarsest substep the configuration accepts (1 ms) is not flagged: before, the hip
/// stop's explicit damper (`h·b/I` = 2.5, past its bound 2, on the hip's effective
/// inertia of 0.081 kg·m² in flight at the default 200 N·m·s/rad) returned energy and
/// ended 1–14 episodes per 30 s run of these drivers as `Returned(Stops)`; halving the
/// damping cured it, which named the cause. Ideal actuators are left out: without the
/// rotor's armature (0.071 kg·m²) one run in four is still flagged, the stop's spring
/// (`h·√(k/I)` = 1.2) turning the joint round within two or three substeps, and the
/// damper's work on the turning substep, metered at the mid-step speed as every force's
/// is (so that the ledger closes), reads negative. The nut stop's damper is implicit in
/// the leg motor's midpoint solve.
#[test]
fn a_policy_driving_the_joints_into_their_stops_at_the_coarsest_substep_stays_passive() {
    // The default stops, and the stiffest damping accepted (1e5), where the nut stop's
    // damper, explicit on the rotor's small inertia, flagged 2–4 of these runs.
    for damping in [StopParams::default().damping, 1e5] {
        let mut config = EnvConfig::default();
        config.robot.timing.substep = 1e-3;
        config.robot.stops.damping = damping;
        for driver in [Driver::Random, Driver::BangBang] {
            for (robot, run) in [
                ("hopper", run::<5, 1>(config, driver, 2000)),
                ("biped", run::<7, 2>(config, driver, 2000)),
            ] {
                let what = format!("stop damping {damping}, {robot}, {driver:?}");
                assert_eq!(run.diverged, [], "{what}");
                assert!(
                    run.margin >= 0.0,
                    "{what}: a sink returned {} J too much",
                    -run.margin
                );
                assert!(run.overrun > 0.0, "{what}: no stop was reached");
            }
        }
    }
}

/// The leg damper is implicit across the screw: the stiffest accepted (1e4 N·s/m, which
/// diverged in the first substep when it was explicit, `h b / m` = 2 on the leg's 0.5 kg
/// at the default substep) locks leg and nut together at any substep, with either
/// actuation, either spring arrangement, and the lightest nut the ranges allow (rotor
/// inertia 1e-8 kg·m² behind a 0.1 m lead: 4e-5 kg reflected at the nut, where the
/// explicit damper diverged at every damping tried, down to 0.5 N·s/m). Ideal actuation
/// runs at the default substep only: at 1 ms its stops, not the damper, return energy
/// (see the coarsest-substep test above).
#[test]
fn the_stiffest_leg_damper_accepted_stays_passive_at_every_substep() {
    let mut stiff = EnvConfig::default();
    stiff.robot.leg_spring.damping = 1e4;
    let mut light_nut = stiff;
    light_nut.robot.actuators.leg_motor.rotor_inertia = 1e-8;
    light_nut.robot.actuators.leg_screw.lead = 0.1;
    let mut ideal = stiff;
    ideal.robot.actuators.mode = ActuationMode::Ideal;
    let mut series_parallel = stiff;
    series_parallel.robot.leg_spring.configuration = LegConfiguration::SeriesParallel;
    let cases = [
        ("DC", stiff),
        ("DC, lightest nut", light_nut),
        ("ideal", ideal),
        ("DC, series-parallel", series_parallel),
    ];
    for (name, config) in cases {
        let default = EnvConfig::default().robot.timing.substep;
        let ideal = config.robot.actuators.mode == ActuationMode::Ideal;
        let substeps: &[f64] = if ideal { &[default] } else { &[default, 1e-3] };
        for &substep in substeps {
            let mut config = config;
            config.robot.timing.substep = substep;
            for driver in [Driver::Idle, Driver::Random, Driver::BangBang] {
                for (robot, run) in [
                    ("hopper", run::<5, 1>(config, driver, 500)),
                    ("biped", run::<7, 2>(config, driver, 500)),
                ] {
                    let what = format!("{name}, substep {substep}, {robot}, {driver:?}");
                    assert_eq!(run.diverged, [], "{what}");
                    assert!(
                        run.margin >= 0.0,
                        "{what}: a sink returned {} J too much",
                        -run.margin
                    );
                    assert!(
                        run.highest < 1.0,
                        "{what}: the body rose to {} m",
                        run.highest
                    );
                }
            }
        }
    }
}
