//! The hostile battery: what a careless or hostile client can send, against a real server.
//! Every case asserts the documented status, that a failed call changed nothing, that
//! accepted inputs give finite answers within the published bounds, and that the server
//! keeps serving a bystander whose results stay bit-identical to a twin's.

mod common;

use std::time::{Duration, Instant};

use common::*;
use stance_proto::v1 as pb;
use tonic::Code;

/// Hostile values for every numeric field.
const HOSTILE: [f64; 11] = [
    -1.0,
    0.0,
    5e-324,
    1e-300,
    1e-12,
    1e12,
    1e300,
    f64::MAX,
    -f64::MAX,
    f64::NAN,
    f64::INFINITY,
];

type Setter = fn(&mut pb::EnvConfig, f64);

fn models(normal: pb::normal_model::Model, friction: pb::friction_model::Model) -> pb::Ground {
    pb::Ground {
        ground: Some(pb::ground::Ground::Models(pb::GroundModels {
            normal: Some(pb::NormalModel {
                model: Some(normal),
            }),
            friction: Some(pb::FrictionModel {
                model: Some(friction),
            }),
        })),
    }
}

fn bliman_sorine() -> pb::friction_model::Model {
    pb::friction_model::Model::BlimanSorine(pb::BlimanSorineFriction {
        f_k: 0.6,
        s_p: 1e-3,
    })
}

fn hunt_crossley() -> pb::normal_model::Model {
    pb::normal_model::Model::HuntCrossley(pb::HuntCrossleyNormal {
        stiffness: 5e4,
        damping: 3.75e4,
        stiffness_exponent: 1.0,
        damping_exponent: 1.0,
        rate_exponent: 1.0,
    })
}

/// Sets one normal-model field on a ground whose friction is the default's.
fn normal(c: &mut pb::EnvConfig, model: pb::normal_model::Model) {
    c.ground = Some(models(model, bliman_sorine()));
}

/// Sets one friction-model field on a ground whose normal model is the default's.
fn friction(c: &mut pb::EnvConfig, model: pb::friction_model::Model) {
    c.ground = Some(models(hunt_crossley(), model));
}

fn timing(c: &mut pb::EnvConfig) -> &mut pb::Timing {
    c.timing.get_or_insert_with(Default::default)
}

fn task(c: &mut pb::EnvConfig) -> &mut pb::Task {
    c.task.get_or_insert_with(Default::default)
}

fn mech(c: &mut pb::EnvConfig) -> &mut pb::Mechanics {
    c.mechanics.get_or_insert_with(Default::default)
}

fn random(c: &mut pb::EnvConfig) -> &mut pb::Randomization {
    c.randomization.get_or_insert_with(Default::default)
}

fn range(low: f64, high: f64) -> Option<pb::Range> {
    Some(pb::Range { low, high })
}

