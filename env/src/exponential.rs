//! `e^x` for the physics, written once over [`Real`] so that lanes compute it with vector
//! instructions and the scalar path computes the same bits (issue 13), as [`crate::trig`]
//! does for the sine and cosine.
//!
//! The substep takes exponentials in the ground's friction (the exact relaxation of the
//! friction state over a substep, and the Stribeck curve) and, when an armature current
//! changes sign within a substep, in the motors' exact current integrals. Calling the C
//! library per lane took ~5 % of a lane substep and spilled the lane registers around each
//! call. Here the argument is reduced and a polynomial evaluated with plain `+ − × ÷`, which
//! a lane kernel runs `W` environments at a time.
//!
//! Method (the classic one of fdlibm's `e_exp.c`):
//! 1. `k = round(x / ln 2)`, so that `r = x − k·ln 2` lies in `[−ln 2 / 2, ln 2 / 2]`, with
//!    `ln 2 = LN2_HI + LN2_LO` (`LN2_HI` has 32 significant bits, so `k·LN2_HI` is exact for
//!    `|k| < 2²¹` and `hi = x − k·LN2_HI` is exact too);
//! 2. `e^r` by the rational form `1 + 2r / (2 − R(r))`, written
//!    `1 − ((lo − r·c / (2 − c)) − hi)` with `c = r − r²·P(r²)` (fdlibm's published
//!    Remez coefficients, error below 2⁻⁵⁹ on that interval);
//! 3. `e^x = 2^k · e^r`, with `2^k` built from its exponent bits ([`Real::exp2_integer`]):
//!    the product is exact, because both `2^k` and the result are normal numbers.
//!
//! Accuracy: on every argument the test below tries (a dense sweep of ±20, magnitudes from
//! 1e-300 to the limits, neighbours of multiples of `ln 2 / 2`), within 1 ulp of libm, and
//! equal to it for 90.5 % of them (glibc's `exp` is nearly correctly rounded, fdlibm's
//! kernel is within 1 ulp). Outside [`REDUCED_RANGE`] — where the result would be subnormal
//! or overflow, and for NaN — each such lane is handed to `libm`; below [`ZERO_BELOW`] the
//! result is `+0`, as libm's is. The substep does reach both: the Stribeck and LuGre curves'
//! `−(v / v_s)²` at sliding speeds of a few cm/s (LuGre's preset `v_s` is 1 mm/s), and a
//! friction state's relaxation under a vanishing normal force. Those lanes get libm's bits or
//! `+0`, exact as ever and only slower.

use crate::lane::{Real, round_half_even};

/// Arguments `lo < x < hi` reduced here: `k` in `[−1021, 1023]`, so `2^k` and the result
/// are normal numbers.
pub const REDUCED_RANGE: (f64, f64) = (-708.0, 709.0);
/// Below this `e^x` is `+0` (it is below half the least subnormal, `2⁻¹⁰⁷⁵`, from
/// `x < −745.1332`).
pub const ZERO_BELOW: f64 = -746.0;

const INV_LN2: f64 = std::f64::consts::LOG2_E;
/// `ln 2` as `LN2_HI + LN2_LO`, given by their bits: 6.93147180369123816490e-01 and
/// 1.90821492927058770002e-10.
const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);
/// `R(r) ≈ r²·(P1 + r² P2 + … + r⁸ P5)` on `[−ln 2 / 2, ln 2 / 2]`, given by their bits.
const P: [f64; 5] = [
    f64::from_bits(0x3FC5_5555_5555_553E),
    f64::from_bits(0xBF66_C16C_16BE_BD93),
    f64::from_bits(0x3F11_566A_AF25_DE2C),
    f64::from_bits(0xBEBB_BD41_C5D2_6BF1),
    f64::from_bits(0x3E66_3769_72BE_A4D0),
];

/// `e^x` per lane; see the module docs for the method and its accuracy.
#[inline(always)]
pub fn exp<T: Real>(x: T) -> T {
    let (lo, hi) = REDUCED_RANGE;
    let in_range = T::and(T::splat(lo).lt(x), x.lt(T::splat(hi)));
    let zero = x.lt(T::splat(ZERO_BELOW));
    let reduced = T::select(zero, T::zero(), reduced_exp(x));
    let handled = T::or(in_range, zero);
    if T::any(T::not(handled)) {
        return T::select(handled, reduced, x.exp_libm());
    }
    reduced
}

