//! The gRPC service end to end: a real `stance serve` process driven through the generated
//! tonic client. Every RPC, the three autoreset modes, seeding, masks, snapshots, each class
//! of bad input with its status code, concurrency, limits, expiry, health and reflection.

mod common;

use common::*;
use stance_env::{AutoresetMode, HopperBatch, ValidConfig};
use stance_proto::v1 as pb;
use tonic::Code;

const HOP: [usize; 2] = [4, 2];

fn short_episodes(steps: u32) -> pb::EnvConfig {
    pb::EnvConfig {
        task: Some(pb::Task {
            episode_steps: Some(steps),
            ..Default::default()
        }),
        ..Default::default()
    }
}

#[tokio::test]
async fn list_robots_publishes_consistent_specs() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let robots = client
        .list_robots(pb::ListRobotsRequest {})
        .await
        .unwrap()
        .into_inner()
        .robots;
    let names: Vec<&str> = robots.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["hopper", "biped"]);
    for (robot, (obs, act)) in robots.iter().zip([(16, 2), (25, 4)]) {
        let o = robot.observation.as_ref().unwrap();
        let a = robot.action.as_ref().unwrap();
        assert_eq!((o.shape[0], a.shape[0]), (obs, act), "{}", robot.name);
        assert_eq!(o.entry_names.len() as u64, obs);
        assert_eq!((o.lower.len() as u64, o.upper.len() as u64), (obs, obs));
        assert!(
            o.lower.iter().chain(&o.upper).all(|b| b.is_finite()),
            "bounds are finite"
        );
        assert!(a.lower.iter().all(|&l| l == -1.0) && a.upper.iter().all(|&u| u == 1.0));
        assert!((robot.step_dt - 0.01).abs() < 1e-12);
        let config = robot.default_config.as_ref().unwrap();
        assert!(
            config.task.as_ref().unwrap().episode_steps.is_some(),
            "defaults are filled in"
        );
    }
}

#[tokio::test]
async fn grpc_stepping_is_bit_identical_to_in_process_and_seeded() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let a = ready(&mut client, hoppers(4, 42, pb::AutoresetMode::SameStep)).await;
    let b = ready(&mut client, hoppers(4, 42, pb::AutoresetMode::SameStep)).await;
    let c = ready(&mut client, hoppers(4, 43, pb::AutoresetMode::SameStep)).await;
    let mut local =
        HopperBatch::new(&ValidConfig::default(), 4, 42, AutoresetMode::SameStep).unwrap();
    local.reset(None, None).unwrap();
    for t in 0..150 {
        let act = actions(4, 2, t);
        let ra = step(&mut client, &a, HOP, &act).await.unwrap();
        let rb = step(&mut client, &b, HOP, &act).await.unwrap();
        let rc = step(&mut client, &c, HOP, &act).await.unwrap();
        local.step(&act).unwrap();
        assert_eq!(
            ra.observations, rb.observations,
            "same seed, same bytes (step {t})"
        );
        assert_eq!(
            f32s(&ra.observations),
            local.observations(),
            "gRPC == in-process (step {t})"
        );
        let rewards: Vec<f64> = local.outcomes().iter().map(|o| o.reward).collect();
        assert_eq!(f64s(&ra.rewards), rewards);
        if t == 10 {
            assert_ne!(
                ra.observations, rc.observations,
                "another seed, another trajectory"
            );
        }
    }
}

#[tokio::test]
async fn same_step_autoreset_returns_final_observations_and_stats() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let mut request = hoppers(4, 0, pb::AutoresetMode::SameStep);
    request.config = Some(short_episodes(3));
    let id = ready(&mut client, request).await;
    for t in 0..3 {
        let r = step(&mut client, &id, HOP, &actions(4, 2, t))
            .await
            .unwrap();
        let ended = t == 2;
        assert_eq!(bools(&r.truncated), [ended; 4], "step {t}");
        assert_eq!(bools(&r.autoreset), [ended; 4]);
        let finals = f32s(&r.final_observations);
        assert_eq!(finals.len(), 4 * 16);
        if ended {
            assert_eq!(r.final_stats.len(), 4);
            let indices: Vec<u32> = r.final_stats.iter().map(|s| s.env_index).collect();
            assert_eq!(indices, [0, 1, 2, 3]);
            assert_eq!(r.final_stats[0].last_finished.as_ref().unwrap().length, 3);
            assert_ne!(
                finals[..16],
                f32s(&r.observations)[..16],
                "final obs is the old episode's"
            );
        } else {
            assert!(finals.iter().all(|&v| v == 0.0) && r.final_stats.is_empty());
        }
    }
}

