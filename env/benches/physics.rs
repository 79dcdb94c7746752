//! Simulator speed (issue targets on one core of the 2-core CI machine): monopod substep
//! ≤ 250 ns, biped ≤ 400 ns, one 10 ms monopod step ≤ 30 µs, 1024 monopods on both
//! cores ≥ 60 000 env-steps/s; each default (experiment-1) and stiff (Wight) ground.
//!
//! `cargo bench -p stance-env --bench physics`

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::SVector;
use stance_env::ground::Ground;
use stance_env::{AutoresetMode, Biped, Drive, Hopper, HopperBatch, RobotParams, ValidConfig};

fn grounds() -> [(&'static str, Ground); 2] {
    [("default", Ground::default()), ("stiff", Ground::STIFF)]
}

fn substeps(c: &mut Criterion) {
    let mut group = c.benchmark_group("substep");
    for (name, ground) in grounds() {
        let params = RobotParams {
            ground,
            ..Default::default()
        };
        let hopper = Hopper::new(params).unwrap();
        // Standing in stance: the contact path is exercised.
        let mut state =
            hopper.state_at(SVector::from([0.0, 0.49, 0.0, 0.0, 0.0]), SVector::zeros());
        let drive = hopper.saturate(&Drive {
            hip: [2.0],
            leg: [5.0],
        });
        group.bench_function(BenchmarkId::new("hopper", name), |b| {
            b.iter(|| hopper.substep(black_box(&mut state), black_box(&drive)))
        });
        let biped = Biped::new(params).unwrap();
        let mut state = biped.state_at(
            SVector::from([0.0, 0.49, 0.0, 0.0, 0.0, 0.0, 0.0]),
            SVector::zeros(),
        );
        let drive = biped.saturate(&Drive {
            hip: [2.0, -2.0],
            leg: [5.0, 5.0],
        });
        group.bench_function(BenchmarkId::new("biped", name), |b| {
            b.iter(|| biped.substep(black_box(&mut state), black_box(&drive)))
        });
    }
    group.finish();
}

fn env_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("env_step_10ms");
    let hopper = Hopper::new(RobotParams::default()).unwrap();
    let mut state = hopper.state_at(SVector::from([0.0, 0.49, 0.0, 0.0, 0.0]), SVector::zeros());
    let drive = Drive {
        hip: [2.0],
        leg: [5.0],
    };
    group.bench_function("hopper", |b| {
        b.iter(|| hopper.step(black_box(&mut state), black_box(&drive)))
    });
    group.finish();
}

fn batch_throughput(c: &mut Criterion) {
    let mut group = c.benchmark_group("batch_1024_hoppers");
    group.sample_size(10);
    group.throughput(Throughput::Elements(1024));
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut batch =
            HopperBatch::new(&ValidConfig::default(), 1024, 0, AutoresetMode::SameStep).unwrap();
        batch.reset(None, None).unwrap();
        let actions = vec![0.2f32; 2048];
        group.bench_function(BenchmarkId::new("threads", threads), |b| {
            b.iter(|| pool.install(|| batch.step(black_box(&actions)).unwrap()))
        });
    }
    group.finish();
}

criterion_group!(benches, substeps, env_step, batch_throughput);
criterion_main!(benches);
