//! Normal contact-force models (SPEC §4.1, thesis §5.1.2).
//!
//! Each law maps penetration `x >= 0` (m), penetration rate `xd` (m/s, positive into the
//! ground) and, for the double-state model, an internal state to the normal force on the
//! foot (N, positive pushes the foot up). Each also reports the elastic energy it stores,
//! so the energy ledger can separate storage from damping.

use std::fmt::Display;

use serde::{Deserialize, Serialize};

use crate::error::{Result, check};
use crate::lane::{Lanes, Real, same_variant, variant_field};

/// `x^n` with the presets' integer exponents on a fast path (`powf` is slow). In lanes the
/// fast path is taken when every lane's exponent is the integer ([`NormalModel::gather`]
/// asks them to be equal).
#[inline(always)]
fn pow<T: Real>(x: T, n: T) -> T {
    if n == T::one() {
        x
    } else if n == T::splat(2.0) {
        x * x
    } else {
        x.powf(n)
    }
}

/// Linear spring–damper, `F = k x + b xd` (5.2). Shows the jump at impact and the
/// sticking (negative) force before separation (§5.1.2); the force is not clamped.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearParams<T = f64> {
    /// Stiffness `k` (N/m). Preset 5e4.
    pub stiffness: T,
    /// Damping `b` (N·s/m). Preset 300.
    pub damping: T,
}

/// Hertz, `F = k x^n` (5.3): purely elastic.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HertzParams<T = f64> {
    /// Stiffness `k` (N/m^n). Preset 7.21e7.
    pub stiffness: T,
    /// Exponent `n`. Preset 2.31.
    pub exponent: T,
}

/// Hunt–Crossley nonlinear spring–damper, `F = b x^p xd^q + k x^n` (5.4), clamped at `F >= 0`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HuntCrossleyParams<T = f64> {
    /// Stiffness `k` (N/m^n).
    pub stiffness: T,
    /// Damping `b`.
    pub damping: T,
    /// Stiffness exponent `n`.
    pub stiffness_exponent: T,
    /// Damping penetration exponent `p`.
    pub damping_exponent: T,
    /// Rate exponent `q` (applied as `sgn(xd) |xd|^q`).
    pub rate_exponent: T,
}

impl HuntCrossleyParams {
    /// Marhefka–Orin (thesis Table 5.2): `k = 5e4`, `b = 1.5 α k` with `α = 0.5`, `n = p = q = 1`.
    pub const MARHEFKA_ORIN: Self = Self {
        stiffness: 5e4,
        damping: 1.5 * 0.5 * 5e4,
        stiffness_exponent: 1.0,
        damping_exponent: 1.0,
        rate_exponent: 1.0,
    };
    /// Wight (thesis Table 5.2): `k = 7.21e7`, `b = 3.8e4`, `n = 2.31`, `p = 1.1`, `q = 1`.
    pub const WIGHT: Self = Self {
        stiffness: 7.21e7,
        damping: 3.8e4,
        stiffness_exponent: 2.31,
        damping_exponent: 1.1,
        rate_exponent: 1.0,
    };
}

/// Double-state visco-elastic (5.6–5.7): a spring `k2` in series with a parallel pair
/// (`k1`, `b`); `F = k2 (x - y)`, `b yd + k1 y = F`. The surface cannot pull: when
/// `k2 (x - y)` would be negative the series spring goes slack and `y` relaxes alone.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoubleStateParams<T = f64> {
    /// Parallel stiffness `k1` (N/m). Preset 5e4.
    pub k1: T,
    /// Series stiffness `k2` (N/m). Preset 2.5e5.
    pub k2: T,
    /// Damping `b` (N·s/m). Preset 100.
    pub damping: T,
}

/// A normal-force law (SPEC §4.1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum NormalModel<T = f64> {
    /// Linear spring–damper (5.2).
    Linear(LinearParams<T>),
    /// Hertz (5.3).
    Hertz(HertzParams<T>),
    /// Hunt–Crossley (5.4).
    HuntCrossley(HuntCrossleyParams<T>),
    /// Double-state visco-elastic (5.6–5.7).
    DoubleState(DoubleStateParams<T>),
}

impl NormalModel {
    /// The linear preset (`k = 5e4`, `b = 300`).
    pub const LINEAR: Self = NormalModel::Linear(LinearParams {
        stiffness: 5e4,
        damping: 300.0,
    });
    /// The Hertz preset (`k = 7.21e7`, `n = 2.31`).
    pub const HERTZ: Self = NormalModel::Hertz(HertzParams {
        stiffness: 7.21e7,
        exponent: 2.31,
    });
    /// Hunt–Crossley, Marhefka–Orin parameters.
    pub const MARHEFKA_ORIN: Self = NormalModel::HuntCrossley(HuntCrossleyParams::MARHEFKA_ORIN);
    /// Hunt–Crossley, Wight parameters.
    pub const WIGHT: Self = NormalModel::HuntCrossley(HuntCrossleyParams::WIGHT);
    /// Double-state visco-elastic preset (`k1 = 5e4`, `k2 = 2.5e5`, `b = 100`).
    pub const DOUBLE_STATE: Self = NormalModel::DoubleState(DoubleStateParams {
        k1: 5e4,
        k2: 2.5e5,
        damping: 100.0,
    });
    /// Every preset above, one per law (Hunt–Crossley twice): what tests sweep.
    pub const PRESETS: [Self; 5] = [
        Self::LINEAR,
        Self::HERTZ,
        Self::MARHEFKA_ORIN,
        Self::WIGHT,
        Self::DOUBLE_STATE,
    ];

