//! Rigid-body dynamics of planar kinematic trees (SPEC §2, thesis eq. 2.1).
//!
//! `tau = H(q) qdd + C(q, qd)`. [`Tree::forward_dynamics`] is Featherstone's
//! articulated-body algorithm (RBDA Table 7.1), O(N); [`Tree::mass_matrix`] is the
//! composite-rigid-body algorithm (RBDA Table 6.2) and [`Tree::bias_forces`] the
//! recursive Newton–Euler algorithm (RBDA Table 5.1) with `qdd = 0`. The latter two
//! are oracles for tests and for energy reports; the simulator steps with the ABA.
//! Gravity enters as a fictitious upward acceleration of the fixed base.

use nalgebra::{SMatrix, SVector, Vector2};
use serde::{Deserialize, Serialize};

use crate::spatial::{Force, Inertia, Motion, Transform, cross_force, cross_motion};

/// A joint of a planar tree; each has one degree of freedom.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Joint {
    /// Rotation about z (rad).
    Revolute,
    /// Translation along a unit `axis` of the joint frame (m).
    Prismatic {
        /// Unit direction of travel, in the joint (= child) frame.
        axis: Vector2<f64>,
    },
}

impl Joint {
    /// Motion subspace `S` (a single column in the planar case).
    fn subspace(&self) -> Motion {
        match *self {
            Joint::Revolute => Motion::new(1.0, 0.0, 0.0),
            Joint::Prismatic { axis } => Motion::new(0.0, axis.x, axis.y),
        }
    }

    /// Joint transform `X_J(q)` from the joint frame to the child body frame.
    fn transform(&self, q: f64) -> Transform {
        match *self {
            Joint::Revolute => Transform::rotation(q),
            Joint::Prismatic { axis } => Transform::translation(axis * q),
        }
    }
}

/// A kinematic tree of `N` bodies in topological order (`parent[i] < i`).
///
/// Body `i` hangs from joint `i`; `parent[i] == None` means the fixed base.
#[derive(Clone, Debug, PartialEq)]
pub struct Tree<const N: usize> {
    /// Parent body of each body (`None` = fixed base).
    pub parent: [Option<usize>; N],
    /// Joint connecting each body to its parent.
    pub joint: [Joint; N],
    /// Fixed transform from the parent body frame to each joint frame.
    pub x_tree: [Transform; N],
    /// Spatial inertia of each body in its own frame.
    pub inertia: [Inertia; N],
    /// Extra joint-space inertia on each joint's diagonal (rotor armature, SPEC §2).
    pub armature: [f64; N],
}

/// Per-body quantities of one forward-kinematics pass.
#[derive(Clone, Copy, Debug)]
pub struct BodyKinematics<const N: usize> {
    /// `X_up[i]`: parent frame → body frame.
    pub x_up: [Transform; N],
    /// Body pose in world (base) coordinates.
    pub x_world: [Transform; N],
    /// Body spatial velocity in body coordinates.
    pub v: [Motion; N],
}

impl<const N: usize> Tree<N> {
    /// Checks topological order; called when a robot is built so the algorithms never
    /// meet a malformed tree.
    pub fn validate(&self) -> Result<(), String> {
        for (i, p) in self.parent.iter().enumerate() {
            if let Some(p) = p {
                if *p >= i {
                    return Err(format!("parent[{i}] = {p} is not < {i}"));
                }
            }
            if let Joint::Prismatic { axis } = self.joint[i] {
                if (axis.norm() - 1.0).abs() > 1e-12 {
                    return Err(format!("joint[{i}] axis is not a unit vector"));
                }
            }
        }
        Ok(())
    }

    /// Forward kinematics: transforms and body velocities.
    pub fn kinematics(&self, q: &SVector<f64, N>, qd: &SVector<f64, N>) -> BodyKinematics<N> {
        let mut k = BodyKinematics {
            x_up: [Transform::IDENTITY; N],
            x_world: [Transform::IDENTITY; N],
            v: [Motion::zeros(); N],
        };
        for i in 0..N {
            let x_up = self.joint[i].transform(q[i]).after(&self.x_tree[i]);
            let v_j = self.joint[i].subspace() * qd[i];
            k.x_up[i] = x_up;
            match self.parent[i] {
                Some(p) => {
                    k.x_world[i] = x_up.after(&k.x_world[p]);
                    k.v[i] = x_up.apply_motion(&k.v[p]) + v_j;
                }
                None => {
                    k.x_world[i] = x_up;
                    k.v[i] = v_j;
                }
            }
        }
        k
    }

    /// Kinetic energy `Σ ½ vᵢᵀ Iᵢ vᵢ` summed body by body, plus armature `½ a qd²` (J).
    pub fn kinetic_energy(&self, q: &SVector<f64, N>, qd: &SVector<f64, N>) -> f64 {
        let k = self.kinematics(q, qd);
        (0..N)
            .map(|i| {
                0.5 * k.v[i].dot(&(self.inertia[i] * k.v[i]))
                    + 0.5 * self.armature[i] * qd[i] * qd[i]
            })
            .sum()
    }

