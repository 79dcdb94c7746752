//! Tangential friction models (SPEC §4.2, thesis §5.2).
//!
//! Each law maps the normal force `F_n >= 0` (N), the foot's slip velocity `v` (m/s) and
//! an internal [`FrictionState`] to the tangential force on the foot (N, opposing slip).
//! Internal states are advanced by exact or implicit updates so they stay stable at the
//! default step even where the thesis notes stiffness (Dahl and LuGre as `F_n → 0`, §5.3).

use std::fmt::Display;

use serde::{Deserialize, Serialize};

use crate::error::{Result, check};
use crate::lane::{Lanes, Real, gather_by_field, same_variant, variant_field};

/// Coulomb + viscous, `F = -mu_c F_n sgn(v) - sigma v` (5.8–5.10).
///
/// **[decided]** `sgn` is regularised as `tanh(v / v_reg)`; `v_reg` defaults to 0.05 m/s,
/// the smallest value that keeps the explicit rigid-body step stable at peak stance load
/// (`mu F_n h / (v_reg m_foot) < 2` with `m_foot ≈ 0.3 kg`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoulombParams<T = f64> {
    /// Coulomb coefficient `mu_c`. Preset 0.5.
    pub mu_c: T,
    /// Viscous coefficient `sigma` (N·s/m). Preset 0.
    pub sigma: T,
    /// Sign-regularisation velocity (m/s). Preset 0.05.
    pub v_reg: T,
}

/// Stribeck curve with stiction (5.13–5.14): `F_st(v) = F_c + (F_s - F_c) e^{-(v/v_s)²} + sigma |v|`.
///
/// **[decided]** The Karnopp stick band is realised as a stiff presliding spring–damper
/// (`k_stick`, `b_stick`) to an anchor: the explicit step cannot solve the stick force
/// balance exactly. Stick breaks away at `mu_s F_n`; the foot then slides, the spring
/// yielding at `F_st(v)` (an elasto-plastic update, `z ← clamp(z + v h, ±F_st(v)/k_stick)`,
/// force `-k_stick z`), until its speed falls below `v_stick`, where it sticks again with
/// the spring still loaded. `z` is continuous and `½ k_stick z²` is stored in both regimes,
/// so the law is passive: it never returns more work than it absorbed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StribeckParams<T = f64> {
    /// Coulomb coefficient `mu_c`. Preset 0.5.
    pub mu_c: T,
    /// Static coefficient `mu_s`. Preset 0.7.
    pub mu_s: T,
    /// Stribeck velocity `v_s` (m/s). Preset 0.01.
    pub v_s: T,
    /// Viscous coefficient `sigma` (N·s/m). Preset 0.
    pub sigma: T,
    /// Stick-band speed below which sliding re-sticks (m/s). Preset 1e-3.
    pub v_stick: T,
    /// Presliding stiffness (N/m), stuck or sliding. Preset 5e4.
    pub k_stick: T,
    /// Presliding damping while stuck (N·s/m). Preset 100.
    pub b_stick: T,
}

/// Double-state friction (§5.2.1): a presliding spring–damper to an anchor, Coulomb
/// sliding with the anchor dragged behind. **[decided]** Elasto-plastic update,
/// `z ← clamp(z + v h, ±mu_c F_n / k)`, `F = clamp(-k z - b v, ±mu_c F_n)`: the spring
/// yields at the Coulomb limit, so slip never re-arms it beyond what the motion loaded
/// (passive: each step dissipates `≥ 0`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoubleStateFrictionParams<T = f64> {
    /// Presliding stiffness `k` (N/m). Preset 5e4.
    pub stiffness: T,
    /// Presliding damping `b` (N·s/m). Preset 100.
    pub damping: T,
    /// Coulomb coefficient `mu_c`. Preset 0.5.
    pub mu_c: T,
}

/// Dahl (5.15) with exponent 1: `zd = v (1 - sigma0 z sgn(v) / F_c)`, `F = -sigma0 z`, `F_c = mu_c F_n`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DahlParams<T = f64> {
    /// Bristle stiffness `sigma0` (N/m). Preset 1e5.
    pub sigma0: T,
    /// Coulomb coefficient `mu_c`. Preset 1.0.
    pub mu_c: T,
}