/// Every numeric field of `EnvConfig`, by its proto path, with a setter.
fn fields() -> Vec<(&'static str, Setter)> {
    use pb::friction_model::Model as F;
    use pb::normal_model::Model as N;
    vec![
        ("timing.substep", |c, v| timing(c).substep = Some(v)),
        ("timing.control_tick", |c, v| {
            timing(c).control_tick = Some(v)
        }),
        ("timing.env_step", |c, v| timing(c).env_step = Some(v)),
        ("task.healthy_bonus", |c, v| task(c).healthy_bonus = Some(v)),
        ("task.energy_weight", |c, v| task(c).energy_weight = Some(v)),
        ("task.tracking_weight", |c, v| {
            task(c).tracking_weight = Some(v)
        }),
        ("task.height_weight", |c, v| task(c).height_weight = Some(v)),
        ("task.attitude_weight", |c, v| {
            task(c).attitude_weight = Some(v)
        }),
        ("task.fall_penalty", |c, v| task(c).fall_penalty = Some(v)),
        ("task.reset_height", |c, v| task(c).reset_height = Some(v)),
        ("task.reset_speed", |c, v| task(c).reset_speed = Some(v)),
        ("task.reset_noise", |c, v| task(c).reset_noise = Some(v)),
        ("task.max_pitch", |c, v| task(c).max_pitch = Some(v)),
        ("task.speed_command", |c, v| {
            task(c).speed_command = range(v.min(1.0), v.max(1.0))
        }),
        ("task.height_command", |c, v| {
            task(c).height_command = range(v.min(0.6), v.max(0.6))
        }),
        ("mechanics.body_mass", |c, v| mech(c).body_mass = Some(v)),
        ("mechanics.body_inertia", |c, v| {
            mech(c).body_inertia = Some(v)
        }),
        ("mechanics.hip_mass", |c, v| mech(c).hip_mass = Some(v)),
        ("mechanics.leg_mass", |c, v| mech(c).leg_mass = Some(v)),
        ("mechanics.leg_spring_stiffness", |c, v| {
            mech(c).leg_spring_stiffness = Some(v)
        }),
        ("mechanics.leg_spring_damping", |c, v| {
            mech(c).leg_spring_damping = Some(v)
        }),
        ("mechanics.hip_gear_ratio", |c, v| {
            mech(c).hip_gear_ratio = Some(v)
        }),
        ("mechanics.leg_screw_lead", |c, v| {
            mech(c).leg_screw_lead = Some(v)
        }),
        ("mechanics.hip_motor_resistance", |c, v| {
            mech(c).hip_motor_resistance = Some(v)
        }),
        ("mechanics.leg_motor_resistance", |c, v| {
            mech(c).leg_motor_resistance = Some(v)
        }),
        ("mechanics.supply_voltage", |c, v| {
            mech(c).supply_voltage = Some(v)
        }),
        ("mechanics.ideal_hip_torque", |c, v| {
            mech(c).ideal_hip_torque = Some(v)
        }),
        ("mechanics.ideal_leg_force", |c, v| {
            mech(c).ideal_leg_force = Some(v)
        }),
        ("mechanics.gravity", |c, v| mech(c).gravity = Some(v)),
        ("randomization.ground_stiffness", |c, v| {
            random(c).ground_stiffness = range(v.min(1.0), v.max(1.0))
        }),
        ("randomization.ground_friction", |c, v| {
            random(c).ground_friction = range(v.min(1.0), v.max(1.0))
        }),
        ("randomization.mass", |c, v| {
            random(c).mass = range(v.min(1.0), v.max(1.0))
        }),
        ("randomization.motor_resistance", |c, v| {
            random(c).motor_resistance = range(v.min(1.0), v.max(1.0))
        }),
        ("ground.models.normal.linear.stiffness", |c, v| {
            normal(
                c,
                N::Linear(pb::LinearNormal {
                    stiffness: v,
                    damping: 300.0,
                }),
            )
        }),
        ("ground.models.normal.linear.damping", |c, v| {
            normal(
                c,
                N::Linear(pb::LinearNormal {
                    stiffness: 5e4,
                    damping: v,
                }),
            )
        }),
        ("ground.models.normal.hertz.stiffness", |c, v| {
            normal(
                c,
                N::Hertz(pb::HertzNormal {
                    stiffness: v,
                    exponent: 2.31,
                }),
            )
        }),
        ("ground.models.normal.hertz.exponent", |c, v| {
            normal(
                c,
                N::Hertz(pb::HertzNormal {
                    stiffness: 7.21e7,
                    exponent: v,
                }),
            )
        }),
        ("ground.models.normal.hunt_crossley.stiffness", |c, v| {
            let N::HuntCrossley(mut p) = hunt_crossley() else {
                unreachable!()
            };
            p.stiffness = v;
            normal(c, N::HuntCrossley(p))
        }),
        ("ground.models.normal.hunt_crossley.damping", |c, v| {
            let N::HuntCrossley(mut p) = hunt_crossley() else {
                unreachable!()
            };
            p.damping = v;
            normal(c, N::HuntCrossley(p))
        }),
        (
            "ground.models.normal.hunt_crossley.stiffness_exponent",
            |c, v| {
                let N::HuntCrossley(mut p) = hunt_crossley() else {
                    unreachable!()
                };
                p.stiffness_exponent = v;
                normal(c, N::HuntCrossley(p))
            },
        ),
        (
            "ground.models.normal.hunt_crossley.damping_exponent",
            |c, v| {
                let N::HuntCrossley(mut p) = hunt_crossley() else {
                    unreachable!()
                };
                p.damping_exponent = v;
                normal(c, N::HuntCrossley(p))
            },
        ),
        (
            "ground.models.normal.hunt_crossley.rate_exponent",
            |c, v| {
                let N::HuntCrossley(mut p) = hunt_crossley() else {
                    unreachable!()
                };
                p.rate_exponent = v;
                normal(c, N::HuntCrossley(p))
            },
        ),
        ("ground.models.normal.double_state.k1", |c, v| {
            normal(
                c,
                N::DoubleState(pb::DoubleStateNormal {
                    k1: v,
                    k2: 2.5e5,
                    damping: 100.0,
                }),
            )
        }),
        ("ground.models.normal.double_state.k2", |c, v| {
            normal(
                c,
                N::DoubleState(pb::DoubleStateNormal {
                    k1: 5e4,
                    k2: v,
                    damping: 100.0,
                }),
            )
        }),
        ("ground.models.normal.double_state.damping", |c, v| {
            normal(
                c,
                N::DoubleState(pb::DoubleStateNormal {
                    k1: 5e4,
                    k2: 2.5e5,
                    damping: v,
                }),
            )
        }),
        ("ground.models.friction.coulomb.mu_c", |c, v| {
            friction(
                c,
                F::Coulomb(pb::CoulombFriction {
                    mu_c: v,
                    sigma: 0.0,
                    v_reg: 0.05,
                }),
            )
        }),
        ("ground.models.friction.coulomb.sigma", |c, v| {
            friction(
                c,
                F::Coulomb(pb::CoulombFriction {
                    mu_c: 0.5,
                    sigma: v,
                    v_reg: 0.05,
                }),
            )
        }),
        ("ground.models.friction.coulomb.v_reg", |c, v| {
            friction(
                c,
                F::Coulomb(pb::CoulombFriction {
                    mu_c: 0.5,
                    sigma: 0.0,
                    v_reg: v,
                }),
            )
        }),
        ("ground.models.friction.stribeck.v_s", |c, v| {
            friction(
                c,
                F::Stribeck(pb::StribeckFriction {
                    v_s: v,
                    ..stribeck()
                }),
            )
        }),
        ("ground.models.friction.stribeck.mu_s", |c, v| {
            friction(
                c,
                F::Stribeck(pb::StribeckFriction {
                    mu_s: v,
                    ..stribeck()
                }),
            )
        }),
        ("ground.models.friction.stribeck.k_stick", |c, v| {
            friction(
                c,
                F::Stribeck(pb::StribeckFriction {
                    k_stick: v,
                    ..stribeck()
                }),
            )
        }),
        ("ground.models.friction.stribeck.b_stick", |c, v| {
            friction(
                c,
                F::Stribeck(pb::StribeckFriction {
                    b_stick: v,
                    ..stribeck()
                }),
            )
        }),
        ("ground.models.friction.stribeck.v_stick", |c, v| {
            friction(
                c,
                F::Stribeck(pb::StribeckFriction {
                    v_stick: v,
                    ..stribeck()
                }),
            )
        }),
        ("ground.models.friction.double_state.stiffness", |c, v| {
            friction(
                c,
                F::DoubleState(pb::DoubleStateFriction {
                    stiffness: v,
                    damping: 100.0,
                    mu_c: 0.5,
                }),
            )
        }),
        ("ground.models.friction.dahl.sigma0", |c, v| {
            friction(
                c,
                F::Dahl(pb::DahlFriction {
                    sigma0: v,
                    mu_c: 1.0,
                }),
            )
        }),
        ("ground.models.friction.lugre.sigma1", |c, v| {
            friction(
                c,
                F::Lugre(pb::LuGreFriction {
                    sigma1: v,
                    ..lugre()
                }),
            )
        }),
        ("ground.models.friction.lugre.sigma2", |c, v| {
            friction(
                c,
                F::Lugre(pb::LuGreFriction {
                    sigma2: v,
                    ..lugre()
                }),
            )
        }),
        ("ground.models.friction.lugre.v_s", |c, v| {
            friction(c, F::Lugre(pb::LuGreFriction { v_s: v, ..lugre() }))
        }),
        ("ground.models.friction.bliman_sorine.f_k", |c, v| {
            friction(
                c,
                F::BlimanSorine(pb::BlimanSorineFriction { f_k: v, s_p: 1e-3 }),
            )
        }),
        ("ground.models.friction.bliman_sorine.s_p", |c, v| {
            friction(
                c,
                F::BlimanSorine(pb::BlimanSorineFriction { f_k: 0.6, s_p: v }),
            )
        }),
    ]
}