#[tokio::test]
async fn next_step_and_disabled_autoreset() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let mut next = hoppers(4, 0, pb::AutoresetMode::NextStep);
    next.config = Some(short_episodes(2));
    let id = ready(&mut client, next).await;
    let zeros = vec![0.0; 8];
    step(&mut client, &id, HOP, &zeros).await.unwrap();
    let end = step(&mut client, &id, HOP, &zeros).await.unwrap();
    assert_eq!(bools(&end.truncated), [true; 4]);
    assert!(
        end.final_observations.is_none(),
        "only same-step mode sends final observations"
    );
    let after = step(&mut client, &id, HOP, &zeros).await.unwrap();
    assert_eq!(bools(&after.autoreset), [true; 4]);
    assert_eq!(f64s(&after.rewards), [0.0; 4]);

    let mut disabled = hoppers(4, 0, pb::AutoresetMode::Disabled);
    disabled.config = Some(short_episodes(2));
    let id = ready(&mut client, disabled).await;
    step(&mut client, &id, HOP, &zeros).await.unwrap();
    step(&mut client, &id, HOP, &zeros).await.unwrap();
    let err = step(&mut client, &id, HOP, &zeros).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{}", err.message());
    let mask = pb::ResetRequest {
        batch_id: id.clone(),
        mask: Some(bool_tensor(&[true, true, false, true])),
        ..Default::default()
    };
    client.reset(mask).await.unwrap();
    let err = step(&mut client, &id, HOP, &zeros).await.unwrap_err();
    assert!(err.message().contains("environment 2"), "{}", err.message());
}

#[tokio::test]
async fn reset_masks_seeds_and_commands() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(3, 5, pb::AutoresetMode::SameStep)).await;
    let before = step(&mut client, &id, [3, 2], &[0.2; 6]).await.unwrap();
    let request = pb::ResetRequest {
        batch_id: id.clone(),
        mask: Some(bool_tensor(&[false, true, true])),
        seeds: Some(u64_tensor(&[0, 9, 9])),
        commands: vec![
            pb::Command {
                speed: 1.0,
                height: 0.6,
            },
            pb::Command {
                speed: 0.5,
                height: 0.7,
            },
            pb::Command {
                speed: 1.5,
                height: 0.65,
            },
        ],
        ..Default::default()
    };
    let obs = f32s(
        &client
            .reset(request)
            .await
            .unwrap()
            .into_inner()
            .observations,
    );
    assert_eq!(
        obs[..16],
        f32s(&before.observations)[..16],
        "unmasked env untouched"
    );
    assert_eq!(obs[16..30], obs[32..46], "same per-env seed, same start");
    assert_eq!((obs[30], obs[31]), (0.5, 0.7));
    assert_eq!((obs[46], obs[47]), (1.5, 0.65));

    let both = pb::ResetRequest {
        batch_id: id.clone(),
        seed: Some(1),
        seeds: Some(u64_tensor(&[1, 2, 3])),
        ..Default::default()
    };
    let err = client.reset(both).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("seed"));
}

#[tokio::test]
async fn baseline_step_hops_and_reports_its_actions() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(2, 3, pb::AutoresetMode::Disabled)).await;
    let mut distance = 0.0;
    for _ in 0..300 {
        let r = client
            .baseline_step(pb::BaselineStepRequest {
                batch_id: id.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let result = r.result.unwrap();
        assert_eq!(
            bools(&result.terminated),
            [false, false],
            "Raibert does not fall"
        );
        let taken = f32s(&r.actions);
        assert_eq!(taken.len(), 4);
        assert!(taken.iter().all(|a| (-1.0..=1.0).contains(a)));
        distance += f32s(&result.observations)[2] as f64 * 0.01;
    }
    assert!(
        distance > 1.0,
        "it runs forward (accelerating at 0.5 m/s²): {distance} m in 3 s"
    );
    let stats = client
        .get_episode_stats(pb::GetEpisodeStatsRequest {
            batch_id: id.clone(),
            env_indices: vec![1],
        })
        .await
        .unwrap()
        .into_inner()
        .stats;
    let current = stats[0].current.as_ref().unwrap();
    assert_eq!(current.length, 300);
    assert!(current.cost_of_transport > 0.0 && current.ledger_closure < 0.01);
    assert!(stats[0].last_finished.is_none());

    let masked = pb::BaselineStepRequest {
        batch_id: id.clone(),
        mask: Some(bool_tensor(&[true, false])),
        ..Default::default()
    };
    let err = client.baseline_step(masked).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("actions"), "{}", err.message());
}