/// LuGre (5.17–5.18): `zd = v - sigma0 |v| z / g(v)`, `F = -(sigma0 z + sigma1 zd + sigma2 v)`,
/// `g(v) = F_c + (F_s - F_c) e^{-(v/v_s)²}`, `F_c = mu_c F_n`, `F_s = mu_s F_n`.
/// **[decided]** `|F|` is capped at `F_s + sigma2 |v|` (see [`FrictionModel::force`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LuGreParams<T = f64> {
    /// Bristle stiffness `sigma0` (N/m). Preset 1e5.
    pub sigma0: T,
    /// Bristle damping `sigma1` (N·s/m). Preset sqrt(1e5).
    pub sigma1: T,
    /// Viscous coefficient `sigma2` (N·s/m). Preset 0.4.
    pub sigma2: T,
    /// Coulomb coefficient `mu_c`. Preset 1.0.
    pub mu_c: T,
    /// Static coefficient `mu_s`. Preset 1.5.
    pub mu_s: T,
    /// Stribeck velocity `v_s` (m/s). Preset 1e-3.
    pub v_s: T,
}

/// Bliman–Sorine in Wight's form (5.19): `ud = -3|v|/s_p u + 3 f_k / s_p v`, `F = -u F_n`.
/// The state is a friction coefficient, so it is not stiff as `F_n → 0`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlimanSorineParams<T = f64> {
    /// Kinetic coefficient `f_k`. Preset 0.6.
    pub f_k: T,
    /// Presliding distance to saturation `s_p` (m). Preset 1e-3.
    pub s_p: T,
}

/// A friction law (SPEC §4.2).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum FrictionModel<T = f64> {
    /// Coulomb + viscous (5.8–5.10).
    Coulomb(CoulombParams<T>),
    /// Stribeck with stiction (5.13–5.14).
    Stribeck(StribeckParams<T>),
    /// Double-state presliding + Coulomb (§5.2.1).
    DoubleState(DoubleStateFrictionParams<T>),
    /// Dahl (5.15).
    Dahl(DahlParams<T>),
    /// LuGre (5.17–5.18).
    LuGre(LuGreParams<T>),
    /// Bliman–Sorine, Wight's form (5.19).
    BlimanSorine(BlimanSorineParams<T>),
}

/// Internal state of a friction model: part of the environment state (of `W`
/// environments at `T = Lanes<W>`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrictionState<T: Real = f64> {
    /// Presliding deflection (m; double-state and Stribeck), bristle deflection (m; Dahl,
    /// LuGre) or friction coefficient (Bliman–Sorine).
    pub z: T,
    /// Stribeck only: the contact is sliding rather than stuck.
    pub sliding: T::Mask,
}

impl<T: Real> Default for FrictionState<T> {
    /// At rest: no deflection, stuck.
    fn default() -> Self {
        Self {
            z: T::zero(),
            sliding: T::mask(false),
        }
    }
}

impl<T: Real> FrictionState<T> {
    /// Lane by lane, `next` where `mask` is set, else `self`.
    #[inline(always)]
    pub fn select(mask: T::Mask, next: Self, current: Self) -> Self {
        Self {
            z: T::select(mask, next.z, current.z),
            sliding: T::select_mask(mask, next.sliding, current.sliding),
        }
    }
}

gather_by_field!(FrictionState { z, sliding });

/// Exact solution of `z' = -a (z - z_ss)` over `h` with `a >= 0` held constant.
#[inline(always)]
fn relax<T: Real>(z: T, z_ss: T, a: T, h: T) -> T {
    z_ss + (z - z_ss) * (-a * h).exp()
}

