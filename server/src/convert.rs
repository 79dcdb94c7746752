//! Conversions between the `stance.v1` configuration messages and `stance-env`'s
//! parameter structs, each message written once: one field list per message
//! ([`config_fields!`], [`ground_models!`], [`enum_map!`]) generates decoding, encoding and
//! the table that names a field's proto path, so the three cannot drift apart. Unset proto
//! fields keep the env defaults. Decoding ends in [`ValidConfig::new`], the one validation,
//! and maps its error to the proto path of the field it came from.

use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::ground::{
    BlimanSorineParams, CoulombParams, DahlParams, DoubleStateFrictionParams, DoubleStateParams,
    FrictionModel, Ground, GroundPreset, HertzParams, HuntCrossleyParams, LinearParams,
    LuGreParams, NormalModel, StribeckParams,
};
use stance_env::task::EnvConfig;
use stance_env::{AutoresetMode, Error, ValidConfig};
use stance_proto::v1 as pb;

use crate::robot::RobotKind;
use crate::status::Refusal;

/// Reads a proto enum value, refusing numbers this server does not know.
pub fn known_enum<E: TryFrom<i32>>(field: &str, value: i32) -> Result<E, Refusal> {
    E::try_from(value).map_err(|_| Refusal::field(field, format!("unknown enum value {value}")))
}

/// A proto enum and its `stance-env` counterpart, both directions from one variant list
/// (`decode NAME` only: no encoder); `UNSPECIFIED` decodes as `$default`.
macro_rules! enum_map {
    (decode $decode:ident, $field:literal, $pb:ident => $env:ident,
     default $default:ident, { $($p:ident <=> $e:ident),+ $(,)? }) => {
        /// Decodes the proto value of the request field it is named after.
        pub fn $decode(value: i32) -> Result<$env, Refusal> {
            Ok(match known_enum::<$pb>($field, value)? {
                $pb::Unspecified => $env::$default,
                $($pb::$p => $env::$e,)+
            })
        }
    };
    (decode $decode:ident, encode $encode:ident, $field:literal, $pb:ident => $env:ident,
     default $default:ident, { $($p:ident <=> $e:ident),+ $(,)? }) => {
        enum_map!(decode $decode, $field, $pb => $env, default $default, { $($p <=> $e),+ });

        /// The proto value.
        pub fn $encode(value: $env) -> $pb {
            match value {
                $($env::$e => $pb::$p,)+
            }
        }
    };
}

use pb::ActuationMode as PbActuation;
use pb::AutoresetMode as PbAutoreset;
use pb::GroundPreset as PbPreset;
use pb::LegConfiguration as PbLeg;

enum_map!(decode actuation_from, encode actuation_to, "config.actuation", PbActuation => ActuationMode,
    default DcMotor, { DcMotor <=> DcMotor, Ideal <=> Ideal });
enum_map!(decode leg_from, encode leg_to, "config.leg_configuration", PbLeg => LegConfiguration,
    default Series, { Series <=> Series, SeriesParallel <=> SeriesParallel });
enum_map!(decode preset_from, "config.ground.preset", PbPreset => GroundPreset,
    default Experiment1, { Experiment1 <=> Experiment1, Experiment2 <=> Experiment2 });
enum_map!(decode autoreset_from, encode autoreset_to, "autoreset_mode", PbAutoreset => AutoresetMode,
    default NextStep, { NextStep <=> NextStep, SameStep <=> SameStep, Disabled <=> Disabled });

/// A scalar proto field (`optional` in the proto): unset keeps the default.
struct Scalar;

impl Scalar {
    fn decode<T: Copy>(target: &mut T, value: &Option<T>) {
        if let Some(value) = value {
            *target = *value;
        }
    }

    fn encode<T: Copy>(value: &T) -> Option<T> {
        Some(*value)
    }
}

/// A `[low, high]` range, a `stance.v1.Range` in the proto: unset keeps the default.
struct Span;

impl Span {
    fn decode(target: &mut [f64; 2], value: &Option<pb::Range>) {
        if let Some(r) = value {
            *target = [r.low, r.high];
        }
    }

    fn encode(value: &[f64; 2]) -> Option<pb::Range> {
        Some(pb::Range {
            low: value[0],
            high: value[1],
        })
    }
}

