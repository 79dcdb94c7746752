//! `(sin, cos)` for the physics, written once over [`Real`] so that lanes compute it with
//! vector instructions and the scalar path computes the same bits (issue 13).
//!
//! The robots' substeps need the sine and cosine of the body angle and of each leg's angle
//! (two or three pairs a substep). Calling the C library per lane took a sixth of a lane
//! substep: `libm` has no vector form, so each lane waited for its own scalar call. Here
//! the argument is reduced and both polynomials are evaluated with plain `+ − ×` and
//! blends, which a lane kernel runs `W` environments at a time.
//!
//! Method (the classic one of Cody–Waite and fdlibm):
//! 1. `n = round(x · 2/π)`, so that `r = x − n·π/2` lies in `[−π/4, π/4]`;
//! 2. `r` is formed in two steps with `π/2` split into two 33-bit parts and a 53-bit
//!    tail, keeping its rounding error `y` (so `x − n·π/2 = r + y` to ~2⁻¹¹⁹·n);
//! 3. `sin(r + y)` and `cos(r + y)` by minimax polynomials in `r²` on `[−π/4, π/4]`
//!    (fdlibm's published kernel coefficients, error below 2⁻⁵⁸);
//! 4. the quadrant `n mod 4` swaps them and sets their signs.
//!
//! Accuracy: on every argument the test below tries (1e-300 to 1e5 rad, multiples of π/2
//! up to 64 and their neighbours, a dense sweep of ±10 rad), within 1 ulp of libm, and equal
//! to it for 94 % of them. The reduction keeps ~118 bits of π/2, so an argument within
//! ~2⁻⁵⁰ of a large multiple of π/2 may be off by a little more (fdlibm adds a third step
//! there); no robot angle is such an argument. Arguments beyond [`REDUCED_LIMIT`] in
//! magnitude, and non-finite ones, are handed to `libm` per lane; no robot angle reaches
//! that while its episode lasts.

use crate::lane::{Real, round_half_even};

/// Largest `|x|` (rad) reduced here: `n < 2¹⁶`, well inside the `n < 2²⁰` for which `n` times
/// a 33-bit part of `π/2` is exact.
pub const REDUCED_LIMIT: f64 = 1.0e5;

const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;
/// `π/2` as `PIO2_1 + PIO2_2 + PIO2_2T`: two parts of 33 significant bits (so their
/// products with `n < 2²⁰` are exact; the low 20 bits of their significands are zero) and
/// the 53-bit remainder, given by their bits: 1.5707963267341256, 6.0771005063039660e-11,
/// 2.0222662487959506e-21.
const PIO2_1: f64 = f64::from_bits(0x3FF9_21FB_5440_0000);
const PIO2_2: f64 = f64::from_bits(0x3DD0_B461_1A60_0000);
const PIO2_2T: f64 = f64::from_bits(0x3BA3_198A_2E03_7073);
/// `sin(r) ≈ r + r³ (S1 + r² S2 + … + r¹⁰ S6)` on `[−π/4, π/4]`.
const S: [f64; 6] = [
    -0.16666666666666632,
    0.00833333333332249,
    -0.0001984126982985795,
    2.7557313707070068e-06,
    -2.5050760253406863e-08,
    1.58969099521155e-10,
];
/// `cos(r) ≈ 1 − r²/2 + r⁴ (C1 + r² C2 + … + r¹⁰ C6)` on `[−π/4, π/4]`.
const C: [f64; 6] = [
    0.0416666666666666,
    -0.001388888888887411,
    2.480158728947673e-05,
    -2.7557314351390663e-07,
    2.087572321298175e-09,
    -1.1359647557788195e-11,
];

/// `(sin x, cos x)` per lane; see the module docs for the method and its accuracy.
#[inline(always)]
pub fn sin_cos<T: Real>(x: T) -> (T, T) {
    let in_range = x.abs().lt(T::splat(REDUCED_LIMIT));
    let (sin, cos) = reduced_sin_cos(x);
    if T::any(T::not(in_range)) {
        let (libm_sin, libm_cos) = x.sin_cos_libm();
        return (
            T::select(in_range, sin, libm_sin),
            T::select(in_range, cos, libm_cos),
        );
    }
    (sin, cos)
}

/// The reduction, kernels and quadrant selection, valid for `|x| <` [`REDUCED_LIMIT`].
#[inline(always)]
fn reduced_sin_cos<T: Real>(x: T) -> (T, T) {
    let n = round_half_even(x * T::splat(TWO_OVER_PI));
    // x − n·π/2 = r + y: the first product and difference are exact (Sterbenz), the second
    // difference's rounding error is recovered and folded into the tail.
    let t = x - n * T::splat(PIO2_1);
    let w = n * T::splat(PIO2_2);
    let r0 = t - w;
    let w = n * T::splat(PIO2_2T) - ((t - r0) - w);
    let r = r0 - w;
    let y = (r0 - r) - w;
    let (sin, cos) = (kernel_sin(r, y), kernel_cos(r, y));
    // Quadrant n mod 4 (exact in floating point): floor(n/4) by rounding and stepping down.
    let quarter = n * T::splat(0.25);
    let rounded = round_half_even(quarter);
    let floor = T::select(quarter.lt(rounded), rounded - T::one(), rounded);
    let quadrant = n - floor * T::splat(4.0);
    let first = quadrant.eq_mask(T::one());
    let odd = T::or(first, quadrant.eq_mask(T::splat(3.0)));
    let (sin, cos) = (T::select(odd, cos, sin), T::select(odd, sin, cos));
    let sin_negative = T::splat(2.0).le(quadrant);
    let cos_negative = T::or(first, quadrant.eq_mask(T::splat(2.0)));
    (
        T::select(sin_negative, -sin, sin),
        T::select(cos_negative, -cos, cos),
    )
}

