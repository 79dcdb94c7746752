//! The energy ledger's closure against the mechanical flow `∫|K i ω| dt` (issue 11):
//! Raibert hopping, random actions and 50 Hz bang-bang, both robots, both ground presets,
//! 10 s each. `cargo run --release -p stance-env --example ledger`
//!
//! Random and bang-bang runs start from a 0.6 m drop and keep going whatever happens (no
//! termination), so falls are included.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use stance_env::control::{Raibert, RaibertParams};
use stance_env::ground::GroundPreset;
use stance_env::task::Command;
use stance_env::{Drive, Env, EnvConfig, ValidConfig};

#[derive(Clone, Copy, Debug)]
enum Driver {
    Raibert,
    Random,
    BangBang,
}

fn run<const N: usize, const L: usize>(preset: GroundPreset, driver: Driver) -> String {
    let mut config = EnvConfig::default();
    config.robot.ground = preset.ground();
    config.task.episode_steps = u32::MAX;
    config.task.max_pitch = 3.15; // the largest accepted: no termination on pitch
    let valid = ValidConfig::new(config).unwrap();
    let mut env = Env::<N, L>::new(&valid, 0).unwrap();
    let command = Command {
        speed: 1.0,
        height: 0.6,
    };
    env.reset_with(None, Some(command)).unwrap();
    let mut controller = Raibert::<L>::new(RaibertParams::default(), command).unwrap();
    let mut rng = Pcg64Mcg::seed_from_u64(7);
    let supply = config.robot.actuators.hip_motor.supply_voltage;
    let mut fell = None;
    for step in 0..1000 {
        let mut drive = Drive::<L>::default();
        for k in 0..L {
            match driver {
                Driver::Random => {
                    drive.hip[k] = rng.random_range(-supply..supply);
                    drive.leg[k] = rng.random_range(-supply..supply);
                }
                Driver::BangBang => {
                    let sign = if step % 2 == 0 { 1.0 } else { -1.0 };
                    drive.hip[k] = sign * supply;
                    drive.leg[k] = -sign * supply;
                }
                Driver::Raibert => {}
            }
        }
        let outcome = match driver {
            Driver::Raibert => env.step_with(|robot, state| controller.act(robot, state)),
            _ => env.step_drive(&drive),
        };
        if outcome.diverged {
            return format!("diverged at step {step}");
        }
        if fell.is_none() && env.state().q[1] < 0.3 {
            fell = Some(env.state().time);
        }
    }
    let state = env.state();
    let ledger = state.energy.ledger(&env.robot().stored_energy(state));
    let flow = state.energy.total_output();
    format!(
        "residual {:+9.4} J  mechanical flow {:8.2} J  residual/flow {:7.4} %  reported closure {:7.4} %{}",
        ledger.residual,
        flow,
        100.0 * ledger.residual.abs() / flow,
        100.0 * ledger.closure(),
        fell.map_or(String::new(), |t| format!(
            "  (body below 0.3 m at {t:.2} s)"
        ))
    )
}

fn main() {
    for preset in [GroundPreset::Experiment1, GroundPreset::Experiment2] {
        for driver in [Driver::Raibert, Driver::Random, Driver::BangBang] {
            println!(
                "hopper {preset:?} {driver:?}: {}",
                run::<5, 1>(preset, driver)
            );
            println!(
                "biped  {preset:?} {driver:?}: {}",
                run::<7, 2>(preset, driver)
            );
        }
    }
}
