//! Domain randomisation: physical parameters resampled at every reset from the
//! environment's own seeded RNG, so a batch stays reproducible.
//!
//! **[decided]** Each knob is a multiplicative factor range `[lo, hi]` on the configured
//! value (default `[1, 1]`: off), sampled uniformly and independently per episode. Factors
//! scale positive quantities only, so a randomised robot is as valid as the configured one.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, check};
use crate::ground::{FrictionModel, NormalModel};
use crate::robot::RobotParams;

/// Factor ranges for the parameters that vary between real machines and floors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Randomisation {
    /// Ground stiffness (every stiffness of the normal model, its damping scaled with it so
    /// the restitution stays put). Default [1, 1].
    pub ground_stiffness: [f64; 2],
    /// Ground friction coefficients (every `mu`/`f_k` of the friction model). Default [1, 1].
    pub ground_friction: [f64; 2],
    /// Body, hip and leg masses and inertias (one factor for all links). Default [1, 1].
    pub mass: [f64; 2],
    /// Armature resistance of every motor. Default [1, 1].
    pub motor_resistance: [f64; 2],
}

impl Default for Randomisation {
    fn default() -> Self {
        Self {
            ground_stiffness: [1.0, 1.0],
            ground_friction: [1.0, 1.0],
            mass: [1.0, 1.0],
            motor_resistance: [1.0, 1.0],
        }
    }
}

/// Widest factor a knob may span: beyond it the ground or the motors leave the regime the
/// substep is stable in.
pub const MAX_FACTOR: f64 = 10.0;

impl Randomisation {
    /// Checks every range: ordered, within `[1/MAX_FACTOR, MAX_FACTOR]`.
    pub fn validate(&self) -> Result<()> {
        for (field, range) in self.knobs() {
            check::ordered(field, range)?;
            if range[0] < 1.0 / MAX_FACTOR || range[1] > MAX_FACTOR {
                return Err(Error::InvalidParameter {
                    field: field.into(),
                    reason: format!(
                        "factors must lie in [{}, {MAX_FACTOR}], got [{}, {}]",
                        1.0 / MAX_FACTOR,
                        range[0],
                        range[1]
                    ),
                });
            }
        }
        Ok(())
    }

    /// Whether any knob varies.
    pub fn is_active(&self) -> bool {
        self.knobs().iter().any(|(_, r)| r[1] > r[0] || r[0] != 1.0)
    }

