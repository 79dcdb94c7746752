//! Runs `N` control ticks (10 substeps each) of a default hopper with fixed voltages, for
//! counting the floating-point work of one substep under an instruction-level tool:
//!
//! ```sh
//! cargo build --release -p stance-env --example substep_ops
//! valgrind --tool=lackey --detailed-counts=yes target/release/examples/substep_ops 0
//! valgrind --tool=lackey --detailed-counts=yes target/release/examples/substep_ops 1000
//! ```
//!
//! The difference of the two runs' F64 operation counts over 10 000 substeps is the count
//! per substep (README, "Speed").

use stance_env::{Drive, EnvConfig, Hopper};

fn main() {
    let ticks: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1000);
    let robot = Hopper::new(EnvConfig::default().robot).expect("default parameters are valid");
    let mut q = nalgebra::SVector::<f64, 5>::zeros();
    q[1] = 0.6;
    let mut state = robot.state_at(q, nalgebra::SVector::zeros());
    let drive = Drive {
        hip: [3.0],
        leg: [6.0],
    };
    for _ in 0..ticks {
        robot.control_tick(&mut state, &drive);
    }
    // Print the state so the work cannot be optimised away.
    println!("{:.6} {:.6}", state.q[1], state.time);
}
