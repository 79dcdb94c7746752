//! Where a call on a batch runs: small batches step inline on the runtime thread that
//! decoded the request, chunk after chunk, the others on a rayon pool, their chunks in
//! parallel.
//!
//! A hop to the pool and back costs two thread wake-ups (the pool's worker, then the
//! runtime thread the answer goes back to). For one hopper (~25 µs of physics) on a loaded
//! two-core machine those wake-ups cost more than the physics, so a batch whose step is
//! cheap runs where the request already is. The bound keeps such a call short enough
//! (about a quarter of a millisecond of one core) that other connections' I/O on the same
//! runtime thread hardly waits for it.

use std::panic::{AssertUnwindSafe, catch_unwind};

use crate::service::LONG_CALL_SUBSTEPS;
use crate::status::Refusal;

/// By default, batches whose step costs at most this many physics substeps (ten hoppers at
/// the default 100 substeps per step, about 0.25 ms) are stepped inline on the runtime
/// thread (`stance serve --inline-substeps`).
pub const INLINE_SUBSTEPS: u64 = 1_000;

/// Where a call runs, chosen from what one step of its batch costs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Placement {
    /// On the runtime thread, without a hop: its chunks of environments one after another
    /// there, not handed to the pool's workers (which would cost the same two wake-ups,
    /// and leave them spinning after each step on the cores the client needs).
    Inline,
    /// On the global rayon pool.
    Shared,
    /// On the long-call pool.
    Long,
}

impl Placement {
    /// The placement of a call on a batch whose step costs `substeps` physics substeps, on
    /// a server stepping batches of up to `inline_substeps` inline.
    pub fn of(substeps: u64, inline_substeps: u64) -> Self {
        if substeps <= inline_substeps {
            Self::Inline
        } else if substeps <= LONG_CALL_SUBSTEPS {
            Self::Shared
        } else {
            Self::Long
        }
    }
}

/// Runs `work` inline; a panic inside is caught, logged and reported as INTERNAL, as on
/// the pool.
pub fn inline<T>(work: impl FnOnce() -> Result<T, Refusal>) -> Result<T, Refusal> {
    catch_unwind(AssertUnwindSafe(work)).unwrap_or_else(|_| {
        tracing::error!("a call panicked inside the simulator");
        Err(Refusal::Internal(
            "the call failed inside the simulator (see the server log)".into(),
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn placement_follows_the_cost_of_a_step() {
        let of = |substeps| Placement::of(substeps, INLINE_SUBSTEPS);
        assert_eq!(of(100), Placement::Inline);
        assert_eq!(of(INLINE_SUBSTEPS), Placement::Inline);
        assert_eq!(of(INLINE_SUBSTEPS + 1), Placement::Shared);
        assert_eq!(of(LONG_CALL_SUBSTEPS), Placement::Shared);
        assert_eq!(of(LONG_CALL_SUBSTEPS + 1), Placement::Long);
        // --inline-substeps 0: every call on a pool.
        assert_eq!(Placement::of(1, 0), Placement::Shared);
    }

    #[test]
    fn a_panic_inline_is_an_internal_error() {
        let outcome: Result<(), Refusal> = inline(|| panic!("boom"));
        assert!(matches!(outcome, Err(Refusal::Internal(_))));
        assert_eq!(inline(|| Ok(3)).unwrap(), 3);
    }
}
