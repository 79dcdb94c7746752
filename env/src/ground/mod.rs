//! Foot–ground contact (SPEC §4, thesis ch. 5): a normal model and a friction model,
//! composed as a [`Ground`], with the thesis's named presets.

mod friction;
mod normal;

pub use friction::{
    BlimanSorineParams, CoulombParams, DahlParams, DoubleStateFrictionParams, FrictionModel,
    FrictionState, LuGreParams, StribeckParams,
};
pub use normal::{DoubleStateParams, HertzParams, HuntCrossleyParams, LinearParams, NormalModel};

use serde::{Deserialize, Serialize};

use crate::error::Result;

/// The ground under one foot: normal and tangential laws.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground {
    /// Normal-force law.
    pub normal: NormalModel,
    /// Friction law.
    pub friction: FrictionModel,
}

/// Named ground presets (thesis §6.1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GroundPreset {
    /// Hunt–Crossley (Marhefka–Orin) + Bliman–Sorine: the default.
    #[default]
    Experiment1,
    /// Double-state visco-elastic + double-state friction.
    Experiment2,
}

impl GroundPreset {
    /// The preset's models.
    pub fn ground(self) -> Ground {
        match self {
            GroundPreset::Experiment1 => Ground {
                normal: NormalModel::MARHEFKA_ORIN,
                friction: FrictionModel::BLIMAN_SORINE,
            },
            GroundPreset::Experiment2 => Ground {
                normal: NormalModel::DOUBLE_STATE,
                friction: FrictionModel::DOUBLE_STATE,
            },
        }
    }
}

impl Default for Ground {
    fn default() -> Self {
        GroundPreset::Experiment1.ground()
    }
}

/// Internal states of one foot's contact (SPEC §4: saved, restored, reset with the episode).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ContactState {
    /// Double-state visco-elastic internal displacement `y` (m).
    pub normal_y: f64,
    /// Friction state.
    pub friction: FrictionState,
}

/// Forces from one contact evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactForce {
    /// Normal force on the foot, up positive (N).
    pub normal: f64,
    /// Tangential force on the foot, +x positive (N).
    pub tangential: f64,
}

impl Ground {
    /// Wight normal force with LuGre friction: the stiffest, most expensive pairing on
    /// offer, which the benchmarks measure beside the default.
    pub const STIFF: Ground = Ground {
        normal: NormalModel::WIGHT,
        friction: FrictionModel::LUGRE,
    };

    pub(crate) fn validate(&self, field: &str) -> Result<()> {
        self.normal.validate(&format!("{field}.normal"))?;
        self.friction.validate(&format!("{field}.friction"))
    }

    /// Contact force on a foot at height `foot_y` (m) moving at `(vx, vy)` (m/s); advances
    /// the contact's internal states over `h`. Friction sees `max(F_n, 0)`.
    pub fn contact(
        &self,
        foot_y: f64,
        vx: f64,
        vy: f64,
        state: &mut ContactState,
        h: f64,
    ) -> ContactForce {
        let normal = self.normal.force(-foot_y, -vy, &mut state.normal_y, h);
        let tangential = self
            .friction
            .force(normal.max(0.0), vx, &mut state.friction, h);
        ContactForce { normal, tangential }
    }

    /// Elastic energy held by the ground under a foot at height `foot_y` (J).
    pub fn stored_energy(&self, foot_y: f64, state: &ContactState) -> f64 {
        self.normal.stored_energy(-foot_y, state.normal_y)
            + self.friction.stored_energy(&state.friction)
    }
}