/// The configuration's sections (`EnvConfig.timing`, `.task`, `.randomization`,
/// `.mechanics`): for each proto field, its kind and the place(s) in [`EnvConfig`] it
/// sets (the first is the one encoded). Generates [`decode_sections`],
/// [`encode_sections`] and [`SECTION_PATHS`]. Encoding builds each proto message whole,
/// so a proto field missing here does not compile.
macro_rules! config_fields {
    (@first $kind:ident $config:ident [$r:ident $(. $s:tt)* $(, $($more:tt)*)?]) => {
        $kind::encode(&$config.$r $(.$s)*)
    };
    ($( $section:ident : $msg:ident {
        $( $field:ident : $kind:ident => [ $( $root:ident $(. $rest:tt)* ),+ ] ),+ $(,)?
    } )+) => {
        fn decode_sections(c: &pb::EnvConfig, out: &mut EnvConfig) {
            $( if let Some(section) = &c.$section {
                $( $( $kind::decode(&mut out.$root $(.$rest)*, &section.$field); )+ )+
            } )+
        }

        fn encode_sections(config: &EnvConfig, c: &mut pb::EnvConfig) {
            $( c.$section = Some(pb::$msg {
                $( $field: config_fields!(@first $kind config [$( $root $(. $rest)* ),+]), )+
            }); )+
        }

        /// (path of the place in `EnvConfig`, proto path below `config.`) of every field.
        const SECTION_PATHS: &[(&str, &str)] = &[
            $( $( $( (
                concat!(stringify!($root) $(, ".", stringify!($rest))*),
                concat!(stringify!($section), ".", stringify!($field)),
            ), )+ )+ )+
        ];
    };
}

config_fields! {
    timing: Timing {
        substep: Scalar => [robot.timing.substep],
        control_tick: Scalar => [robot.timing.control_tick],
        env_step: Scalar => [robot.timing.env_step],
    }
    task: Task {
        healthy_bonus: Scalar => [task.healthy_bonus],
        energy_weight: Scalar => [task.energy_weight],
        tracking_weight: Scalar => [task.tracking_weight],
        height_weight: Scalar => [task.height_weight],
        attitude_weight: Scalar => [task.attitude_weight],
        fall_penalty: Scalar => [task.fall_penalty],
        episode_steps: Scalar => [task.episode_steps],
        reset_height: Scalar => [task.reset_height],
        reset_speed: Scalar => [task.reset_speed],
        reset_noise: Scalar => [task.reset_noise],
        max_pitch: Scalar => [task.max_pitch],
        speed_command: Span => [task.speed_command],
        height_command: Span => [task.height_command],
    }
    randomization: Randomization {
        ground_stiffness: Span => [randomisation.ground_stiffness],
        ground_friction: Span => [randomisation.ground_friction],
        mass: Span => [randomisation.mass],
        motor_resistance: Span => [randomisation.motor_resistance],
    }
    mechanics: Mechanics {
        body_mass: Scalar => [robot.body.mass],
        body_inertia: Scalar => [robot.body.inertia],
        hip_mass: Scalar => [robot.hip.mass],
        leg_mass: Scalar => [robot.leg.mass],
        leg_spring_stiffness: Scalar => [robot.leg_spring.stiffness],
        leg_spring_damping: Scalar => [robot.leg_spring.damping],
        hip_gear_ratio: Scalar => [robot.actuators.hip_gear.ratio],
        leg_screw_lead: Scalar => [robot.actuators.leg_screw.lead],
        hip_motor_resistance: Scalar => [robot.actuators.hip_motor.resistance],
        leg_motor_resistance: Scalar => [robot.actuators.leg_motor.resistance],
        supply_voltage: Scalar => [
            robot.actuators.hip_motor.supply_voltage,
            robot.actuators.leg_motor.supply_voltage
        ],
        ideal_hip_torque: Scalar => [robot.actuators.ideal_hip_torque],
        ideal_leg_force: Scalar => [robot.actuators.ideal_leg_force],
        gravity: Scalar => [robot.gravity.0],
    }
}

