//! The Raibert baseline (SPEC §8): it hops, tracks its commands, and its energetics move
//! in the directions the thesis reports (§6.4).

use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::control::{FootPlacementInput, Phase, Raibert, RaibertParams};
use stance_env::ground::GroundPreset;
use stance_env::rollout::{self, CommandChange, Rollout, RolloutSpec};
use stance_env::task::{Command, EnvConfig, MIN_TRANSPORT_DISTANCE};
use stance_env::{Env, ValidConfig};

fn spec(speed: f64, height: f64, duration: f64) -> RolloutSpec {
    RolloutSpec {
        env: EnvConfig::default(),
        raibert: RaibertParams::default(),
        duration,
        schedule: vec![CommandChange {
            time: 0.0,
            command: Command { speed, height },
        }],
        seed: 1,
        report_from: duration / 2.0,
        trace: true,
    }
}

fn hopper(spec: &RolloutSpec) -> Rollout {
    rollout::run::<5, 1>(spec, |_| {}).unwrap()
}

/// Mean forward speed over `[from, to]` from the trace.
fn mean_speed(r: &Rollout, from: f64, to: f64) -> f64 {
    let rows: Vec<_> = r
        .trace
        .iter()
        .filter(|row| row.t >= from && row.t <= to)
        .collect();
    (rows.last().unwrap().x - rows[0].x) / (rows.last().unwrap().t - rows[0].t)
}

#[test]
fn hopper_hops_for_60_s_at_every_commanded_speed() {
    for speed in [0.0, 0.5, 1.0, 1.5] {
        let r = hopper(&spec(speed, 0.6, 60.0));
        assert_eq!(r.fell_at, None, "fell at {speed} m/s");
        assert!(
            r.hops.len() > 100,
            "only {} hops at {speed} m/s",
            r.hops.len()
        );
        let v = mean_speed(&r, 40.0, 60.0);
        assert!((v - speed).abs() < 0.1, "mean speed {v} at command {speed}");
    }
}

#[test]
fn hopper_tracks_1_m_s_and_0_6_m_apex() {
    let r = hopper(&spec(1.0, 0.6, 60.0));
    let v = mean_speed(&r, 40.0, 60.0);
    assert!((v - 1.0).abs() < 0.1, "mean speed over the last 20 s: {v}");
    let late: Vec<f64> = r
        .hops
        .iter()
        .filter(|h| h.touchdown > 40.0)
        .map(|h| h.apex)
        .collect();
    assert!(!late.is_empty());
    for apex in late {
        assert!((apex - 0.6).abs() < 0.03, "apex {apex}");
    }
}

/// Hops steadily at `before`, switches to `after` at 20 s, and checks that from the 5th
/// hop after the change on, every hop is within 0.1 m/s and 3 cm of the new command.
fn tracks_change(before: Command, after: Command) {
    let mut s = spec(before.speed, before.height, 40.0);
    s.schedule.push(CommandChange {
        time: 20.0,
        command: after,
    });
    let r = hopper(&s);
    assert_eq!(r.fell_at, None);
    let hops: Vec<_> = r.hops.iter().filter(|h| h.touchdown > 20.0).collect();
    assert!(hops.len() > 20);
    for (i, h) in hops.iter().enumerate().skip(5) {
        assert!(
            (h.speed - after.speed).abs() < 0.1,
            "hop {i} after the change: speed {}",
            h.speed
        );
        assert!(
            (h.apex - after.height).abs() < 0.03,
            "hop {i} after the change: apex {}",
            h.apex
        );
    }
}

#[test]
fn height_change_is_tracked_within_5_hops() {
    tracks_change(
        Command {
            speed: 0.5,
            height: 0.6,
        },
        Command {
            speed: 0.5,
            height: 0.7,
        },
    );
}

#[test]
fn speed_change_is_tracked_within_5_hops() {
    tracks_change(
        Command {
            speed: 0.5,
            height: 0.6,
        },
        Command {
            speed: 1.0,
            height: 0.6,
        },
    );
}

#[test]
fn biped_runs_30_s_at_1_m_s() {
    let r = rollout::run::<7, 2>(&spec(1.0, 0.6, 30.0), |_| {}).unwrap();
    assert_eq!(r.fell_at, None);
    let v = mean_speed(&r, 15.0, 30.0);
    assert!((v - 1.0).abs() < 0.15, "biped speed {v}");
    // Leg sequencing: both legs take stance.
    assert!(r.trace.iter().any(|row| row.leg == 0) && r.trace.iter().any(|row| row.leg == 1));
}

