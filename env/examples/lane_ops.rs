//! Runs `N` physics substeps of W default hoppers standing on their legs with fixed
//! voltages, in control ticks of the lane kernel on the path this CPU runs (`lanes`, the
//! default) or one robot at a time (`scalar`), restored to standing every 100 substeps:
//! the workload of `cargo bench -p stance-env --bench lanes`, for
//! `tests/bench/count_flops.py` to count the operations of both paths on the same work
//! (the lanes' useful fraction; README, "Speed"):
//!
//! ```sh
//! cargo build --release -p stance-env --example lane_ops
//! python3 tests/bench/count_flops.py target/release/examples/lane_ops --arg lanes
//! python3 tests/bench/count_flops.py target/release/examples/lane_ops --arg scalar
//! ```
//!
//! Under valgrind, which emulates no AVX-512, the lanes run on AVX2 (W = 4).

use nalgebra::SVector;
use stance_env::lane::{LanePath, Lanes};
use stance_env::robot::RobotLanes;
use stance_env::{Drive, Robot, RobotParams};

/// Control ticks between restores of the standing state (100 substeps at the default
/// timing), as in `substep_ops`.
const TICKS_PER_RESTORE: usize = 10;

fn run<const W: usize>(substeps: usize, lanes_path: Option<LanePath>) {
    let robots: [Robot<5, 1>; W] =
        std::array::from_fn(|_| Robot::new(RobotParams::default()).expect("default robot"));
    let mut q = SVector::<f64, 5>::zeros();
    q[1] = 0.49;
    let standing = robots[0].state_at(q, SVector::zeros());
    let drive = robots[0].saturate(&Drive {
        hip: [2.0],
        leg: [5.0],
    });
    let substeps_per_tick = robots[0].substeps_per_tick();
    let per_restore = substeps_per_tick * TICKS_PER_RESTORE;
    assert!(
        substeps.is_multiple_of(per_restore),
        "the substep count must be a multiple of {per_restore} (count_flops.py divides by it)"
    );
    let restores = substeps / per_restore;
    let mut checksum = 0.0;
    match lanes_path {
        Some(path) => {
            let lanes = RobotLanes::<5, 1, Lanes<W>>::gather(robots.each_ref())
                .expect("the lane kernel covers the default hopper");
            let standing_lanes = RobotLanes::<5, 1, Lanes<W>>::gather_states([&standing; W]);
            let lane_drive = RobotLanes::<5, 1, Lanes<W>>::gather_drives([&drive; W]);
            for _ in 0..restores {
                let mut state = standing_lanes;
                lanes.control_ticks_on(path, &mut state, &lane_drive, TICKS_PER_RESTORE, &|| true);
                let mut after = [standing; W];
                RobotLanes::scatter_states(&state, after.each_mut());
                checksum += after.iter().map(|s| s.q[1]).sum::<f64>();
            }
        }
        None => {
            for _ in 0..restores {
                for robot in &robots {
                    let mut state = standing;
                    for _ in 0..TICKS_PER_RESTORE {
                        robot.control_tick(&mut state, &drive);
                    }
                    checksum += state.q[1];
                }
            }
        }
    }
    let path = lanes_path.map_or("scalar", LanePath::name);
    // Printing the checksum keeps the work from being optimised away; count_flops.py
    // reads the environment count from the first line.
    println!("environments per substep: {W}");
    println!("path {path}; checksum {checksum:.6}");
}

fn main() {
    let mut args = std::env::args().skip(1);
    let substeps: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(10_000);
    let lanes = args.next().is_none_or(|mode| mode != "scalar");
    let path = LanePath::detect();
    match (lanes, path.width()) {
        (true, 8) => run::<8>(substeps, Some(path)),
        (true, _) => run::<4>(substeps, Some(path)),
        (false, _) => run::<4>(substeps, None),
    }
}
