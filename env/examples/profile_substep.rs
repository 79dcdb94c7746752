//! Runs hopper substeps in a loop, for profilers: `cargo run --release --example profile_substep`.
use nalgebra::SVector;
use stance_env::{Drive, Hopper, RobotParams};

fn main() {
    let hopper = Hopper::new(RobotParams::default()).unwrap();
    let mut state = hopper.state_at(SVector::from([0.0, 0.49, 0.0, 0.0, 0.0]), SVector::zeros());
    let drive = Drive {
        hip: [2.0],
        leg: [5.0],
    };
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(2_000_000);
    for _ in 0..n {
        hopper.substep(&mut state, &drive);
    }
    println!("{:?}", state.q);
}