#[tokio::test]
async fn episode_stats_add_up_the_per_step_energy() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(4, 8, pb::AutoresetMode::Disabled)).await;
    let mut energy_in = [0.0f64; 4];
    for t in 0..40 {
        let r = step(&mut client, &id, HOP, &actions(4, 2, t))
            .await
            .unwrap();
        for (i, row) in f64s(&r.energy_in).chunks(2).enumerate() {
            energy_in[i] += row.iter().sum::<f64>();
        }
    }
    let stats = client
        .get_episode_stats(pb::GetEpisodeStatsRequest {
            batch_id: id,
            env_indices: vec![],
        })
        .await
        .unwrap()
        .into_inner()
        .stats;
    assert_eq!(stats.len(), 4);
    for (s, e) in stats.iter().zip(energy_in) {
        let current = s.current.as_ref().unwrap();
        assert!(
            (current.energy_in - e).abs() <= 1e-9 * e.max(1.0),
            "{} vs {e}",
            current.energy_in
        );
        let motors: f64 = current.motors.iter().map(|m| m.input).sum();
        assert!((motors - current.energy_in).abs() < 1e-9);
        assert!(e > 0.0);
    }
}

#[tokio::test]
async fn snapshot_restore_replays_exactly() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(4, 1, pb::AutoresetMode::SameStep)).await;
    for t in 0..10 {
        step(&mut client, &id, HOP, &actions(4, 2, t))
            .await
            .unwrap();
    }
    let snapshot = client
        .snapshot(pb::SnapshotRequest {
            batch_id: id.clone(),
            env_index: 2,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(snapshot.robot, pb::Robot::Hopper as i32);
    let mut later = Vec::new();
    for t in 10..30 {
        later.push(f32s(
            &step(&mut client, &id, HOP, &actions(4, 2, t))
                .await
                .unwrap()
                .observations,
        ));
    }
    // Restore into another batch's env 0 and replay env 2's actions there.
    let other = ready(&mut client, hoppers(4, 99, pb::AutoresetMode::SameStep)).await;
    let restored = pb::RestoreRequest {
        batch_id: other.clone(),
        env_index: 0,
        state: snapshot.state.clone(),
    };
    client.restore(restored).await.unwrap();
    for (k, t) in (10..30).enumerate() {
        let act = actions(4, 2, t);
        let mut replay = vec![0.0; 8];
        replay[..2].copy_from_slice(&act[4..6]);
        let obs = f32s(
            &step(&mut client, &other, HOP, &replay)
                .await
                .unwrap()
                .observations,
        );
        assert_eq!(obs[..16], later[k][32..48], "replayed step {t}");
    }
    let biped = pb::CreateBatchRequest {
        robot: pb::Robot::Biped as i32,
        ..hoppers(1, 0, pb::AutoresetMode::SameStep)
    };
    let biped = ready(&mut client, biped).await;
    let wrong = pb::RestoreRequest {
        batch_id: biped,
        env_index: 0,
        state: snapshot.state,
    };
    let err = client.restore(wrong).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("state:"), "{}", err.message());
}

