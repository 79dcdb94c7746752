//! Simulator errors as gRPC statuses: the code a client can act on and a message that
//! names the field by its path in the proto request.

use stance_env::Error;
use tonic::Status;

/// Maps a `stance-env` error. Configuration errors are reported under `config.` with the
/// proto's field path (e.g. `config.mechanics.body_mass`).
pub fn from_env(error: Error) -> Status {
    match error {
        Error::NeedsReset { index } => Status::failed_precondition(format!(
            "environment {index} must be reset before it steps (call Reset, with a mask for just the ended ones)"
        )),
        Error::InvalidParameter { field, reason } if is_config_path(&field) => {
            Status::invalid_argument(format!("config.{}: {reason}", proto_path(&field)))
        }
        Error::InvalidParameter { field, reason } => {
            Status::invalid_argument(format!("{field}: {reason}"))
        }
        Error::Cancelled => Status::cancelled(Error::Cancelled.to_string()),
        other => Status::invalid_argument(other.to_string()),
    }
}

fn is_config_path(field: &str) -> bool {
    let root = field.split(['.', '[']).next().unwrap_or(field);
    matches!(
        root,
        "body"
            | "hip"
            | "leg"
            | "actuators"
            | "leg_spring"
            | "stops"
            | "ground"
            | "timing"
            | "gravity"
            | "task"
            | "randomisation"
    )
}

/// The proto path of an env parameter path, where the proto names it differently.
fn proto_path(field: &str) -> String {
    const RENAMED: [(&str, &str); 15] = [
        ("body.mass", "mechanics.body_mass"),
        ("body.inertia", "mechanics.body_inertia"),
        ("hip.mass", "mechanics.hip_mass"),
        ("leg.mass", "mechanics.leg_mass"),
        ("leg_spring.stiffness", "mechanics.leg_spring_stiffness"),
        ("leg_spring.damping", "mechanics.leg_spring_damping"),
        ("actuators.hip_gear.ratio", "mechanics.hip_gear_ratio"),
        ("actuators.leg_screw.lead", "mechanics.leg_screw_lead"),
        (
            "actuators.hip_motor.resistance",
            "mechanics.hip_motor_resistance",
        ),
        (
            "actuators.leg_motor.resistance",
            "mechanics.leg_motor_resistance",
        ),
        (
            "actuators.hip_motor.supply_voltage",
            "mechanics.supply_voltage",
        ),
        (
            "actuators.leg_motor.supply_voltage",
            "mechanics.supply_voltage",
        ),
        ("actuators.ideal_hip_torque", "mechanics.ideal_hip_torque"),
        ("actuators.ideal_leg_force", "mechanics.ideal_leg_force"),
        ("gravity", "mechanics.gravity"),
    ];
    if let Some((_, to)) = RENAMED.iter().find(|(from, _)| *from == field) {
        return (*to).to_string();
    }
    if let Some(rest) = field.strip_prefix("randomisation.") {
        return format!("randomization.{rest}");
    }
    if let Some(rest) = field.strip_prefix("ground.") {
        return format!("ground.models.{rest}");
    }
    field.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn invalid(field: &str) -> Status {
        from_env(Error::InvalidParameter {
            field: field.into(),
            reason: "must be > 0".into(),
        })
    }

    #[test]
    fn config_fields_get_their_proto_paths() {
        assert_eq!(
            invalid("body.mass").message(),
            "config.mechanics.body_mass: must be > 0"
        );
        assert!(
            invalid("task.energy_weight")
                .message()
                .starts_with("config.task.energy_weight")
        );
        assert!(
            invalid("randomisation.mass")
                .message()
                .starts_with("config.randomization.mass")
        );
        assert!(
            invalid("commands[0].height")
                .message()
                .starts_with("commands[0].height")
        );
        assert_eq!(invalid("env_index").code(), tonic::Code::InvalidArgument);
        let needs = from_env(Error::NeedsReset { index: 3 });
        assert_eq!(needs.code(), tonic::Code::FailedPrecondition);
    }
}