/// One part of the ground (`normal` or `friction`): each proto oneof variant with its
/// message, its `stance-env` variant and params struct, its oneof field name and its
/// fields (named alike on both sides). Generates the decoder, the encoder and the
/// (env path, proto path) table of every model field; each side's struct is built whole,
/// so a field missing here does not compile.
macro_rules! ground_models {
    ($part:ident, $decode:ident, $encode:ident, $paths:ident, $pb_model:ident => $env_model:ident {
        $( $pb_variant:ident($pb_struct:ident) <=> $env_variant:ident($env_struct:ident)
            as $oneof:ident { $($f:ident),+ $(,)? } ),+ $(,)?
    }) => {
        fn $decode(model: $pb_model) -> $env_model {
            match model {
                $( $pb_model::$pb_variant(p) => $env_model::$env_variant($env_struct {
                    $($f: p.$f),+
                }), )+
            }
        }

        fn $encode(model: &$env_model) -> $pb_model {
            match *model {
                $( $env_model::$env_variant(p) => $pb_model::$pb_variant(pb::$pb_struct {
                    $($f: p.$f),+
                }), )+
            }
        }

        /// (env path, proto path below `config.`) of every model field.
        const $paths: &[(&str, &str)] = &[
            $( $( (
                concat!("ground.", stringify!($part), ".", stringify!($oneof), ".", stringify!($f)),
                concat!("ground.models.", stringify!($part), ".", stringify!($oneof), ".",
                    stringify!($f)),
            ), )+ )+
        ];
    };
}

use pb::friction_model::Model as PbFriction;
use pb::normal_model::Model as PbNormal;

ground_models!(normal, normal_from, normal_to, NORMAL_PATHS, PbNormal => NormalModel {
    Linear(LinearNormal) <=> Linear(LinearParams) as linear { stiffness, damping },
    Hertz(HertzNormal) <=> Hertz(HertzParams) as hertz { stiffness, exponent },
    HuntCrossley(HuntCrossleyNormal) <=> HuntCrossley(HuntCrossleyParams) as hunt_crossley {
        stiffness, damping, stiffness_exponent, damping_exponent, rate_exponent
    },
    DoubleState(DoubleStateNormal) <=> DoubleState(DoubleStateParams) as double_state {
        k1, k2, damping
    },
});

ground_models!(friction, friction_from, friction_to, FRICTION_PATHS, PbFriction => FrictionModel {
    Coulomb(CoulombFriction) <=> Coulomb(CoulombParams) as coulomb { mu_c, sigma, v_reg },
    Stribeck(StribeckFriction) <=> Stribeck(StribeckParams) as stribeck {
        mu_c, mu_s, v_s, sigma, v_stick, k_stick, b_stick
    },
    DoubleState(DoubleStateFriction) <=> DoubleState(DoubleStateFrictionParams) as double_state {
        stiffness, damping, mu_c
    },
    Dahl(DahlFriction) <=> Dahl(DahlParams) as dahl { sigma0, mu_c },
    Lugre(LuGreFriction) <=> LuGre(LuGreParams) as lugre { sigma0, sigma1, sigma2, mu_c, mu_s, v_s },
    BlimanSorine(BlimanSorineFriction) <=> BlimanSorine(BlimanSorineParams) as bliman_sorine {
        f_k, s_p
    },
});

/// The proto path (below `config.`) of the field that set the `stance-env` parameter
/// `field` (as `stance-env` names it in errors: robot parameters without `robot.`), from
/// the tables the decoders are generated with. `None`: no proto field sets it.
fn proto_path(field: &str) -> Option<&'static str> {
    let robot = format!("robot.{field}");
    SECTION_PATHS
        .iter()
        .find(|(env, _)| {
            // A newtype's place (`robot.gravity.0`) is named without its `.0`.
            let env = env.strip_suffix(".0").unwrap_or(env);
            env == field || env == robot
        })
        .or_else(|| {
            NORMAL_PATHS
                .iter()
                .chain(FRICTION_PATHS)
                .find(|(env, _)| *env == field)
        })
        .map(|(_, proto)| *proto)
}

/// A `stance-env` configuration error as a refusal naming the request field:
/// `config.<proto path>`. A parameter no proto field sets cannot be wrong in a decoded
/// configuration; should one be, it is named as `stance-env` names it.
fn config_error(error: Error) -> Refusal {
    match error {
        Error::InvalidParameter { field, reason } => match proto_path(&field) {
            Some(path) => Refusal::field(format!("config.{path}"), reason),
            None => Refusal::field("config", format!("{field}: {reason}")),
        },
        other => Refusal::field("config", other.to_string()),
    }
}