    /// The model's name, as the proto's `NormalModel` oneof names it.
    pub fn name(&self) -> &'static str {
        match self {
            NormalModel::Linear(_) => "linear",
            NormalModel::Hertz(_) => "hertz",
            NormalModel::HuntCrossley(_) => "hunt_crossley",
            NormalModel::DoubleState(_) => "double_state",
        }
    }

    /// Checks the parameters; errors name `field.<model>.<parameter>`.
    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        let field = check::Field(&field, self.name());
        match self {
            NormalModel::Linear(p) => {
                check::positive(check::Field(&field, "stiffness"), p.stiffness)?;
                check::non_negative(check::Field(&field, "damping"), p.damping)
            }
            NormalModel::Hertz(p) => {
                check::positive(check::Field(&field, "stiffness"), p.stiffness)?;
                check::within(check::Field(&field, "exponent"), p.exponent, 1.0, 4.0)
            }
            NormalModel::HuntCrossley(p) => {
                check::positive(check::Field(&field, "stiffness"), p.stiffness)?;
                check::non_negative(check::Field(&field, "damping"), p.damping)?;
                check::within(
                    check::Field(&field, "stiffness_exponent"),
                    p.stiffness_exponent,
                    1.0,
                    4.0,
                )?;
                check::within(
                    check::Field(&field, "damping_exponent"),
                    p.damping_exponent,
                    0.0,
                    4.0,
                )?;
                check::within(
                    check::Field(&field, "rate_exponent"),
                    p.rate_exponent,
                    0.0,
                    4.0,
                )
            }
            NormalModel::DoubleState(p) => {
                check::positive(check::Field(&field, "k1"), p.k1)?;
                check::positive(check::Field(&field, "k2"), p.k2)?;
                check::positive(check::Field(&field, "damping"), p.damping)
            }
        }
    }
}

impl<T: Real> NormalModel<T> {
    /// Normal force on the foot (N, up positive) for penetration `x` and rate `xd`;
    /// advances the internal state `y` (double-state model only) over a step `h` by
    /// implicit Euler, stable at any step. At `T = Lanes<W>`, each lane's force and state
    /// are those of its own model at `f64`, bit for bit.
    #[inline(always)]
    pub fn force(&self, x: T, xd: T, y: &mut T, h: T) -> T {
        let zero = T::zero();
        let x = x.max(zero);
        let inside = zero.lt(x);
        match *self {
            NormalModel::DoubleState(p) => {
                // b yd = k2 (x - y) - k1 y while the series spring is taut, else b yd = -k1 y.
                let taut = (p.damping * *y + h * p.k2 * x) / (p.damping + h * (p.k1 + p.k2));
                let slack = p.damping * *y / (p.damping + h * p.k1);
                *y = T::select(zero.le(x - taut), taut, slack);
                p.k2 * (x - *y).max(zero)
            }
            _ if !T::any(inside) => zero,
            NormalModel::Linear(p) => T::select(inside, p.stiffness * x + p.damping * xd, zero),
            NormalModel::Hertz(p) => T::select(inside, p.stiffness * pow(x, p.exponent), zero),
            NormalModel::HuntCrossley(p) => {
                let rate = xd.signum() * pow(xd.abs(), p.rate_exponent);
                let damping = p.damping * pow(x, p.damping_exponent) * rate;
                let force = (p.stiffness * pow(x, p.stiffness_exponent) + damping).max(zero);
                T::select(inside, force, zero)
            }
        }
    }
}

