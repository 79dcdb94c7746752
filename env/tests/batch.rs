//! Batch semantics: determinism across thread counts, autoreset modes, input validation,
//! memory per environment.

use stance_env::task::Env;
use stance_env::{AutoresetMode, BipedBatch, EnvConfig, Error, HopperBatch};

fn actions(n: usize, width: usize, t: usize) -> Vec<f32> {
    (0..n * width)
        .map(|i| ((i * 7 + t * 13) % 17) as f32 / 8.0 - 1.0)
        .collect()
}

fn run(threads: usize) -> (Vec<f32>, Vec<f64>) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut batch =
            BipedBatch::new(&EnvConfig::default(), 8, 42, AutoresetMode::SameStep).unwrap();
        batch.reset(None, None).unwrap();
        let mut rewards = Vec::new();
        for t in 0..60 {
            batch.step(&actions(8, 4, t)).unwrap();
            rewards.extend(batch.outcomes().iter().map(|o| o.reward));
        }
        (batch.observations().to_vec(), rewards)
    })
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let one = run(1);
    let two = run(2);
    assert_eq!(one.0, two.0);
    assert_eq!(one.1, two.1);
}

#[test]
fn bad_input_is_rejected_and_changes_nothing() {
    let mut batch = HopperBatch::new(&EnvConfig::default(), 4, 0, AutoresetMode::NextStep).unwrap();
    assert!(matches!(
        batch.step(&[0.0; 8]),
        Err(Error::NeedsReset { index: 0 })
    ));
    batch.reset(None, None).unwrap();
    let snapshot: Vec<_> = batch.envs().iter().map(|e| *e.state()).collect();
    assert!(matches!(
        batch.step(&[0.0; 7]),
        Err(Error::Shape {
            got: 7,
            expected: 8,
            ..
        })
    ));
    let mut nan = [0.0f32; 8];
    nan[5] = f32::NAN;
    assert!(matches!(
        batch.step(&nan),
        Err(Error::NotFinite { index: 5, .. })
    ));
    let after: Vec<_> = batch.envs().iter().map(|e| *e.state()).collect();
    assert_eq!(snapshot, after);
}

/// Steps an idle hopper batch until env 0 terminates; returns the batch.
fn until_end(mode: AutoresetMode) -> HopperBatch {
    let mut batch = HopperBatch::new(&EnvConfig::default(), 2, 3, mode).unwrap();
    batch.reset(None, None).unwrap();
    for _ in 0..1000 {
        match batch.step(&[0.0; 4]) {
            // Disabled mode: env 1 may end first; reset it and carry on.
            Err(Error::NeedsReset { index: 1 }) => batch.reset(Some(&[false, true]), None).unwrap(),
            result => result.unwrap(),
        }
        if batch.outcomes()[0].terminated {
            return batch;
        }
    }
    panic!("an idle hopper never fell");
}

#[test]
fn same_step_autoreset_returns_final_and_fresh_observations() {
    let batch = until_end(AutoresetMode::SameStep);
    let d = HopperBatch::observation_len();
    assert!(batch.autoreset_now()[0]);
    let fresh = &batch.observations()[..d];
    let last = &batch.final_observations()[..d];
    // Fresh episode: body back near 0.6 m; the final one ended fallen.
    assert!((fresh[0] - 0.6).abs() <= 0.011, "fresh height {}", fresh[0]);
    assert_ne!(fresh, last);
}

#[test]
fn next_step_autoreset_resets_on_the_following_step() {
    let mut batch = until_end(AutoresetMode::NextStep);
    assert!(!batch.autoreset_now()[0]);
    batch.step(&[1.0; 4]).unwrap();
    assert!(batch.autoreset_now()[0]);
    let o = batch.outcomes()[0];
    assert!(o.reward == 0.0 && !o.terminated && !o.truncated);
    assert!((batch.observations()[0] - 0.6).abs() <= 0.011);
}

#[test]
fn disabled_autoreset_requires_an_explicit_masked_reset() {
    let mut batch = until_end(AutoresetMode::Disabled);
    assert!(matches!(
        batch.step(&[0.0; 4]),
        Err(Error::NeedsReset { index: 0 })
    ));
    batch.reset(Some(&[true, false]), None).unwrap();
    batch.step(&[0.0; 4]).unwrap();
}

#[test]
fn memory_per_environment_is_under_4_kib() {
    assert!(
        std::mem::size_of::<Env<5, 1>>() <= 4096,
        "{}",
        std::mem::size_of::<Env<5, 1>>()
    );
    assert!(
        std::mem::size_of::<Env<7, 2>>() <= 4096,
        "{}",
        std::mem::size_of::<Env<7, 2>>()
    );
}
