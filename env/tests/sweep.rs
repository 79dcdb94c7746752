//! The Raibert baseline across the configuration matrix (robot × ground × leg
//! configuration × actuation × foot placement × speed, 96 runs of 30 s, in parallel), with
//! the gains scheduled from each configuration: every run holds its command.

use stance_env::sweep::{self, SweepCase, SweepResult};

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