impl<const W: usize> NormalModel<Lanes<W>> {
    /// `W` environments' models side by side, lane `j` holding `models[j]`'s parameters;
    /// `None` unless all are the same law with the same exponents (the exponents pick
    /// [`pow`]'s path, which must be every lane's).
    pub fn gather(models: [&NormalModel; W]) -> Option<Self> {
        if !same_variant(&models) {
            return None;
        }
        macro_rules! field {
            ($variant:ident, $name:ident) => {
                variant_field!(models, NormalModel::$variant, $name)
            };
        }
        let shared = |exponent: Lanes<W>| exponent.0.iter().all(|n| *n == exponent.0[0]);
        Some(match models[0] {
            NormalModel::Linear(_) => NormalModel::Linear(LinearParams {
                stiffness: field!(Linear, stiffness),
                damping: field!(Linear, damping),
            }),
            NormalModel::Hertz(_) => {
                let exponent = field!(Hertz, exponent);
                if !shared(exponent) {
                    return None;
                }
                NormalModel::Hertz(HertzParams {
                    stiffness: field!(Hertz, stiffness),
                    exponent,
                })
            }
            NormalModel::HuntCrossley(_) => {
                let exponents = [
                    field!(HuntCrossley, stiffness_exponent),
                    field!(HuntCrossley, damping_exponent),
                    field!(HuntCrossley, rate_exponent),
                ];
                if !exponents.into_iter().all(shared) {
                    return None;
                }
                NormalModel::HuntCrossley(HuntCrossleyParams {
                    stiffness: field!(HuntCrossley, stiffness),
                    damping: field!(HuntCrossley, damping),
                    stiffness_exponent: exponents[0],
                    damping_exponent: exponents[1],
                    rate_exponent: exponents[2],
                })
            }
            NormalModel::DoubleState(_) => NormalModel::DoubleState(DoubleStateParams {
                k1: field!(DoubleState, k1),
                k2: field!(DoubleState, k2),
                damping: field!(DoubleState, damping),
            }),
        })
    }
}

impl NormalModel {
    /// Elastic energy stored in the ground at penetration `x` and internal state `y` (J).
    pub fn stored_energy(&self, x: f64, y: f64) -> f64 {
        let x = x.max(0.0);
        match *self {
            NormalModel::Linear(p) => 0.5 * p.stiffness * x * x,
            NormalModel::Hertz(p) => p.stiffness * x.powf(p.exponent + 1.0) / (p.exponent + 1.0),
            NormalModel::HuntCrossley(p) => {
                p.stiffness * x.powf(p.stiffness_exponent + 1.0) / (p.stiffness_exponent + 1.0)
            }
            NormalModel::DoubleState(p) => {
                let stretch = (x - y).max(0.0);
                0.5 * p.k1 * y * y + 0.5 * p.k2 * stretch * stretch
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Drops a 0.5 kg point mass (the leg's mass) on the ground at `v0` and returns
    /// (time, penetration, force) samples through the impact.
    fn impact(model: NormalModel, v0: f64) -> Vec<(f64, f64, f64)> {
        let (m, h) = (0.5, 1e-6);
        let (mut x, mut v, mut y) = (0.0, v0, 0.0); // v: penetration rate
        let mut out = Vec::new();
        for n in 0..200_000 {
            let f = model.force(x, v, &mut y, h);
            out.push((n as f64 * h, x, f));
            v += h * (-f / m);
            x += h * v;
            if x < 0.0 && n > 10 && model != NormalModel::DOUBLE_STATE {
                break;
            }
            if x < -1e-3 {
                break;
            }
        }
        out
    }

    #[test]
    fn linear_model_jumps_at_impact_and_sticks_before_separation() {
        let samples = impact(NormalModel::LINEAR, 1.0);
        // At first contact the damping term gives an instantaneous b·v = 300 N.
        let first = samples.iter().find(|s| s.1 > 0.0).unwrap();
        assert!(first.2 > 250.0, "no jump at impact: {}", first.2);
        // Before separation the force is negative (the sticking effect).
        let min = samples
            .iter()
            .filter(|s| s.1 > 0.0)
            .map(|s| s.2)
            .fold(f64::MAX, f64::min);
        assert!(min < -1.0, "no sticking force: {min}");
    }

    #[test]
    fn hunt_crossley_is_continuous_and_never_negative() {
        for model in [NormalModel::MARHEFKA_ORIN, NormalModel::WIGHT] {
            let samples = impact(model, 2.0);
            let mut prev = 0.0;
            let peak = samples.iter().map(|s| s.2).fold(0.0, f64::max);
            for s in &samples {
                assert!(s.2 >= 0.0);
                // Continuity: no step larger than 1 % of the peak between 1 µs samples.
                assert!((s.2 - prev).abs() < 0.01 * peak, "jump {} -> {}", prev, s.2);
                prev = s.2;
            }
            assert!(peak > 10.0);
        }
    }

    #[test]
    fn double_state_force_is_continuous_in_time() {
        let samples = impact(NormalModel::DOUBLE_STATE, 1.0);
        let peak = samples.iter().map(|s| s.2).fold(0.0, f64::max);
        assert!(peak > 10.0);
        let mut prev = 0.0;
        for s in &samples {
            assert!(s.2 >= 0.0 && (s.2 - prev).abs() < 0.01 * peak);
            prev = s.2;
        }
    }

    #[test]
    fn hertz_is_elastic() {
        // A frictionless elastic impact returns the mass at its impact speed.
        let (m, h) = (0.5, 1e-7);
        let model = NormalModel::HERTZ;
        let (mut x, mut v, mut y) = (0.0, 1.0, 0.0);
        while x >= 0.0 {
            let f = model.force(x, v, &mut y, h);
            v += h * (-f / m);
            x += h * v;
        }
        assert!((v + 1.0).abs() < 1e-3, "exit speed {v}");
    }
}
