//! Conversions between the `stance.v1` configuration messages and `stance-env`'s
//! parameter structs. Unset proto fields keep the env defaults; validation stays in
//! `stance-env` (its errors name the field, which [`crate::status`] prefixes with `config.`).

use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::ground::{
    BlimanSorineParams, CoulombParams, DahlParams, DoubleStateFrictionParams, DoubleStateParams,
    FrictionModel, Ground, GroundPreset, HertzParams, HuntCrossleyParams, LinearParams,
    LuGreParams, NormalModel, StribeckParams,
};
use stance_env::randomise::Randomisation;
use stance_env::task::EnvConfig;
use stance_proto::v1 as pb;
use tonic::Status;

/// Reads a proto enum value, refusing numbers this server does not know.
pub fn known_enum<E: TryFrom<i32>>(field: &str, value: i32) -> Result<E, Status> {
    E::try_from(value)
        .map_err(|_| Status::invalid_argument(format!("{field}: unknown enum value {value}")))
}

/// The env configuration a request asks for: the defaults with every set field applied.
/// Not yet validated (building the batch validates it).
pub fn env_config(config: Option<&pb::EnvConfig>) -> Result<EnvConfig, Status> {
    let mut out = EnvConfig::default();
    let Some(c) = config else {
        return Ok(out);
    };
    let robot = &mut out.robot;
    robot.actuators.mode = match known_enum("config.actuation", c.actuation)? {
        pb::ActuationMode::Unspecified | pb::ActuationMode::DcMotor => ActuationMode::DcMotor,
        pb::ActuationMode::Ideal => ActuationMode::Ideal,
    };
    robot.leg_spring.configuration =
        match known_enum("config.leg_configuration", c.leg_configuration)? {
            pb::LegConfiguration::Unspecified | pb::LegConfiguration::Series => {
                LegConfiguration::Series
            }
            pb::LegConfiguration::SeriesParallel => LegConfiguration::SeriesParallel,
        };
    if let Some(ground) = c.ground.and_then(|g| g.ground) {
        robot.ground = ground_from(ground)?;
    }
    if let Some(t) = &c.timing {
        let timing = &mut robot.timing;
        set(&mut timing.substep, t.substep);
        set(&mut timing.control_tick, t.control_tick);
        set(&mut timing.env_step, t.env_step);
    }
    if let Some(m) = &c.mechanics {
        set(&mut robot.body.mass, m.body_mass);
        set(&mut robot.body.inertia, m.body_inertia);
        set(&mut robot.hip.mass, m.hip_mass);
        set(&mut robot.leg.mass, m.leg_mass);
        set(&mut robot.leg_spring.stiffness, m.leg_spring_stiffness);
        set(&mut robot.leg_spring.damping, m.leg_spring_damping);
        set(&mut robot.actuators.hip_gear.ratio, m.hip_gear_ratio);
        set(&mut robot.actuators.leg_screw.lead, m.leg_screw_lead);
        set(
            &mut robot.actuators.hip_motor.resistance,
            m.hip_motor_resistance,
        );
        set(
            &mut robot.actuators.leg_motor.resistance,
            m.leg_motor_resistance,
        );
        set(
            &mut robot.actuators.hip_motor.supply_voltage,
            m.supply_voltage,
        );
        set(
            &mut robot.actuators.leg_motor.supply_voltage,
            m.supply_voltage,
        );
        set(&mut robot.actuators.ideal_hip_torque, m.ideal_hip_torque);
        set(&mut robot.actuators.ideal_leg_force, m.ideal_leg_force);
        set(&mut robot.gravity.0, m.gravity);
    }
    if let Some(t) = &c.task {
        let task = &mut out.task;
        set(&mut task.healthy_bonus, t.healthy_bonus);
        set(&mut task.energy_weight, t.energy_weight);
        set(&mut task.tracking_weight, t.tracking_weight);
        set(&mut task.episode_steps, t.episode_steps);
        set(&mut task.reset_height, t.reset_height);
        set(&mut task.reset_speed, t.reset_speed);
        set(&mut task.reset_noise, t.reset_noise);
        set(&mut task.max_pitch, t.max_pitch);
        set_range(&mut task.speed_command, t.speed_command);
        set_range(&mut task.height_command, t.height_command);
    }
    if let Some(r) = &c.randomization {
        let random = &mut out.randomisation;
        set_range(&mut random.ground_stiffness, r.ground_stiffness);
        set_range(&mut random.ground_friction, r.ground_friction);
        set_range(&mut random.mass, r.mass);
        set_range(&mut random.motor_resistance, r.motor_resistance);
    }
    Ok(out)
}

