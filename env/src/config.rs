//! The published physical range of every numeric configuration field, and
//! [`ValidConfig`]: an [`EnvConfig`] that has passed every check, once.
//!
//! Ranges bound what one environment can cost and what it can produce: the substep is at
//! least 1 µs and a step at most 1 s (so a step is at most 10⁶ substeps), gravity is
//! positive (rewards and costs of transport divide by `M g`), and masses, inertias,
//! stiffnesses and motor constants lie within a few decades of their defaults, where the
//! fixed substep still integrates them and no energy or reward can overflow. The proto
//! (`stance.v1.EnvConfig`) documents the same ranges beside each field.
//!
//! The ranges are checked by walking the configuration's serialised form, so a numeric
//! field added later without a range is refused (and the unit test that walks every model
//! variant fails) rather than silently unbounded.

use serde_json::Value;

use crate::error::check::Number;
use crate::error::{Error, Result};
use crate::task::EnvConfig;

/// The closed range `[low, high]` of the field(s) at `path` (dotted, `*` matches one
/// segment; ground models are named by their proto oneof field, e.g.
/// `ground.normal.hunt_crossley.stiffness`). Array fields apply it to every entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FieldRange {
    /// Dotted path below the configuration (`robot.` omitted).
    pub path: &'static str,
    /// Smallest accepted value.
    pub low: f64,
    /// Largest accepted value.
    pub high: f64,
}

const fn range(path: &'static str, low: f64, high: f64) -> FieldRange {
    FieldRange { path, low, high }
}

/// Shortest substep (s): below it a step costs more substeps than a call may do.
pub const MIN_SUBSTEP: f64 = 1e-6;
/// Longest environment step (s).
pub const MAX_ENV_STEP: f64 = 1.0;
/// Most substeps one environment step can take under the published ranges.
pub const MAX_SUBSTEPS_PER_STEP: u64 = 1_000_000;
/// Most substeps in one control tick: a cancelled step stops at the next tick, so this
/// bounds how long a cancellation takes (about 3 ms of one core per environment).
pub const MAX_SUBSTEPS_PER_TICK: u64 = 10_000;

