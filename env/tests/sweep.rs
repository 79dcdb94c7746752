//! The Raibert baseline across the configuration matrix (robot × ground × leg
//! configuration × actuation × foot placement × speed, 96 runs of 30 s, in parallel), with
//! the gains scheduled from each configuration: every run holds its command.

use rayon::prelude::*;
use stance_env::ground::{HertzParams, NormalModel};
use stance_env::rollout;
use stance_env::sweep::{self, RobotKind, SweepCase, SweepResult};

fn describe(r: &SweepResult) -> String {
    format!(
        "{:?}: fell at {:?}, speed {:.3} m/s, apex {:.3} m",
        r.case, r.fell_at, r.report.speed, r.report.apex
    )
}

#[test]
fn the_scheduled_baseline_holds_its_command_across_the_matrix() {
    let cases = SweepCase::matrix();
    assert_eq!(cases.len(), 96);
    let results = sweep::run_all(&cases, 0, |_| {}).unwrap();
    let failing: Vec<String> = results
        .iter()
        .filter(|r| !r.holds())
        .map(describe)
        .collect();
    assert!(failing.is_empty(), "did not hold:\n{}", failing.join("\n"));
}

/// On the purely elastic Hertz ground (5.3), the undamped contact bounces the unsprung foot
/// off the ground every ~20 ms through the stance while the spring still carries the body.
/// Read as lift-offs (and the leg's stretch as maximum compression), those bounces ended
/// every stance within ~40 ms and the hopper fell in every case of the matrix; the
/// controller now takes a foot off the ground for a bounce while its spring is loaded, and
/// the start of Thrust from the hip, not the bouncing leg. The hopper holds 0.5 m/s on this
/// ground with either preset's friction law, in every leg configuration, actuation and
/// foot-placement input.
#[test]
fn the_hopper_holds_a_walking_pace_on_the_undamped_hertz_ground() {
    let cases: Vec<SweepCase> = SweepCase::matrix()
        .into_iter()
        .filter(|c| c.robot == RobotKind::Hopper && c.speed == 0.5)
        .collect();
    assert_eq!(cases.len(), 16);
    let failing: Vec<String> = cases
        .par_iter()
        .map(|case| {
            let mut spec = case.spec(0);
            spec.env.robot.ground.normal = NormalModel::Hertz(HertzParams {
                stiffness: 7.21e7,
                exponent: 2.31,
            });
            let rollout = rollout::run::<5, 1>(&spec, |_| {}).unwrap();
            SweepResult {
                case: *case,
                fell_at: rollout.fell_at,
                report: rollout.report,
            }
        })
        .filter(|r| !r.holds())
        .map(|r| describe(&r))
        .collect();
    assert!(failing.is_empty(), "did not hold:\n{}", failing.join("\n"));
}