fn stribeck() -> pb::StribeckFriction {
    pb::StribeckFriction {
        mu_c: 0.5,
        mu_s: 0.7,
        v_s: 0.01,
        sigma: 0.0,
        v_stick: 1e-3,
        k_stick: 5e4,
        b_stick: 100.0,
    }
}

fn lugre() -> pb::LuGreFriction {
    pb::LuGreFriction {
        sigma0: 1e5,
        sigma1: 316.227_766_016_837_94,
        sigma2: 0.4,
        mu_c: 1.0,
        mu_s: 1.5,
        v_s: 1e-3,
    }
}

/// A bystander batch and its twin, seeded alike: after any hostile call the two still step
/// to bit-identical observations.
struct Bystander {
    ids: [String; 2],
    t: usize,
}

impl Bystander {
    async fn new(client: &mut Client) -> Self {
        let mut make = async || ready(client, hoppers(2, 77, pb::AutoresetMode::SameStep)).await;
        let ids = [make().await, make().await];
        Self { ids, t: 0 }
    }

    async fn still_served(&mut self, client: &mut Client) {
        self.t += 1;
        let a = actions(2, 2, self.t);
        let one = step(client, &self.ids[0], [2, 2], &a)
            .await
            .expect("bystander steps");
        let two = step(client, &self.ids[1], [2, 2], &a)
            .await
            .expect("twin steps");
        assert_eq!(
            f32s(&one.observations),
            f32s(&two.observations),
            "a hostile call disturbed another batch"
        );
    }
}

