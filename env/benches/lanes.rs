//! The lane kernel against the scalar path (issue 13): one control tick (10 substeps) of
//! W robots standing on their legs, stepped one at a time and in lanes on the path this
//! CPU runs (W = 8 with AVX-512, else 4). Throughput is per environment-tick, so the two
//! rows' ratio is the lane gain; the goal is 2.5×.
//!
//! `cargo bench -p stance-env --bench lanes`

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::SVector;
use stance_env::ground::Ground;
use stance_env::lane::LanePath;
use stance_env::robot::RobotLanes;
use stance_env::{Drive, Robot, RobotParams};

/// Control ticks between restores of the standing state (one 10 ms env step), so the
/// workload stays in stance instead of drifting into flight or a fall.
const TICKS_PER_RESTORE: usize = 10;

fn robot_pair<const N: usize, const L: usize, const W: usize>(
    c: &mut Criterion,
    robot: &str,
    ground_name: &str,
    ground: Ground,
    path: LanePath,
) {
    let params = RobotParams {
        ground,
        ..Default::default()
    };
    let robots: [Robot<N, L>; W] = std::array::from_fn(|_| Robot::new(params).unwrap());
    let mut q = SVector::<f64, N>::zeros();
    q[1] = 0.49;
    let standing = robots[0].state_at(q, SVector::zeros());
    let drive = robots[0].saturate(&Drive {
        hip: [2.0; L],
        leg: [5.0; L],
    });
    let mut group = c.benchmark_group(format!("control_tick_{robot}_{ground_name}"));
    group.throughput(Throughput::Elements(W as u64));

    let mut states = [standing; W];
    let mut count = 0usize;
    group.bench_function(BenchmarkId::new("scalar", W), |b| {
        b.iter(|| {
            count += 1;
            if count.is_multiple_of(TICKS_PER_RESTORE) {
                states = [standing; W];
            }
            for (robot, state) in robots.iter().zip(&mut states) {
                robot.control_tick(black_box(state), black_box(&drive));
            }
        })
    });

    let lanes = RobotLanes::<N, L, _>::gather(std::array::from_fn(|j| &robots[j]))
        .expect("the lane kernel covers the default robots");
    let standing_lanes = RobotLanes::<N, L, _>::gather_states([&standing; W]);
    let lane_drive = RobotLanes::<N, L, _>::gather_drives([&drive; W]);
    let mut state = standing_lanes;
    group.bench_function(BenchmarkId::new(path.name(), W), |b| {
        b.iter(|| {
            count += 1;
            if count.is_multiple_of(TICKS_PER_RESTORE) {
                state = standing_lanes;
            }
            lanes.control_ticks_on(
                path,
                black_box(&mut state),
                black_box(&lane_drive),
                1,
                &|| true,
            );
        })
    });
    group.finish();
}

fn lanes_against_scalar(c: &mut Criterion) {
    let path = LanePath::detect();
    for (ground_name, ground) in [("default", Ground::default()), ("stiff", Ground::STIFF)] {
        if path.width() == 8 {
            robot_pair::<5, 1, 8>(c, "hopper", ground_name, ground, path);
            robot_pair::<7, 2, 8>(c, "biped", ground_name, ground, path);
        } else {
            robot_pair::<5, 1, 4>(c, "hopper", ground_name, ground, path);
            robot_pair::<7, 2, 4>(c, "biped", ground_name, ground, path);
        }
    }
}

criterion_group!(benches, lanes_against_scalar);
criterion_main!(benches);
