//! Runs `N` physics substeps of a default hopper standing on its leg with fixed voltages,
//! restored to standing every 100 substeps — the workload `stance bench --physics` times
//! — for `tests/bench/count_flops.py` to count its floating-point operations (callgrind
//! instruction counts of two runs, 0 and `N` substeps; their difference over `N` is the
//! count per substep; README, "Speed"):
//!
//! ```sh
//! cargo build --release -p stance-env --example substep_ops
//! python3 tests/bench/count_flops.py target/release/examples/substep_ops
//! ```

use stance_env::{Drive, EnvConfig, Hopper};

fn main() {
    let substeps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10_000);
    let robot = Hopper::new(EnvConfig::default().robot).expect("default parameters are valid");
    let mut q = nalgebra::SVector::<f64, 5>::zeros();
    q[1] = 0.49;
    let standing = robot.state_at(q, nalgebra::SVector::zeros());
    let drive = robot.saturate(&Drive {
        hip: [2.0],
        leg: [5.0],
    });
    let mut state = standing;
    let mut checksum = 0.0;
    for k in 1..=substeps {
        robot.substep(&mut state, &drive);
        if k.is_multiple_of(100) {
            checksum += state.q[1];
            state = standing;
        }
    }
    // The foot starts pressed into the ground (the contact path runs); printing the
    // checksum keeps the work from being optimised away.
    let foot = robot.foot(&standing, 0).position.y;
    println!("foot {foot:.4} m; checksum {checksum:.6}");
}
