//! Foot–ground contact (SPEC §4, thesis ch. 5): a normal model and a friction model,
//! composed as a [`Ground`], with the thesis's named presets.

mod friction;
mod normal;

pub use friction::{
    BlimanSorineParams, CoulombParams, DahlParams, DoubleStateFrictionParams, FrictionModel,
    FrictionState, LuGreParams, StribeckParams,
};
pub use normal::{DoubleStateParams, HertzParams, HuntCrossleyParams, LinearParams, NormalModel};

use std::fmt::Display;

use serde::{Deserialize, Serialize};

use crate::error::{Result, check};
use crate::lane::{Lanes, Real, gather_by_field};

/// The ground under one foot: normal and tangential laws (of `W` environments, lane by
/// lane, at `T = Lanes<W>`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground<T = f64> {
    /// Normal-force law.
    pub normal: NormalModel<T>,
    /// Friction law.
    pub friction: FrictionModel<T>,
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
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound(
    serialize = "T: Serialize, T::Mask: Serialize",
    deserialize = "T: Deserialize<'de>, T::Mask: Deserialize<'de>"
))]
pub struct ContactState<T: Real = f64> {
    /// Double-state visco-elastic internal displacement `y` (m).
    pub normal_y: T,
    /// Friction state.
    pub friction: FrictionState<T>,
}

impl<T: Real> Default for ContactState<T> {
    /// At rest: nothing deflected.
    fn default() -> Self {
        Self {
            normal_y: T::zero(),
            friction: FrictionState::default(),
        }
    }
}

impl<T: Real> ContactState<T> {
    /// Where the state is not at rest ([`Default`]): such a contact is evaluated even
    /// clear of the ground, so that its states relax.
    #[inline(always)]
    pub fn active(&self) -> T::Mask {
        let zero = T::zero();
        let at_rest = T::and(
            T::and(self.normal_y.eq_mask(zero), self.friction.z.eq_mask(zero)),
            T::not(self.friction.sliding),
        );
        T::not(at_rest)
    }
}

gather_by_field!(ContactState { normal_y, friction });

/// Forces from one contact evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactForce<T = f64> {
    /// Normal force on the foot, up positive (N).
    pub normal: T,
    /// Tangential force on the foot, +x positive (N).
    pub tangential: T,
}

/// A point's contact over a step: where it touches (see [`Ground::touching_contact`]) and
/// the ground's force there (zero elsewhere).
#[derive(Clone, Copy, Debug)]
pub struct Touch<T: Real = f64> {
    /// Where the point is in the ground or its contact state is not at rest.
    pub touching: T::Mask,
    /// The ground's force.
    pub force: ContactForce<T>,
}

impl<T: Real> Default for Touch<T> {
    /// Nowhere touching.
    fn default() -> Self {
        Self {
            touching: T::mask(false),
            force: ContactForce {
                normal: T::zero(),
                tangential: T::zero(),
            },
        }
    }
}

impl Ground {
    /// Wight normal force with LuGre friction: the stiffest, most expensive pairing on
    /// offer, which the benchmarks measure beside the default.
    pub const STIFF: Ground = Ground {
        normal: NormalModel::WIGHT,
        friction: FrictionModel::LUGRE,
    };

    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        self.normal.validate(check::Field(&field, "normal"))?;
        self.friction.validate(check::Field(&field, "friction"))
    }
}

impl<T: Real> Ground<T> {
    /// Contact force on a foot at height `foot_y` (m) moving at `(vx, vy)` (m/s); advances
    /// the contact's internal states over `h`. Friction sees `max(F_n, 0)`.
    #[inline(always)]
    pub fn contact(
        &self,
        foot_y: T,
        vx: T,
        vy: T,
        state: &mut ContactState<T>,
        h: T,
    ) -> ContactForce<T> {
        let normal = self.normal.force(-foot_y, -vy, &mut state.normal_y, h);
        let tangential = self
            .friction
            .force(normal.max(T::zero()), vx, &mut state.friction, h);
        ContactForce { normal, tangential }
    }

    /// [`contact`](Self::contact) where the point touches: below the ground (`foot_y <
    /// 0`) or with a contact state not at rest. Elsewhere the force is zero and the state
    /// is left alone; where no lane touches nothing is evaluated.
    #[inline(always)]
    pub fn touching_contact(
        &self,
        foot_y: T,
        vx: T,
        vy: T,
        state: &mut ContactState<T>,
        h: T,
    ) -> Touch<T> {
        let touching = T::or(foot_y.lt(T::zero()), state.active());
        if !T::any(touching) {
            return Touch::default();
        }
        let mut next = *state;
        let force = self.contact(foot_y, vx, vy, &mut next, h);
        *state = ContactState {
            normal_y: T::select(touching, next.normal_y, state.normal_y),
            friction: FrictionState::select(touching, next.friction, state.friction),
        };
        let zero = T::zero();
        Touch {
            touching,
            force: ContactForce {
                normal: T::select(touching, force.normal, zero),
                tangential: T::select(touching, force.tangential, zero),
            },
        }
    }
}

