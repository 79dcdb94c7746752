//! Planar spatial algebra (Featherstone, RBDA §2.16).
//!
//! Motion vectors are `[ω, vx, vy]` and force vectors `[n, fx, fy]`, both expressed in
//! some body frame and referred to that frame's origin. A [`Transform`] moves such
//! vectors from a parent frame into a child frame; spatial inertias are symmetric 3×3.
//!
//! Everything is generic over the lane scalar [`Real`]: `f64` for one environment,
//! [`Lanes`](crate::lane::Lanes) for several side by side, with the same operations in
//! the same order at either type.

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::lane::Real;

/// A planar motion (velocity or acceleration) vector `[ω, vx, vy]`.
pub type Motion<T = f64> = Vector3<T>;
/// A planar force vector `[n, fx, fy]` (moment about the frame origin, then force).
pub type Force<T = f64> = Vector3<T>;
/// A planar spatial inertia (symmetric 3×3, kg·m² / kg·m / kg).
pub type Inertia<T = f64> = Matrix3<T>;

/// Pose of a child frame in its parent: rotated by `angle`, origin at `r` (parent coords).
///
/// As an operator it is Featherstone's `X` from parent to child coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound(
    serialize = "T: Real + Serialize",
    deserialize = "T: Real + Deserialize<'de>"
))]
pub struct Transform<T: Real = f64> {
    cos: T,
    sin: T,
    r: Vector2<T>,
}

impl Default for Transform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Transform {
    /// The identity transform.
    pub const IDENTITY: Self = Self {
        cos: 1.0,
        sin: 0.0,
        r: Vector2::new(0.0, 0.0),
    };

    /// Rotation angle of the child frame relative to the parent (rad).
    #[inline]
    pub fn angle(&self) -> f64 {
        self.sin.atan2(self.cos)
    }
}

impl<T: Real> Transform<T> {
    /// The identity transform at any lane type.
    #[inline(always)]
    pub fn identity() -> Self {
        Self {
            cos: T::one(),
            sin: T::zero(),
            r: Vector2::zeros(),
        }
    }

    /// A transform from its rotation's `cos` and `sin` and its origin `r`.
    #[inline(always)]
    pub(crate) fn from_parts(cos: T, sin: T, r: Vector2<T>) -> Self {
        Self { cos, sin, r }
    }

    /// Its rotation's `cos` and `sin` and its origin `r`.
    #[inline(always)]
    pub(crate) fn parts(&self) -> (T, T, Vector2<T>) {
        (self.cos, self.sin, self.r)
    }

    /// Every lane's copy of one scalar transform.
    #[inline(always)]
    pub fn splat(x: &Transform) -> Self {
        Self {
            cos: T::splat(x.cos),
            sin: T::splat(x.sin),
            r: Vector2::new(T::splat(x.r.x), T::splat(x.r.y)),
        }
    }

    /// The child frame rotated by `angle` (rad) about the parent origin.
    #[inline(always)]
    pub fn rotation(angle: T) -> Self {
        let (sin, cos) = angle.sin_cos();
        Self {
            cos,
            sin,
            r: Vector2::zeros(),
        }
    }

    /// The child frame translated to `r` (parent coordinates), not rotated.
    #[inline(always)]
    pub fn translation(r: Vector2<T>) -> Self {
        Self {
            cos: T::one(),
            sin: T::zero(),
            r,
        }
    }

    /// Child origin in parent coordinates (m).
    #[inline(always)]
    pub fn origin(&self) -> Vector2<T> {
        self.r
    }

    /// Rotates a parent-coordinate 2-vector into child coordinates (`E a`).
    #[inline(always)]
    fn rotate_in(&self, a: Vector2<T>) -> Vector2<T> {
        Vector2::new(
            self.cos * a.x + self.sin * a.y,
            -self.sin * a.x + self.cos * a.y,
        )
    }

    /// Rotates a child-coordinate 2-vector into parent coordinates (`Eᵀ a`).
    #[inline(always)]
    pub fn rotate_out(&self, a: Vector2<T>) -> Vector2<T> {
        Vector2::new(
            self.cos * a.x - self.sin * a.y,
            self.sin * a.x + self.cos * a.y,
        )
    }

    /// `self ∘ inner`: first `inner` (parent → middle), then `self` (middle → child).
    #[inline(always)]
    pub fn after(&self, inner: &Transform<T>) -> Transform<T> {
        Transform {
            cos: inner.cos * self.cos - inner.sin * self.sin,
            sin: inner.sin * self.cos + inner.cos * self.sin,
            r: inner.r + inner.rotate_out(self.r),
        }
    }

    /// `X m`: a motion vector from parent into child coordinates.
    #[inline(always)]
    pub fn apply_motion(&self, m: &Motion<T>) -> Motion<T> {
        let w = m[0];
        let v = Vector2::new(m[1] - w * self.r.y, m[2] + w * self.r.x);
        let v = self.rotate_in(v);
        Motion::new(w, v.x, v.y)
    }