    /// Articulated-body forward dynamics: `qdd` for joint forces `tau` (RBDA Table 7.1).
    pub fn forward_dynamics(
        &self,
        q: &SVector<f64, N>,
        qd: &SVector<f64, N>,
        tau: &SVector<f64, N>,
        gravity: f64,
    ) -> SVector<f64, N> {
        let mut x_up = [Transform::IDENTITY; N];
        let mut s = [Motion::zeros(); N];
        let mut v = [Motion::zeros(); N];
        let mut c = [Motion::zeros(); N];
        let mut i_a = self.inertia;
        let mut p_a = [Force::zeros(); N];
        for i in 0..N {
            x_up[i] = self.joint[i].transform(q[i]).after(&self.x_tree[i]);
            s[i] = self.joint[i].subspace();
            let v_j = s[i] * qd[i];
            if let Some(p) = self.parent[i] {
                v[i] = x_up[i].apply_motion(&v[p]) + v_j;
                c[i] = cross_motion(&v[i], &v_j);
            } else {
                v[i] = v_j;
            }
            p_a[i] = cross_force(&v[i], &(self.inertia[i] * v[i]));
        }
        let mut u_vec = [Force::zeros(); N];
        let mut d = [0.0; N];
        let mut u = [0.0; N];
        for i in (0..N).rev() {
            u_vec[i] = i_a[i] * s[i];
            d[i] = s[i].dot(&u_vec[i]) + self.armature[i];
            u[i] = tau[i] - s[i].dot(&p_a[i]);
            if let Some(p) = self.parent[i] {
                let ia = i_a[i] - u_vec[i] * u_vec[i].transpose() / d[i];
                let pa = p_a[i] + ia * c[i] + u_vec[i] * (u[i] / d[i]);
                i_a[p] += x_up[i].inertia_to_parent(&ia);
                p_a[p] += x_up[i].transpose_apply_force(&pa);
            }
        }
        let a_base = Motion::new(0.0, 0.0, gravity);
        let mut a = [Motion::zeros(); N];
        let mut qdd = SVector::<f64, N>::zeros();
        for i in 0..N {
            let a_parent = match self.parent[i] {
                Some(p) => a[p],
                None => a_base,
            };
            let a_prime = x_up[i].apply_motion(&a_parent) + c[i];
            qdd[i] = (u[i] - u_vec[i].dot(&a_prime)) / d[i];
            a[i] = a_prime + s[i] * qdd[i];
        }
        qdd
    }

    /// Recursive Newton–Euler inverse dynamics: `tau = H qdd + C` (RBDA Table 5.1).
    pub fn inverse_dynamics(
        &self,
        q: &SVector<f64, N>,
        qd: &SVector<f64, N>,
        qdd: &SVector<f64, N>,
        gravity: f64,
    ) -> SVector<f64, N> {
        let k = self.kinematics(q, qd);
        let mut a = [Motion::zeros(); N];
        let mut f = [Force::zeros(); N];
        let a_base = Motion::new(0.0, 0.0, gravity);
        for i in 0..N {
            let s = self.joint[i].subspace();
            let v_j = s * qd[i];
            a[i] = match self.parent[i] {
                Some(p) => k.x_up[i].apply_motion(&a[p]) + s * qdd[i] + cross_motion(&k.v[i], &v_j),
                None => k.x_up[i].apply_motion(&a_base) + s * qdd[i],
            };
            let iv = self.inertia[i] * k.v[i];
            f[i] = self.inertia[i] * a[i] + cross_force(&k.v[i], &iv);
        }
        let mut tau = SVector::<f64, N>::zeros();
        for i in (0..N).rev() {
            tau[i] = self.joint[i].subspace().dot(&f[i]) + self.armature[i] * qdd[i];
            if let Some(p) = self.parent[i] {
                let fp = k.x_up[i].transpose_apply_force(&f[i]);
                f[p] += fp;
            }
        }
        tau
    }

    /// Bias forces `C(q, qd)` (Coriolis, centrifugal, gravity): RNEA with `qdd = 0`.
    pub fn bias_forces(
        &self,
        q: &SVector<f64, N>,
        qd: &SVector<f64, N>,
        gravity: f64,
    ) -> SVector<f64, N> {
        self.inverse_dynamics(q, qd, &SVector::zeros(), gravity)
    }

    /// Joint-space inertia `H(q)` by the composite-rigid-body algorithm (RBDA Table 6.2).
    pub fn mass_matrix(&self, q: &SVector<f64, N>) -> SMatrix<f64, N, N> {
        let k = self.kinematics(q, &SVector::zeros());
        let mut i_c = self.inertia;
        for i in (0..N).rev() {
            if let Some(p) = self.parent[i] {
                let ic = k.x_up[i].inertia_to_parent(&i_c[i]);
                i_c[p] += ic;
            }
        }
        let mut h = SMatrix::<f64, N, N>::zeros();
        for i in 0..N {
            let s_i = self.joint[i].subspace();
            let mut f = i_c[i] * s_i;
            h[(i, i)] = s_i.dot(&f) + self.armature[i];
            let mut j = i;
            while let Some(p) = self.parent[j] {
                f = k.x_up[j].transpose_apply_force(&f);
                j = p;
                let hij = self.joint[j].subspace().dot(&f);
                h[(i, j)] = hij;
                h[(j, i)] = hij;
            }
        }
        h
    }
}