impl<const W: usize> Ground<Lanes<W>> {
    /// `W` environments' grounds side by side; `None` unless their normal laws agree (in
    /// law and exponents) and their friction laws do (see [`NormalModel::gather`],
    /// [`FrictionModel::gather`]).
    pub fn gather(grounds: [&Ground; W]) -> Option<Self> {
        Some(Self {
            normal: NormalModel::gather(grounds.map(|g| &g.normal))?,
            friction: FrictionModel::gather(grounds.map(|g| &g.friction))?,
        })
    }
}

impl Ground {
    /// Elastic energy held by the ground under a foot at height `foot_y` (J).
    pub fn stored_energy(&self, foot_y: f64, state: &ContactState) -> f64 {
        self.normal.stored_energy(-foot_y, state.normal_y)
            + self.friction.stored_energy(&state.friction)
    }
}

#[cfg(test)]
mod passivity {
    //! Every friction and normal law is passive: under any imposed motion, the work it
    //! absorbs is never less than the growth of the energy it stores (SPEC §6: only then
    //! is its ledger entry a dissipation).

    use std::f64::consts::TAU;

    use super::*;

    const FRICTIONS: [FrictionModel; 5] = [
        FrictionModel::COULOMB,
        FrictionModel::STRIBECK,
        FrictionModel::DOUBLE_STATE,
        FrictionModel::DAHL,
        FrictionModel::LUGRE,
    ];