    /// `X⁻¹ m`: a motion vector from child into parent coordinates.
    #[inline(always)]
    pub fn inv_apply_motion(&self, m: &Motion<T>) -> Motion<T> {
        let w = m[0];
        let v = self.rotate_out(Vector2::new(m[1], m[2]));
        Motion::new(w, v.x + w * self.r.y, v.y - w * self.r.x)
    }

    /// `Xᵀ f`: a force vector from child into parent coordinates.
    #[inline(always)]
    pub fn transpose_apply_force(&self, f: &Force<T>) -> Force<T> {
        let fa = self.rotate_out(Vector2::new(f[1], f[2]));
        Force::new(f[0] + self.r.x * fa.y - self.r.y * fa.x, fa.x, fa.y)
    }

    /// The 3×3 matrix of `X` (parent → child, motion vectors).
    #[inline(always)]
    pub fn matrix(&self) -> Matrix3<T> {
        let (c, s) = (self.cos, self.sin);
        let (rx, ry) = (self.r.x, self.r.y);
        let (zero, one) = (T::zero(), T::one());
        Matrix3::new(
            one,
            zero,
            zero,
            s * rx - c * ry,
            c,
            s,
            c * rx + s * ry,
            -s,
            c,
        )
    }

    /// `Xᵀ I X`: a child-frame inertia expressed in the parent frame.
    ///
    /// Written out for the planar `X = [[1, 0, 0], [a, c, s], [b, -s, c]]`, whose
    /// sparsity halves the work of two dense 3×3 products; `I` must be symmetric.
    #[inline(always)]
    pub fn inertia_to_parent(&self, inertia: &Inertia<T>) -> Inertia<T> {
        let (c, s) = (self.cos, self.sin);
        let a = s * self.r.x - c * self.r.y;
        let b = c * self.r.x + s * self.r.y;
        let i = inertia;
        // Y = I X, column by column.
        let y0 = [
            i[(0, 0)] + a * i[(0, 1)] + b * i[(0, 2)],
            i[(1, 0)] + a * i[(1, 1)] + b * i[(1, 2)],
            i[(2, 0)] + a * i[(2, 1)] + b * i[(2, 2)],
        ];
        let y1 = [
            c * i[(0, 1)] - s * i[(0, 2)],
            c * i[(1, 1)] - s * i[(1, 2)],
            c * i[(2, 1)] - s * i[(2, 2)],
        ];
        let y2 = [
            s * i[(0, 1)] + c * i[(0, 2)],
            s * i[(1, 1)] + c * i[(1, 2)],
            s * i[(2, 1)] + c * i[(2, 2)],
        ];
        // Z = Xᵀ Y; symmetric, so only the upper triangle is computed.
        let z00 = y0[0] + a * y0[1] + b * y0[2];
        let z01 = y1[0] + a * y1[1] + b * y1[2];
        let z02 = y2[0] + a * y2[1] + b * y2[2];
        let z11 = c * y1[1] - s * y1[2];
        let z12 = c * y2[1] - s * y2[2];
        let z22 = s * y2[1] + c * y2[2];
        Matrix3::new(z00, z01, z02, z01, z11, z12, z02, z12, z22)
    }
}

/// `I v`: the force (momentum) of inertia `i` at motion `v`. The product written out,
/// with the same operations in the same order as nalgebra's `i * v` (each row's terms
/// summed left to right), because nalgebra's generic product is not inlined into the lane
/// kernels (which then ran it with baseline instructions, through memory).
#[inline(always)]
pub fn inertia_times<T: Real>(i: &Inertia<T>, v: &Motion<T>) -> Force<T> {
    let row = |r: usize| i[(r, 0)] * v[0] + i[(r, 1)] * v[1] + i[(r, 2)] * v[2];
    Force::new(row(0), row(1), row(2))
}

/// `i - u (uᵀ d⁻¹)`: an inertia less the rank-one part a joint of stiffness `d` along
/// `u` takes up (RBDA's `I^a - U D⁻¹ Uᵀ`), given `d_inv = 1 / d`, written out as
/// nalgebra's outer product and difference compute it (see [`inertia_times`]).
#[inline(always)]
pub fn inertia_less_outer<T: Real>(i: &Inertia<T>, u: &Force<T>, d_inv: T) -> Inertia<T> {
    let scaled = [u[0] * d_inv, u[1] * d_inv, u[2] * d_inv];
    Inertia::from_fn(|r, c| i[(r, c)] - u[r] * scaled[c])
}