fn set<T>(target: &mut T, value: Option<T>) {
    if let Some(value) = value {
        *target = value;
    }
}

fn set_range(target: &mut [f64; 2], range: Option<pb::Range>) {
    if let Some(r) = range {
        *target = [r.low, r.high];
    }
}

fn range(r: [f64; 2]) -> Option<pb::Range> {
    Some(pb::Range {
        low: r[0],
        high: r[1],
    })
}

fn ground_from(ground: pb::ground::Ground) -> Result<Ground, Status> {
    use pb::friction_model::Model as F;
    use pb::normal_model::Model as Nm;
    let models = match ground {
        pb::ground::Ground::Preset(p) => {
            return Ok(match known_enum("config.ground.preset", p)? {
                pb::GroundPreset::Unspecified | pb::GroundPreset::Experiment1 => {
                    GroundPreset::Experiment1
                }
                pb::GroundPreset::Experiment2 => GroundPreset::Experiment2,
            }
            .ground());
        }
        pb::ground::Ground::Models(models) => models,
    };
    let missing = |what: &str| {
        Status::invalid_argument(format!(
            "config.ground.models.{what}: give one of its models (or use config.ground.preset)"
        ))
    };
    let normal = match models
        .normal
        .and_then(|n| n.model)
        .ok_or_else(|| missing("normal"))?
    {
        Nm::Linear(p) => NormalModel::Linear(LinearParams {
            stiffness: p.stiffness,
            damping: p.damping,
        }),
        Nm::Hertz(p) => NormalModel::Hertz(HertzParams {
            stiffness: p.stiffness,
            exponent: p.exponent,
        }),
        Nm::HuntCrossley(p) => NormalModel::HuntCrossley(HuntCrossleyParams {
            stiffness: p.stiffness,
            damping: p.damping,
            stiffness_exponent: p.stiffness_exponent,
            damping_exponent: p.damping_exponent,
            rate_exponent: p.rate_exponent,
        }),
        Nm::DoubleState(p) => NormalModel::DoubleState(DoubleStateParams {
            k1: p.k1,
            k2: p.k2,
            damping: p.damping,
        }),
    };
    let friction = match models
        .friction
        .and_then(|f| f.model)
        .ok_or_else(|| missing("friction"))?
    {
        F::Coulomb(p) => FrictionModel::Coulomb(CoulombParams {
            mu_c: p.mu_c,
            sigma: p.sigma,
            v_reg: p.v_reg,
        }),
        F::Stribeck(p) => FrictionModel::Stribeck(StribeckParams {
            mu_c: p.mu_c,
            mu_s: p.mu_s,
            v_s: p.v_s,
            sigma: p.sigma,
            v_stick: p.v_stick,
            k_stick: p.k_stick,
            b_stick: p.b_stick,
        }),
        F::DoubleState(p) => FrictionModel::DoubleState(DoubleStateFrictionParams {
            stiffness: p.stiffness,
            damping: p.damping,
            mu_c: p.mu_c,
        }),
        F::Dahl(p) => FrictionModel::Dahl(DahlParams {
            sigma0: p.sigma0,
            mu_c: p.mu_c,
        }),
        F::Lugre(p) => FrictionModel::LuGre(LuGreParams {
            sigma0: p.sigma0,
            sigma1: p.sigma1,
            sigma2: p.sigma2,
            mu_c: p.mu_c,
            mu_s: p.mu_s,
            v_s: p.v_s,
        }),
        F::BlimanSorine(p) => FrictionModel::BlimanSorine(BlimanSorineParams {
            f_k: p.f_k,
            s_p: p.s_p,
        }),
    };
    Ok(Ground { normal, friction })
}

