//! Soft joint and nut stops (SPEC §1.3): spring–dampers acting only beyond a limit.

use serde::{Deserialize, Serialize};

use crate::error::{Result, check};

/// Soft joint and nut stops (SPEC §1.3): spring–dampers acting only beyond a limit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StopParams {
    /// Stiffness (N/m or N·m/rad). Default 1e5.
    pub stiffness: f64,
    /// Damping (N·s/m or N·m·s/rad). Default 200.
    pub damping: f64,
    /// Hip angle range (rad). Default [-1.2, 1.2].
    pub hip: [f64; 2],
    /// Leg extension range (m). Default [-0.20, 0.05].
    pub leg: [f64; 2],
    /// Ball-screw nut range (m). Default [-0.08, 0.04].
    pub nut: [f64; 2],
}

impl Default for StopParams {
    fn default() -> Self {
        Self {
            stiffness: 1e5,
            damping: 200.0,
            hip: [-1.2, 1.2],
            leg: [-0.20, 0.05],
            nut: [-0.08, 0.04],
        }
    }
}

/// Force of one soft stop.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StopForce {
    /// Total force (pushes back into range, never pulls).
    pub force: f64,
    /// The damping part of `force`.
    pub damping: f64,
    /// Elastic energy (J).
    pub energy: f64,
}

impl StopParams {
    pub(crate) fn validate(&self, field: &str) -> Result<()> {
        check::non_negative(&format!("{field}.stiffness"), self.stiffness)?;
        check::non_negative(&format!("{field}.damping"), self.damping)?;
        check::ordered(&format!("{field}.hip"), self.hip)?;
        check::ordered(&format!("{field}.leg"), self.leg)?;
        check::ordered(&format!("{field}.nut"), self.nut)
    }

    /// Force of the stop with `range` at position `q` moving at `qd`: `-k·depth - b·qd`
    /// beyond the range, clipped so it never pulls toward the limit.
    pub fn force(&self, q: f64, qd: f64, range: [f64; 2]) -> StopForce {
        let depth = if q > range[1] {
            q - range[1]
        } else if q < range[0] {
            q - range[0]
        } else {
            return StopForce::default();
        };
        let spring = -self.stiffness * depth;
        let raw = spring - self.damping * qd;
        let force = if depth > 0.0 {
            raw.min(0.0)
        } else {
            raw.max(0.0)
        };
        StopForce {
            force,
            damping: force - spring,
            energy: 0.5 * self.stiffness * depth * depth,
        }
    }
}