type Client =
    stance_proto::v1::stance_service_client::StanceServiceClient<tonic::transport::Channel>;

fn all_finite_stats(stats: &pb::GetEpisodeStatsResponse) -> bool {
    stats.stats.iter().all(|s| {
        s.current.iter().chain(&s.last_finished).all(|e| {
            let motors = e
                .motors
                .iter()
                .flat_map(|m| [m.input, m.input_signed, m.output, m.efficiency]);
            [
                e.episode_return,
                e.distance,
                e.energy_in,
                e.energy_out,
                e.cost_of_transport,
                e.specific_resistance,
                e.efficiency,
                e.ledger_closure,
                e.ledger_residual,
            ]
            .into_iter()
            .chain(motors)
            .all(f64::is_finite)
        })
    })
}

#[tokio::test]
async fn every_numeric_config_field_times_hostile_values() {
    let server = Server::start(&["--max-batches", "8"]);
    let mut client = server.client().await;
    let mut bystander = Bystander::new(&mut client).await;
    let (mut refused, mut accepted, mut worst) = (0, 0, (Duration::ZERO, String::new()));
    for (path, set) in fields() {
        for value in HOSTILE {
            let mut config = pb::EnvConfig {
                task: Some(pb::Task {
                    episode_steps: Some(4),
                    ..Default::default()
                }),
                ..Default::default()
            };
            set(&mut config, value);
            let request = pb::CreateBatchRequest {
                config: Some(config),
                ..hoppers(1, 3, pb::AutoresetMode::SameStep)
            };
            match client.create_batch(request).await {
                Err(status) => {
                    refused += 1;
                    assert_eq!(
                        status.code(),
                        Code::InvalidArgument,
                        "{path} = {value}: {status:?}"
                    );
                    assert!(
                        status.message().starts_with(&format!("config.{path}")),
                        "{path} = {value}: the error names another field: {}",
                        status.message()
                    );
                }
                Ok(created) => {
                    accepted += 1;
                    let created = created.into_inner();
                    let spec = created.spec.expect("spec");
                    let bounds = spec.observation.expect("observation spec");
                    let id = created.batch_id;
                    client
                        .reset(pb::ResetRequest {
                            batch_id: id.clone(),
                            ..Default::default()
                        })
                        .await
                        .expect("an accepted config resets");
                    for t in 0..6 {
                        let started = Instant::now();
                        let result = step(&mut client, &id, [1, 2], &actions(1, 2, t))
                            .await
                            .unwrap_or_else(|e| panic!("{path} = {value}: step {t}: {e:?}"));
                        let took = started.elapsed();
                        if took > worst.0 {
                            worst = (took, format!("{path} = {value:e}"));
                        }
                        let obs = f32s(&result.observations);
                        for (i, v) in obs.iter().enumerate() {
                            let v = f64::from(*v);
                            assert!(
                                v.is_finite() && bounds.lower[i] <= v && v <= bounds.upper[i],
                                "{path} = {value}: observation {i} = {v} outside its bounds"
                            );
                        }
                        assert!(f64s(&result.rewards).iter().all(|r| r.is_finite()));
                        assert_eq!(result.step_index, t as u64 + 1);
                    }
                    let stats = client
                        .get_episode_stats(pb::GetEpisodeStatsRequest {
                            batch_id: id.clone(),
                            env_indices: vec![],
                        })
                        .await
                        .expect("stats")
                        .into_inner();
                    assert!(
                        all_finite_stats(&stats),
                        "{path} = {value}: stats not finite"
                    );
                    client
                        .close_batch(pb::CloseBatchRequest { batch_id: id })
                        .await
                        .expect("closes");
                }
            }
        }
        bystander.still_served(&mut client).await;
    }
    println!(
        "config battery: {} fields x {} values: {refused} refused INVALID_ARGUMENT, {accepted} \
         accepted and stepped finitely; slowest accepted step {:?} ({})",
        fields().len(),
        HOSTILE.len(),
        worst.0,
        worst.1
    );
    assert!(accepted > 0 && refused > accepted);
}