#[test]
fn every_ground_leg_configuration_and_placement_input_hops_30_s() {
    for preset in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
        for configuration in [LegConfiguration::Series, LegConfiguration::SeriesParallel] {
            for input in [FootPlacementInput::Step, FootPlacementInput::Trajectory] {
                let mut s = spec(1.0, 0.6, 30.0);
                s.env.robot.ground = preset.ground();
                s.env.robot.leg_spring.configuration = configuration;
                s.raibert.foot_placement = input;
                let r = hopper(&s);
                assert_eq!(r.fell_at, None, "{preset:?} {configuration:?} {input:?}");
            }
        }
    }
}

#[test]
fn hopper_hops_with_ideal_actuators() {
    for preset in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
        let mut s = spec(1.0, 0.6, 30.0);
        s.env.robot.actuators.mode = ActuationMode::Ideal;
        s.env.robot.ground = preset.ground();
        let r = hopper(&s);
        assert_eq!(r.fell_at, None, "{preset:?}");
        assert!((mean_speed(&r, 15.0, 30.0) - 1.0).abs() < 0.1, "{preset:?}");
    }
}

#[test]
fn biped_runs_with_ideal_actuators_on_both_grounds() {
    for preset in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
        for seed in 0..3 {
            let mut s = spec(1.0, 0.6, 30.0);
            s.env.robot.actuators.mode = ActuationMode::Ideal;
            s.env.robot.ground = preset.ground();
            s.seed = seed;
            let r = rollout::run::<7, 2>(&s, |_| {}).unwrap();
            assert_eq!(r.fell_at, None, "{preset:?}, seed {seed}");
            let v = mean_speed(&r, 15.0, 30.0);
            assert!((v - 1.0).abs() < 0.15, "{preset:?}, seed {seed}: {v} m/s");
        }
    }
}

#[test]
fn configuration_2_needs_less_leg_input_energy() {
    let one = hopper(&spec(1.0, 0.6, 40.0)).report;
    let mut s = spec(1.0, 0.6, 40.0);
    s.env.robot.leg_spring.configuration = LegConfiguration::SeriesParallel;
    let two = hopper(&s).report;
    // Same hopping…
    assert!((one.speed - two.speed).abs() < 0.05 && (one.apex - two.apex).abs() < 0.03);
    // …for less leg-motor input per metre.
    let per_metre = |r: &rollout::EnergyReport| r.leg.input / (r.speed * 20.0);
    assert!(
        per_metre(&two) < per_metre(&one),
        "config 2 {} J/m vs config 1 {} J/m",
        per_metre(&two),
        per_metre(&one)
    );
}

#[test]
fn trajectory_input_needs_less_hip_input_energy_than_step() {
    let step = hopper(&spec(1.0, 0.6, 40.0)).report;
    let mut s = spec(1.0, 0.6, 40.0);
    s.raibert.foot_placement = FootPlacementInput::Trajectory;
    let trajectory = hopper(&s).report;
    assert!((step.speed - trajectory.speed).abs() < 0.05);
    assert!(
        trajectory.hip.input < step.hip.input,
        "trajectory {} J vs step {} J",
        trajectory.hip.input,
        step.hip.input
    );
}

#[test]
fn energy_report_is_deterministic_and_physical() {
    let a = hopper(&spec(1.0, 0.6, 30.0));
    let b = hopper(&spec(1.0, 0.6, 30.0));
    assert_eq!(a.report, b.report);
    let r = a.report;
    assert!(
        r.ledger_closure < 1e-3,
        "ledger closure {}",
        r.ledger_closure
    );
    // Motors convert less than they take in; COT exceeds specific resistance.
    for efficiency in [r.leg_efficiency, r.hip_efficiency] {
        assert!(
            efficiency.is_some_and(|e| e > 0.0 && e < 1.0),
            "{efficiency:?}"
        );
    }
    let (cot, resistance) = (r.cost_of_transport.unwrap(), r.specific_resistance.unwrap());
    assert!(cot > resistance && resistance > 0.0);
    assert!((0.15..0.3).contains(&r.stance_time));
}

#[test]
fn ideal_mode_reports_no_efficiency() {
    // Ideal actuators' input and output are both mechanical work: their ratio is no
    // efficiency (it read 194.6 % for the hip).
    let mut s = spec(1.0, 0.6, 10.0);
    s.env.robot.actuators.mode = ActuationMode::Ideal;
    let r = hopper(&s);
    assert!(r.report.hip.input > 0.0 && r.report.leg.input > 0.0);
    assert_eq!(
        (r.report.hip_efficiency, r.report.leg_efficiency),
        (None, None)
    );
    assert_eq!(r.episode.efficiency(), None);
    assert!(r.report.cost_of_transport.is_some());
}