#[tokio::test]
async fn bad_inputs_get_their_codes_and_disturb_no_one() {
    let server = Server::start(&[]);
    let mut bad = server.client().await;
    let mut good = server.client().await;
    let victim = ready(&mut good, hoppers(4, 21, pb::AutoresetMode::SameStep)).await;
    let mut reference =
        HopperBatch::new(&ValidConfig::default(), 4, 21, AutoresetMode::SameStep).unwrap();
    reference.reset(None, None).unwrap();
    let target = ready(&mut bad, hoppers(4, 0, pb::AutoresetMode::SameStep)).await;

    let expect = |r: Result<pb::StepResult, tonic::Status>, code: Code, names: &str| {
        let err = r.expect_err("refused");
        assert_eq!(err.code(), code, "{}", err.message());
        assert!(
            err.message().contains(names),
            "{:?} does not name {names}",
            err.message()
        );
    };
    for t in 0..20 {
        let act = actions(4, 2, t);
        match t % 5 {
            0 => expect(
                step(&mut bad, &target, [4, 3], &[0.0; 12]).await,
                Code::InvalidArgument,
                "actions",
            ),
            1 => {
                let mut nan = act.clone();
                nan[5] = f32::NAN;
                expect(
                    step(&mut bad, &target, HOP, &nan).await,
                    Code::InvalidArgument,
                    "actions[5]",
                );
            }
            2 => expect(
                step(&mut bad, "batch-404", HOP, &act).await,
                Code::NotFound,
                "batch_id",
            ),
            3 => {
                let mut inf = act.clone();
                inf[0] = f32::INFINITY;
                expect(
                    step(&mut bad, &target, HOP, &inf).await,
                    Code::InvalidArgument,
                    "actions[0]",
                );
            }
            _ => {
                let wrong_dtype = pb::StepRequest {
                    batch_id: target.clone(),
                    actions: Some(bool_tensor(&[true; 8])),
                };
                let err = bad.step(wrong_dtype).await.unwrap_err();
                assert_eq!(err.code(), Code::InvalidArgument);
                assert!(err.message().contains("dtype"));
            }
        }
        let r = step(&mut good, &victim, HOP, &act).await.unwrap();
        reference.step(&act).unwrap();
        assert_eq!(
            f32s(&r.observations),
            reference.observations(),
            "the other client is undisturbed"
        );
    }
    // The bad client's own batch lost nothing either: it still steps.
    step(&mut bad, &target, HOP, &[0.0; 8]).await.unwrap();

    let fresh = bad
        .create_batch(hoppers(2, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap()
        .into_inner()
        .batch_id;
    expect(
        step(&mut bad, &fresh, [2, 2], &[0.0; 4]).await,
        Code::FailedPrecondition,
        "reset",
    );
}

#[tokio::test]
async fn bad_configurations_name_the_field() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let cases: Vec<(pb::CreateBatchRequest, &str)> = vec![
        (
            pb::CreateBatchRequest {
                robot: 0,
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "robot",
        ),
        (
            pb::CreateBatchRequest {
                robot: 9,
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "robot",
        ),
        (hoppers(0, 0, pb::AutoresetMode::SameStep), "num_envs"),
        (
            pb::CreateBatchRequest {
                autoreset_mode: 7,
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "autoreset_mode",
        ),
        (
            pb::CreateBatchRequest {
                config: Some(pb::EnvConfig {
                    task: Some(pb::Task {
                        energy_weight: Some(-1.0),
                        ..Default::default()
                    }),
                    ..Default::default()
                }),
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "config.task.energy_weight",
        ),
        (
            pb::CreateBatchRequest {
                config: Some(pb::EnvConfig {
                    timing: Some(pb::Timing {
                        control_tick: Some(1.5e-4),
                        ..Default::default()
                    }),
                    ..Default::default()
                }),
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "config.timing.control_tick",
        ),
        (
            pb::CreateBatchRequest {
                config: Some(pb::EnvConfig {
                    mechanics: Some(pb::Mechanics {
                        body_mass: Some(-3.0),
                        ..Default::default()
                    }),
                    ..Default::default()
                }),
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "config.mechanics.body_mass",
        ),
        (
            pb::CreateBatchRequest {
                config: Some(pb::EnvConfig {
                    randomization: Some(pb::Randomization {
                        mass: Some(pb::Range {
                            low: 1.2,
                            high: 0.8,
                        }),
                        ..Default::default()
                    }),
                    ..Default::default()
                }),
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "config.randomization.mass",
        ),
        (
            pb::CreateBatchRequest {
                config: Some(pb::EnvConfig {
                    ground: Some(pb::Ground {
                        ground: Some(pb::ground::Ground::Models(pb::GroundModels::default())),
                    }),
                    ..Default::default()
                }),
                ..hoppers(1, 0, pb::AutoresetMode::SameStep)
            },
            "config.ground.models.normal",
        ),
    ];
    for (request, field) in cases {
        let err = client.create_batch(request).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{field}: {}",
            err.message()
        );
        assert!(
            err.message().contains(field),
            "{:?} does not name {field}",
            err.message()
        );
    }
    // An explicit ground model is accepted and used.
    let lugre = pb::EnvConfig {
        ground: Some(pb::Ground {
            ground: Some(pb::ground::Ground::Models(pb::GroundModels {
                normal: Some(pb::NormalModel {
                    model: Some(pb::normal_model::Model::Linear(pb::LinearNormal {
                        stiffness: 5e4,
                        damping: 300.0,
                    })),
                }),
                friction: Some(pb::FrictionModel {
                    model: Some(pb::friction_model::Model::Coulomb(pb::CoulombFriction {
                        mu_c: 0.6,
                        sigma: 0.0,
                        v_reg: 0.05,
                    })),
                }),
            })),
        }),
        ..Default::default()
    };
    let created = client
        .create_batch(pb::CreateBatchRequest {
            config: Some(lugre),
            ..hoppers(1, 0, pb::AutoresetMode::SameStep)
        })
        .await
        .unwrap()
        .into_inner();
    let ground = created
        .spec
        .unwrap()
        .default_config
        .unwrap()
        .ground
        .unwrap();
    let Some(pb::ground::Ground::Models(models)) = ground.ground else {
        panic!("models")
    };
    assert!(
        matches!(models.friction.unwrap().model, Some(pb::friction_model::Model::Coulomb(c)) if c.mu_c == 0.6)
    );
}

#[tokio::test]
async fn two_clients_step_different_batches_concurrently() {
    let server = Server::start(&[]);
    let run = |seed: u64| {
        let server = &server;
        async move {
            let mut client = server.client().await;
            let id = ready(&mut client, hoppers(64, seed, pb::AutoresetMode::SameStep)).await;
            let mut last = Vec::new();
            for t in 0..60 {
                last = f32s(
                    &step(&mut client, &id, [64, 2], &actions(64, 2, t))
                        .await
                        .unwrap()
                        .observations,
                );
            }
            last
        }
    };
    let (a, b) = tokio::join!(run(1), run(2));
    let mut local =
        HopperBatch::new(&ValidConfig::default(), 64, 1, AutoresetMode::SameStep).unwrap();
    local.reset(None, None).unwrap();
    for t in 0..60 {
        local.step(&actions(64, 2, t)).unwrap();
    }
    assert_eq!(a, local.observations());
    assert_ne!(a, b);
}

#[tokio::test]
async fn limits_answer_resource_exhausted() {
    let server = Server::start(&[
        "--max-envs-per-batch",
        "8",
        "--max-batches",
        "2",
        "--max-total-envs",
        "10",
    ]);
    let mut client = server.client().await;
    let too_big = client
        .create_batch(hoppers(9, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap_err();
    assert_eq!(too_big.code(), Code::ResourceExhausted);
    assert!(too_big.message().contains("--max-envs-per-batch"));
    let first = client
        .create_batch(hoppers(8, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap()
        .into_inner();
    let total = client
        .create_batch(hoppers(3, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap_err();
    assert_eq!(total.code(), Code::ResourceExhausted);
    assert!(total.message().contains("--max-total-envs"));
    client
        .create_batch(hoppers(2, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap();
    let count = client
        .create_batch(hoppers(1, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap_err();
    assert!(count.message().contains("--max-batches"));
    client
        .close_batch(pb::CloseBatchRequest {
            batch_id: first.batch_id.clone(),
        })
        .await
        .unwrap();
    client
        .create_batch(hoppers(1, 0, pb::AutoresetMode::SameStep))
        .await
        .expect("room again after closing");
    let closed = client
        .close_batch(pb::CloseBatchRequest {
            batch_id: first.batch_id,
        })
        .await
        .unwrap_err();
    assert_eq!(closed.code(), Code::NotFound);
}

#[tokio::test]
async fn oversized_messages_answer_resource_exhausted() {
    let server = Server::start(&["--max-message-bytes", "4000"]);
    let mut client = server.client().await;
    // A batch whose answers could not fit is refused when it is created, not when stepped.
    let err = client
        .create_batch(hoppers(1000, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert!(
        err.message().contains("--max-message-bytes"),
        "{}",
        err.message()
    );
    // The largest batch the message names does fit: every env finishing at once still answers.
    let most: usize = err
        .message()
        .split("at most ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("the message names a batch size");
    let one_more = client
        .create_batch(hoppers(most as u32 + 1, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap_err();
    assert_eq!(
        one_more.code(),
        Code::ResourceExhausted,
        "the size named is the largest"
    );
    let mut request = hoppers(most as u32, 0, pb::AutoresetMode::SameStep);
    request.config = Some(short_episodes(1));
    let batch = ready(&mut client, request).await;
    let actions = vec![0.0; 2 * most];
    let result = step(&mut client, &batch, [most, 2], &actions)
        .await
        .expect("a batch that was created always answers");
    assert_eq!(
        result.final_stats.len(),
        most,
        "every env truncated at once"
    );
    // An oversized request is refused before it is looked at, and changes nothing.
    let err = step(&mut client, &batch, [1000, 2], &vec![0.0; 2000])
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    step(&mut client, &batch, [most, 2], &actions)
        .await
        .expect("the batch still steps");
}

#[tokio::test]
async fn idle_batches_expire() {
    let server = Server::start(&["--idle-timeout", "0.3"]);
    let mut client = server.client().await;
    let idle = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    let busy = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    for _ in 0..10 {
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        step(&mut client, &busy, [1, 2], &[0.0, 0.0])
            .await
            .expect("a used batch stays");
    }
    let err = step(&mut client, &idle, [1, 2], &[0.0, 0.0])
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert!(err.message().contains("expired"), "{}", err.message());
}

#[tokio::test]
async fn a_batch_busy_longer_than_the_idle_timeout_does_not_expire() {
    let server = Server::start(&["--idle-timeout", "0.2"]);
    let mut client = server.client().await;
    // One step: 8e6 substeps (a second of 1 µs substeps for 8 hoppers), over 0.2 s and
    // so over several of the sweeps (every 50 ms here).
    let batch = ready(&mut client, slow_batch(8)).await;
    let started = std::time::Instant::now();
    step(&mut client, &batch, [8, 2], &[0.0; 16])
        .await
        .expect("the first step");
    assert!(
        started.elapsed() > std::time::Duration::from_millis(250),
        "the step was meant to outlast the idle timeout"
    );
    // Idle time counts from the answer, and the sweep skips a batch a call holds.
    step(&mut client, &batch, [8, 2], &[0.0; 16])
        .await
        .expect("a batch in use all along has not expired");
}

#[tokio::test]
async fn closing_a_batch_cancels_its_running_step_before_it_answers() {
    let server = Server::start(&["--max-batches", "1", "--max-substeps-per-call", "20000000"]);
    let mut client = server.client().await;
    // One step: 1.6e7 substeps, about a second of both cores.
    let batch = ready(&mut client, slow_batch(16)).await;
    let spawn_step =
        |client: &pb::stance_service_client::StanceServiceClient<tonic::transport::Channel>| {
            let (mut client, id) = (client.clone(), batch.clone());
            tokio::spawn(async move { step(&mut client, &id, [16, 2], &[0.0; 32]).await })
        };
    let pause = || tokio::time::sleep(std::time::Duration::from_millis(150));
    let running = spawn_step(&client);
    pause().await;
    let queued = spawn_step(&client);
    pause().await;
    client
        .close_batch(pb::CloseBatchRequest {
            batch_id: batch.clone(),
        })
        .await
        .expect("closed");
    // The step was stopped, not left to run on with the batch's quota already free, and
    // the one waiting behind it never ran.
    match running.await.expect("the stepping task") {
        Ok(_) => panic!("the step ran to its end after CloseBatch answered"),
        Err(status) => assert_eq!(status.code(), Code::Cancelled, "{status:?}"),
    }
    match queued.await.expect("the queued task") {
        Ok(_) => panic!("a step queued behind CloseBatch ran"),
        Err(status) => assert_eq!(status.code(), Code::NotFound, "{status:?}"),
    }
    // The only batch --max-batches allows is free again once CloseBatch has answered.
    ready(&mut client, hoppers(2, 0, pb::AutoresetMode::SameStep)).await;
    let gone = step(&mut client, &batch, [16, 2], &[0.0; 32]).await;
    assert_eq!(gone.expect_err("closed").code(), Code::NotFound);
}

#[tokio::test]
async fn diverged_simulations_are_flagged_and_never_send_nan() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    // The coarsest substep the ranges allow (1 ms) on the stiffest leg spring and lightest
    // leg they allow (omega h = 14) cannot stay finite: stable ranges are not promised,
    // but a diverging state is reported, never sent.
    let coarse = pb::EnvConfig {
        timing: Some(pb::Timing {
            substep: Some(1e-3),
            control_tick: Some(1e-3),
            env_step: Some(1e-2),
        }),
        mechanics: Some(pb::Mechanics {
            leg_spring_stiffness: Some(1e6),
            leg_mass: Some(0.005),
            ..Default::default()
        }),
        ..Default::default()
    };
    let mut request = hoppers(2, 0, pb::AutoresetMode::Disabled);
    request.config = Some(coarse);
    let id = ready(&mut client, request).await;
    let mut diverged = false;
    for t in 0..200 {
        let r = step(&mut client, &id, [2, 2], &actions(2, 2, t)).await;
        let r = r.expect("steps");
        assert!(f32s(&r.observations).iter().all(|v| v.is_finite()));
        assert!(f64s(&r.rewards).iter().all(|v| v.is_finite()));
        let flags = bools(&r.diverged);
        let terminated = bools(&r.terminated);
        if flags.iter().any(|&d| d) {
            assert!(
                flags.iter().zip(&terminated).all(|(&d, &t)| !d || t),
                "diverged ⇒ terminated"
            );
            diverged = true;
            break;
        }
        if terminated.iter().any(|&x| x) {
            let mask = pb::ResetRequest {
                batch_id: id.clone(),
                mask: Some(bool_tensor(&terminated)),
                ..Default::default()
            };
            client.reset(mask).await.unwrap();
        }
    }
    assert!(diverged, "the coarse substep should have diverged");
}

#[tokio::test]
async fn health_reflection_and_graceful_shutdown() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let server = Server::start(&["--shutdown-grace", "1.5"]);
    let mut health = HealthClient::new(server.channel().await);
    for service in ["", "stance.v1.StanceService"] {
        let status = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status;
        assert_eq!(status, ServingStatus::Serving as i32, "{service:?}");
    }

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(server.channel().await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = reflection
        .server_reflection_info(tokio_stream::once(request))
        .await
        .unwrap()
        .into_inner();
    let response = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("a service list")
    };
    assert!(
        list.service
            .iter()
            .any(|s| s.name == "stance.v1.StanceService"),
        "{:?}",
        list.service
    );

    server.terminate();
    tokio::time::sleep(std::time::Duration::from_millis(400)).await;
    let status = health
        .check(HealthCheckRequest {
            service: "stance.v1.StanceService".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        ServingStatus::NotServing as i32,
        "NOT_SERVING once shutdown begins"
    );
    assert!(server.wait(), "exits cleanly after SIGTERM");
}

#[tokio::test]
async fn inline_and_pool_stepping_give_the_same_bytes() {
    // 4 hoppers (400 substeps a step) step inline by default, on the pool with
    // --inline-substeps 0: the answers must not depend on where the call ran.
    let inline = Server::start(&[]);
    let pooled = Server::start(&["--inline-substeps", "0"]);
    let (mut ci, mut cp) = (inline.client().await, pooled.client().await);
    let a = ready(&mut ci, hoppers(4, 7, pb::AutoresetMode::SameStep)).await;
    let b = ready(&mut cp, hoppers(4, 7, pb::AutoresetMode::SameStep)).await;
    for t in 0..200 {
        let act = actions(4, 2, t);
        let ra = step(&mut ci, &a, HOP, &act).await.unwrap();
        let rb = step(&mut cp, &b, HOP, &act).await.unwrap();
        assert_eq!(ra, rb, "inline == pool (step {t})");
    }
}