fn ground_from(ground: pb::ground::Ground) -> Result<Ground, Refusal> {
    let models = match ground {
        pb::ground::Ground::Preset(p) => return Ok(preset_from(p)?.ground()),
        pb::ground::Ground::Models(models) => models,
    };
    let missing = |what: &str| {
        Refusal::field(
            format!("config.ground.models.{what}"),
            "give one of its models (or use config.ground.preset)",
        )
    };
    let normal = models.normal.and_then(|n| n.model);
    let friction = models.friction.and_then(|f| f.model);
    Ok(Ground {
        normal: normal_from(normal.ok_or_else(|| missing("normal"))?),
        friction: friction_from(friction.ok_or_else(|| missing("friction"))?),
    })
}

/// The configuration a request asks for (`robot`'s defaults with every set field applied),
/// validated; an error names the request field by its proto path (`config.…`).
pub fn decode_config(
    robot: RobotKind,
    config: Option<&pb::EnvConfig>,
) -> Result<ValidConfig, Refusal> {
    ValidConfig::new(env_config(robot, config)?).map_err(config_error)
}

/// `robot`'s defaults with every set field of `config` applied, not yet validated.
fn env_config(robot: RobotKind, config: Option<&pb::EnvConfig>) -> Result<EnvConfig, Refusal> {
    let mut out = EnvConfig::default_for_legs(robot.legs());
    let Some(c) = config else {
        return Ok(out);
    };
    out.robot.actuators.mode = actuation_from(c.actuation)?;
    out.robot.leg_spring.configuration = leg_from(c.leg_configuration)?;
    if let Some(ground) = c.ground.and_then(|g| g.ground) {
        out.robot.ground = ground_from(ground)?;
    }
    decode_sections(c, &mut out);
    Ok(out)
}