impl FrictionModel {
    /// Coulomb preset (`mu_c = 0.5`, `sigma = 0`).
    pub const COULOMB: Self = FrictionModel::Coulomb(CoulombParams {
        mu_c: 0.5,
        sigma: 0.0,
        v_reg: 0.05,
    });
    /// Stribeck preset (`mu_c = 0.5`, `mu_s = 0.7`, `v_s = 0.01`, `sigma = 0`).
    pub const STRIBECK: Self = FrictionModel::Stribeck(StribeckParams {
        mu_c: 0.5,
        mu_s: 0.7,
        v_s: 0.01,
        sigma: 0.0,
        v_stick: 1e-3,
        k_stick: 5e4,
        b_stick: 100.0,
    });
    /// Double-state preset (`k = 5e4`, `b = 100`, `mu_c = 0.5`).
    pub const DOUBLE_STATE: Self = FrictionModel::DoubleState(DoubleStateFrictionParams {
        stiffness: 5e4,
        damping: 100.0,
        mu_c: 0.5,
    });
    /// Dahl preset (`sigma0 = 1e5`, `mu_c = 1`).
    pub const DAHL: Self = FrictionModel::Dahl(DahlParams {
        sigma0: 1e5,
        mu_c: 1.0,
    });
    /// LuGre preset (thesis Table 5.3).
    pub const LUGRE: Self = FrictionModel::LuGre(LuGreParams {
        sigma0: 1e5,
        sigma1: 316.227_766_016_837_94,
        sigma2: 0.4,
        mu_c: 1.0,
        mu_s: 1.5,
        v_s: 1e-3,
    });
    /// Bliman–Sorine preset (`f_k = 0.6`, `s_p = 1e-3`, thesis Table 5.3).
    pub const BLIMAN_SORINE: Self = FrictionModel::BlimanSorine(BlimanSorineParams {
        f_k: 0.6,
        s_p: 1e-3,
    });
    /// Every preset above, one per law: what tests sweep.
    pub const PRESETS: [Self; 6] = [
        Self::COULOMB,
        Self::STRIBECK,
        Self::DOUBLE_STATE,
        Self::DAHL,
        Self::LUGRE,
        Self::BLIMAN_SORINE,
    ];

    /// The model's name, as the proto's `FrictionModel` oneof names it.
    pub fn name(&self) -> &'static str {
        match self {
            FrictionModel::Coulomb(_) => "coulomb",
            FrictionModel::Stribeck(_) => "stribeck",
            FrictionModel::DoubleState(_) => "double_state",
            FrictionModel::Dahl(_) => "dahl",
            FrictionModel::LuGre(_) => "lugre",
            FrictionModel::BlimanSorine(_) => "bliman_sorine",
        }
    }

    /// Checks the parameters; errors name `field.<model>.<parameter>`.
    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        let model = check::Field(&field, self.name());
        let f = |name: &'static str| check::Field(&model, name);
        match self {
            FrictionModel::Coulomb(p) => {
                check::non_negative(f("mu_c"), p.mu_c)?;
                check::non_negative(f("sigma"), p.sigma)?;
                check::positive(f("v_reg"), p.v_reg)
            }
            FrictionModel::Stribeck(p) => {
                check::non_negative(f("mu_c"), p.mu_c)?;
                check::at_least(f("mu_s"), p.mu_s, p.mu_c)?;
                check::positive(f("v_s"), p.v_s)?;
                check::non_negative(f("sigma"), p.sigma)?;
                check::positive(f("v_stick"), p.v_stick)?;
                check::positive(f("k_stick"), p.k_stick)?;
                check::non_negative(f("b_stick"), p.b_stick)
            }
            FrictionModel::DoubleState(p) => {
                check::positive(f("stiffness"), p.stiffness)?;
                check::non_negative(f("damping"), p.damping)?;
                check::non_negative(f("mu_c"), p.mu_c)
            }
            FrictionModel::Dahl(p) => {
                check::positive(f("sigma0"), p.sigma0)?;
                check::non_negative(f("mu_c"), p.mu_c)
            }
            FrictionModel::LuGre(p) => {
                check::positive(f("sigma0"), p.sigma0)?;
                check::non_negative(f("sigma1"), p.sigma1)?;
                check::non_negative(f("sigma2"), p.sigma2)?;
                check::non_negative(f("mu_c"), p.mu_c)?;
                check::at_least(f("mu_s"), p.mu_s, p.mu_c)?;
                check::positive(f("v_s"), p.v_s)
            }
            FrictionModel::BlimanSorine(p) => {
                check::non_negative(f("f_k"), p.f_k)?;
                check::positive(f("s_p"), p.s_p)
            }
        }
    }

    /// Elastic energy held in the presliding spring or bristles (J). Bliman–Sorine (whose
    /// state is a coefficient) stores none.
    pub fn stored_energy(&self, state: &FrictionState) -> f64 {
        let z2 = state.z * state.z;
        match *self {
            FrictionModel::Stribeck(p) => 0.5 * p.k_stick * z2,
            FrictionModel::DoubleState(p) => 0.5 * p.stiffness * z2,
            FrictionModel::Dahl(DahlParams { sigma0, .. })
            | FrictionModel::LuGre(LuGreParams { sigma0, .. }) => 0.5 * sigma0 * z2,
            _ => 0.0,
        }
    }
}