#[test]
fn hopping_in_place_has_no_cost_of_transport_in_either_actuation_mode() {
    // Hopping in place drifts by micrometres, in either direction: E / (M g d) measured
    // the drift (2.7e7 in ideal mode, where the drift was forward). Per-distance figures
    // are defined from a centimetre on, both or neither.
    for mode in [ActuationMode::DcMotor, ActuationMode::Ideal] {
        let mut s = spec(0.0, 0.6, 20.0);
        s.env.robot.actuators.mode = mode;
        let r = hopper(&s);
        assert_eq!(r.fell_at, None, "{mode:?}");
        let travelled = r.report.speed * (s.duration - s.report_from);
        assert!(
            travelled.abs() < MIN_TRANSPORT_DISTANCE,
            "{mode:?}: {travelled} m"
        );
        assert!(r.report.leg.input > 0.0, "{mode:?}: the leg worked");
        assert_eq!(
            (r.report.cost_of_transport, r.report.specific_resistance),
            (None, None),
            "{mode:?}"
        );
        assert!(
            r.episode.distance.abs() < MIN_TRANSPORT_DISTANCE,
            "{mode:?}"
        );
        assert_eq!(
            (r.episode.cost_of_transport, r.episode.specific_resistance),
            (None, None),
            "{mode:?}"
        );
    }
}

#[test]
fn running_backward_has_a_cost_of_transport_like_running_forward() {
    // The speed command reaches -100 m/s and Raibert tracks -1 m/s; the per-distance
    // figures were undefined for any backward run (the distance was taken signed).
    let forward = hopper(&spec(1.0, 0.6, 20.0));
    let backward = hopper(&spec(-1.0, 0.6, 20.0));
    assert_eq!(backward.fell_at, None);
    assert!(
        backward.report.speed < -0.9,
        "{} m/s",
        backward.report.speed
    );
    let (Some(cot_forward), Some(cot_backward)) = (
        forward.report.cost_of_transport,
        backward.report.cost_of_transport,
    ) else {
        panic!(
            "undefined: {:?} / {:?}",
            forward.report.cost_of_transport, backward.report.cost_of_transport
        )
    };
    assert!(backward.report.specific_resistance.is_some());
    assert!(backward.episode.cost_of_transport.is_some());
    // The machine is nearly symmetric fore and aft (the hip offset and the leg's mass
    // distribution are not): the same gait costs about the same per metre.
    assert!(
        (cot_backward / cot_forward - 1.0).abs() < 0.25,
        "{cot_backward} backward against {cot_forward} forward"
    );
}

/// Share of the stance ticks (Compression and Thrust, after the first 2 s) in which the
/// biped's idle foot is below the ground.
fn idle_foot_on_ground_share(configuration: LegConfiguration, mode: ActuationMode) -> f64 {
    let mut config = EnvConfig::default();
    config.robot.leg_spring.configuration = configuration;
    config.robot.actuators.mode = mode;
    config.task.episode_steps = u32::MAX;
    let command = Command {
        speed: 1.0,
        height: 0.6,
    };
    let mut env = Env::<7, 2>::new(&ValidConfig::new(config).unwrap(), 3).unwrap();
    env.reset_with(None, Some(command)).unwrap();
    let params = RaibertParams::scheduled(&config.robot);
    let mut controller = Raibert::<2>::new(params, command).unwrap();
    let (mut stance, mut touching) = (0usize, 0usize);
    for _ in 0..1000 {
        let outcome = env.step_with(|robot, state| {
            let drive = controller.act(robot, state);
            if state.time > 2.0 && matches!(controller.phase(), Phase::Compression | Phase::Thrust)
            {
                stance += 1;
                let idle = 1 - controller.active_leg();
                if robot.foot(state, idle).position.y < 0.0 {
                    touching += 1;
                }
            }
            drive
        });
        assert!(!outcome.terminated, "{configuration:?} {mode:?} fell");
    }
    touching as f64 / stance as f64
}

#[test]
fn the_biped_idle_foot_stays_off_the_ground_through_the_other_legs_stance() {
    // Mirroring the stance leg put the idle foot on the ground for 40 % (configuration 1)
    // to 75 % (configuration 2) of Compression and Thrust: it carried up to half the load.
    for configuration in [LegConfiguration::Series, LegConfiguration::SeriesParallel] {
        for mode in [ActuationMode::DcMotor, ActuationMode::Ideal] {
            let share = idle_foot_on_ground_share(configuration, mode);
            assert!(share < 0.02, "{configuration:?} {mode:?}: {share}");
        }
    }
}
