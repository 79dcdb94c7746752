//! Soft joint and nut stops (SPEC §1.3): spring–dampers acting only beyond a limit.

use std::fmt::Display;

use serde::{Deserialize, Serialize};

use crate::error::{Result, check};
use crate::lane::{Real, gather_by_field};

/// Soft joint and nut stops (SPEC §1.3): spring–dampers acting only beyond a limit (of
/// `W` environments, lane by lane, at `T = Lanes<W>`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct StopParams<T = f64> {
    /// Stiffness (N/m or N·m/rad). Default 1e5.
    pub stiffness: T,
    /// Damping (N·s/m or N·m·s/rad). Default 200.
    pub damping: T,
    /// Hip angle range (rad). Default [-1.2, 1.2].
    pub hip: [T; 2],
    /// Leg extension range (m). Default [-0.20, 0.05].
    pub leg: [T; 2],
    /// Ball-screw nut range (m). Default [-0.08, 0.04].
    pub nut: [T; 2],
}

impl<T: Real> Default for StopParams<T> {
    fn default() -> Self {
        let range = |lo, hi| [T::splat(lo), T::splat(hi)];
        Self {
            stiffness: T::splat(1e5),
            damping: T::splat(200.0),
            hip: range(-1.2, 1.2),
            leg: range(-0.20, 0.05),
            nut: range(-0.08, 0.04),
        }
    }
}

/// Force of one soft stop.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StopForce<T = f64> {
    /// Total force (pushes back into range, never pulls).
    pub force: T,
    /// The damping part of `force`.
    pub damping: T,
    /// `-∂force/∂qd`: the damping `b` where the stop acts unclipped, zero elsewhere. The
    /// stops' dampers are integrated implicitly with it (the joint stops' in
    /// [`Tree::forward_dynamics_in`](crate::dynamics::Tree::forward_dynamics_in), the
    /// nut stop's in [`predict_leg`]): at the default 200 N·m·s/rad the hip stop's
    /// explicit step `h·b/I` is 2.5 at the 1 ms substep, past its stability bound 2, on
    /// the hip's effective inertia in flight (0.081 kg·m² with the rotor's armature).
    ///
    /// [`predict_leg`]: crate::actuator::ActuatorParams::predict_leg
    pub rate: T,
    /// Elastic energy (J).
    pub energy: T,
}

impl<T: Real> StopParams<T> {
    /// Force of the stop with `range` at position `q` moving at `qd`: `-k·depth - b·qd`
    /// beyond the range, clipped so it never pulls toward the limit; zero within range.
    #[inline(always)]
    pub fn force(&self, q: T, qd: T, range: [T; 2]) -> StopForce<T> {
        let zero = T::zero();
        let above = range[1].lt(q);
        let below = q.lt(range[0]);
        let beyond = T::or(above, below);
        if !T::any(beyond) {
            return StopForce {
                force: zero,
                damping: zero,
                rate: zero,
                energy: zero,
            };
        }
        let depth = T::select(above, q - range[1], q - range[0]);
        let spring = -self.stiffness * depth;
        let raw = spring - self.damping * qd;
        let force = T::select(zero.lt(depth), raw.min(zero), raw.max(zero));
        let unclipped = T::and(beyond, force.eq_mask(raw));
        StopForce {
            force: T::select(beyond, force, zero),
            damping: T::select(beyond, force - spring, zero),
            rate: T::select(unclipped, self.damping, zero),
            energy: T::select(beyond, T::splat(0.5) * self.stiffness * depth * depth, zero),
        }
    }
}

gather_by_field!(StopParams {
    stiffness,
    damping,
    hip,
    leg,
    nut
});

impl StopParams {
    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        check::non_negative(check::Field(&field, "stiffness"), self.stiffness)?;
        check::non_negative(check::Field(&field, "damping"), self.damping)?;
        check::ordered(check::Field(&field, "hip"), self.hip)?;
        check::ordered(check::Field(&field, "leg"), self.leg)?;
        check::ordered(check::Field(&field, "nut"), self.nut)
    }
}