/// Every numeric field's range (defaults in the field docs of the parameter structs).
pub const RANGES: &[FieldRange] = &[
    // Time stepping (SPEC §5).
    range("timing.substep", MIN_SUBSTEP, 1e-3),
    range("timing.control_tick", MIN_SUBSTEP, 0.1),
    range("timing.env_step", MIN_SUBSTEP, MAX_ENV_STEP),
    range("gravity", 0.1, 100.0),
    // Links (Table 2.1).
    range("body.mass", 0.05, 500.0),
    range("body.inertia", 1e-4, 100.0),
    range("body.width", 0.01, 10.0),
    range("hip.mass", 0.005, 50.0),
    range("hip.inertia", 1e-6, 1.0),
    range("hip.length", 0.01, 3.0),
    range("leg.mass", 0.005, 50.0),
    range("leg.inertia", 1e-5, 5.0),
    range("leg.length", 0.01, 6.0),
    range("leg.foot_offset", 0.01, 5.0),
    // Motors and transmissions (SPEC §3).
    range("actuators.*.resistance", 0.01, 100.0),
    range("actuators.*.inductance", 1e-6, 0.1),
    range("actuators.*.torque_constant", 1e-3, 1.0),
    range("actuators.*.rotor_inertia", 1e-8, 1e-3),
    range("actuators.*.viscous_friction", 0.0, 1e-3),
    range("actuators.*.supply_voltage", 1.0, 1000.0),
    range("actuators.hip_gear.ratio", 1.0, 1000.0),
    range("actuators.hip_gear.blend_speed", 0.0, 10.0),
    range("actuators.leg_screw.lead", 1e-4, 0.1),
    range("actuators.*.efficiency.efficiency", 1e-3, 1.0),
    range("actuators.*.efficiency.blend_power", 1e-4, 100.0),
    range("actuators.ideal_hip_torque", 0.01, 1e4),
    range("actuators.ideal_leg_force", 0.1, 1e5),
    range("leg_spring.stiffness", 1.0, 1e6),
    range("leg_spring.damping", 0.0, 1e4),
    // Soft stops (SPEC §1.3).
    range("stops.stiffness", 0.0, 1e7),
    range("stops.damping", 0.0, 1e5),
    range("stops.hip", -3.15, 3.15),
    range("stops.leg", -1.0, 1.0),
    range("stops.nut", -1.0, 1.0),
    // Normal-force models (SPEC §4.1).
    range("ground.normal.linear.stiffness", 100.0, 1e8),
    range("ground.normal.linear.damping", 0.0, 1e6),
    range("ground.normal.hertz.stiffness", 100.0, 1e10),
    range("ground.normal.hertz.exponent", 1.0, 4.0),
    range("ground.normal.hunt_crossley.stiffness", 100.0, 1e10),
    range("ground.normal.hunt_crossley.damping", 0.0, 1e8),
    range("ground.normal.hunt_crossley.stiffness_exponent", 1.0, 4.0),
    range("ground.normal.hunt_crossley.damping_exponent", 0.0, 4.0),
    range("ground.normal.hunt_crossley.rate_exponent", 0.0, 4.0),
    range("ground.normal.double_state.k1", 100.0, 1e8),
    range("ground.normal.double_state.k2", 100.0, 1e8),
    range("ground.normal.double_state.damping", 1e-3, 1e6),
    // Friction models (SPEC §4.2).
    range("ground.friction.*.mu_c", 0.0, 5.0),
    range("ground.friction.*.mu_s", 0.0, 5.0),
    range("ground.friction.*.v_s", 1e-6, 10.0),
    range("ground.friction.*.sigma", 0.0, 1e5),
    range("ground.friction.coulomb.v_reg", 1e-6, 10.0),
    range("ground.friction.stribeck.v_stick", 1e-6, 10.0),
    range("ground.friction.stribeck.k_stick", 1.0, 1e8),
    range("ground.friction.stribeck.b_stick", 0.0, 1e6),
    range("ground.friction.double_state.stiffness", 1.0, 1e8),
    range("ground.friction.double_state.damping", 0.0, 1e6),
    range("ground.friction.*.sigma0", 1.0, 1e8),
    range("ground.friction.lugre.sigma1", 0.0, 1e6),
    range("ground.friction.lugre.sigma2", 0.0, 1e4),
    range("ground.friction.bliman_sorine.f_k", 0.0, 5.0),
    range("ground.friction.bliman_sorine.s_p", 1e-6, 1.0),
    // Task (SPEC §7).
    range("task.healthy_bonus", -1e6, 1e6),
    range("task.energy_weight", 0.0, 1e6),
    range("task.tracking_weight", 0.0, 1e6),
    range("task.height_weight", 0.0, 1e6),
    range("task.attitude_weight", 0.0, 1e6),
    range("task.fall_penalty", 0.0, 1e9),
    range("task.episode_steps", 1.0, u32::MAX as f64),
    range("task.reset_height", 1e-3, 10.0),
    range("task.reset_speed", -100.0, 100.0),
    range("task.reset_noise", 0.0, 0.5),
    range("task.max_pitch", 1e-3, 3.15),
    range("task.speed_command", -100.0, 100.0),
    range("task.height_command", 1e-3, 10.0),
    // Domain randomisation factors.
    range("randomisation.*", 0.1, 10.0),
];

/// The range published for `path`, if any.
pub fn range_of(path: &str) -> Option<&'static FieldRange> {
    let segments: Vec<&str> = path.split('.').collect();
    RANGES.iter().find(|r| {
        let pattern: Vec<&str> = r.path.split('.').collect();
        pattern.len() == segments.len()
            && pattern
                .iter()
                .zip(&segments)
                .all(|(p, s)| *p == "*" || p == s)
    })
}

/// The proto oneof field name of a serialised ground model tag (`hunt-crossley` →
/// `hunt_crossley`, `lu-gre` → `lugre`).
fn model_name(tag: &str) -> String {
    match tag {
        "lu-gre" => "lugre".into(),
        other => other.replace('-', "_"),
    }
}