#[tokio::test]
async fn tampered_and_foreign_snapshots_are_refused_and_change_nothing() {
    let server = Server::start(&[]);
    let other = Server::start(&[]);
    let mut client = server.client().await;
    let mut elsewhere = other.client().await;
    let mut bystander = Bystander::new(&mut client).await;
    let id = ready(&mut client, hoppers(2, 5, pb::AutoresetMode::SameStep)).await;
    step(&mut client, &id, [2, 2], &actions(2, 2, 0))
        .await
        .unwrap();
    let snapshot = |client: &mut Client, id: String, env_index| {
        let mut client = client.clone();
        async move {
            client
                .snapshot(pb::SnapshotRequest {
                    batch_id: id,
                    env_index,
                })
                .await
                .unwrap()
                .into_inner()
                .state
        }
    };
    let good = snapshot(&mut client, id.clone(), 0).await;
    let before = snapshot(&mut client, id.clone(), 1).await;
    let foreign_id = ready(&mut elsewhere, hoppers(1, 5, pb::AutoresetMode::SameStep)).await;
    let foreign = snapshot(&mut elsewhere, foreign_id, 0).await;
    let biped = ready(
        &mut client,
        pb::CreateBatchRequest {
            robot: pb::Robot::Biped as i32,
            ..hoppers(1, 0, pb::AutoresetMode::SameStep)
        },
    )
    .await;
    let biped_state = snapshot(&mut client, biped, 0).await;
    let mut cases: Vec<Vec<u8>> = vec![foreign, biped_state, vec![], b"{}".to_vec()];
    for i in (0..good.len()).step_by(good.len() / 64 + 1) {
        let mut flipped = good.clone();
        flipped[i] ^= 0x20;
        cases.push(flipped);
        cases.push(good[..i].to_vec());
    }
    let tried = cases.len();
    for state in cases {
        let err = client
            .restore(pb::RestoreRequest {
                batch_id: id.clone(),
                env_index: 1,
                state,
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().starts_with("state:"), "{}", err.message());
        assert!(
            !err.message().contains("struct"),
            "serializer internals: {}",
            err.message()
        );
        assert_eq!(
            snapshot(&mut client, id.clone(), 1).await,
            before,
            "a refused restore changed the env"
        );
    }
    bystander.still_served(&mut client).await;
    // The untouched snapshot restores.
    client
        .restore(pb::RestoreRequest {
            batch_id: id.clone(),
            env_index: 1,
            state: good.clone(),
        })
        .await
        .expect("this server's own snapshot restores");
    println!(
        "snapshot battery: {tried} tampered, truncated or foreign snapshots, all INVALID_ARGUMENT"
    );
}

#[tokio::test]
async fn ids_are_unguessable_and_errors_echo_little() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let a = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    let b = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    for id in [&a, &b] {
        let hex = id.strip_prefix("b-").expect("b-<hex>");
        assert_eq!(hex.len(), 32, "128 random bits");
        assert!(hex.chars().all(|c| c.is_ascii_hexdigit()));
    }
    let differing = a.chars().zip(b.chars()).filter(|(x, y)| x != y).count();
    assert!(differing > 16, "{a} and {b} look related");
    for guess in [
        "batch-1",
        "batch-2",
        "b-0",
        "b-00000000000000000000000000000001",
    ] {
        let err = step(&mut client, guess, [1, 2], &[0.0, 0.0])
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::NotFound);
    }
    let long = "x".repeat(1 << 20);
    let err = step(&mut client, &long, [1, 2], &[0.0, 0.0])
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert!(
        err.message().len() < 300,
        "echoes {} bytes",
        err.message().len()
    );
}

