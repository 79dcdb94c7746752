//! The lane scalar: what the physics is generic over (issue 13).
//!
//! [`Real`] is implemented by `f64` (one environment, the scalar path) and by
//! [`Lanes<W>`] (`W` environments side by side, struct-of-arrays). Every `Lanes` operation
//! is the same IEEE operation as the scalar one, applied lane by lane, and the generic
//! code runs the same operations in the same order at either type, so lane `j` of a lane
//! result is bit-identical to the scalar result for environment `j`. Rust never contracts
//! a multiply and an add into an FMA, so enabling AVX2 or AVX-512 for the lane kernels
//! (chosen at run time, see [`LanePath`]) only changes how many lanes one instruction
//! covers, not the rounding. `sin_cos` and `exp` are computed by [`crate::trig`] and
//! [`crate::exponential`] from these same operations, at either type; the other functions
//! that are not correctly rounded (`ln`, `tanh`, `powf`) call the scalar `libm` routine per
//! lane for the same reason.
//!
//! Per-environment branches become masks: a comparison gives a [`Real::Mask`] and
//! [`Real::select`] blends two values lane by lane; for `f64` the mask is a `bool`, for
//! lanes a [`LaneMask`] (all ones or all zeros per 64-bit lane, the layout of a vector
//! comparison's result, so that masks stay in vector registers and a blend is bitwise).

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub, SubAssign};

use num_traits::{One, Zero};