impl<T: Real> FrictionModel<T> {
    /// Tangential force for normal force `normal` (N) and slip velocity `v` (m/s); advances
    /// `state` over a step `h`. With no normal force the state is released (set to rest).
    /// At `T = Lanes<W>`, each lane's force and state are those of its own model at `f64`,
    /// bit for bit: the law runs on a normal force of 1 N in unloaded lanes, which are
    /// then released.
    #[inline(always)]
    pub fn force(&self, normal: T, v: T, state: &mut FrictionState<T>, h: T) -> T {
        let zero = T::zero();
        let loaded = T::not(normal.le(zero));
        if !T::any(loaded) {
            *state = FrictionState::default();
            return zero;
        }
        let normal = T::select(loaded, normal, T::one());
        let mut next = *state;
        let force = self.loaded_force(normal, v, &mut next, h);
        *state = FrictionState::select(loaded, next, FrictionState::default());
        T::select(loaded, force, zero)
    }

    /// [`force`](Self::force) for `normal > 0` in every lane.
    #[inline(always)]
    fn loaded_force(&self, normal: T, v: T, state: &mut FrictionState<T>, h: T) -> T {
        match *self {
            FrictionModel::Coulomb(p) => -p.mu_c * normal * (v / p.v_reg).tanh() - p.sigma * v,
            FrictionModel::Stribeck(p) => {
                // A sliding contact slower than the stick band sticks again.
                let sliding = T::and(state.sliding, T::not(v.abs().lt(p.v_stick)));
                let z = state.z + v * h;
                let trial = -p.k_stick * z - p.b_stick * v;
                let sticks = T::and(T::not(sliding), trial.abs().le(p.mu_s * normal));
                state.sliding = T::not(sticks);
                if !T::any(state.sliding) {
                    state.z = z;
                    return trial;
                }
                // Sliding: the presliding spring yields at the Stribeck curve
                // (elasto-plastic), so `z` stays continuous through slip and re-stick.
                let (f_c, f_s) = (p.mu_c * normal, p.mu_s * normal);
                let curve = f_c + (f_s - f_c) * (-(v / p.v_s).powi(2)).exp() + p.sigma * v.abs();
                let bound = curve / p.k_stick;
                let slid = z.clamp(-bound, bound);
                state.z = T::select(sticks, z, slid);
                T::select(sticks, trial, -p.k_stick * slid)
            }
            FrictionModel::DoubleState(p) => {
                // Elasto-plastic: the spring yields at the Coulomb limit, and the force
                // (spring + damper) is capped there.
                let limit = p.mu_c * normal;
                let bound = limit / p.stiffness;
                state.z = (state.z + v * h).clamp(-bound, bound);
                (-p.stiffness * state.z - p.damping * v).clamp(-limit, limit)
            }
            FrictionModel::Dahl(p) => {
                let f_c = p.mu_c * normal;
                state.z = bristle_update(state.z, v, p.sigma0, f_c, h);
                -p.sigma0 * state.z
            }
            FrictionModel::LuGre(p) => {
                let (f_c, f_s) = (p.mu_c * normal, p.mu_s * normal);
                let g = f_c + (f_s - f_c) * (-(v / p.v_s).powi(2)).exp();
                state.z = bristle_update(state.z, v, p.sigma0, g, h);
                // Where g is 0 (no normal force, or mu_c = mu_s = 0) the bristle is 0 and
                // so is its relaxation term: divided by 1 there, not by 0 (0/0 is NaN).
                let g_or_one = T::select(T::not(g.le(T::zero())), g, T::one());
                let zd = v - p.sigma0 * v.abs() * state.z / g_or_one;
                // [decided] The bristle-damping transient may not exceed the stiction
                // limit, so the force vanishes with F_n (§5.3).
                let limit = f_s + p.sigma2 * v.abs();
                (-(p.sigma0 * state.z + p.sigma1 * zd + p.sigma2 * v)).clamp(-limit, limit)
            }
            FrictionModel::BlimanSorine(p) => {
                let a = T::splat(3.0) * v.abs() / p.s_p;
                state.z = relax(state.z, p.f_k * v.signum(), a, h);
                -state.z * normal
            }
        }
    }
}