#[tokio::test]
async fn repeated_indices_are_refused_before_anything_is_built() {
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(4, 0, pb::AutoresetMode::SameStep)).await;
    let err = client
        .get_episode_stats(pb::GetEpisodeStatsRequest {
            batch_id: id.clone(),
            env_indices: vec![0; 2_000_000],
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("env_indices"), "{}", err.message());
    // An index out of range is named by its place in the request's field.
    let err = client
        .get_episode_stats(pb::GetEpisodeStatsRequest {
            batch_id: id.clone(),
            env_indices: vec![1, 4],
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message()
            .starts_with("env_indices[1]: 4 is out of range"),
        "{}",
        err.message()
    );
    // Up to the batch's size, repeats are answered.
    let stats = client
        .get_episode_stats(pb::GetEpisodeStatsRequest {
            batch_id: id,
            env_indices: vec![3; 4],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stats.stats.len(), 4);
}

/// Repeated fields that decode to several times their wire size (a packed `shape` entry of
/// one byte is eight in memory, an empty `Command` of two is sixteen) are refused on the
/// wire: the server's peak memory grows by about the request's own size, not by what
/// decoding it would take, and a bystander is served throughout.
#[tokio::test]
async fn repeated_fields_past_the_contract_are_refused_before_they_are_decoded() {
    const WIRE_BYTES: usize = 12 << 20;
    // Measured: 13.5 MiB with the check, 117 MiB without it.
    const GROWTH_ALLOWED_KB: u64 = 3 * (WIRE_BYTES as u64 >> 10);
    let server = Server::start(&[]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(2, 0, pb::AutoresetMode::SameStep)).await;
    let mut bystander = server.client().await;
    let bystander_id = ready(&mut bystander, hoppers(1, 1, pb::AutoresetMode::SameStep)).await;
    let refused = |answer: Result<(), tonic::Status>, expected: &str| {
        let err = answer.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().starts_with(expected), "{}", err.message());
    };
    let mut tensor = f32_tensor(&[2, 2], &[0.0; 4]);
    tensor.shape = vec![1; WIRE_BYTES];
    let shape = pb::StepRequest {
        batch_id: id.clone(),
        actions: Some(tensor),
    };
    let commands = pb::ResetRequest {
        batch_id: id.clone(),
        commands: vec![pb::Command::default(); WIRE_BYTES / 2],
        ..Default::default()
    };
    let indices = pb::GetEpisodeStatsRequest {
        batch_id: id.clone(),
        env_indices: vec![1; WIRE_BYTES],
    };
    let peak_before_kb = server.status_kb("VmHWM");
    refused(
        client.step(shape).await.map(drop),
        "actions.shape: 12582912 entries, more than 8",
    );
    step(&mut bystander, &bystander_id, [1, 2], &actions(1, 2, 0))
        .await
        .unwrap();
    refused(
        client.reset(commands).await.map(drop),
        "commands: 6291456 entries, more than 65536",
    );
    step(&mut bystander, &bystander_id, [1, 2], &actions(1, 2, 1))
        .await
        .unwrap();
    refused(
        client.get_episode_stats(indices).await.map(drop),
        "env_indices: 12582912 entries, more than 65536",
    );
    step(&mut bystander, &bystander_id, [1, 2], &actions(1, 2, 2))
        .await
        .unwrap();
    let growth_kb = server.status_kb("VmHWM") - peak_before_kb;
    assert!(
        growth_kb < GROWTH_ALLOWED_KB,
        "the server's peak memory grew by {growth_kb} kB for {} kB requests",
        WIRE_BYTES >> 10
    );
}

#[tokio::test]
async fn long_steps_are_budgeted_and_cancelled_steps_change_nothing() {
    // A budget of 4e7 substeps per call: 32 envs x 1e6 substeps, 1-2 s of stepping on two
    // cores in lanes, so that the step outlasts its 100 ms deadline >= 10x on any machine
    // (8 of them took ~0.3 s in lanes, too close to the deadline for a faster CPU).
    let server = Server::start(&["--max-substeps-per-call", "40000000"]);
    let mut client = server.client().await;
    let mut bystander = Bystander::new(&mut client).await;
    // 41 envs x 1e6 substeps is over the budget.
    let err = client.create_batch(slow_batch(41)).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(
        err.message().contains("--max-substeps-per-call"),
        "{}",
        err.message()
    );
    // 32 envs x 1e6 substeps fit; a Step with a 100 ms deadline is abandoned.
    let id = ready(&mut client, slow_batch(32)).await;
    let stats = |client: &mut Client, id: String| {
        let mut client = client.clone();
        async move {
            client
                .get_episode_stats(pb::GetEpisodeStatsRequest {
                    batch_id: id,
                    env_indices: vec![],
                })
                .await
                .unwrap()
                .into_inner()
        }
    };
    let before = stats(&mut client, id.clone()).await;
    let mut attacker = server.client().await;
    let mut request = tonic::Request::new(pb::StepRequest {
        batch_id: id.clone(),
        actions: Some(f32_tensor(&[32, 2], &actions(32, 2, 0))),
    });
    request.set_timeout(Duration::from_millis(100));
    let started = Instant::now();
    let err = attacker.step(request).await.unwrap_err();
    assert!(
        matches!(err.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{err:?}"
    );
    // The bystander is served while the abandoned step winds down.
    let victim = Instant::now();
    bystander.still_served(&mut client).await;
    let victim_latency = victim.elapsed();
    // The abandoned step changed nothing (stats waits for the batch, so it sees the end).
    let after = stats(&mut client, id.clone()).await;
    let unlocked = started.elapsed();
    assert_eq!(after, before, "a cancelled step left traces");
    assert_eq!(after.step_index, 0);
    println!(
        "cancellation: deadline 100 ms on a {}-substep step; batch free again after {unlocked:?}; \
         bystander's two steps took {victim_latency:?}",
        32_000_000
    );
}

#[tokio::test]
async fn concurrent_clients_with_churn_then_determinism() {
    let server = Server::start(&["--max-batches", "64"]);
    let mut handles = Vec::new();
    for worker in 0..4u64 {
        let mut client = server.client().await;
        handles.push(tokio::spawn(async move {
            for round in 0..6u64 {
                let n = (1 + (worker + round) % 5) as u32 * 8;
                let id = ready(
                    &mut client,
                    hoppers(n, worker * 100 + round, pb::AutoresetMode::SameStep),
                )
                .await;
                for t in 0..10 {
                    let r = step(
                        &mut client,
                        &id,
                        [n as usize, 2],
                        &actions(n as usize, 2, t),
                    )
                    .await
                    .expect("steps under load");
                    assert!(f32s(&r.observations).iter().all(|v| v.is_finite()));
                }
                if round % 2 == 0 {
                    client
                        .close_batch(pb::CloseBatchRequest { batch_id: id })
                        .await
                        .unwrap();
                }
                // Odd rounds leave their batch open, as a crashed client would.
            }
        }));
    }
    for h in handles {
        h.await.expect("a worker panicked");
    }
    // After the load, a batch steps exactly as in-process.
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(4, 42, pb::AutoresetMode::SameStep)).await;
    let mut local = stance_env::HopperBatch::new(
        &stance_env::ValidConfig::default(),
        4,
        42,
        stance_env::AutoresetMode::SameStep,
    )
    .unwrap();
    local.reset(None, None).unwrap();
    for t in 0..30 {
        let a = actions(4, 2, t);
        let remote = step(&mut client, &id, [4, 2], &a).await.unwrap();
        local.step(&a).unwrap();
        assert_eq!(f32s(&remote.observations), local.observations(), "step {t}");
    }
}

#[tokio::test]
async fn tokens_quotas_and_disconnects_isolate_clients() {
    let dir = std::env::temp_dir().join(format!("stance-token-{}", std::process::id()));
    std::fs::write(&dir, "  sesame\n").unwrap();
    let server = Server::start(&[
        "--auth-token-file",
        dir.to_str().unwrap(),
        "--max-batches-per-client",
        "2",
        "--close-on-disconnect",
    ]);
    let channel = server.channel().await;
    let mut anonymous =
        stance_proto::v1::stance_service_client::StanceServiceClient::new(channel.clone());
    let err = anonymous
        .list_robots(pb::ListRobotsRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let token: tonic::metadata::MetadataValue<_> = "Bearer sesame".parse().unwrap();
    let with_token = move |mut request: tonic::Request<()>| {
        request
            .metadata_mut()
            .insert("authorization", token.clone());
        Ok(request)
    };
    let mut client = stance_proto::v1::stance_service_client::StanceServiceClient::with_interceptor(
        channel,
        with_token.clone(),
    );
    client
        .list_robots(pb::ListRobotsRequest {})
        .await
        .expect("the token is accepted");
    let mut wrong = stance_proto::v1::stance_service_client::StanceServiceClient::with_interceptor(
        server.channel().await,
        |mut request: tonic::Request<()>| {
            request
                .metadata_mut()
                .insert("authorization", "Bearer sesam".parse().unwrap());
            Ok(request)
        },
    );
    let err = wrong
        .list_robots(pb::ListRobotsRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    // Per-client quota: this machine may hold two batches.
    let make = async |client: &mut _| {
        let c: &mut stance_proto::v1::stance_service_client::StanceServiceClient<_> = client;
        c.create_batch(hoppers(1, 0, pb::AutoresetMode::SameStep))
            .await
    };
    let kept = make(&mut client).await.unwrap().into_inner().batch_id;
    let mut crashing =
        stance_proto::v1::stance_service_client::StanceServiceClient::with_interceptor(
            server.channel().await,
            with_token.clone(),
        );
    let orphan = make(&mut crashing).await.unwrap().into_inner().batch_id;
    let err = make(&mut client).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(
        err.message().contains("--max-batches-per-client"),
        "{}",
        err.message()
    );
    // The crashing client's connection goes: its batch closes and its quota frees.
    drop(crashing);
    let freed = answers_not_found_soon(|| {
        let (mut client, batch_id) = (client.clone(), orphan.clone());
        async move {
            client
                .get_episode_stats(pb::GetEpisodeStatsRequest {
                    batch_id,
                    env_indices: vec![],
                })
                .await
        }
    })
    .await;
    assert!(freed, "the orphan's batch outlived its connection");
    make(&mut client).await.expect("the quota was freed");
    // The surviving client's batch is untouched.
    client
        .reset(pb::ResetRequest {
            batch_id: kept,
            ..Default::default()
        })
        .await
        .expect("kept");
    std::fs::remove_file(dir).unwrap();
}

/// A client that sends `authorization: Bearer <token>`.
async fn client_with_token(
    server: &Server,
    token: &str,
) -> stance_proto::v1::stance_service_client::StanceServiceClient<
    tonic::service::interceptor::InterceptedService<
        tonic::transport::Channel,
        impl tonic::service::Interceptor,
    >,
> {
    let value: tonic::metadata::MetadataValue<_> = format!("Bearer {token}").parse().unwrap();
    stance_proto::v1::stance_service_client::StanceServiceClient::with_interceptor(
        server.channel().await,
        move |mut request: tonic::Request<()>| {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
            Ok(request)
        },
    )
}

#[tokio::test]
async fn each_token_is_a_client_with_its_own_quota() {
    let file = std::env::temp_dir().join(format!("stance-tokens-{}", std::process::id()));
    std::fs::write(&file, "alpha\n\n  beta  \n").unwrap();
    let server = Server::start(&[
        "--auth-token-file",
        file.to_str().unwrap(),
        "--max-batches-per-client",
        "1",
        "--max-envs-per-client",
        "8",
    ]);
    let mut alpha = client_with_token(&server, "alpha").await;
    let mut beta = client_with_token(&server, "beta").await;
    let mut alpha_again = client_with_token(&server, "alpha").await;
    let one = hoppers(2, 0, pb::AutoresetMode::SameStep);
    alpha.create_batch(one).await.expect("alpha's first batch");
    // The same token on another connection is the same client: over its quota.
    let err = alpha_again.create_batch(one).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(
        err.message().contains("--max-batches-per-client"),
        "{}",
        err.message()
    );
    // Another token from the same machine is another client, with a quota of its own.
    let beta_batch = beta
        .create_batch(one)
        .await
        .expect("beta's quota is its own")
        .into_inner()
        .batch_id;
    beta.close_batch(pb::CloseBatchRequest {
        batch_id: beta_batch,
    })
    .await
    .unwrap();
    let err = beta
        .create_batch(hoppers(9, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(
        err.message().contains("--max-envs-per-client"),
        "{}",
        err.message()
    );
    // A token not in the file is refused.
    let mut stranger = client_with_token(&server, "gamma").await;
    let err = stranger.create_batch(one).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    std::fs::remove_file(file).unwrap();
}
