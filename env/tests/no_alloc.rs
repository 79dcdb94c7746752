//! Nothing allocates inside a step, and a batch's environments fit in 4 KiB each, counted
//! on the heap. The counting allocator sees the whole process, so this binary holds a
//! single test.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, AtomicUsize, Ordering};

use stance_env::control::{Raibert, RaibertParams};
use stance_env::robot::{Robot, RobotParams};
use stance_env::{AutoresetMode, Batch, BipedBatch, Env, EnvConfig, HopperBatch, ValidConfig};

/// Counts every allocation in the process, and per thread, and the bytes live.
struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
static LIVE_BYTES: AtomicIsize = AtomicIsize::new(0);
thread_local! {
    // Const-initialised: touching it never allocates.
    static THIS_THREAD: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

// SAFETY: forwards every call unchanged to the system allocator; the counter is atomic.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        LIVE_BYTES.fetch_add(layout.size() as isize, Ordering::Relaxed);
        THIS_THREAD.with(|n| n.set(n.get() + 1));
        // SAFETY: same layout contract as our caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE_BYTES.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        // SAFETY: ptr was allocated by System.alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The checks live in one test: the only test of this binary, so the harness spawns no
/// thread (which would allocate) while they count.
#[test]
fn nothing_allocates_inside_a_step_and_environments_fit_in_4_kib() {
    stepping_environments_does_not_allocate();
    batch_step_allocates_only_the_schedulers_amortised_queue_blocks(ValidConfig::default());
    // With randomisation on, resets inside steps draw new robots (each environment's own,
    // replaced in place) and keep the old ones' parameters for rollback (in a box per
    // environment): both made at its first reset and reused after.
    let mut randomised = EnvConfig::default();
    randomised.randomisation.mass = [0.5, 2.0];
    randomised.task.episode_steps = 10;
    let randomised = ValidConfig::new(randomised).unwrap();
    batch_step_allocates_only_the_schedulers_amortised_queue_blocks(randomised);
    a_batch_holds_what_it_says_per_environment(ValidConfig::default(), randomised);
}

/// Heap bytes per environment of a batch of `n`, built, reset and stepped: its arrays and
/// everything they point to, the shared robot amortised over the batch.
fn heap_per_env<const N: usize, const L: usize>(config: &ValidConfig, n: usize) -> f64 {
    let before = LIVE_BYTES.load(Ordering::SeqCst);
    let mut batch = Batch::<N, L>::new(config, n, 3, AutoresetMode::SameStep).unwrap();
    batch.reset(None, None).unwrap();
    batch.step(&vec![0.3f32; n * 2 * L]).unwrap();
    let held = LIVE_BYTES.load(Ordering::SeqCst) - before;
    drop(batch);
    held as f64 / n as f64
}

fn a_batch_holds_what_it_says_per_environment(config: ValidConfig, randomised: ValidConfig) {
    let n = 2000;
    let hopper = heap_per_env::<5, 1>(&config, n);
    let biped = heap_per_env::<7, 2>(&config, n);
    eprintln!("heap per environment: hopper {hopper:.0} B, biped {biped:.0} B");
    // The environments share their robot: what each holds is what the batch says.
    for (held, says) in [
        (hopper, HopperBatch::bytes_per_env()),
        (biped, BipedBatch::bytes_per_env()),
    ] {
        assert!(held <= 4096.0, "{held} B per environment");
        assert!(
            (held - says as f64).abs() < 16.0,
            "{held} B held, {says} B said"
        );
    }
    // With randomisation each environment that reset owns its robot (behind the `Arc`'s
    // two counts) and a box of its parameters for the rollback, as the batch says.
    let own = std::mem::size_of::<Robot<5, 1>>()
        + 2 * std::mem::size_of::<usize>()
        + std::mem::size_of::<RobotParams>();
    let held = heap_per_env::<5, 1>(&randomised, n);
    let says = (HopperBatch::bytes_per_env() + own) as f64;
    eprintln!("randomised hopper: {held:.0} B per environment");
    assert!((held - says).abs() < 16.0, "{held} B held, {says} B said");
}

fn stepping_environments_does_not_allocate() {
    let config = ValidConfig::default();
    let mut envs: Vec<Env<5, 1>> = (0..64).map(|i| Env::new(&config, i).unwrap()).collect();
    let mut controllers = Vec::new();
    for env in &mut envs {
        env.reset(None).unwrap();
        controllers.push(Raibert::<1>::new(RaibertParams::default(), env.command()).unwrap());
    }
    let mut obs = [0.0f32; 16];
    // Environments step on this thread: count this thread's allocations only (rayon's
    // workers may still be allocating their start-up). Even envs take actions, odd ones
    // the Raibert baseline.
    let before = THIS_THREAD.with(|n| n.get());
    for _ in 0..200 {
        for (index, (env, controller)) in envs.iter_mut().zip(&mut controllers).enumerate() {
            if env.needs_reset() {
                env.reset(None).unwrap();
                controller.restart(env.command()).unwrap();
            }
            if index % 2 == 0 {
                env.step(&[0.3, 0.3]);
            } else {
                env.step_with(|robot, state| controller.act(robot, state));
            }
            env.observe(&mut obs);
        }
    }
    let allocated = THIS_THREAD.with(|n| n.get()) - before;
    assert_eq!(
        allocated, 0,
        "{allocated} allocations in 12 800 environment steps"
    );
}

fn batch_step_allocates_only_the_schedulers_amortised_queue_blocks(config: ValidConfig) {
    let mut batch = HopperBatch::new(&config, 64, 1, AutoresetMode::SameStep).unwrap();
    batch.reset(None, None).unwrap();
    let actions = vec![0.3f32; 128];
    // Warm the rayon pool and, with short episodes, take every environment through its
    // first episode end (a randomised one boxes its rollback robot there, once)…
    for _ in 0..config.get().task.episode_steps.min(20) {
        batch.step(&actions).unwrap();
    }
    std::thread::sleep(std::time::Duration::from_millis(200)); // …and let its workers finish starting
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..200 {
        batch.step(&actions).unwrap(); // includes episode ends and same-step resets
    }
    let allocated = ALLOCATIONS.load(Ordering::SeqCst) - before;
    // rayon's injector queue allocates one block per few dozen jobs injected from outside
    // the pool; anything per step or per environment would be >= 200.
    assert!(
        allocated <= 200 / 32,
        "{allocated} allocations in 200 batch steps"
    );
}
