//! Steps a batch of 1024 environments in lanes on one thread for a few seconds, for
//! profilers, and prints its rate: `cargo run --release --example profile_batch -- biped 5`
//! (robot `hopper`, `biped` or both when omitted; seconds, default 5), e.g. under
//! `perf record --call-graph dwarf`. The batch is `stance bench --physics`'s lane row
//! without the scalar rounds around it.
use std::time::Instant;

use stance_env::{AutoresetMode, Batch, EnvConfig, ValidConfig};

const ENVS: usize = 1024;

fn run<const N: usize, const L: usize>(robot: &str, seconds: f64) {
    let config = ValidConfig::new(EnvConfig::default()).expect("the default config is valid");
    let mut batch = Batch::<N, L>::new(&config, ENVS, 0, AutoresetMode::SameStep)
        .expect("a default batch builds");
    batch.reset(None, None).expect("a fresh batch resets");
    let actions = vec![0.2f32; ENVS * Batch::<N, L>::action_len()];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool builds");
    let start = Instant::now();
    let mut steps = 0usize;
    while start.elapsed().as_secs_f64() < seconds {
        pool.install(|| batch.step(&actions))
            .expect("valid actions step");
        steps += 1;
    }
    let rate = (steps * ENVS) as f64 / start.elapsed().as_secs_f64();
    println!("{robot}: {rate:.0} env-steps/s on 1 thread ({ENVS} envs, lanes)");
}

fn main() {
    let mut args = std::env::args().skip(1);
    let robot = args.next().unwrap_or_default();
    let seconds = args.next().and_then(|s| s.parse().ok()).unwrap_or(5.0);
    if robot != "biped" {
        run::<5, 1>("hopper", seconds);
    }
    if robot != "hopper" {
        run::<7, 2>("biped", seconds);
    }
}