fn ground_to(ground: &Ground) -> pb::Ground {
    use pb::friction_model::Model as F;
    use pb::normal_model::Model as Nm;
    let normal = match ground.normal {
        NormalModel::Linear(p) => Nm::Linear(pb::LinearNormal {
            stiffness: p.stiffness,
            damping: p.damping,
        }),
        NormalModel::Hertz(p) => Nm::Hertz(pb::HertzNormal {
            stiffness: p.stiffness,
            exponent: p.exponent,
        }),
        NormalModel::HuntCrossley(p) => Nm::HuntCrossley(pb::HuntCrossleyNormal {
            stiffness: p.stiffness,
            damping: p.damping,
            stiffness_exponent: p.stiffness_exponent,
            damping_exponent: p.damping_exponent,
            rate_exponent: p.rate_exponent,
        }),
        NormalModel::DoubleState(p) => Nm::DoubleState(pb::DoubleStateNormal {
            k1: p.k1,
            k2: p.k2,
            damping: p.damping,
        }),
    };
    let friction = match ground.friction {
        FrictionModel::Coulomb(p) => F::Coulomb(pb::CoulombFriction {
            mu_c: p.mu_c,
            sigma: p.sigma,
            v_reg: p.v_reg,
        }),
        FrictionModel::Stribeck(p) => F::Stribeck(pb::StribeckFriction {
            mu_c: p.mu_c,
            mu_s: p.mu_s,
            v_s: p.v_s,
            sigma: p.sigma,
            v_stick: p.v_stick,
            k_stick: p.k_stick,
            b_stick: p.b_stick,
        }),
        FrictionModel::DoubleState(p) => F::DoubleState(pb::DoubleStateFriction {
            stiffness: p.stiffness,
            damping: p.damping,
            mu_c: p.mu_c,
        }),
        FrictionModel::Dahl(p) => F::Dahl(pb::DahlFriction {
            sigma0: p.sigma0,
            mu_c: p.mu_c,
        }),
        FrictionModel::LuGre(p) => F::Lugre(pb::LuGreFriction {
            sigma0: p.sigma0,
            sigma1: p.sigma1,
            sigma2: p.sigma2,
            mu_c: p.mu_c,
            mu_s: p.mu_s,
            v_s: p.v_s,
        }),
        FrictionModel::BlimanSorine(p) => F::BlimanSorine(pb::BlimanSorineFriction {
            f_k: p.f_k,
            s_p: p.s_p,
        }),
    };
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

/// The proto form of `config`, every field set (ground as explicit models).
pub fn env_config_to_proto(config: &EnvConfig) -> pb::EnvConfig {
    let r = &config.robot;
    let t = &config.task;
    let random: &Randomisation = &config.randomisation;
    pb::EnvConfig {
        actuation: match r.actuators.mode {
            ActuationMode::DcMotor => pb::ActuationMode::DcMotor,
            ActuationMode::Ideal => pb::ActuationMode::Ideal,
        } as i32,
        leg_configuration: match r.leg_spring.configuration {
            LegConfiguration::Series => pb::LegConfiguration::Series,
            LegConfiguration::SeriesParallel => pb::LegConfiguration::SeriesParallel,
        } as i32,
        ground: Some(ground_to(&r.ground)),
        timing: Some(pb::Timing {
            substep: Some(r.timing.substep),
            control_tick: Some(r.timing.control_tick),
            env_step: Some(r.timing.env_step),
        }),
        task: Some(pb::Task {
            healthy_bonus: Some(t.healthy_bonus),
            energy_weight: Some(t.energy_weight),
            tracking_weight: Some(t.tracking_weight),
            episode_steps: Some(t.episode_steps),
            reset_height: Some(t.reset_height),
            reset_speed: Some(t.reset_speed),
            reset_noise: Some(t.reset_noise),
            max_pitch: Some(t.max_pitch),
            speed_command: range(t.speed_command),
            height_command: range(t.height_command),
        }),
        randomization: Some(pb::Randomization {
            ground_stiffness: range(random.ground_stiffness),
            ground_friction: range(random.ground_friction),
            mass: range(random.mass),
            motor_resistance: range(random.motor_resistance),
        }),
        mechanics: Some(pb::Mechanics {
            body_mass: Some(r.body.mass),
            body_inertia: Some(r.body.inertia),
            hip_mass: Some(r.hip.mass),
            leg_mass: Some(r.leg.mass),
            leg_spring_stiffness: Some(r.leg_spring.stiffness),
            leg_spring_damping: Some(r.leg_spring.damping),
            hip_gear_ratio: Some(r.actuators.hip_gear.ratio),
            leg_screw_lead: Some(r.actuators.leg_screw.lead),
            hip_motor_resistance: Some(r.actuators.hip_motor.resistance),
            leg_motor_resistance: Some(r.actuators.leg_motor.resistance),
            supply_voltage: Some(r.actuators.hip_motor.supply_voltage),
            ideal_hip_torque: Some(r.actuators.ideal_hip_torque),
            ideal_leg_force: Some(r.actuators.ideal_leg_force),
            gravity: Some(r.gravity.0),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_through_the_proto() {
        let default = EnvConfig::default();
        let proto = env_config_to_proto(&default);
        assert_eq!(env_config(Some(&proto)).unwrap(), default);
        assert_eq!(env_config(None).unwrap(), default);
    }

    #[test]
    fn every_ground_model_round_trips() {
        for normal in [
            NormalModel::LINEAR,
            NormalModel::HERTZ,
            NormalModel::MARHEFKA_ORIN,
            NormalModel::DOUBLE_STATE,
        ] {
            for friction in [
                FrictionModel::COULOMB,
                FrictionModel::STRIBECK,
                FrictionModel::DOUBLE_STATE,
                FrictionModel::DAHL,
                FrictionModel::LUGRE,
                FrictionModel::BLIMAN_SORINE,
            ] {
                let mut config = EnvConfig::default();
                config.robot.ground = Ground { normal, friction };
                let back = env_config(Some(&env_config_to_proto(&config))).unwrap();
                assert_eq!(back, config);
            }
        }
    }

    #[test]
    fn unknown_enum_values_name_the_field() {
        let proto = pb::EnvConfig {
            actuation: 42,
            ..Default::default()
        };
        let err = env_config(Some(&proto)).unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(
            err.message().contains("config.actuation"),
            "{}",
            err.message()
        );
    }
}

/// Bounded fuzzing of the configuration path: any request either is refused with
/// INVALID_ARGUMENT or builds environments that step without a panic and send only finite
/// values.
#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;
    use stance_env::{AutoresetMode, HopperBatch, ValidConfig};

    fn wild() -> impl Strategy<Value = Option<f64>> {
        prop_oneof![
            3 => Just(None),
            1 => Just(Some(f64::NAN)),
            1 => Just(Some(f64::INFINITY)),
            1 => Just(Some(-1.0)),
            1 => Just(Some(0.0)),
            1 => Just(Some(1e300)),
            4 => (1e-6f64..1e3).prop_map(Some),
        ]
    }

    /// The default configuration with one or two fields set to wild values, so that a good
    /// share of the cases is valid and steps.
    fn any_config() -> impl Strategy<Value = pb::EnvConfig> {
        prop::collection::vec((0usize..12, wild(), -1i32..4), 1..3).prop_map(|mutations| {
            let mut c = pb::EnvConfig {
                timing: Some(pb::Timing::default()),
                task: Some(pb::Task {
                    episode_steps: Some(5),
                    ..Default::default()
                }),
                mechanics: Some(pb::Mechanics::default()),
                ..Default::default()
            };
            for (field, value, enum_value) in mutations {
                let (timing, task, mechanics) = (
                    c.timing.as_mut().unwrap(),
                    c.task.as_mut().unwrap(),
                    c.mechanics.as_mut().unwrap(),
                );
                match field {
                    0 => c.actuation = enum_value,
                    1 => c.leg_configuration = enum_value,
                    2 => timing.substep = value,
                    3 => timing.control_tick = value,
                    4 => timing.env_step = value,
                    5 => task.healthy_bonus = value,
                    6 => task.reset_height = value,
                    7 => task.max_pitch = value,
                    8 => mechanics.body_mass = value,
                    9 => mechanics.leg_spring_stiffness = value,
                    10 => mechanics.leg_motor_resistance = value,
                    _ => {
                        c.randomization = value.map(|v| pb::Randomization {
                            mass: Some(pb::Range {
                                low: v.min(1.0),
                                high: v.max(1.0),
                            }),
                            ..Default::default()
                        })
                    }
                }
            }
            c
        })
    }

    #[test]
    fn any_config_is_refused_or_steps_finitely() {
        let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig::with_cases(300));
        let stepped = std::cell::Cell::new(0usize);
        runner
            .run(&any_config(), |config| {
                let Ok(env) = env_config(Some(&config)) else {
                    return Ok(());
                };
                let Ok(env) = ValidConfig::new(env) else {
                    return Ok(());
                };
                // Very fine timing is valid but slow to step; the property is about decoding.
                if env.substeps_per_step() > 2000 {
                    return Ok(());
                }
                let Ok(mut batch) = HopperBatch::new(&env, 2, 0, AutoresetMode::SameStep) else {
                    return Ok(());
                };
                stepped.set(stepped.get() + 1);
                batch.reset(None, None).unwrap();
                for _ in 0..3 {
                    batch.step(&[0.5, -0.5, 0.2, 0.9]).unwrap();
                    prop_assert!(batch.observations().iter().all(|v| v.is_finite()));
                    prop_assert!(batch.outcomes().iter().all(|o| o.reward.is_finite()));
                }
                Ok(())
            })
            .unwrap();
        assert!(
            stepped.get() >= 50,
            "only {} of 300 cases stepped: the property is vacuous",
            stepped.get()
        );
    }
}
