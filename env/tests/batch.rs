//! Batch semantics: determinism across thread counts, autoreset modes, input validation
//! (memory per environment is counted on the heap in `no_alloc.rs`).

use stance_env::{AutoresetMode, BipedBatch, EnvConfig, Error, HopperBatch, ValidConfig};

fn actions(n: usize, width: usize, t: usize) -> Vec<f32> {
    (0..n * width)
        .map(|i| ((i * 7 + t * 13) % 17) as f32 / 8.0 - 1.0)
        .collect()
}

fn run(threads: usize) -> (Vec<f32>, Vec<f64>) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut batch =
            BipedBatch::new(&ValidConfig::default(), 8, 42, AutoresetMode::SameStep).unwrap();
        batch.reset(None, None).unwrap();
        let mut rewards = Vec::new();
        for t in 0..60 {
            batch.step(&actions(8, 4, t)).unwrap();
            rewards.extend(batch.outcomes().iter().map(|o| o.reward));
        }
        (batch.observations().to_vec(), rewards)
    })
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let one = run(1);
    let two = run(2);
    assert_eq!(one.0, two.0);
    assert_eq!(one.1, two.1);
}

#[test]
fn bad_input_is_rejected_and_changes_nothing() {
    let mut batch =
        HopperBatch::new(&ValidConfig::default(), 4, 0, AutoresetMode::NextStep).unwrap();
    assert!(matches!(
        batch.step(&[0.0; 8]),
        Err(Error::NeedsReset { index: 0 })
    ));
    batch.reset(None, None).unwrap();
    let snapshot: Vec<_> = batch.envs().iter().map(|e| *e.state()).collect();
    assert!(matches!(
        batch.step(&[0.0; 7]),
        Err(Error::Shape {
            got: 7,
            expected: 8,
            ..
        })
    ));
    let mut nan = [0.0f32; 8];
    nan[5] = f32::NAN;
    assert!(matches!(
        batch.step(&nan),
        Err(Error::NotFinite { index: 5, .. })
    ));
    let after: Vec<_> = batch.envs().iter().map(|e| *e.state()).collect();
    assert_eq!(snapshot, after);
}

/// Steps an idle hopper batch until env 0 terminates; returns the batch.
fn until_end(mode: AutoresetMode) -> HopperBatch {
    let mut batch = HopperBatch::new(&ValidConfig::default(), 2, 3, mode).unwrap();
    batch.reset(None, None).unwrap();
    for _ in 0..1000 {
        match batch.step(&[0.0; 4]) {
            // Disabled mode: env 1 may end first; reset it and carry on.
            Err(Error::NeedsReset { index: 1 }) => batch.reset(Some(&[false, true]), None).unwrap(),
            result => result.unwrap(),
        }
        if batch.outcomes()[0].terminated {
            return batch;
        }
    }
    panic!("an idle hopper never fell");
}

#[test]
fn same_step_autoreset_returns_final_and_fresh_observations() {
    let batch = until_end(AutoresetMode::SameStep);
    let d = HopperBatch::observation_len();
    assert!(batch.autoreset_now()[0]);
    let fresh = &batch.observations()[..d];
    let last = &batch.final_observations()[..d];
    // Fresh episode: body back near 0.6 m; the final one ended fallen.
    assert!((fresh[0] - 0.6).abs() <= 0.011, "fresh height {}", fresh[0]);
    assert_ne!(fresh, last);
}

#[test]
fn next_step_autoreset_resets_on_the_following_step() {
    let mut batch = until_end(AutoresetMode::NextStep);
    assert!(!batch.autoreset_now()[0]);
    batch.step(&[1.0; 4]).unwrap();
    assert!(batch.autoreset_now()[0]);
    let o = batch.outcomes()[0];
    assert!(o.reward == 0.0 && !o.terminated && !o.truncated);
    assert!((batch.observations()[0] - 0.6).abs() <= 0.011);
}

#[test]
fn disabled_autoreset_requires_an_explicit_masked_reset() {
    let mut batch = until_end(AutoresetMode::Disabled);
    assert!(matches!(
        batch.step(&[0.0; 4]),
        Err(Error::NeedsReset { index: 0 })
    ));
    batch.reset(Some(&[true, false]), None).unwrap();
    batch.step(&[0.0; 4]).unwrap();
}

