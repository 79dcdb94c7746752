//! The robots this binary serves and simulates, as one closed enum. Everything that depends
//! on the robot's type (`Batch<N, L>`, `Env<N, L>`: its coordinates `N` and legs `L`) goes
//! through [`RobotKind::dispatch`], the one `match` on it; its proto value and name are its
//! discriminant and its command-line name.

use clap::ValueEnum;
use stance_proto::v1 as pb;

use crate::convert::known_enum;
use crate::status::Refusal;

/// Which machine. The discriminants are the `stance.v1.Robot` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
#[repr(i32)]
pub enum RobotKind {
    /// The 5-DOF monopod hopper.
    Hopper = pb::Robot::Hopper as i32,
    /// The 7-DOF bipedal runner.
    Biped = pb::Robot::Biped as i32,
}

/// Work on a robot of either kind, generic over its coordinates `N` and legs `L`.
pub trait ForRobot {
    /// What the work gives.
    type Output;
    /// Does the work for the robot `kind`, which has `N` coordinates and `L` legs.
    fn run<const N: usize, const L: usize>(self, kind: RobotKind) -> Self::Output;
}

impl RobotKind {
    /// Every robot, in the order ListRobots lists them.
    pub const ALL: [RobotKind; 2] = [RobotKind::Hopper, RobotKind::Biped];

    /// Runs `work` on this robot's types: the one place a robot kind is matched.
    pub fn dispatch<W: ForRobot>(self, work: W) -> W::Output {
        match self {
            RobotKind::Hopper => work.run::<5, 1>(self),
            RobotKind::Biped => work.run::<7, 2>(self),
        }
    }

    /// The robot a request's `robot` field names.
    pub fn decode(value: i32) -> Result<Self, Refusal> {
        let robot: pb::Robot = known_enum("robot", value)?;
        Self::ALL
            .into_iter()
            .find(|kind| *kind as i32 == robot as i32)
            .ok_or_else(|| {
                Refusal::field(
                    "robot",
                    "choose ROBOT_HOPPER or ROBOT_BIPED (ListRobots lists them)",
                )
            })
    }

    /// Legs of the machine.
    pub fn legs(self) -> usize {
        struct Legs;
        impl ForRobot for Legs {
            type Output = usize;
            fn run<const N: usize, const L: usize>(self, _: RobotKind) -> usize {
                L
            }
        }
        self.dispatch(Legs)
    }

    /// The proto value.
    pub fn proto(self) -> i32 {
        self as i32
    }

    /// The robot's name (`hopper`, `biped`), as on the command line and in RobotInfo.
    pub fn name(self) -> String {
        // Every variant is a command-line value (none is skipped).
        self.to_possible_value()
            .map(|value| value.get_name().to_owned())
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Legs;

    impl ForRobot for Legs {
        type Output = (usize, usize);
        fn run<const N: usize, const L: usize>(self, _: RobotKind) -> (usize, usize) {
            (N, L)
        }
    }

    #[test]
    fn kinds_decode_from_the_proto_and_dispatch_to_their_types() {
        assert_eq!(RobotKind::Hopper.dispatch(Legs), (5, 1));
        assert_eq!(RobotKind::Biped.dispatch(Legs), (7, 2));
        for kind in RobotKind::ALL {
            assert_eq!(RobotKind::decode(kind.proto()), Ok(kind));
        }
        assert_eq!(RobotKind::Hopper.name(), "hopper");
        assert_eq!(RobotKind::Biped.name(), "biped");
        assert!(RobotKind::decode(pb::Robot::Unspecified as i32).is_err());
        assert!(RobotKind::decode(9).is_err());
    }
}