/// `a += b` for inertias, element by element (see [`inertia_times`]).
#[inline(always)]
pub fn add_inertia<T: Real>(a: &mut Inertia<T>, b: &Inertia<T>) {
    for (x, y) in a.iter_mut().zip(b.iter()) {
        *x += *y;
    }
}

/// Spatial inertia of a body of `mass` (kg) with centre of mass at `com` (body frame, m)
/// and rotational inertia `inertia_com` about the centre of mass (kg·m²).
#[inline]
pub fn inertia(mass: f64, com: Vector2<f64>, inertia_com: f64) -> Inertia {
    let (cx, cy) = (com.x, com.y);
    Matrix3::new(
        inertia_com + mass * (cx * cx + cy * cy),
        -mass * cy,
        mass * cx,
        -mass * cy,
        mass,
        0.0,
        mass * cx,
        0.0,
        mass,
    )
}

/// Motion cross product `v × m` (RBDA eq. 2.31, planar).
#[inline(always)]
pub fn cross_motion<T: Real>(v: &Motion<T>, m: &Motion<T>) -> Motion<T> {
    Motion::new(
        T::zero(),
        -v[0] * m[2] + v[2] * m[0],
        v[0] * m[1] - v[1] * m[0],
    )
}

/// Force cross product `v ×* f` (RBDA eq. 2.32, planar).
#[inline(always)]
pub fn cross_force<T: Real>(v: &Motion<T>, f: &Force<T>) -> Force<T> {
    Force::new(v[1] * f[2] - v[2] * f[1], -v[0] * f[2], v[0] * f[1])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Transform {
        Transform::translation(Vector2::new(0.3, -0.7)).after(&Transform::rotation(0.9))
    }

    #[test]
    fn motion_round_trips_through_inverse() {
        let x = sample();
        let m = Motion::new(1.3, -0.4, 2.2);
        let back = x.inv_apply_motion(&x.apply_motion(&m));
        assert!((back - m).norm() < 1e-14);
        assert!((x.matrix() * m - x.apply_motion(&m)).norm() < 1e-14);
    }

    #[test]
    fn power_is_frame_invariant() {
        // f_parent · m_parent == f_child · m_child with f_parent = Xᵀ f_child.
        let x = sample();
        let m_parent = Motion::new(0.7, 1.1, -0.5);
        let f_child = Force::new(-0.2, 3.0, 1.5);
        let p_child = f_child.dot(&x.apply_motion(&m_parent));
        let p_parent = x.transpose_apply_force(&f_child).dot(&m_parent);
        assert!((p_child - p_parent).abs() < 1e-13);
    }

    #[test]
    fn inertia_gives_point_mass_kinetic_energy() {
        // A point mass 2 kg at (0.5, 0) spinning at 3 rad/s about the origin: KE = ½ m (ωr)².
        let i = inertia(2.0, Vector2::new(0.5, 0.0), 0.0);
        let v = Motion::new(3.0, 0.0, 0.0);
        let ke = 0.5 * v.dot(&(i * v));
        assert!((ke - 0.5 * 2.0 * 1.5f64.powi(2)).abs() < 1e-12);
    }

    #[test]
    fn inertia_transform_matches_dense_product() {
        let x = sample();
        let i = inertia(1.7, Vector2::new(0.2, -0.4), 0.3)
            + inertia(0.4, Vector2::new(-0.1, 0.6), 0.05);
        let dense = x.matrix().transpose() * i * x.matrix();
        assert!((x.inertia_to_parent(&i) - dense).norm() < 1e-13);
    }

    #[test]
    fn written_out_products_equal_nalgebra_bit_for_bit() {
        let x = sample();
        let i = x.inertia_to_parent(&inertia(2.3, Vector2::new(0.17, -0.41), 0.031));
        let v = Motion::new(-1.7, 0.33, 2.9e-3);
        let u = Force::new(0.6, -3.1, 1.3e2);
        let d_inv = 1.0 / 0.77;
        let bits = |m: &Inertia| m.map(f64::to_bits);
        assert_eq!(
            inertia_times(&i, &v).map(f64::to_bits),
            (i * v).map(f64::to_bits)
        );
        let outer = i - u * (u.transpose() * d_inv);
        assert_eq!(bits(&inertia_less_outer(&i, &u, d_inv)), bits(&outer));
        let mut sum = i;
        add_inertia(&mut sum, &outer);
        assert_eq!(bits(&sum), bits(&(i + outer)));
    }

    #[test]
    fn cross_products_are_adjoint() {
        // (v ×* f) · m == -f · (v × m)
        let v = Motion::new(0.4, -1.0, 2.0);
        let m = Motion::new(-0.3, 0.8, 0.1);
        let f = Force::new(1.2, -0.6, 0.9);
        let lhs = cross_force(&v, &f).dot(&m);
        let rhs = -f.dot(&cross_motion(&v, &m));
        assert!((lhs - rhs).abs() < 1e-13);
    }
}