fn out_of_range(field: &str, value: f64, range: &FieldRange) -> Error {
    Error::InvalidParameter {
        field: field.to_owned(),
        reason: format!(
            "must be in [{}, {}], got {}",
            Number(range.low),
            Number(range.high),
            Number(value)
        ),
    }
}

/// Checks every numeric leaf of `value` (at `path`) against its published range, each
/// bound widened by the factor `slack` (1: as published).
fn check_leaves(path: &str, value: &Value, slack: f64) -> Result<()> {
    match value {
        Value::Number(n) => {
            let v = n.as_f64().unwrap_or(f64::NAN);
            let published = range_of(path).ok_or_else(|| Error::InvalidParameter {
                field: path.to_owned(),
                reason: "has no published range (a bug: please report it)".into(),
            })?;
            let widen = |b: f64, up: bool| {
                if (b > 0.0) == up {
                    b * slack
                } else {
                    b / slack
                }
            };
            let range = FieldRange {
                low: widen(published.low, false),
                high: widen(published.high, true),
                ..*published
            };
            if v.is_finite() && (range.low..=range.high).contains(&v) {
                Ok(())
            } else {
                Err(out_of_range(path, v, &range))
            }
        }
        // serde_json writes non-finite floats as null.
        Value::Null => Err(Error::InvalidParameter {
            field: path.to_owned(),
            reason: "must be finite".into(),
        }),
        Value::Array(items) => items
            .iter()
            .try_for_each(|item| check_leaves(path, item, slack)),
        Value::Object(fields) => {
            // A ground model: its fields sit under the model's name.
            let base = match fields.get("model").and_then(Value::as_str) {
                Some(tag) => format!("{path}.{}", model_name(tag)),
                None => path.to_owned(),
            };
            fields
                .iter()
                .filter(|(key, _)| key.as_str() != "model")
                .try_for_each(|(key, v)| {
                    let child = if base.is_empty() {
                        key.clone()
                    } else {
                        format!("{base}.{key}")
                    };
                    check_leaves(&child, v, slack)
                })
        }
        Value::Bool(_) | Value::String(_) => Ok(()),
    }
}

/// Checks every numeric field of `config` against [`RANGES`].
pub fn check_ranges(config: &EnvConfig) -> Result<()> {
    check_ranges_widened(config, 1.0)
}

/// [`check_ranges`] with every bound widened by the factor `slack` (a randomised robot
/// may lie up to the randomisation's widest factor beyond the published ranges).
pub(crate) fn check_ranges_widened(config: &EnvConfig, slack: f64) -> Result<()> {
    let value = serde_json::to_value(config).map_err(|e| Error::InvalidParameter {
        field: "config".into(),
        reason: format!("cannot be read ({e})"),
    })?;
    let Value::Object(parts) = value else {
        return Ok(());
    };
    for (part, v) in &parts {
        // Robot parameters are named without their `robot.` prefix, as in every error.
        let path = if part == "robot" { "" } else { part.as_str() };
        check_leaves(path, v, slack)?;
    }
    Ok(())
}

/// Checks that every number in the serialised form of `value` is finite and at most `max`
/// in magnitude; the error names `field` and the path below it.
pub(crate) fn check_magnitudes(field: &str, value: &impl serde::Serialize, max: f64) -> Result<()> {
    fn walk(path: &str, value: &Value, max: f64) -> Result<()> {
        match value {
            Value::Number(n) => {
                let v = n.as_f64().unwrap_or(f64::NAN);
                if v.is_finite() && v.abs() <= max {
                    Ok(())
                } else {
                    Err(Error::InvalidParameter {
                        field: path.to_owned(),
                        reason: format!("must be finite and at most {max:e} in magnitude"),
                    })
                }
            }
            Value::Array(items) => items.iter().try_for_each(|v| walk(path, v, max)),
            Value::Object(fields) => fields
                .iter()
                .try_for_each(|(key, v)| walk(&format!("{path}.{key}"), v, max)),
            Value::Null | Value::Bool(_) | Value::String(_) => Ok(()),
        }
    }
    let value = serde_json::to_value(value).map_err(|e| Error::InvalidParameter {
        field: field.to_owned(),
        reason: format!("cannot be read ({e})"),
    })?;
    walk(field, &value, max)
}