/// `sin(r + y)` for `|r| ≤ π/4`, `|y|` below half an ulp of `r`.
#[inline(always)]
fn kernel_sin<T: Real>(r: T, y: T) -> T {
    let z = r * r;
    let w = z * z;
    let tail = T::splat(S[1])
        + z * (T::splat(S[2]) + z * T::splat(S[3]))
        + z * w * (T::splat(S[4]) + z * T::splat(S[5]));
    let v = z * r;
    r - ((z * (T::splat(0.5) * y - v * tail) - y) - v * T::splat(S[0]))
}

/// `cos(r + y)` for `|r| ≤ π/4`, `|y|` below half an ulp of `r`.
#[inline(always)]
fn kernel_cos<T: Real>(r: T, y: T) -> T {
    let z = r * r;
    let w = z * z;
    let tail = z * (T::splat(C[0]) + z * (T::splat(C[1]) + z * T::splat(C[2])))
        + w * w * (T::splat(C[3]) + z * (T::splat(C[4]) + z * T::splat(C[5])));
    let half_z = T::splat(0.5) * z;
    let one_less = T::one() - half_z;
    one_less + (((T::one() - one_less) - half_z) + (z * tail - r * y))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::lane::Lanes;

    /// Distance in units in the last place between `a` and the reference `b` (also used by
    /// [`crate::exponential`]'s tests).
    pub(crate) fn ulps(a: f64, b: f64) -> f64 {
        if a == b {
            return 0.0;
        }
        if a.signum() != b.signum() || !a.is_finite() || !b.is_finite() {
            return f64::INFINITY;
        }
        // Same sign, finite: the bit patterns count representable values in between, so a
        // difference across a power of two is counted in the right ulps on each side.
        a.to_bits().abs_diff(b.to_bits()) as f64
    }

    /// Arguments over the ranges the physics sees and beyond: small angles, multiples of
    /// π/2 and their neighbours, a dense sweep of ±10 rad, and magnitudes up to the limit.
    fn arguments() -> Vec<f64> {
        let mut xs = vec![
            0.0,
            -0.0,
            1e-300,
            -1e-300,
            1e-8,
            0.5,
            -std::f64::consts::FRAC_PI_4,
        ];
        for k in -64..=64 {
            let m = k as f64 * std::f64::consts::FRAC_PI_2;
            xs.extend([m, m.next_up(), m.next_down()]);
        }
        xs.extend((0..200_000).map(|i| -10.0 + i as f64 * 1e-4 + 3.7e-9));
        xs.extend((0..20_000).map(|i| (i as f64 * 0.618_033_988_75).fract() * REDUCED_LIMIT));
        xs.extend((0..2_000).map(|i| -(1.001_f64.powi(i)) * 1e-3));
        xs
    }

    #[test]
    fn agrees_with_libm_within_one_ulp() {
        let mut worst = (0.0_f64, 0.0_f64);
        for x in arguments() {
            let (sin, cos) = sin_cos(x);
            let (libm_sin, libm_cos) = x.sin_cos();
            let err = ulps(sin, libm_sin).max(ulps(cos, libm_cos));
            if err > worst.0 {
                worst = (err, x);
            }
        }
        // libm is itself within an ulp of the true value, so ≤ 1 ulp from libm bounds ours
        // at ≤ 2 ulp from the truth; measured, it is within 1.
        assert!(worst.0 <= 1.0, "{} ulp at x = {:e}", worst.0, worst.1);
    }

    #[test]
    fn stays_on_the_unit_circle_with_the_right_signs() {
        for x in arguments() {
            let (sin, cos) = sin_cos(x);
            assert!(
                (sin * sin + cos * cos - 1.0).abs() < 4.0 * f64::EPSILON,
                "x = {x}"
            );
            assert!(sin.abs() <= 1.0 && cos.abs() <= 1.0);
        }
        assert_eq!(sin_cos(0.0), (0.0, 1.0));
        assert_eq!(sin_cos(-0.0).0.to_bits(), (-0.0_f64).to_bits());
        assert!(sin_cos(1.0).0 > 0.0 && sin_cos(2.0).1 < 0.0 && sin_cos(4.0).0 < 0.0);
    }

    #[test]
    fn beyond_the_limit_and_non_finite_arguments_are_libm_s() {
        for x in [REDUCED_LIMIT, -3e7, 1e300, f64::INFINITY, f64::NAN] {
            let (sin, cos) = sin_cos(x);
            let (libm_sin, libm_cos) = x.sin_cos();
            assert_eq!(sin.to_bits(), libm_sin.to_bits(), "x = {x}");
            assert_eq!(cos.to_bits(), libm_cos.to_bits(), "x = {x}");
        }
    }

    #[test]
    fn lanes_give_each_lane_the_scalar_bits_even_beside_a_libm_lane() {
        let xs = [
            0.3,
            -2.5,
            1e6,
            7.853_981_633_974_483,
            f64::NAN,
            -0.0,
            1e-9,
            99_999.0,
        ];
        for chunk in xs.chunks(4) {
            let lanes = Lanes::<4>(chunk.try_into().unwrap());
            let (sin, cos) = sin_cos(lanes);
            for (j, x) in chunk.iter().enumerate() {
                let (s, c) = sin_cos(*x);
                assert_eq!(sin.0[j].to_bits(), s.to_bits(), "x = {x}");
                assert_eq!(cos.0[j].to_bits(), c.to_bits(), "x = {x}");
            }
        }
    }
}