fn hoppers(n: usize, mode: AutoresetMode) -> HopperBatch {
    let mut batch = HopperBatch::new(&ValidConfig::default(), n, 11, mode).unwrap();
    batch.reset(None, None).unwrap();
    batch
}

#[test]
fn baseline_step_hops_and_matches_a_hand_driven_raibert() {
    use stance_env::batch::Baseline;
    use stance_env::control::{Raibert, RaibertParams};
    use stance_env::task::Env;

    let mut batch = hoppers(2, AutoresetMode::Disabled);
    let mut env = Env::<5, 1>::new(&ValidConfig::default(), 11).unwrap();
    env.reset(None).unwrap();
    let mut raibert = Raibert::<1>::new(RaibertParams::default(), env.command()).unwrap();
    for _ in 0..500 {
        batch.step_baseline(None, Baseline::default()).unwrap();
        let by_hand = env.step_with(|robot, state| robot.saturate(&raibert.act(robot, state)));
        assert_eq!(
            batch.outcomes()[0],
            by_hand,
            "the batch's baseline is the controller"
        );
        assert!(!by_hand.terminated, "Raibert keeps hopping for 5 s");
        let applied = &batch.applied_actions()[..2];
        assert!(
            applied.iter().all(|a| (-1.0..=1.0).contains(a)),
            "{applied:?}"
        );
    }
    assert!(
        env.state().q[0] > 2.0,
        "it moved forward: {}",
        env.state().q[0]
    );
}

#[test]
fn zero_residual_is_the_baseline_and_masks_mix_policies() {
    use stance_env::batch::Baseline;
    let mut plain = hoppers(3, AutoresetMode::NextStep);
    let mut residual = plain.clone();
    let mut mixed = plain.clone();
    let zeros = vec![0.0f32; 6];
    let mask = [true, false, true];
    for _ in 0..50 {
        plain.step_baseline(None, Baseline::default()).unwrap();
        let r = Baseline {
            mask: None,
            residual: true,
        };
        residual.step_baseline(Some(&zeros), r).unwrap();
        let m = Baseline {
            mask: Some(&mask),
            residual: false,
        };
        mixed.step_baseline(Some(&zeros), m).unwrap();
    }
    assert_eq!(plain.observations(), residual.observations());
    let d = HopperBatch::observation_len();
    assert_eq!(plain.observations()[..d], mixed.observations()[..d]);
    assert_ne!(
        plain.observations()[d..2 * d],
        mixed.observations()[d..2 * d]
    );
    assert_eq!(
        &mixed.applied_actions()[2..4],
        &[0.0, 0.0],
        "env 1 took the caller's zeros"
    );

    let missing = plain.step_baseline(
        None,
        Baseline {
            mask: Some(&mask),
            residual: false,
        },
    );
    assert!(
        matches!(missing, Err(Error::InvalidParameter { ref field, .. }) if field == "actions")
    );
}

#[test]
fn snapshot_restore_is_exact_and_refuses_another_robot() {
    let mut batch = hoppers(2, AutoresetMode::SameStep);
    let act = actions(2, 2, 3);
    for _ in 0..20 {
        batch.step(&act).unwrap();
    }
    let snapshot = batch.snapshot(1).unwrap();
    let mut expected = Vec::new();
    for _ in 0..30 {
        batch.step(&act).unwrap();
        expected.push(batch.observations()[16..].to_vec());
    }
    batch.restore(1, &snapshot).unwrap();
    for row in expected {
        batch.step(&act).unwrap();
        assert_eq!(
            batch.observations()[16..],
            row[..],
            "restored env replays bit for bit"
        );
    }
    let mut bipeds =
        BipedBatch::new(&ValidConfig::default(), 1, 0, AutoresetMode::SameStep).unwrap();
    assert!(matches!(
        bipeds.restore(0, &snapshot),
        Err(Error::Snapshot(_))
    ));
    assert!(matches!(
        batch.snapshot(2),
        Err(Error::InvalidParameter { .. })
    ));
}