/// An [`EnvConfig`] that has passed every check: structure (whole multiples, ordered
/// ranges, model constraints) and the published ranges. The only way to build a batch or
/// an environment; validated once, here.
/// The default configuration is valid (a unit test holds it to that).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ValidConfig(EnvConfig);

impl ValidConfig {
    /// Validates `config`; the error names the first bad field.
    pub fn new(config: EnvConfig) -> Result<Self> {
        // Ranges first: they name the field a hostile value is in (the structural checks
        // would blame its neighbour, e.g. a 1e-300 s substep as a control tick that is no
        // whole multiple of it).
        check_ranges(&config)?;
        config.validate()?;
        let t = &config.robot.timing;
        let per_tick = (t.control_tick / t.substep).round() as u64;
        if per_tick > MAX_SUBSTEPS_PER_TICK {
            return Err(Error::InvalidParameter {
                field: "timing.control_tick".into(),
                reason: format!(
                    "{} s is {per_tick} substeps of {} s; at most {MAX_SUBSTEPS_PER_TICK} are allowed",
                    t.control_tick, t.substep
                ),
            });
        }
        Ok(Self(config))
    }

    /// The configuration.
    pub fn get(&self) -> &EnvConfig {
        &self.0
    }

    /// Physics substeps in one environment step: the work a step costs per environment.
    pub fn substeps_per_step(&self) -> u64 {
        substeps_per_step(&self.0)
    }
}

impl TryFrom<EnvConfig> for ValidConfig {
    type Error = Error;

    fn try_from(config: EnvConfig) -> Result<Self> {
        Self::new(config)
    }
}

/// Substeps per environment step of a (structurally valid) configuration.
pub(crate) fn substeps_per_step(config: &EnvConfig) -> u64 {
    let t = &config.robot.timing;
    (t.env_step / t.substep).round() as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ground::{FrictionModel, Ground, NormalModel};

    #[test]
    fn every_numeric_field_of_every_model_has_a_range_holding_its_default() {
        for normal in NormalModel::PRESETS {
            for friction in FrictionModel::PRESETS {
                let mut config = EnvConfig::default();
                config.robot.ground = Ground { normal, friction };
                ValidConfig::new(config).unwrap_or_else(|e| panic!("{normal:?} {friction:?}: {e}"));
            }
        }
    }

    #[test]
    fn the_default_is_valid() {
        assert_eq!(
            ValidConfig::new(EnvConfig::default()).unwrap(),
            ValidConfig::default()
        );
    }

    #[test]
    fn ranges_refuse_hostile_values_and_name_the_field() {
        for (value, ok) in [
            (1e-4, true),
            (1e-6, true),
            (1e-7, false),
            (1e-12, false),
            (5e-324, false),
        ] {
            let mut config = EnvConfig::default();
            config.robot.timing.substep = value;
            config.robot.timing.control_tick = 1e-3;
            config.robot.timing.env_step = 1e-3;
            let result = ValidConfig::new(config);
            assert_eq!(result.is_ok(), ok, "substep {value}: {result:?}");
        }
        let mut config = EnvConfig::default();
        config.robot.gravity.0 = 0.0;
        let err = ValidConfig::new(config).unwrap_err().to_string();
        assert!(
            err.contains("gravity") && err.contains("[0.1, 100]"),
            "{err}"
        );
        let mut config = EnvConfig::default();
        config.robot.ground.normal = NormalModel::HuntCrossley(crate::ground::HuntCrossleyParams {
            stiffness: 1e300,
            ..crate::ground::HuntCrossleyParams::MARHEFKA_ORIN
        });
        let err = ValidConfig::new(config).unwrap_err().to_string();
        assert!(
            err.contains("ground.normal.hunt_crossley.stiffness"),
            "{err}"
        );
    }

    #[test]
    fn the_longest_step_is_bounded() {
        let mut config = EnvConfig::default();
        config.robot.timing.substep = MIN_SUBSTEP;
        config.robot.timing.control_tick = 0.01;
        config.robot.timing.env_step = MAX_ENV_STEP;
        let valid = ValidConfig::new(config).unwrap();
        assert_eq!(valid.substeps_per_step(), MAX_SUBSTEPS_PER_STEP);
    }
}