/// The reduction, the rational kernel and the scaling, valid inside [`REDUCED_RANGE`]
/// (elsewhere its lanes hold meaningless values, which [`exp`] replaces).
#[inline(always)]
fn reduced_exp<T: Real>(x: T) -> T {
    let k = round_half_even(x * T::splat(INV_LN2));
    let hi = x - k * T::splat(LN2_HI);
    let lo = k * T::splat(LN2_LO);
    let r = hi - lo;
    let t = r * r;
    let p = T::splat(P[0])
        + t * (T::splat(P[1]) + t * (T::splat(P[2]) + t * (T::splat(P[3]) + t * T::splat(P[4]))));
    let c = r - t * p;
    let e_r = T::one() - ((lo - (r * c) / (T::splat(2.0) - c)) - hi);
    // Outside the range `k` may be anything; keep it where the exponent bits are valid.
    let k = k.clamp(T::splat(-1022.0), T::splat(1023.0));
    e_r * k.exp2_integer()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lane::Lanes;
    use crate::trig::tests::ulps;

    /// Arguments over the ranges the physics sees and beyond: a dense sweep of ±20, tiny
    /// magnitudes, neighbours of multiples of `ln 2 / 2` (where the reduction's rounding
    /// turns), and magnitudes up to the range's ends.
    fn arguments() -> Vec<f64> {
        let mut xs = vec![
            0.0, -0.0, 1e-300, -1e-300, 1e-17, -1e-17, 0.5, -0.5, 1.0, -1.0,
        ];
        xs.extend((0..200_000).map(|i| -20.0 + 40.0 * i as f64 / 200_000.0));
        for k in -2040..2040 {
            let m = k as f64 * std::f64::consts::LN_2 / 2.0;
            xs.extend([m.next_down(), m, m.next_up()]);
        }
        let mut m = 1e-300;
        while m < 708.0 {
            xs.extend([m, -m]);
            m *= 1.37;
        }
        xs.extend([707.99, 708.5, -707.99, 708.99]);
        xs.retain(|x| REDUCED_RANGE.0 < *x && *x < REDUCED_RANGE.1);
        xs
    }

    #[test]
    fn exp_is_within_one_ulp_of_libm() {
        let xs = arguments();
        let mut differ = 0;
        for &x in &xs {
            let (ours, libm) = (exp(x), x.exp());
            let off = ulps(ours, libm);
            assert!(
                off <= 1.0,
                "exp({x:e}) = {ours:e}, libm {libm:e} ({off} ulp)"
            );
            differ += usize::from(off > 0.0);
        }
        // Most arguments agree exactly; a rate far above fdlibm's would mean a broken kernel.
        assert!(differ * 6 < xs.len(), "{differ} of {} differ", xs.len());
    }

    #[test]
    fn exp_keeps_the_identities_it_must() {
        assert_eq!(exp(0.0f64), 1.0);
        // fdlibm's e^1 is E's upper neighbour (as Java's StrictMath.exp(1) is).
        assert_eq!(exp(1.0f64), std::f64::consts::E.next_up());
        for &x in &arguments() {
            let y = exp(x);
            assert!(y > 0.0 && y.is_finite(), "exp({x:e}) = {y:e}");
        }
        // Monotonic ulp by ulp across each place the reduction's k changes (odd multiples of
        // ln 2 / 2), where a kernel's error would show as a step down.
        for k in (-1001..1001).step_by(2) {
            let mut x = k as f64 * std::f64::consts::LN_2 / 2.0;
            for _ in 0..64 {
                x = x.next_down();
            }
            let mut previous = exp(x);
            for _ in 0..128 {
                x = x.next_up();
                let y = exp(x);
                assert!(previous <= y, "exp falls at {x:e}");
                previous = y;
            }
        }
    }

    #[test]
    fn arguments_outside_the_range_give_libm_s_bits_or_zero() {
        for x in [
            -708.0,
            -720.5,
            -745.0,
            -745.13,
            709.0,
            709.7,
            709.8,
            1e4,
            f64::INFINITY,
            f64::NAN,
        ] {
            assert_eq!(exp(x).to_bits(), x.exp().to_bits(), "exp({x:e})");
        }
        for x in [-746.0, -746.5, -1e4, -1e300, f64::NEG_INFINITY] {
            assert_eq!(exp(x).to_bits(), 0.0f64.to_bits(), "exp({x:e})");
            assert_eq!(x.exp(), 0.0, "libm's exp({x:e}) is +0 too");
        }
    }

    #[test]
    fn lanes_give_the_scalar_bits_in_every_lane() {
        let xs = arguments();
        for chunk in xs.chunks_exact(4).step_by(97) {
            let lanes = exp(Lanes([chunk[0], chunk[1], chunk[2], chunk[3]]));
            for (j, &x) in chunk.iter().enumerate() {
                assert_eq!(
                    lanes.0[j].to_bits(),
                    exp(x).to_bits(),
                    "lane {j}, exp({x:e})"
                );
            }
        }
        // A chunk mixing reduced, zero and libm lanes.
        let mixed = [0.3, -800.0, 720.0, f64::NAN];
        let lanes = exp(Lanes(mixed));
        for (j, &x) in mixed.iter().enumerate() {
            assert_eq!(
                lanes.0[j].to_bits(),
                exp(x).to_bits(),
                "lane {j}, exp({x:e})"
            );
        }
    }
}