    /// Imposed normal force and slip velocity as functions of time (N, m/s).
    type Motion = (&'static str, fn(f64) -> f64, fn(f64) -> f64);

    const MOTIONS: [Motion; 6] = [
        // Sliding one way, slowing through zero, sliding back.
        (
            "imposed sliding",
            |_| 100.0,
            |t| 0.3 * (1.0 - 2.0 * ((t - 0.05) / 0.1).clamp(0.0, 1.0)),
        ),
        // Small reversals: stuck in presliding, slipping at the ends.
        ("stick-slip", |_| 100.0, |t| 0.04 * (TAU * 5.0 * t).sin()),
        (
            "large stick-slip",
            |_| 100.0,
            |t| 0.3 * (TAU * 4.0 * t).sin(),
        ),
        (
            "varying normal force",
            |t| 100.0 * (1.0 + 0.8 * (TAU * 13.0 * t).sin()),
            |t| 0.1 * (TAU * 3.0 * t).sin(),
        ),
        // Touch-down and lift-off: the normal force vanishes each cycle.
        (
            "lift-off",
            |t| (150.0 * (TAU * 4.0 * t).sin()).max(0.0),
            |t| 0.2 * (TAU * 2.5 * t).cos(),
        ),
        // Presliding under a light load, the load raised 1000-fold at rest, then reversed.
        (
            "load raised at rest",
            |t| 1.0 + 999.0 * ((t - 0.1) / 0.1).clamp(0.0, 1.0),
            |t| {
                if t < 0.05 {
                    0.01
                } else if t < 0.25 {
                    0.0
                } else {
                    -0.01
                }
            },
        ),
    ];

    /// Runs `model` through `motion` at step `h` for 0.5 s. Per step, the dissipation
    /// `-F v h - Δ(stored)`; returns the most negative step and the gross flow `Σ |F v h|`.
    fn friction_worst_step(model: FrictionModel, motion: &Motion, h: f64) -> (f64, f64) {
        let (_, normal, speed) = motion;
        let mut state = FrictionState::default();
        let (mut worst, mut flow) = (0.0_f64, 0.0);
        let mut stored = 0.0;
        for k in 0..(0.5 / h) as usize {
            let t = k as f64 * h;
            let v = speed(t);
            let force = model.force(normal(t), v, &mut state, h);
            let now = model.stored_energy(&state);
            worst = worst.min(-force * v * h - (now - stored));
            flow += (force * v * h).abs();
            stored = now;
        }
        (worst, flow)
    }

    #[test]
    fn friction_laws_never_return_more_work_than_they_absorbed() {
        for model in FRICTIONS {
            for motion in &MOTIONS {
                for h in [1e-5, 1e-4] {
                    let (worst, flow) = friction_worst_step(model, motion, h);
                    assert!(
                        worst >= -1e-12 * flow.max(1.0),
                        "{model:?}, {}, h = {h}: a step returned {:.3e} J (gross flow {flow:.3} J)",
                        motion.0,
                        -worst
                    );
                }
            }
        }
    }

    /// Bliman–Sorine (Wight's form) is Dahl's model with bristle stiffness `3 f_k F_n / s_p`:
    /// at constant normal force it is passive with storage `F_n u² s_p / (6 f_k)`; a rising
    /// normal force raises that storage without work, so its cumulative absorbed work can dip
    /// below zero, by at most `(f_k s_p / 6) ∫ max(dF_n/dt, 0) dt` — 0.1 mJ per 1000 N of rise
    /// at the preset (`f_k = 0.6`, `s_p = 1 mm`), against ~0.3 J of slip work per hop.
    #[test]
    fn bliman_sorine_is_passive_at_constant_load_and_within_its_bound_when_load_varies() {
        let FrictionModel::BlimanSorine(p) = FrictionModel::BLIMAN_SORINE else {
            unreachable!()
        };
        let storage = |n: f64, u: f64| n * u * u * p.s_p / (6.0 * p.f_k);
        let h = 1e-6;
        let mut dipped_below_zero = false;
        for motion in &MOTIONS {
            let (name, normal, speed) = motion;
            let mut state = FrictionState::default();
            let (mut absorbed, mut rise, mut previous_normal) = (0.0, 0.0, normal(0.0));
            for k in 0..(0.5 / h) as usize {
                let t = k as f64 * h;
                let (n, v) = (normal(t), speed(t));
                rise += (n - previous_normal).max(0.0);
                previous_normal = n;
                let force = FrictionModel::BLIMAN_SORINE.force(n, v, &mut state, h);
                absorbed += -force * v * h;
                let bound = -(p.f_k * p.s_p / 6.0) * rise;
                assert!(
                    absorbed >= bound - 1e-9,
                    "{name}, t = {t}: absorbed {absorbed:.3e} J below the bound {bound:.3e} J"
                );
                if rise == 0.0 {
                    // Constant load: the absorbed work covers the storage.
                    assert!(absorbed >= storage(n, state.z) - 1e-9, "{name}, t = {t}");
                }
                dipped_below_zero |= absorbed < -1e-7;
            }
        }
        // The bound is not vacuous: under varying load the dip is real.
        assert!(dipped_below_zero, "Bliman–Sorine never went non-passive");
    }

    /// A 0.5 kg block on the ground under `normal` with only friction acting, from `v0`
    /// with the friction state `state`: the block's kinetic energy plus the friction's
    /// stored energy may only fall. Returns its largest rise over the start (J) and the
    /// start energy.
    fn block_energy_rise(model: FrictionModel, mut state: FrictionState, v0: f64) -> (f64, f64) {
        let (m, n, h) = (0.5, 100.0, 1e-6);
        let mut v = v0;
        let start = 0.5 * m * v * v + model.stored_energy(&state);
        let mut rise = f64::MIN;
        for _ in 0..(0.2 / h) as usize {
            let force = model.force(n, v, &mut state, h);
            v += h * force / m;
            rise = rise.max(0.5 * m * v * v + model.stored_energy(&state) - start);
        }
        (rise, start)
    }

    #[test]
    fn stribeck_re_stick_creates_no_energy() {
        // Sliding at 0.3 m/s under 100 N, the block slows and sticks.
        let sliding = FrictionState {
            z: 0.0,
            sliding: true,
        };
        let (rise, start) = block_energy_rise(FrictionModel::STRIBECK, sliding, 0.3);
        assert!(
            rise < 1e-3 * start,
            "gained {rise:.4} J (started with {start:.4} J)"
        );
    }

    #[test]
    fn double_state_slip_start_creates_no_energy() {
        // A block arriving at 1 m/s: the damper alone exceeds the Coulomb limit at once.
        let (rise, start) =
            block_energy_rise(FrictionModel::DOUBLE_STATE, FrictionState::default(), 1.0);
        assert!(
            rise < 1e-3 * start,
            "gained {rise:.4} J (started with {start:.4} J)"
        );
    }

    #[test]
    fn normal_laws_never_return_more_work_than_they_absorbed() {
        // Imposed penetration: repeated presses of varying depth and rate, with lift-off.
        let depth = |t: f64| {
            2e-3 * (TAU * 7.0 * t).sin().max(0.0) * (1.0 + 0.5 * (TAU * 1.3 * t).sin()) - 2e-4
        };
        let h = 1e-6;
        for model in NormalModel::PRESETS {
            let mut y = 0.0;
            let (mut absorbed, mut flow, mut worst) = (0.0, 0.0, 0.0_f64);
            let mut previous: Option<(f64, f64)> = None;
            for k in 0..(1.0 / h) as usize {
                let t = k as f64 * h;
                let (x, x_next) = (depth(t), depth(t + h));
                let force = model.force(x, (x_next - x) / h, &mut y, h);
                // Work by the trapezoid rule between force samples.
                if let Some((x_prev, force_prev)) = previous {
                    let work = 0.5 * (force + force_prev) * (x - x_prev);
                    absorbed += work;
                    flow += work.abs();
                }
                previous = Some((x, force));
                worst = worst.min(absorbed - model.stored_energy(x, y));
            }
            assert!(
                worst >= -1e-4 * flow,
                "{model:?}: returned {:.3e} J more than it absorbed (gross flow {flow:.3} J)",
                -worst
            );
        }
    }
}