impl<const W: usize> FrictionModel<Lanes<W>> {
    /// `W` environments' laws side by side, lane `j` holding `models[j]`'s parameters;
    /// `None` unless all are the same law.
    pub fn gather(models: [&FrictionModel; W]) -> Option<Self> {
        if !same_variant(&models) {
            return None;
        }
        macro_rules! field {
            ($variant:ident, $name:ident) => {
                variant_field!(models, FrictionModel::$variant, $name)
            };
        }
        Some(match models[0] {
            FrictionModel::Coulomb(_) => FrictionModel::Coulomb(CoulombParams {
                mu_c: field!(Coulomb, mu_c),
                sigma: field!(Coulomb, sigma),
                v_reg: field!(Coulomb, v_reg),
            }),
            FrictionModel::Stribeck(_) => FrictionModel::Stribeck(StribeckParams {
                mu_c: field!(Stribeck, mu_c),
                mu_s: field!(Stribeck, mu_s),
                v_s: field!(Stribeck, v_s),
                sigma: field!(Stribeck, sigma),
                v_stick: field!(Stribeck, v_stick),
                k_stick: field!(Stribeck, k_stick),
                b_stick: field!(Stribeck, b_stick),
            }),
            FrictionModel::DoubleState(_) => {
                FrictionModel::DoubleState(DoubleStateFrictionParams {
                    stiffness: field!(DoubleState, stiffness),
                    damping: field!(DoubleState, damping),
                    mu_c: field!(DoubleState, mu_c),
                })
            }
            FrictionModel::Dahl(_) => FrictionModel::Dahl(DahlParams {
                sigma0: field!(Dahl, sigma0),
                mu_c: field!(Dahl, mu_c),
            }),
            FrictionModel::LuGre(_) => FrictionModel::LuGre(LuGreParams {
                sigma0: field!(LuGre, sigma0),
                sigma1: field!(LuGre, sigma1),
                sigma2: field!(LuGre, sigma2),
                mu_c: field!(LuGre, mu_c),
                mu_s: field!(LuGre, mu_s),
                v_s: field!(LuGre, v_s),
            }),
            FrictionModel::BlimanSorine(_) => FrictionModel::BlimanSorine(BlimanSorineParams {
                f_k: field!(BlimanSorine, f_k),
                s_p: field!(BlimanSorine, s_p),
            }),
        })
    }
}