#[test]
fn reset_with_seeds_and_commands() {
    use stance_env::batch::ResetOptions;
    use stance_env::task::Command;
    let mut batch = hoppers(2, AutoresetMode::SameStep);
    let commands = [
        Command {
            speed: 0.5,
            height: 0.7,
        },
        Command {
            speed: 1.5,
            height: 0.6,
        },
    ];
    let options = ResetOptions {
        seeds: Some(&[7, 7]),
        commands: Some(&commands),
        mask: None,
    };
    batch.reset_with(options).unwrap();
    let obs = batch.observations();
    assert_eq!(obs[..14], obs[16..30], "same seed, same start");
    assert_eq!(&obs[14..16], &[0.5, 0.7]);
    assert_eq!(&obs[30..32], &[1.5, 0.6]);
    let bad = [Command {
        speed: 1.0,
        height: -0.1,
    }; 2];
    let err = batch.reset_with(ResetOptions {
        commands: Some(&bad),
        ..ResetOptions::default()
    });
    assert!(err.unwrap_err().to_string().contains("commands[0].height"));
    // A reset command is held to the range the configuration's command is (a speed of
    // 1000 m/s was accepted here while task.speed_command refused it).
    let range = stance_env::config::range_of("task.speed_command").unwrap();
    for speed in [range.high * 1.01, range.low * 1.01, range.high] {
        let commands = [Command { speed, height: 0.6 }; 2];
        let result = batch.reset_with(ResetOptions {
            commands: Some(&commands),
            ..ResetOptions::default()
        });
        if speed == range.high {
            result.unwrap();
        } else {
            assert!(
                result
                    .unwrap_err()
                    .to_string()
                    .contains("commands[0].speed"),
                "speed {speed} accepted"
            );
        }
    }
    let short = batch.reset_with(ResetOptions {
        seeds: Some(&[1]),
        ..ResetOptions::default()
    });
    assert!(matches!(short, Err(Error::Shape { .. })));
}

#[test]
fn every_way_to_set_a_command_holds_it_to_the_published_ranges() {
    use stance_env::control::{Raibert, RaibertParams};
    use stance_env::task::{Command, Env};
    let mut env = Env::<5, 1>::new(&ValidConfig::default(), 1).unwrap();
    env.reset(None).unwrap();
    let good = Command {
        speed: 1.25,
        height: 0.65,
    };
    let speed = stance_env::config::range_of("task.speed_command").unwrap();
    let too_fast = Command {
        speed: speed.high * 2.0,
        height: 0.6,
    };
    let not_a_height = Command {
        speed: 1.0,
        height: f64::NAN,
    };
    env.set_command(good).unwrap();
    for bad in [too_fast, not_a_height] {
        let error = env.set_command(bad).unwrap_err().to_string();
        assert!(error.contains("command."), "{error}");
        assert_eq!(env.command(), good, "a refused command leaves the old one");
    }
    assert!(Raibert::<1>::new(RaibertParams::default(), too_fast).is_err());
    let mut controller = Raibert::<1>::new(RaibertParams::default(), good).unwrap();
    assert!(controller.set_command(not_a_height).is_err());
    assert!(controller.restart(too_fast).is_err());
    assert_eq!(controller.command(), good);
    controller.restart(env.command()).unwrap();
}

#[test]
fn randomised_episodes_differ_reproducibly_and_reports_are_kept() {
    use stance_env::randomise::Randomisation;
    let mut config = EnvConfig {
        randomisation: Randomisation {
            mass: [0.7, 1.3],
            ..Randomisation::default()
        },
        ..EnvConfig::default()
    };
    config.task.episode_steps = 5;
    let run = || {
        let mut batch = HopperBatch::new(
            &ValidConfig::new(config).unwrap(),
            1,
            3,
            AutoresetMode::SameStep,
        )
        .unwrap();
        batch.reset(None, None).unwrap();
        let mut masses = vec![batch.envs()[0].robot().params().body.mass];
        for _ in 0..15 {
            batch.step(&[0.0, 0.0]).unwrap();
            if batch.autoreset_now()[0] {
                masses.push(batch.envs()[0].robot().params().body.mass);
            }
        }
        (masses, batch.envs()[0].last_episode().copied())
    };
    let (masses, last) = run();
    assert_eq!(masses.len(), 4, "three truncations, four episodes");
    assert!(masses.windows(2).all(|w| w[0] != w[1]), "{masses:?}");
    let base = EnvConfig::default().robot.body.mass;
    assert!(masses.iter().all(|m| (0.7 * base..=1.3 * base).contains(m)));
    assert_eq!(run(), (masses, last), "seeded");
    assert_eq!(last.expect("an episode ended").length, 5);
}