    fn knobs(&self) -> [(&'static str, [f64; 2]); 4] {
        [
            ("randomisation.ground_stiffness", self.ground_stiffness),
            ("randomisation.ground_friction", self.ground_friction),
            ("randomisation.mass", self.mass),
            ("randomisation.motor_resistance", self.motor_resistance),
        ]
    }

    /// `base` with one factor per knob drawn from `rng`. The draw order is fixed, so the
    /// same RNG state gives the same robot.
    pub fn sample(&self, base: &RobotParams, rng: &mut impl Rng) -> RobotParams {
        let mut draw = |range: [f64; 2]| {
            if range[1] > range[0] {
                rng.random_range(range[0]..=range[1])
            } else {
                range[0]
            }
        };
        let stiffness = draw(self.ground_stiffness);
        let friction = draw(self.ground_friction);
        let mass = draw(self.mass);
        let resistance = draw(self.motor_resistance);
        let mut p = *base;
        scale_stiffness(&mut p.ground.normal, stiffness);
        scale_friction(&mut p.ground.friction, friction);
        for (m, i) in [
            (&mut p.body.mass, &mut p.body.inertia),
            (&mut p.hip.mass, &mut p.hip.inertia),
            (&mut p.leg.mass, &mut p.leg.inertia),
        ] {
            *m *= mass;
            *i *= mass;
        }
        p.actuators.hip_motor.resistance *= resistance;
        p.actuators.leg_motor.resistance *= resistance;
        p
    }
}

/// Scales a normal model's stiffness by `factor` and its damping with it so that the
/// coefficient of restitution stays put and the knob means stiffness only. In the
/// impact's own length scale `(m v²/k)^{1/(n+1)}`, Hunt–Crossley's `b x^p ẋ + k x^n`
/// has the single group `b v (m v²)^{(p-n)/(n+1)} / k^{(p+1)/(n+1)}`, so `b` scales with
/// `factor^{(p+1)/(n+1)}` (`factor` itself when `p = n`, as for Marhefka–Orin); the linear
/// and double-state models' restitution depends on the damping ratio `b / √(k m)`, so `b`
/// scales with `√factor`.
fn scale_stiffness(model: &mut NormalModel, factor: f64) {
    match model {
        NormalModel::Linear(p) => {
            p.stiffness *= factor;
            p.damping *= factor.sqrt();
        }
        NormalModel::Hertz(p) => p.stiffness *= factor,
        NormalModel::HuntCrossley(p) => {
            p.stiffness *= factor;
            p.damping *= factor.powf((p.damping_exponent + 1.0) / (p.stiffness_exponent + 1.0));
        }
        NormalModel::DoubleState(p) => {
            p.k1 *= factor;
            p.k2 *= factor;
            p.damping *= factor.sqrt();
        }
    }
}

/// For a restored robot: checks that `drawn`'s Hunt–Crossley damping is one
/// [`scale_stiffness`] can draw from `base`'s (moved by at most
/// `MAX_FACTOR^{(p+1)/(n+1)}`, up to ×316 for the published exponents), then puts `base`'s
/// back, so that the rest of `drawn` is checked as every other randomised parameter is
/// (ranges widened by [`MAX_FACTOR`]). Other laws are left as they are.
pub(crate) fn unscale_damping(drawn: &mut NormalModel, base: &NormalModel) -> Result<()> {
    let (NormalModel::HuntCrossley(drawn), NormalModel::HuntCrossley(base)) = (drawn, base) else {
        return Ok(());
    };
    let widest = MAX_FACTOR.powf((base.damping_exponent + 1.0) / (base.stiffness_exponent + 1.0));
    let ratio = drawn.damping / base.damping;
    let reachable = if base.damping == 0.0 {
        drawn.damping == 0.0
    } else {
        (1.0 / widest * (1.0 - 1e-12)..=widest * (1.0 + 1e-12)).contains(&ratio)
    };
    if !reachable {
        return Err(Error::InvalidParameter {
            field: "ground.normal.hunt_crossley.damping".into(),
            reason: format!(
                "{} is not the configured {} scaled by at most {widest:.3} either way",
                drawn.damping, base.damping
            ),
        });
    }
    drawn.damping = base.damping;
    Ok(())
}

fn scale_friction(model: &mut FrictionModel, factor: f64) {
    match model {
        FrictionModel::Coulomb(p) => p.mu_c *= factor,
        FrictionModel::Stribeck(p) => {
            p.mu_c *= factor;
            p.mu_s *= factor;
        }
        FrictionModel::DoubleState(p) => p.mu_c *= factor,
        FrictionModel::Dahl(p) => p.mu_c *= factor,
        FrictionModel::LuGre(p) => {
            p.mu_c *= factor;
            p.mu_s *= factor;
        }
        FrictionModel::BlimanSorine(p) => p.f_k *= factor,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    /// Exit / impact speed of a 0.5 kg point mass dropped on `model` at 1 m/s.
    fn restitution(model: NormalModel) -> f64 {
        let (m, h) = (0.5, 1e-7);
        let (mut x, mut v, mut y) = (0.0, 1.0, 0.0);
        for _ in 0..10_000_000 {
            let f = model.force(x, v, &mut y, h);
            v -= h * f / m;
            x += h * v;
            if x < 0.0 {
                break;
            }
        }
        -v
    }

    #[test]
    fn the_stiffness_knob_leaves_restitution_unchanged() {
        for model in [
            NormalModel::MARHEFKA_ORIN,
            NormalModel::WIGHT,
            NormalModel::LINEAR,
            NormalModel::DOUBLE_STATE,
        ] {
            let mut stiff = model;
            scale_stiffness(&mut stiff, 4.0);
            let (e, e_stiff) = (restitution(model), restitution(stiff));
            assert!(
                (e - e_stiff).abs() < 0.01,
                "{model:?}: restitution {e:.4} becomes {e_stiff:.4} at 4x stiffness"
            );
        }
    }

    #[test]
    fn off_by_default_and_identity() {
        let r = Randomisation::default();
        assert!(!r.is_active());
        let base = RobotParams::default();
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        assert_eq!(r.sample(&base, &mut rng), base);
    }

    #[test]
    fn factors_stay_in_range_and_are_seeded() {
        let r = Randomisation {
            mass: [0.8, 1.2],
            motor_resistance: [0.9, 1.1],
            ..Randomisation::default()
        };
        let base = RobotParams::default();
        let draw = |seed| r.sample(&base, &mut Pcg64Mcg::seed_from_u64(seed));
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
        for seed in 0..50 {
            let p = draw(seed);
            let f = p.body.mass / base.body.mass;
            assert!((0.8..=1.2).contains(&f), "{f}");
            assert!(
                (p.hip.mass / base.hip.mass - f).abs() < 1e-12,
                "one factor for all links"
            );
            let g = p.actuators.leg_motor.resistance / base.actuators.leg_motor.resistance;
            assert!((0.9..=1.1).contains(&g));
        }
    }

    #[test]
    fn every_extreme_draw_of_every_ground_builds_a_robot() {
        use crate::ground::Ground;
        use crate::robot::Robot;
        let extremes = [1.0 / MAX_FACTOR, MAX_FACTOR];
        for normal in NormalModel::PRESETS {
            for friction in FrictionModel::PRESETS {
                let base = RobotParams {
                    ground: Ground { normal, friction },
                    ..RobotParams::default()
                };
                for corner in 0..16 {
                    let f = |bit: usize| extremes[(corner >> bit) & 1];
                    let r = Randomisation {
                        ground_stiffness: [f(0); 2],
                        ground_friction: [f(1); 2],
                        mass: [f(2); 2],
                        motor_resistance: [f(3); 2],
                    };
                    let drawn = r.sample(&base, &mut Pcg64Mcg::seed_from_u64(0));
                    Robot::<5, 1>::new(drawn)
                        .unwrap_or_else(|e| panic!("{normal:?} {friction:?} {r:?}: {e}"));
                }
            }
        }
    }

    #[test]
    fn a_drawn_damping_unscales_within_its_widest_reach_and_no_further() {
        let base = NormalModel::HuntCrossley(crate::ground::HuntCrossleyParams {
            stiffness: 1e6,
            damping: 1e8,
            stiffness_exponent: 1.0,
            damping_exponent: 4.0,
            rate_exponent: 1.0,
        });
        for factor in [1.0 / MAX_FACTOR, MAX_FACTOR] {
            let mut drawn = base;
            scale_stiffness(&mut drawn, factor);
            assert_ne!(drawn, base, "{factor}");
            unscale_damping(&mut drawn, &base).unwrap();
            let (NormalModel::HuntCrossley(d), NormalModel::HuntCrossley(b)) = (drawn, base) else {
                unreachable!()
            };
            assert_eq!(d.damping, b.damping, "{factor}");
        }
        let mut beyond = base;
        scale_stiffness(&mut beyond, MAX_FACTOR * 1.01);
        let err = unscale_damping(&mut beyond, &base).unwrap_err().to_string();
        assert!(err.contains("hunt_crossley.damping"), "{err}");
    }

    #[test]
    fn bad_ranges_name_the_field() {
        let reversed = Randomisation {
            ground_friction: [1.2, 0.8],
            ..Randomisation::default()
        };
        let err = reversed.validate().unwrap_err().to_string();
        assert!(err.contains("randomisation.ground_friction"), "{err}");
        let wide = Randomisation {
            mass: [0.5, 20.0],
            ..Randomisation::default()
        };
        assert!(
            wide.validate()
                .unwrap_err()
                .to_string()
                .contains("randomisation.mass")
        );
    }
}
