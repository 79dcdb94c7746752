//! Nothing allocates inside a step (alone in their own test binary, so no other test's
//! allocations are counted).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use stance_env::{AutoresetMode, EnvConfig, HopperBatch};

/// Counts every allocation in the process.
struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call unchanged to the system allocator; the counter is atomic.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same layout contract as our caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: ptr was allocated by System.alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Tests in this binary run one at a time, so each counts only its own allocations.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn stepping_environments_does_not_allocate() {
    let _serial = SERIAL.lock().unwrap();
    let mut batch =
        HopperBatch::new(&EnvConfig::default(), 64, 1, AutoresetMode::SameStep).unwrap();
    batch.reset(None, None).unwrap();
    let mut obs = [0.0f32; 16];
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..200 {
        for index in 0..64 {
            let env = batch.env_mut(index);
            if env.needs_reset() {
                env.reset(None);
            }
            env.step(&[0.3, 0.3]);
            env.observe(&mut obs);
        }
    }
    let allocated = ALLOCATIONS.load(Ordering::SeqCst) - before;
    assert_eq!(
        allocated, 0,
        "{allocated} allocations in 12 800 environment steps"
    );
}

#[test]
fn batch_step_allocates_only_the_schedulers_amortised_queue_blocks() {
    let _serial = SERIAL.lock().unwrap();
    let mut batch =
        HopperBatch::new(&EnvConfig::default(), 64, 1, AutoresetMode::SameStep).unwrap();
    batch.reset(None, None).unwrap();
    let actions = vec![0.3f32; 128];
    batch.step(&actions).unwrap(); // warm the rayon pool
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