/// Exact update of a Dahl/LuGre bristle `zd = v - sigma0 |v| z / g`, then clamped to
/// `|sigma0 z| <= g` so the force stays bounded when `g` (∝ `F_n`) falls faster than the
/// bristle can relax. **[decided]** Zero where `g <= 0`.
#[inline(always)]
fn bristle_update<T: Real>(z: T, v: T, sigma0: T, g: T, h: T) -> T {
    let zero = T::zero();
    let positive = T::not(g.le(zero));
    if !T::any(positive) {
        return zero;
    }
    let g = T::select(positive, g, T::one());
    let z = relax(z, g * v.signum() / sigma0, sigma0 * v.abs() / g, h);
    T::select(positive, z.clamp(-g / sigma0, g / sigma0), zero)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Slides at constant speed `v` under normal force `n` for `t` seconds; returns the
    /// final force.
    fn steady(model: FrictionModel, n: f64, v: f64, t: f64) -> f64 {
        let h = 1e-5;
        let mut s = FrictionState::default();
        let mut f = 0.0;
        for _ in 0..(t / h) as usize {
            f = model.force(n, v, &mut s, h);
        }
        f
    }

    #[test]
    fn steady_sliding_gives_mu_times_normal() {
        let n = 100.0;
        for (model, mu) in [
            (FrictionModel::COULOMB, 0.5),
            (FrictionModel::DOUBLE_STATE, 0.5),
            (FrictionModel::DAHL, 1.0),
            (FrictionModel::BLIMAN_SORINE, 0.6),
        ] {
            for v in [0.5, -0.5] {
                let f = steady(model, n, v, 0.2);
                assert!(
                    (f + mu * n * v.signum()).abs() < 0.01 * mu * n,
                    "{model:?} v={v}: {f}"
                );
            }
        }
    }

    #[test]
    fn stribeck_and_lugre_follow_the_stribeck_curve() {
        let n = 100.0;
        // Well above v_s the curve is Coulomb (+ viscous).
        let f = steady(FrictionModel::STRIBECK, n, 0.2, 0.1);
        assert!((f + 0.5 * n).abs() < 0.5, "stribeck fast: {f}");
        // At v = v_s the curve is F_c + (F_s - F_c)/e.
        let f = steady(FrictionModel::STRIBECK, n, 0.01, 0.5);
        let expected = 0.5 * n + 0.2 * n * (-1.0f64).exp();
        assert!(
            (f + expected).abs() < 0.5,
            "stribeck at v_s: {f} vs {expected}"
        );
        // LuGre at steady state: g(v) + sigma2 v (the bristle relaxes at sigma0 |v| / g ≈ 1/s here).
        let v = 1e-3;
        let f = steady(FrictionModel::LUGRE, n, v, 20.0);
        let expected = n * (1.0 + 0.5 * (-1.0f64).exp()) + 0.4 * v;
        assert!(
            (f + expected).abs() < 0.01 * expected,
            "lugre: {f} vs {expected}"
        );
    }

    #[test]
    fn frictionless_parameters_give_no_force_and_never_nan() {
        // Every model with its friction coefficients at 0 (in the published ranges): no
        // force, sliding or at rest, in contact or not (LuGre divided 0 by g = 0).
        let lugre = match FrictionModel::LUGRE {
            FrictionModel::LuGre(p) => FrictionModel::LuGre(LuGreParams {
                mu_c: 0.0,
                mu_s: 0.0,
                sigma2: 0.0,
                ..p
            }),
            _ => unreachable!(),
        };
        let dahl = match FrictionModel::DAHL {
            FrictionModel::Dahl(p) => FrictionModel::Dahl(DahlParams { mu_c: 0.0, ..p }),
            _ => unreachable!(),
        };
        for model in [lugre, dahl] {
            for n in [0.0, 100.0] {
                for v in [0.0, 0.3, -1e-4] {
                    let mut s = FrictionState::default();
                    for _ in 0..100 {
                        let f = model.force(n, v, &mut s, 1e-4);
                        assert_eq!(f, 0.0, "{model:?} n={n} v={v}");
                    }
                }
            }
        }
    }

    #[test]
    fn stiction_holds_until_breakaway() {
        // A stuck contact resists a slowly growing push until mu_s F_n, then slips.
        let (n, h) = (100.0, 1e-5);
        let mut s = FrictionState::default();
        let mut peak: f64 = 0.0;
        for _ in 0..400_000 {
            let f = FrictionModel::STRIBECK.force(n, 5e-4, &mut s, h);
            peak = peak.max(-f);
        }
        assert!((peak - 70.0).abs() < 1.0, "breakaway at {peak}");
    }

    #[test]
    fn bliman_sorine_presliding_is_of_order_s_p() {
        // From rest, the friction coefficient reaches 95 % of f_k after a displacement of
        // s_p (u = f_k (1 - e^{-3 d / s_p})).
        let (h, v) = (1e-6, 0.01);
        let mut s = FrictionState::default();
        let mut d = 0.0;
        while s.z < 0.95 * 0.6 {
            FrictionModel::BLIMAN_SORINE.force(100.0, v, &mut s, h);
            d += v * h;
        }
        assert!(d > 0.5e-3 && d < 2e-3, "presliding {d}");
    }

    #[test]
    fn dahl_and_lugre_stay_bounded_as_normal_force_vanishes() {
        for model in [FrictionModel::DAHL, FrictionModel::LUGRE] {
            let mut s = FrictionState::default();
            let h = 1e-4; // the default physics step
            for k in 0..10_000 {
                // Normal force decays to ~0 while sliding back and forth.
                let n = 200.0 * (-(k as f64) * 1e-3).exp();
                let v = 0.5 * ((k as f64) * 0.01).sin();
                let f = model.force(n, v, &mut s, h);
                // Never beyond the stiction limit, so the force vanishes with F_n.
                assert!(
                    f.is_finite() && f.abs() <= 1.5 * n + 0.4 * v.abs() + 1e-9,
                    "{model:?} k={k} f={f} n={n}"
                );
            }
        }
    }
}
