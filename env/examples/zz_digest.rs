//! Temporary: digest of many trajectories for bit-identity checks (not committed).
#![allow(clippy::all)]
use nalgebra::SVector;
use stance_env::actuator::{ActuationMode, LegConfiguration};
use stance_env::ground::{FrictionModel, Ground, NormalModel};
use stance_env::{Drive, Robot, RobotParams};
use std::hash::{Hash, Hasher};

fn run<const N: usize, const L: usize>(p: RobotParams, out: &mut Vec<String>) {
    let robot = Robot::<N, L>::new(p).unwrap();
    let mut q = SVector::<f64, N>::zeros();
    let mut qd = SVector::<f64, N>::zeros();
    q[1] = 0.55;
    q[2] = 0.05;
    qd[0] = 0.4;
    for k in 0..L {
        q[3 + 2 * k] = 0.15 * (k as f64 * 2.0 - 1.0);
    }
    let mut s = robot.state_at(q, qd);
    let mut x: u64 = 12345;
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for step in 0..300 {
        let mut d = Drive::<L>::default();
        for k in 0..L {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let a = ((x >> 33) as f64 / (1u64 << 31) as f64) * 2.0 - 1.0;
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let b = ((x >> 33) as f64 / (1u64 << 31) as f64) * 2.0 - 1.0;
            let scale = if p.actuators.mode == ActuationMode::DcMotor {
                24.0
            } else {
                1.0
            };
            d.hip[k] = a
                * scale
                * if p.actuators.mode == ActuationMode::DcMotor {
                    1.0
                } else {
                    10.0
                };
            d.leg[k] = b
                * scale
                * if p.actuators.mode == ActuationMode::DcMotor {
                    1.0
                } else {
                    200.0
                };
        }
        robot.step(&mut s, &d);
        if step % 10 == 0 {
            serde_json::to_string(&s).unwrap().hash(&mut h);
            let l = s.energy.ledger(&robot.stored_energy(&s));
            serde_json::to_string(&l).unwrap().hash(&mut h);
        }
    }
    out.push(format!("{:016x} {}", h.finish(), s.q[1]));
}

fn main() {
    let mut out = Vec::new();
    let grounds = [
        Ground::default(),
        stance_env::ground::GroundPreset::Experiment2.ground(),
        Ground::STIFF,
        Ground {
            normal: NormalModel::HERTZ,
            friction: FrictionModel::STRIBECK,
        },
        Ground {
            normal: NormalModel::LINEAR,
            friction: FrictionModel::DAHL,
        },
        Ground {
            normal: NormalModel::HERTZ,
            friction: FrictionModel::COULOMB,
        },
    ];
    for g in grounds {
        for mode in [ActuationMode::DcMotor, ActuationMode::Ideal] {
            for c in [LegConfiguration::Series, LegConfiguration::SeriesParallel] {
                let mut p = RobotParams::default();
                p.ground = g;
                p.actuators.mode = mode;
                p.leg_spring.configuration = c;
                run::<5, 1>(p, &mut out);
                run::<7, 2>(p, &mut out);
            }
        }
    }
    for l in out {
        println!("{l}");
    }
}