/// A randomised batch of `n` hoppers with short episodes, stepped `steps` times on `path`
/// with `threads` threads (its chunks in parallel or, `parallel` false, one after another
/// on the calling thread): every observation, outcome and final state, as bits.
fn lane_run(
    n: usize,
    path: Option<stance_env::lane::LanePath>,
    threads: usize,
    mode: AutoresetMode,
    parallel: bool,
) -> Vec<u64> {
    use stance_env::randomise::Randomisation;
    let mut config = EnvConfig {
        randomisation: Randomisation {
            mass: [0.8, 1.2],
            ground_stiffness: [0.5, 2.0],
            ground_friction: [0.6, 1.4],
            motor_resistance: [0.9, 1.1],
        },
        ..EnvConfig::default()
    };
    config.task.episode_steps = 40;
    // Unoptimised (`cargo test` without `--release`; the README's test command is
    // release), the always-inlined 8-lane kernel's frame outgrows rayon's default 2 MiB.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .stack_size(16 << 20)
        .build()
        .unwrap();
    pool.install(|| {
        let mut batch = HopperBatch::new(&ValidConfig::new(config).unwrap(), n, 11, mode).unwrap();
        batch.set_lane_path(path);
        batch.set_parallel(parallel);
        batch.reset(None, None).unwrap();
        let mut bits = Vec::new();
        for t in 0..150 {
            batch.step(&actions(n, 2, t)).unwrap();
            bits.extend(batch.observations().iter().map(|v| u64::from(v.to_bits())));
            for o in batch.outcomes() {
                bits.extend([o.reward.to_bits(), o.x_position.to_bits()]);
                bits.push(u64::from(o.terminated) | u64::from(o.truncated) << 1);
            }
        }
        for env in batch.envs() {
            let s = serde_json::to_string(env.state()).unwrap();
            bits.extend(s.bytes().map(u64::from));
        }
        bits
    })
}

#[test]
fn lane_stepping_equals_scalar_stepping_for_any_path_batch_size_and_thread_count() {
    use stance_env::lane::LanePath;
    for mode in [AutoresetMode::NextStep, AutoresetMode::SameStep] {
        // 19 envs: chunks of 4 or 8 and a short last chunk stepped one by one.
        let scalar = lane_run(19, None, 1, mode, true);
        for path in [LanePath::Baseline, LanePath::Avx2, LanePath::Avx512] {
            assert!(
                lane_run(19, Some(path), 2, mode, true) == scalar,
                "{path:?}, {mode:?}"
            );
            // The server's inline placement: every chunk on the calling thread.
            assert!(
                lane_run(19, Some(path), 2, mode, false) == scalar,
                "{path:?}, {mode:?}, on the calling thread"
            );
        }
        // A batch of 7: one chunk of 4 and three alone, or all alone in lanes of 8.
        let lanes = lane_run(7, Some(LanePath::detect()), 1, mode, true);
        assert!(lanes == lane_run(7, None, 2, mode, true), "{mode:?}");
    }
}

/// Configurations inside every published range on which the explicit integrator gains
/// energy without bound (the linear ground's largest damping, 1e6 N·s/m; ideal actuation
/// with it): each step must come back finite, flagged `diverged` and terminal, with
/// statistics within what the server may send, and a baseline step's applied actions
/// finite (they were NaN, and the server answered INTERNAL on every call). The leg damper
/// at 1e4 N·s/m served here until it became implicit.
#[test]
fn unstable_published_configurations_diverge_flagged_with_bounded_statistics() {
    use stance_env::actuator::ActuationMode;
    use stance_env::batch::Baseline;
    use stance_env::ground::{LinearParams, NormalModel};
    for ideal in [false, true] {
        let mut config = EnvConfig::default();
        config.robot.ground.normal = NormalModel::Linear(LinearParams {
            stiffness: 5e4,
            damping: 1e6,
        });
        if ideal {
            config.robot.actuators.mode = ActuationMode::Ideal;
        }
        let config = ValidConfig::new(config).unwrap();
        for (baseline, bang_bang) in [(false, false), (false, true), (true, false)] {
            let mut batch = HopperBatch::new(&config, 8, 0, AutoresetMode::NextStep).unwrap();
            batch
                .reset_with(stance_env::batch::ResetOptions {
                    seeds: Some(&[0; 8]),
                    ..Default::default()
                })
                .unwrap();
            let mut diverged = 0;
            for t in 0..100 {
                if baseline {
                    batch.step_baseline(None, Baseline::default()).unwrap();
                    assert!(
                        batch.applied_actions().iter().all(|a| a.is_finite()),
                        "step {t}: applied actions {:?}",
                        batch.applied_actions()
                    );
                } else {
                    let actions: Vec<f32> = (0..16)
                        .map(|i| match (bang_bang, (i + t) % 3) {
                            (false, _) => 0.0,
                            (true, 0) => 1.0,
                            (true, _) => -1.0,
                        })
                        .collect();
                    batch.step(&actions).unwrap();
                }
                for (outcome, env) in batch.outcomes().iter().zip(batch.envs()) {
                    if outcome.diverged {
                        diverged += 1;
                        assert!(outcome.terminated && outcome.reward.is_finite());
                    }
                    assert!(env.episode_report().is_bounded(), "ideal {ideal}, step {t}");
                    if let Some(last) = env.last_episode() {
                        assert!(last.is_bounded(), "ideal {ideal}, step {t}");
                    }
                }
                assert!(batch.observations().iter().all(|o| o.is_finite()));
            }
            assert!(
                diverged > 0,
                "ideal {ideal}, baseline {baseline}: nothing diverged"
            );
        }
    }
}