/// The proto form of `config`, every field set (ground as explicit models).
pub fn env_config_to_proto(config: &EnvConfig) -> pb::EnvConfig {
    let robot = &config.robot;
    let mut c = pb::EnvConfig {
        actuation: actuation_to(robot.actuators.mode) as i32,
        leg_configuration: leg_to(robot.leg_spring.configuration) as i32,
        ground: Some(pb::Ground {
            ground: Some(pb::ground::Ground::Models(pb::GroundModels {
                normal: Some(pb::NormalModel {
                    model: Some(normal_to(&robot.ground.normal)),
                }),
                friction: Some(pb::FrictionModel {
                    model: Some(friction_to(&robot.ground.friction)),
                }),
            })),
        }),
        ..Default::default()
    };
    encode_sections(config, &mut c);
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;
    use prost_types::{DescriptorProto, FileDescriptorSet};

    #[test]
    fn defaults_round_trip_through_the_proto() {
        for robot in RobotKind::ALL {
            let default = EnvConfig::default_for_legs(robot.legs());
            let proto = env_config_to_proto(&default);
            assert_eq!(env_config(robot, Some(&proto)).unwrap(), default);
            assert_eq!(env_config(robot, None).unwrap(), default);
        }
        // Each robot's unset fields take its own defaults: the task's energy weight differs.
        let unset = pb::EnvConfig::default();
        let [hopper, biped] = RobotKind::ALL.map(|robot| env_config(robot, Some(&unset)).unwrap());
        assert_eq!(hopper, EnvConfig::default());
        assert_eq!(
            biped.task.energy_weight,
            stance_env::task::BIPED_ENERGY_WEIGHT
        );
        assert_ne!(hopper.task.energy_weight, biped.task.energy_weight);
        assert_eq!(
            (hopper.robot, hopper.randomisation),
            (biped.robot, biped.randomisation)
        );
    }

    #[test]
    fn every_ground_model_round_trips() {
        for normal in NormalModel::PRESETS {
            for friction in FrictionModel::PRESETS {
                let mut config = EnvConfig::default();
                config.robot.ground = Ground { normal, friction };
                let back =
                    env_config(RobotKind::Hopper, Some(&env_config_to_proto(&config))).unwrap();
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
        let err = decode_config(RobotKind::Hopper, Some(&proto)).unwrap_err();
        assert!(
            matches!(&err, Refusal::BadField { field, .. } if field == "config.actuation"),
            "{err:?}"
        );
    }

    /// Whether `path` (dotted field names, oneof members included) leads from
    /// `stance.v1.EnvConfig` to a field of the compiled proto.
    fn is_proto_field(path: &str) -> bool {
        let files = FileDescriptorSet::decode(pb::FILE_DESCRIPTOR_SET).unwrap();
        let messages: Vec<&DescriptorProto> =
            files.file.iter().flat_map(|f| &f.message_type).collect();
        let message = |name: &str| messages.iter().find(|m| m.name() == name).copied();
        let mut current = message("EnvConfig");
        for segment in path.split('.') {
            let Some(m) = current else {
                return false;
            };
            let Some(field) = m.field.iter().find(|f| f.name() == segment) else {
                return false;
            };
            current = message(field.type_name().rsplit('.').next().unwrap_or(""));
        }
        true
    }

    #[test]
    fn every_path_in_the_tables_is_a_field_of_the_proto() {
        let all: Vec<_> = SECTION_PATHS
            .iter()
            .chain(NORMAL_PATHS)
            .chain(FRICTION_PATHS)
            .collect();
        assert_eq!(
            [
                SECTION_PATHS.len(),
                NORMAL_PATHS.len(),
                FRICTION_PATHS.len()
            ],
            [35, 12, 23]
        );
        for (_, proto) in all {
            assert!(is_proto_field(proto), "{proto} is not a field of the proto");
        }
        assert!(!is_proto_field("ground.normal.stiffness"));
    }

    /// `config` with the numeric leaf at `env_path` of its serialised form (robot fields
    /// under `robot`) set to `value`.
    fn with_leaf(config: &EnvConfig, path: &str, value: serde_json::Value) -> EnvConfig {
        let mut json = serde_json::to_value(config).unwrap();
        let mut at = &mut json;
        for key in path.split('.') {
            at = &mut at[key];
        }
        *at = match at {
            serde_json::Value::Array(items) => {
                serde_json::Value::Array(vec![value.clone(); items.len()])
            }
            _ => value,
        };
        serde_json::from_value(json).unwrap()
    }

    /// A value out of range on each field, sent through the proto, is refused naming that
    /// field's proto path: decoding, validation and the path tables agree.
    #[test]
    fn a_bad_value_on_any_field_is_refused_naming_its_proto_field() {
        let refused_at = |config: &EnvConfig| match decode_config(
            RobotKind::Hopper,
            Some(&env_config_to_proto(config)),
        ) {
            Err(Refusal::BadField { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut tried = std::collections::HashSet::new();
        for (env, proto) in SECTION_PATHS {
            // A field setting two places encodes the first.
            if !tried.insert(proto) {
                continue;
            }
            // The u32 episode count: 0; every other field: far below its range.
            let bad = if *env == "task.episode_steps" {
                serde_json::json!(0)
            } else {
                serde_json::json!(-1e300)
            };
            let env = env.replace(".0", "");
            let config = with_leaf(&EnvConfig::default(), &env, bad);
            assert_eq!(refused_at(&config), format!("config.{proto}"), "{env}");
        }
        for normal in NormalModel::PRESETS {
            for friction in FrictionModel::PRESETS {
                let mut base = EnvConfig::default();
                base.robot.ground = Ground { normal, friction };
                let json = serde_json::to_value(base.robot.ground).unwrap();
                for part in ["normal", "friction"] {
                    for (key, _) in json[part].as_object().unwrap() {
                        if key == "model" {
                            continue;
                        }
                        let leaf = format!("robot.ground.{part}.{key}");
                        let config = with_leaf(&base, &leaf, serde_json::json!(-1e300));
                        let field = refused_at(&config);
                        let proto = field.strip_prefix("config.").unwrap();
                        assert!(
                            proto.starts_with(&format!("ground.models.{part}."))
                                && proto.ends_with(&format!(".{key}"))
                                && is_proto_field(proto),
                            "{leaf}: {field}"
                        );
                    }
                }
            }
        }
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
                let Ok(env) = env_config(RobotKind::Hopper, Some(&config)) else {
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