/// A scalar of the physics: `f64`, or `W` environments' values in lanes.
pub trait Real:
    Copy
    + Debug
    + Default
    + PartialEq
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Zero
    + One
{
    /// Per-lane truth values (`bool` for `f64`).
    type Mask: Copy + Debug + PartialEq;

    /// Every lane `x`.
    fn splat(x: f64) -> Self;
    /// `(sin, cos)` per lane, by [`crate::trig::sin_cos`] (vector arithmetic, the same
    /// bits at every width).
    #[inline(always)]
    fn sin_cos(self) -> (Self, Self) {
        crate::trig::sin_cos(self)
    }
    /// `(sin, cos)` per lane by the C library (the fallback for huge or non-finite angles).
    fn sin_cos_libm(self) -> (Self, Self);
    /// Square root per lane (correctly rounded, so any instruction gives the same bits).
    fn sqrt(self) -> Self;
    /// `e^x` per lane, by [`crate::exponential::exp`] (vector arithmetic, the same bits at
    /// every width).
    #[inline(always)]
    fn exp(self) -> Self {
        crate::exponential::exp(self)
    }
    /// `e^x` per lane by the C library (the fallback for subnormal, overflowing or NaN
    /// results).
    fn exp_libm(self) -> Self;
    /// `2^k` per lane for an integer-valued `k` in `[−1022, 1023]`, built from its exponent
    /// bits: `k + 1023 + 2⁵²` (exact) holds `k + 1023` in its low significand bits, which a
    /// shift by 52 moves into the exponent field.
    fn exp2_integer(self) -> Self;
    /// Natural logarithm per lane.
    fn ln(self) -> Self;
    /// `tanh` per lane.
    fn tanh(self) -> Self;
    /// `self^n` per lane.
    fn powf(self, n: Self) -> Self;
    /// `self^n` per lane, integer `n` (`f64::powi`).
    fn powi(self, n: i32) -> Self;
    /// `|x|` per lane.
    fn abs(self) -> Self;
    /// `f64::signum` per lane.
    fn signum(self) -> Self;
    /// `f64::max` per lane.
    fn max(self, other: Self) -> Self;
    /// `f64::min` per lane.
    fn min(self, other: Self) -> Self;
    /// `f64::clamp` per lane, for `lo <= hi`; with NaN or unordered bounds `self` unless
    /// below `lo` (then `lo`) or above `hi` (then `hi`), never a panic.
    fn clamp(self, lo: Self, hi: Self) -> Self;
    /// `self < other` per lane.
    fn lt(self, other: Self) -> Self::Mask;
    /// `self <= other` per lane.
    fn le(self, other: Self) -> Self::Mask;
    /// `self == other` per lane.
    fn eq_mask(self, other: Self) -> Self::Mask;
    /// `if mask { yes } else { no }` per lane.
    fn select(mask: Self::Mask, yes: Self, no: Self) -> Self;
    /// Lane-wise `a && b`.
    fn and(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// Lane-wise `a || b`.
    fn or(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// Lane-wise `!a`.
    fn not(a: Self::Mask) -> Self::Mask;
    /// Whether any lane of `mask` is set.
    fn any(mask: Self::Mask) -> bool;
    /// `value` in every lane.
    fn mask(value: bool) -> Self::Mask;
    /// `if mask { yes } else { no }` per lane, for masks.
    fn select_mask(mask: Self::Mask, yes: Self::Mask, no: Self::Mask) -> Self::Mask;
}

/// `1.5 · 2⁵²`: see [`round_half_even`].
const ROUNDING_SHIFT: f64 = 6_755_399_441_055_744.0;

/// `x` rounded to the nearest integer, ties to even, for `|x| < 2⁵¹`: adding and then
/// subtracting `1.5 · 2⁵²` (two exactly ordered additions, so lanes and `f64` agree). The
/// reductions of [`crate::trig`] and [`crate::exponential`] use it.
#[inline(always)]
pub fn round_half_even<T: Real>(x: T) -> T {
    let shift = T::splat(ROUNDING_SHIFT);
    (x + shift) - shift
}

/// `2⁵² + 1023`: see [`Real::exp2_integer`].
const EXPONENT_SHIFT: f64 = 4_503_599_627_371_519.0;

impl Real for f64 {
    type Mask = bool;

    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn sin_cos_libm(self) -> (Self, Self) {
        f64::sin_cos(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn exp_libm(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn exp2_integer(self) -> Self {
        f64::from_bits((self + EXPONENT_SHIFT).to_bits() << 52)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        f64::ln(self)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    #[inline(always)]
    fn powf(self, n: Self) -> Self {
        f64::powf(self, n)
    }
    #[inline(always)]
    fn powi(self, n: i32) -> Self {
        f64::powi(self, n)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn signum(self) -> Self {
        f64::signum(self)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        f64::max(self, other)
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        f64::min(self, other)
    }
    #[inline(always)]
    fn clamp(self, lo: Self, hi: Self) -> Self {
        // `f64::clamp`'s comparisons without its panic on NaN or unordered bounds: a state
        // turning NaN mid-step (a stiff law diverging) makes a friction bound NaN, and the
        // step must come back flagged diverged, not panic. The lanes' clamp is the same.
        if self < lo {
            lo
        } else if hi < self {
            hi
        } else {
            self
        }
    }
    #[inline(always)]
    fn lt(self, other: Self) -> bool {
        self < other
    }
    #[inline(always)]
    fn le(self, other: Self) -> bool {
        self <= other
    }
    #[inline(always)]
    fn eq_mask(self, other: Self) -> bool {
        self == other
    }
    #[inline(always)]
    fn select(mask: bool, yes: Self, no: Self) -> Self {
        if mask { yes } else { no }
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a && b
    }
    #[inline(always)]
    fn or(a: bool, b: bool) -> bool {
        a || b
    }
    #[inline(always)]
    fn not(a: bool) -> bool {
        !a
    }
    #[inline(always)]
    fn any(mask: bool) -> bool {
        mask
    }
    #[inline(always)]
    fn mask(value: bool) -> bool {
        value
    }
    #[inline(always)]
    fn select_mask(mask: bool, yes: bool, no: bool) -> bool {
        if mask { yes } else { no }
    }
}

/// `W` environments' values of one scalar, side by side (struct-of-arrays). The
/// operations are lane-by-lane loops over a fixed-size array, which the compiler turns
/// into vector instructions of the width the calling kernel was compiled for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lanes<const W: usize>(pub [f64; W]);

impl<const W: usize> Lanes<W> {
    /// `f` applied lane by lane.
    #[inline(always)]
    pub fn map(self, f: impl Fn(f64) -> f64) -> Self {
        Lanes(self.0.map(f))
    }

    /// `f` applied to the lanes of `self` and `other` pairwise.
    #[inline(always)]
    pub fn zip(self, other: Self, f: impl Fn(f64, f64) -> f64) -> Self {
        Lanes(std::array::from_fn(|j| f(self.0[j], other.0[j])))
    }

    #[inline(always)]
    fn compare(self, other: Self, f: impl Fn(f64, f64) -> bool) -> LaneMask<W> {
        LaneMask(std::array::from_fn(|j| {
            LaneMask::<W>::lane_bits(f(self.0[j], other.0[j]))
        }))
    }

    /// The mask whose lane `j` is `values[j]`.
    #[inline]
    pub fn mask_from(values: [bool; W]) -> LaneMask<W> {
        LaneMask(values.map(LaneMask::<W>::lane_bits))
    }

    /// Lane `j` of `mask`.
    #[inline]
    pub fn mask_lane(mask: LaneMask<W>, j: usize) -> bool {
        mask.0[j] != 0
    }
}

/// Per-lane truth values of [`Lanes<W>`]: each lane all ones (set) or all zeros (clear),
/// as a vector comparison leaves them, so that blends and logic are bitwise.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LaneMask<const W: usize>(pub [u64; W]);

impl<const W: usize> LaneMask<W> {
    /// A lane's bits for `value`.
    #[inline(always)]
    fn lane_bits(value: bool) -> u64 {
        0u64.wrapping_sub(u64::from(value))
    }

    #[inline(always)]
    fn zip(self, other: Self, f: impl Fn(u64, u64) -> u64) -> Self {
        LaneMask(std::array::from_fn(|j| f(self.0[j], other.0[j])))
    }
}

/// `W` environments' values of one parameter or state side by side, and back: what a
/// batch gathers into lanes before a tick and scatters after it.
pub trait Gather<const W: usize>: Sized {
    /// One environment's value.
    type One;
    /// Lane `j` holding `items[j]`.
    fn gather(items: [&Self::One; W]) -> Self;
    /// Lane `j`'s value.
    fn lane(&self, j: usize) -> Self::One;
}

impl<const W: usize> Gather<W> for Lanes<W> {
    type One = f64;
    #[inline]
    fn gather(items: [&f64; W]) -> Self {
        Lanes(items.map(|x| *x))
    }
    #[inline]
    fn lane(&self, j: usize) -> f64 {
        self.0[j]
    }
}

impl<const W: usize> Gather<W> for LaneMask<W> {
    type One = bool;
    #[inline]
    fn gather(items: [&bool; W]) -> Self {
        Lanes::mask_from(items.map(|x| *x))
    }
    #[inline]
    fn lane(&self, j: usize) -> bool {
        Lanes::mask_lane(*self, j)
    }
}

/// Arrays of gathered values (a stop's `[low, high]`, one entry per leg), entry by entry.
impl<G: Gather<W>, const W: usize, const K: usize> Gather<W> for [G; K] {
    type One = [G::One; K];
    #[inline]
    fn gather(items: [&Self::One; W]) -> Self {
        std::array::from_fn(|k| G::gather(items.map(|x| &x[k])))
    }
    #[inline]
    fn lane(&self, j: usize) -> Self::One {
        std::array::from_fn(|k| self[k].lane(j))
    }
}

/// [`Gather`] field by field for a struct generic over its [`Real`] (defaulting to
/// `f64`), every field of which is itself [`Gather`] in its lane form.
macro_rules! gather_by_field {
    ($ty:ident { $($field:ident),+ $(,)? }) => {
        impl<const W: usize> $crate::lane::Gather<W> for $ty<$crate::lane::Lanes<W>> {
            type One = $ty;
            #[inline]
            fn gather(items: [&$ty; W]) -> Self {
                Self { $($field: $crate::lane::Gather::gather(items.map(|x| &x.$field)),)+ }
            }
            #[inline]
            fn lane(&self, j: usize) -> $ty {
                $ty { $($field: $crate::lane::Gather::lane(&self.$field, j),)+ }
            }
        }
    };
}
pub(crate) use gather_by_field;

/// Whether all of `items` are the same variant of their enum: environments' laws can run
/// side by side in lanes only then.
pub fn same_variant<T>(items: &[&T]) -> bool {
    let first = std::mem::discriminant(items[0]);
    items.iter().all(|m| std::mem::discriminant(*m) == first)
}

/// The lanes of parameter `$name` of variant `$enum::$variant`, from an array of
/// references all of that variant (checked with [`same_variant`]).
macro_rules! variant_field {
    ($items:expr, $enum:ident :: $variant:ident, $name:ident) => {
        $crate::lane::Lanes($items.map(|m| match m {
            $enum::$variant(p) => p.$name,
            _ => unreachable!("every lane has the same law"),
        }))
    };
}
pub(crate) use variant_field;

macro_rules! lane_binary {
    ($trait:ident, $method:ident, $assign:ident, $assign_method:ident, $op:tt) => {
        impl<const W: usize> $trait for Lanes<W> {
            type Output = Self;
            #[inline(always)]
            fn $method(self, other: Self) -> Self {
                self.zip(other, |a, b| a $op b)
            }
        }
        impl<const W: usize> $assign for Lanes<W> {
            #[inline(always)]
            fn $assign_method(&mut self, other: Self) {
                *self = self.zip(other, |a, b| a $op b);
            }
        }
    };
}

lane_binary!(Add, add, AddAssign, add_assign, +);
lane_binary!(Sub, sub, SubAssign, sub_assign, -);
lane_binary!(Mul, mul, MulAssign, mul_assign, *);
lane_binary!(Div, div, DivAssign, div_assign, /);

impl<const W: usize> Neg for Lanes<W> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        self.map(|a| -a)
    }
}

impl<const W: usize> Zero for Lanes<W> {
    #[inline(always)]
    fn zero() -> Self {
        Lanes([0.0; W])
    }
    fn is_zero(&self) -> bool {
        self.0.iter().all(|a| *a == 0.0)
    }
}

impl<const W: usize> Default for Lanes<W> {
    /// Zero in every lane.
    fn default() -> Self {
        Self::zero()
    }
}

impl<const W: usize> One for Lanes<W> {
    #[inline(always)]
    fn one() -> Self {
        Lanes([1.0; W])
    }
}

impl<const W: usize> Real for Lanes<W> {
    type Mask = LaneMask<W>;

    #[inline(always)]
    fn splat(x: f64) -> Self {
        Lanes([x; W])
    }
    #[inline(always)]
    fn sin_cos_libm(self) -> (Self, Self) {
        let both: [(f64, f64); W] = self.0.map(f64::sin_cos);
        (Lanes(both.map(|b| b.0)), Lanes(both.map(|b| b.1)))
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        self.map(f64::sqrt)
    }
    #[inline(always)]
    fn exp_libm(self) -> Self {
        self.map(f64::exp)
    }
    #[inline(always)]
    fn exp2_integer(self) -> Self {
        self.map(f64::exp2_integer)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        self.map(f64::ln)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        self.map(f64::tanh)
    }
    #[inline(always)]
    fn powf(self, n: Self) -> Self {
        self.zip(n, f64::powf)
    }
    #[inline(always)]
    fn powi(self, n: i32) -> Self {
        self.map(|x| x.powi(n))
    }
    #[inline(always)]
    fn abs(self) -> Self {
        self.map(f64::abs)
    }
    #[inline(always)]
    fn signum(self) -> Self {
        self.map(f64::signum)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        self.zip(other, f64::max)
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        self.zip(other, f64::min)
    }
    #[inline(always)]
    fn clamp(self, lo: Self, hi: Self) -> Self {
        // The scalar clamp's comparisons (so NaN stays NaN and -0.0 is kept), as blends.
        Self::select(self.lt(lo), lo, Self::select(hi.lt(self), hi, self))
    }
    #[inline(always)]
    fn lt(self, other: Self) -> LaneMask<W> {
        self.compare(other, |a, b| a < b)
    }
    #[inline(always)]
    fn le(self, other: Self) -> LaneMask<W> {
        self.compare(other, |a, b| a <= b)
    }
    #[inline(always)]
    fn eq_mask(self, other: Self) -> LaneMask<W> {
        self.compare(other, |a, b| a == b)
    }
    #[inline(always)]
    fn select(mask: LaneMask<W>, yes: Self, no: Self) -> Self {
        // Bitwise, so that it is exact for every value (NaNs and -0.0 included).
        Lanes(std::array::from_fn(|j| {
            let m = mask.0[j];
            f64::from_bits((yes.0[j].to_bits() & m) | (no.0[j].to_bits() & !m))
        }))
    }
    #[inline(always)]
    fn and(a: LaneMask<W>, b: LaneMask<W>) -> LaneMask<W> {
        a.zip(b, |a, b| a & b)
    }
    #[inline(always)]
    fn or(a: LaneMask<W>, b: LaneMask<W>) -> LaneMask<W> {
        a.zip(b, |a, b| a | b)
    }
    #[inline(always)]
    fn not(a: LaneMask<W>) -> LaneMask<W> {
        LaneMask(a.0.map(|m| !m))
    }
    #[inline(always)]
    fn any(mask: LaneMask<W>) -> bool {
        mask.0.iter().fold(0, |a, m| a | m) != 0
    }
    #[inline(always)]
    fn mask(value: bool) -> LaneMask<W> {
        LaneMask([LaneMask::<W>::lane_bits(value); W])
    }
    #[inline(always)]
    fn select_mask(mask: LaneMask<W>, yes: LaneMask<W>, no: LaneMask<W>) -> LaneMask<W> {
        LaneMask(std::array::from_fn(|j| {
            (yes.0[j] & mask.0[j]) | (no.0[j] & !mask.0[j])
        }))
    }
}

/// Which instruction set the lane kernels run on, detected once at run time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LanePath {
    /// No vector extension beyond the x86-64 baseline (SSE2) or a non-x86 target: lanes
    /// of 4, compiled for the baseline.
    Baseline,
    /// AVX2: lanes of 4 (one 256-bit register per `f64` quantity).
    Avx2,
    /// AVX-512F: lanes of 8 (one 512-bit register per `f64` quantity).
    Avx512,
}

impl LanePath {
    /// The best path this CPU supports.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return LanePath::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return LanePath::Avx2;
            }
        }
        LanePath::Baseline
    }

    /// Environments per lane chunk on this path.
    pub fn width(self) -> usize {
        match self {
            LanePath::Baseline | LanePath::Avx2 => 4,
            LanePath::Avx512 => 8,
        }
    }

    /// The path's name, as `stance bench --physics` prints it.
    pub fn name(self) -> &'static str {
        match self {
            LanePath::Baseline => "baseline (SSE2)",
            LanePath::Avx2 => "AVX2",
            LanePath::Avx512 => "AVX-512",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ground::ContactState;
    use crate::stops::StopParams;

    #[test]
    fn clamp_is_the_same_lane_by_lane_as_alone_and_never_panics_on_nan() {
        let nan = f64::NAN;
        let cases = [
            (0.5, -1.0, 1.0),
            (-2.0, -1.0, 1.0),
            (2.0, -1.0, 1.0),
            (-0.0, 0.0, 1.0),
            (nan, -1.0, 1.0),
            (0.5, nan, 1.0),
            (0.5, -1.0, nan),
            (-2.0, nan, nan),
            (0.5, 1.0, -1.0),
        ];
        for chunk in cases.chunks(4) {
            let lane = |f: fn(&(f64, f64, f64)) -> f64| {
                Lanes::<4>(std::array::from_fn(|j| chunk.get(j).map_or(0.0, f)))
            };
            let clamped = Real::clamp(lane(|c| c.0), lane(|c| c.1), lane(|c| c.2));
            for (j, &(x, lo, hi)) in chunk.iter().enumerate() {
                let alone: f64 = Real::clamp(x, lo, hi);
                assert_eq!(
                    clamped.0[j].to_bits(),
                    alone.to_bits(),
                    "{x} in [{lo}, {hi}]"
                );
                if lo <= hi {
                    assert_eq!(alone.to_bits(), x.clamp(lo, hi).to_bits(), "f64::clamp's");
                }
            }
        }
    }

    #[test]
    fn gathering_then_taking_each_lane_gives_back_each_environment() {
        let stops: [StopParams; 4] = std::array::from_fn(|j| StopParams {
            stiffness: 1e5 + j as f64,
            hip: [-1.0 - j as f64, 1.0 + j as f64],
            ..StopParams::default()
        });
        let gathered = StopParams::<Lanes<4>>::gather(stops.each_ref());
        let mut contacts = [ContactState::default(); 4];
        contacts[2].normal_y = 0.01;
        contacts[1].friction.sliding = true;
        let states = ContactState::<Lanes<4>>::gather(contacts.each_ref());
        for j in 0..4 {
            assert_eq!(gathered.lane(j), stops[j]);
            assert_eq!(states.lane(j), contacts[j]);
        }
    }

    #[test]
    fn lanes_equal_the_scalar_operations_bit_for_bit() {
        let a = Lanes([0.3, -1.7, 1e-300, -0.0]);
        let b = Lanes([2.9, -2.0, 3e10, 5.0]);
        for j in 0..4 {
            let (x, y) = (a.0[j], b.0[j]);
            assert_eq!((a * b + a / b).0[j].to_bits(), (x * y + x / y).to_bits());
            assert_eq!(a.sin_cos().1.0[j].to_bits(), Real::sin_cos(x).1.to_bits());
            assert_eq!(a.exp().0[j].to_bits(), Real::exp(x).to_bits());
            assert_eq!(a.max(b).0[j].to_bits(), x.max(y).to_bits());
            assert_eq!(b.powf(a).0[j].to_bits(), y.powf(x).to_bits());
        }
        let k = Lanes([-1022.0, -1.0, 0.0, 1023.0]);
        assert_eq!(
            k.exp2_integer().0,
            [2f64.powi(-1022), 0.5, 1.0, 2f64.powi(1023)]
        );
        let m = a.lt(b);
        assert_eq!(m, Lanes::mask_from([true, false, true, true]));
        assert_eq!(Lanes::select(m, a, b).0, [0.3, -2.0, 1e-300, -0.0]);
        assert!(Lanes::any(m) && !Lanes::<4>::any(Lanes::<4>::mask(false)));
        let flipped = Lanes::<4>::not(m);
        assert_eq!(Lanes::select(flipped, a, b).0, [2.9, -1.7, 3e10, 5.0]);
        assert_eq!(
            Lanes::<4>::select_mask(m, Lanes::<4>::mask(true), flipped),
            Lanes::mask_from([true, true, true, true])
        );
    }
}