/// A stiff ground whose state turns NaN within a step makes a friction bound NaN: the
/// step comes back diverged (it panicked in `f64::clamp` on the scalar path, and the batch
/// answered INTERNAL on every call), the same whether the environment steps alone or in
/// lanes (caller actions: baseline steps are always stepped one by one). The blow-up is
/// Hunt–Crossley's damping at its largest with no penetration factor (exponent 0) on a
/// light leg; an explicit leg damper on it did this until the damper became implicit.
#[test]
fn a_state_turning_nan_mid_step_diverges_alone_or_in_lanes_alike() {
    use stance_env::batch::Baseline;
    use stance_env::ground::{
        DoubleStateFrictionParams, FrictionModel, HuntCrossleyParams, NormalModel,
    };
    use stance_env::lane::LanePath;
    let mut config = EnvConfig::default();
    config.robot.ground.normal = NormalModel::HuntCrossley(HuntCrossleyParams {
        stiffness: 3.2449e9,
        damping: 1e8,
        stiffness_exponent: 4.0,
        damping_exponent: 0.0,
        rate_exponent: 0.0,
    });
    config.robot.ground.friction = FrictionModel::DoubleState(DoubleStateFrictionParams {
        stiffness: 1e8,
        damping: 0.0,
        mu_c: 0.0,
    });
    config.robot.leg.mass = 0.005;
    let config = ValidConfig::new(config).unwrap();
    let path = LanePath::detect();
    // Every environment of a batch from the same seed, driven alike: environment 0's
    // observations and outcomes, as bits.
    let run = |n: usize, path: Option<LanePath>, baseline: bool| {
        let mut batch = HopperBatch::new(&config, n, 0, AutoresetMode::NextStep).unwrap();
        batch.set_lane_path(path);
        batch
            .reset_with(stance_env::batch::ResetOptions {
                seeds: Some(&vec![0; n]),
                ..Default::default()
            })
            .unwrap();
        let (mut bits, mut diverged) = (Vec::new(), 0);
        for t in 0..20 {
            if baseline {
                batch.step_baseline(None, Baseline::default()).unwrap();
            } else {
                let leg = if t % 4 < 2 { 1.0 } else { -1.0 };
                batch.step(&[0.0, leg].repeat(n)).unwrap();
            }
            assert!(batch.observations().iter().all(|o| o.is_finite()));
            let o = batch.outcomes()[0];
            diverged += usize::from(o.diverged);
            bits.extend(
                batch.observations()[..16]
                    .iter()
                    .map(|v| u64::from(v.to_bits())),
            );
            bits.extend([o.reward.to_bits(), u64::from(o.diverged)]);
        }
        (bits, diverged)
    };
    for baseline in [false, true] {
        let (alone, diverged) = run(1, None, baseline);
        assert!(diverged > 0, "baseline {baseline}: nothing diverged");
        let (in_lanes, _) = run(path.width(), Some(path), baseline);
        assert!(
            in_lanes == alone,
            "baseline {baseline}: lanes differ from alone"
        );
    }
}
