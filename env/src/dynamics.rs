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

use crate::lane::{Lanes, Real};
use crate::spatial::{
    Force, Inertia, Motion, Transform, add_inertia, cross_force, cross_motion, inertia_less_outer,
    inertia_times,
};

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
    #[inline(always)]
    fn subspace<T: Real>(&self) -> Motion<T> {
        match *self {
            Joint::Revolute => Motion::new(T::one(), T::zero(), T::zero()),
            Joint::Prismatic { axis } => Motion::new(T::zero(), T::splat(axis.x), T::splat(axis.y)),
        }
    }

    /// `Sᵀ v` for a motion or force vector `v`, using the sparsity of `S`.
    #[inline(always)]
    fn project<T: Real>(&self, v: &Motion<T>) -> T {
        match *self {
            Joint::Revolute => v[0],
            Joint::Prismatic { axis } => T::splat(axis.x) * v[1] + T::splat(axis.y) * v[2],
        }
    }

    /// `I S` for a spatial inertia `I`.
    #[inline(always)]
    fn inertia_column<T: Real>(&self, i: &Inertia<T>) -> Force<T> {
        match *self {
            Joint::Revolute => i.column(0).into_owned(),
            Joint::Prismatic { axis } => {
                i.column(1) * T::splat(axis.x) + i.column(2) * T::splat(axis.y)
            }
        }
    }

    /// Joint transform `X_J(q)` from the joint frame to the child body frame.
    #[inline(always)]
    fn transform<T: Real>(&self, q: T) -> Transform<T> {
        match *self {
            Joint::Revolute => Transform::rotation(q),
            Joint::Prismatic { axis } => {
                Transform::translation(Vector2::new(T::splat(axis.x) * q, T::splat(axis.y) * q))
            }
        }
    }
}

/// A kinematic tree of `N` bodies in topological order (`parent[i] < i`).
///
/// Body `i` hangs from joint `i`; `parent[i] == None` means the fixed base. Built by
/// [`Tree::new`], which validates it, so the algorithms never meet a malformed tree.
///
/// The numbers (`x_tree`, inertias, armatures) are of the lane type `T`: `f64` for one
/// environment, [`Lanes`] for trees of the same structure side by side
/// ([`Tree::gather`]), whose parameters may differ lane by lane (domain randomisation).
#[derive(Clone, Debug, PartialEq)]
pub struct Tree<const N: usize, T: Real = f64> {
    parent: [Option<usize>; N],
    joint: [Joint; N],
    x_tree: [Transform<T>; N],
    /// Whether `x_tree[i]` is the identity (its product is then skipped).
    x_tree_identity: [bool; N],
    inertia: [Inertia<T>; N],
    /// Whether body `i` is massless (its bias force is then skipped).
    massless: [bool; N],
    /// Whether body `i` has children (else its articulated inertia is its own inertia).
    has_children: [bool; N],
    /// Whether body `i` is the highest-numbered child of its parent: the first of them that
    /// ABA pass 2 (leaves to root) visits, which starts the parent's articulated inertia.
    first_visited_child: [bool; N],
    armature: [T; N],
    /// Bodies 0–2 are a planar floating base: massless `px → py`, then a revolute body,
    /// all with identity `x_tree` and no armature, and every later body in body 2's subtree.
    /// [`Tree::forward_dynamics`] then treats them as one free body (RBDA §9.4), which skips
    /// two bodies of recursion.
    floating_base: bool,
}

/// Per-body quantities of one forward-kinematics pass.
#[derive(Clone, Copy, Debug)]
pub struct BodyKinematics<const N: usize, T: Real = f64> {
    /// `X_up[i]`: parent frame → body frame.
    pub x_up: [Transform<T>; N],
    /// Body pose in world (base) coordinates.
    pub x_world: [Transform<T>; N],
    /// Body spatial velocity in body coordinates.
    pub v: [Motion<T>; N],
}

impl<const N: usize> Tree<N> {
    /// A tree from per-body arrays: `parent` (`None` = fixed base), `joint`, the fixed
    /// `x_tree` from parent frame to joint frame, spatial `inertia` in the body frame, and
    /// `armature` added to each joint's diagonal of `H` (rotor inertia, SPEC §2).
    pub fn new(
        parent: [Option<usize>; N],
        joint: [Joint; N],
        x_tree: [Transform; N],
        inertia: [Inertia; N],
        armature: [f64; N],
    ) -> Result<Self, String> {
        let mut tree = Self {
            parent,
            joint,
            x_tree,
            x_tree_identity: x_tree.map(|x| x == Transform::IDENTITY),
            inertia,
            massless: inertia.map(|i| i == Inertia::zeros()),
            has_children: std::array::from_fn(|i| parent.contains(&Some(i))),
            first_visited_child: std::array::from_fn(|i| {
                parent[i].is_some() && !parent[i + 1..].contains(&parent[i])
            }),
            armature,
            floating_base: false,
        };
        tree.validate()?;
        tree.floating_base = N >= 3
            && tree.parent[..3] == [None, Some(0), Some(1)]
            && tree.joint[0] == Joint::Prismatic { axis: Vector2::x() }
            && tree.joint[1] == Joint::Prismatic { axis: Vector2::y() }
            && tree.joint[2] == Joint::Revolute
            && tree.parent[3..].iter().all(|p| p.is_some_and(|p| p >= 2))
            && tree.x_tree[..3].iter().all(|x| *x == Transform::IDENTITY)
            && tree.inertia[..2].iter().all(|i| *i == Inertia::zeros())
            && tree.armature[..3].iter().all(|a| *a == 0.0);
        Ok(tree)
    }

    /// Parent of each body.
    pub fn parent(&self) -> &[Option<usize>; N] {
        &self.parent
    }

    /// Spatial inertia of each body in its own frame.
    pub fn inertia(&self) -> &[Inertia; N] {
        &self.inertia
    }

    /// Armature of each joint.
    pub fn armature(&self) -> &[f64; N] {
        &self.armature
    }

    fn validate(&self) -> Result<(), String> {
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
}

impl<const N: usize, const W: usize> Tree<N, Lanes<W>> {
    /// `W` trees side by side, lane `j` holding `trees[j]`'s parameters; `None` unless
    /// they share one structure (parents, joints, which transforms are identities and
    /// which bodies massless, the floating-base form).
    pub fn gather(trees: [&Tree<N>; W]) -> Option<Self> {
        let first = trees[0];
        let same = trees.iter().all(|t| {
            t.parent == first.parent
                && t.joint == first.joint
                && t.x_tree_identity == first.x_tree_identity
                && t.massless == first.massless
                && t.floating_base == first.floating_base
        });
        if !same {
            return None;
        }
        let lanes = |f: &dyn Fn(&Tree<N>) -> f64| Lanes(trees.map(f));
        let x_tree = std::array::from_fn(|i| {
            Transform::from_parts(
                lanes(&|t| t.x_tree[i].parts().0),
                lanes(&|t| t.x_tree[i].parts().1),
                Vector2::new(
                    lanes(&|t| t.x_tree[i].parts().2.x),
                    lanes(&|t| t.x_tree[i].parts().2.y),
                ),
            )
        });
        let inertia =
            std::array::from_fn(|i| Inertia::from_fn(|r, c| lanes(&|t| t.inertia[i][(r, c)])));
        Some(Self {
            parent: first.parent,
            joint: first.joint,
            x_tree,
            x_tree_identity: first.x_tree_identity,
            inertia,
            massless: first.massless,
            has_children: first.has_children,
            first_visited_child: first.first_visited_child,
            armature: std::array::from_fn(|i| lanes(&|t| t.armature[i])),
            floating_base: first.floating_base,
        })
    }
}

impl<const N: usize, T: Real> Tree<N, T> {
    /// `X_up[i] = X_J(q_i) X_tree[i]`, skipping the product when `X_tree` is the identity.
    #[inline(always)]
    fn joint_to_parent(&self, i: usize, q: T) -> Transform<T> {
        let x_j = self.joint[i].transform(q);
        if self.x_tree_identity[i] {
            x_j
        } else {
            x_j.after(&self.x_tree[i])
        }
    }

    /// Forward kinematics: transforms and body velocities.
    pub fn kinematics(&self, q: &SVector<T, N>, qd: &SVector<T, N>) -> BodyKinematics<N, T> {
        let mut k = BodyKinematics {
            x_up: [Transform::identity(); N],
            x_world: [Transform::identity(); N],
            v: [Motion::zeros(); N],
        };
        for i in 0..N {
            let x_up = self.joint_to_parent(i, q[i]);
            let v_j = self.joint[i].subspace::<T>() * qd[i];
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

    /// Articulated-body forward dynamics: `qdd` for joint forces `tau` (RBDA Table 7.1),
    /// in its floating-base form (RBDA §9.4) when the tree starts with a planar floating base.
    ///
    /// Always inlined, with its passes, so that a lane kernel compiled for AVX2 or AVX-512
    /// (see [`crate::lane::LanePath`]) runs the ABA with those instructions too.
    #[inline(always)]
    pub fn forward_dynamics(
        &self,
        q: &SVector<T, N>,
        qd: &SVector<T, N>,
        tau: &SVector<T, N>,
        gravity: T,
    ) -> SVector<T, N> {
        // A fixed base takes no angle (its trees may have fewer than three bodies).
        let base_trig = if self.floating_base {
            q[2].sin_cos()
        } else {
            (T::zero(), T::one())
        };
        let no_implicit_damping = SVector::zeros();
        self.forward_dynamics_in(
            &mut AbaWorkspace::new(),
            q,
            qd,
            tau,
            &no_implicit_damping,
            gravity,
            base_trig,
        )
    }

    /// [`forward_dynamics`](Self::forward_dynamics) given `(sin, cos)` of `q[2]`, which a
    /// floating base turns by (the robots' substeps have it from their contact stage), in
    /// a workspace the caller keeps across calls (a control tick's substeps): the same
    /// result bit for bit, without computing the angle's trigonometry again or building the
    /// workspace each call. Built per call, the workspace (a few KiB at 8 lanes) was
    /// assembled on the stack and then copied into place, a tenth of a lane substep.
    ///
    /// `implicit_damping[i]` is `h·b_i`, a substep `h` times the rate `b_i = -∂τ_i/∂q̇_i`
    /// of a damper on joint `i` whose force `tau` holds at the current speed: the
    /// accelerations solve `(H + diag(h·b)) q̈ = τ − C`, so the damper acts at the
    /// end-of-substep speed `q̇ + h q̈` (linearly implicit, as an armature `h·b` would) and
    /// is stable at any `h`; the damper's force is then `τ_damper − h b q̈`. Zero for the
    /// floating base's coordinates (they take no damper).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub fn forward_dynamics_in(
        &self,
        w: &mut AbaWorkspace<N, T>,
        q: &SVector<T, N>,
        qd: &SVector<T, N>,
        tau: &SVector<T, N>,
        implicit_damping: &SVector<T, N>,
        gravity: T,
        base_trig: (T, T),
    ) -> SVector<T, N> {
        if self.floating_base {
            self.floating_base_dynamics(w, q, qd, tau, implicit_damping, gravity, base_trig)
        } else {
            self.fixed_base_dynamics(w, q, qd, tau, implicit_damping, gravity)
        }
    }

    /// The ABA with every joint in the recursion (RBDA Table 7.1).
    fn fixed_base_dynamics(
        &self,
        w: &mut AbaWorkspace<N, T>,
        q: &SVector<T, N>,
        qd: &SVector<T, N>,
        tau: &SVector<T, N>,
        implicit_damping: &SVector<T, N>,
        gravity: T,
    ) -> SVector<T, N> {
        for i in 0..N {
            self.aba_velocity(w, i, q[i], qd[i]);
        }
        for i in (0..N).rev() {
            self.aba_articulate(w, i, tau[i], implicit_damping[i]);
        }
        let a_base = Motion::new(T::zero(), T::zero(), gravity);
        let mut qdd = SVector::<T, N>::zeros();
        for i in 0..N {
            qdd[i] = self.aba_accelerate(w, i, a_base);
        }
        qdd
    }

    /// The ABA for a planar floating base (RBDA §9.4): body 2 is a free body whose
    /// coordinates are its world position `(q0, q1)` and angle `q2`; bodies 3.. are its
    /// subtree. Gravity enters as a fictitious upward acceleration, as in the fixed-base
    /// form, so all accelerations in the recursion are apparent ones (`a' = a + X a_g`).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn floating_base_dynamics(
        &self,
        w: &mut AbaWorkspace<N, T>,
        q: &SVector<T, N>,
        qd: &SVector<T, N>,
        tau: &SVector<T, N>,
        implicit_damping: &SVector<T, N>,
        gravity: T,
        (sin, cos): (T, T),
    ) -> SVector<T, N> {
        const BASE: usize = 2;
        // Body velocity in body coordinates: [phid; Rᵀ (xd, yd)].
        let v_base = Motion::new(qd[2], cos * qd[0] + sin * qd[1], -sin * qd[0] + cos * qd[1]);
        w.v[BASE] = v_base;
        w.p_a[BASE] = cross_force(&v_base, &inertia_times(&self.inertia[BASE], &v_base));
        for i in BASE + 1..N {
            self.aba_velocity(w, i, q[i], qd[i]);
        }
        for i in (BASE + 1..N).rev() {
            self.aba_articulate(w, i, tau[i], implicit_damping[i]);
        }
        // The base's generalised forces as a body-frame force: [tau2; Rᵀ (tau0, tau1)].
        let f_base = Force::new(
            tau[2],
            cos * tau[0] + sin * tau[1],
            -sin * tau[0] + cos * tau[1],
        );
        let a_apparent =
            solve_symmetric3(&self.articulated_inertia(w, BASE), &(f_base - w.p_a[BASE]));
        w.a[BASE] = a_apparent;
        // True body acceleration: remove the fictitious [0; Rᵀ (0, g)].
        let a_lin = Vector2::new(a_apparent[1] - sin * gravity, a_apparent[2] - cos * gravity);
        // d/dt (Rᵀ p_d) = a_lin  =>  p_dd = R (a_lin - phid (v_y, -v_x)).
        let omega = v_base[0];
        let rel = Vector2::new(a_lin.x - omega * v_base[2], a_lin.y + omega * v_base[1]);
        let mut qdd = SVector::<T, N>::zeros();
        qdd[0] = cos * rel.x - sin * rel.y;
        qdd[1] = sin * rel.x + cos * rel.y;
        qdd[2] = a_apparent[0];
        for i in BASE + 1..N {
            qdd[i] = self.aba_accelerate(w, i, Motion::zeros());
        }
        qdd
    }

    /// ABA pass 1 for body `i`: transform, velocity, velocity-product acceleration `c`,
    /// and bias force.
    #[inline(always)]
    fn aba_velocity(&self, w: &mut AbaWorkspace<N, T>, i: usize, q: T, qd: T) {
        w.x_up[i] = self.joint_to_parent(i, q);
        let v_j = self.joint[i].subspace::<T>() * qd;
        if let Some(p) = self.parent[i] {
            w.v[i] = w.x_up[i].apply_motion(&w.v[p]) + v_j;
            w.c[i] = cross_motion(&w.v[i], &v_j);
        } else {
            w.v[i] = v_j;
            w.c[i] = Motion::zeros();
        }
        w.p_a[i] = if self.massless[i] {
            Force::zeros()
        } else {
            cross_force(&w.v[i], &inertia_times(&self.inertia[i], &w.v[i]))
        };
    }

    /// ABA pass 2 for body `i`: articulated inertia and bias force, passed to the parent;
    /// `implicit_damping` joins the joint's armature (see `forward_dynamics_in`).
    #[inline(always)]
    fn aba_articulate(&self, w: &mut AbaWorkspace<N, T>, i: usize, tau: T, implicit_damping: T) {
        let joint = &self.joint[i];
        let i_a = self.articulated_inertia(w, i);
        w.u_vec[i] = joint.inertia_column(&i_a);
        // `D⁻¹` once per joint, multiplied where RBDA divides by `D` (five places): four
        // fewer divisions per joint (a vector division costs ~13 cycles of latency on a
        // divider that takes one every ~5), ~2 % of the biped's lane substep.
        w.d_inv[i] =
            T::one() / (joint.project(&w.u_vec[i]) + (self.armature[i] + implicit_damping));
        w.u[i] = tau - joint.project(&w.p_a[i]);
        if let Some(p) = self.parent[i] {
            let ia = inertia_less_outer(&i_a, &w.u_vec[i], w.d_inv[i]);
            let pa = w.p_a[i] + inertia_times(&ia, &w.c[i]) + w.u_vec[i] * (w.u[i] * w.d_inv[i]);
            let ia_parent = w.x_up[i].inertia_to_parent(&ia);
            if self.first_visited_child[i] {
                // I_p^A = I_p + Σ children, children added in visiting order; the first
                // sum is written in place (a copy of I_p, then an add, was a memcpy).
                w.i_a[p] = self.inertia[p].zip_map(&ia_parent, |x, y| x + y);
            } else {
                add_inertia(&mut w.i_a[p], &ia_parent);
            }
            w.p_a[p] += w.x_up[i].transpose_apply_force(&pa);
        }
    }

    /// Body `i`'s articulated inertia once pass 2 has visited its children: its own
    /// inertia for a leaf, the sum its children built otherwise (started by the first
    /// child visited, so that a reused workspace needs no reset).
    #[inline(always)]
    fn articulated_inertia(&self, w: &AbaWorkspace<N, T>, i: usize) -> Inertia<T> {
        if self.has_children[i] {
            w.i_a[i]
        } else {
            self.inertia[i]
        }
    }

    /// ABA pass 3 for body `i`: its joint acceleration, given the base's (apparent)
    /// acceleration for a root body.
    #[inline(always)]
    fn aba_accelerate(&self, w: &mut AbaWorkspace<N, T>, i: usize, a_base: Motion<T>) -> T {
        let a_parent = self.parent[i].map_or(a_base, |p| w.a[p]);
        let a_prime = w.x_up[i].apply_motion(&a_parent) + w.c[i];
        let qdd = (w.u[i] - w.u_vec[i].dot(&a_prime)) * w.d_inv[i];
        w.a[i] = a_prime + self.joint[i].subspace::<T>() * qdd;
        qdd
    }
}

impl<const N: usize> Tree<N> {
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
            let s = self.joint[i].subspace::<f64>();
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
            tau[i] = self.joint[i].subspace::<f64>().dot(&f[i]) + self.armature[i] * qdd[i];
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
            let s_i = self.joint[i].subspace::<f64>();
            let mut f = i_c[i] * s_i;
            h[(i, i)] = s_i.dot(&f) + self.armature[i];
            let mut j = i;
            while let Some(p) = self.parent[j] {
                f = k.x_up[j].transpose_apply_force(&f);
                j = p;
                let hij = self.joint[j].subspace::<f64>().dot(&f);
                h[(i, j)] = hij;
                h[(j, i)] = hij;
            }
        }
        h
    }
}

/// Per-body workspace of the ABA (RBDA symbols). Every call writes each entry it reads
/// before reading it, so one workspace serves any number of calls, on any tree of `N`
/// bodies, and carries nothing from one call to the next.
#[derive(Clone, Debug)]
pub struct AbaWorkspace<const N: usize, T: Real = f64> {
    x_up: [Transform<T>; N],
    v: [Motion<T>; N],
    c: [Motion<T>; N],
    i_a: [Inertia<T>; N],
    p_a: [Force<T>; N],
    u_vec: [Force<T>; N],
    /// `1 / D` (RBDA's `D = Sᵀ U`, plus the joint's armature).
    d_inv: [T; N],
    u: [T; N],
    a: [Motion<T>; N],
}

impl<const N: usize, T: Real> Default for AbaWorkspace<N, T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize, T: Real> AbaWorkspace<N, T> {
    /// A workspace for [`Tree::forward_dynamics_in`].
    #[inline(always)]
    pub fn new() -> Self {
        Self {
            x_up: [Transform::identity(); N],
            v: [Motion::zeros(); N],
            c: [Motion::zeros(); N],
            i_a: [Inertia::zeros(); N],
            p_a: [Force::zeros(); N],
            u_vec: [Force::zeros(); N],
            d_inv: [T::zero(); N],
            u: [T::zero(); N],
            a: [Motion::zeros(); N],
        }
    }
}

/// Solves `m x = b` for a symmetric positive-definite 3×3 `m` by its adjugate (Cramer's
/// rule): cheaper than a factorisation at this size. A singular `m` gives non-finite `x`,
/// which the task layer reports as divergence.
#[inline(always)]
fn solve_symmetric3<T: Real>(m: &Inertia<T>, b: &Force<T>) -> Motion<T> {
    let (a, b_, c) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (d, e, f) = (m[(1, 1)], m[(1, 2)], m[(2, 2)]);
    let c00 = d * f - e * e;
    let c01 = c * e - b_ * f;
    let c02 = b_ * e - c * d;
    let c11 = a * f - c * c;
    let c12 = b_ * c - a * e;
    let c22 = a * d - b_ * b_;
    let inv_det = T::one() / (a * c00 + b_ * c01 + c * c02);
    Motion::new(
        (c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv_det,
        (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv_det,
        (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv_det,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spatial::inertia;

    #[test]
    fn symmetric_solve_inverts() {
        let m = inertia(2.0, Vector2::new(0.3, -0.2), 0.1) + Inertia::identity() * 0.5;
        let b = Force::new(1.0, -2.0, 0.5);
        assert!((m * solve_symmetric3(&m, &b) - b).norm() < 1e-12);
    }

    #[test]
    fn lanes_of_differing_trees_match_each_scalar_tree_bit_for_bit() {
        use crate::model::RobotParams;
        // Four bipeds of different masses (as domain randomisation makes them), each in
        // its own state: lane j of the lane ABA is the scalar ABA of tree j, exactly.
        let trees: [Tree<7>; 4] = std::array::from_fn(|j| {
            let mut p = RobotParams::default();
            p.body.mass *= 1.0 + 0.1 * j as f64;
            p.leg.mass *= 1.0 - 0.07 * j as f64;
            p.tree::<7, 2>().unwrap()
        });
        let lanes = Tree::<7, Lanes<4>>::gather(std::array::from_fn(|j| &trees[j])).unwrap();
        let sample =
            |j: usize, k: usize, scale: f64| scale * ((1 + j) as f64 * 0.37 + k as f64).sin();
        let q: [SVector<f64, 7>; 4] =
            std::array::from_fn(|j| SVector::from_fn(|k, _| sample(j, k, 0.8)));
        let qd: [SVector<f64, 7>; 4] =
            std::array::from_fn(|j| SVector::from_fn(|k, _| sample(j, k + 7, 3.0)));
        let tau: [SVector<f64, 7>; 4] =
            std::array::from_fn(|j| SVector::from_fn(|k, _| sample(j, k + 14, 50.0)));
        let pack = |v: &[SVector<f64, 7>; 4]| {
            SVector::<Lanes<4>, 7>::from_fn(|k, _| Lanes(v.each_ref().map(|x| x[k])))
        };
        let gravity = Lanes([9.81, 9.7, 9.9, 9.81]);
        let qdd = lanes.forward_dynamics(&pack(&q), &pack(&qd), &pack(&tau), gravity);
        for j in 0..4 {
            let scalar = trees[j].forward_dynamics(&q[j], &qd[j], &tau[j], gravity.0[j]);
            for k in 0..7 {
                assert_eq!(
                    qdd[k].0[j].to_bits(),
                    scalar[k].to_bits(),
                    "lane {j}, qdd[{k}]"
                );
            }
        }
    }

    /// A hopper-like tree: sliders x, y, the body, a hip, a leg, with the given parents.
    fn sliders_body_hip_leg(parent: [Option<usize>; 5]) -> Tree<5> {
        let down = Vector2::new(0.0, -1.0);
        Tree::<5>::new(
            parent,
            [
                Joint::Prismatic { axis: Vector2::x() },
                Joint::Prismatic { axis: Vector2::y() },
                Joint::Revolute,
                Joint::Revolute,
                Joint::Prismatic { axis: down },
            ],
            [
                Transform::IDENTITY,
                Transform::IDENTITY,
                Transform::IDENTITY,
                Transform::translation(Vector2::new(0.1, -0.05)),
                Transform::IDENTITY,
            ],
            [
                Inertia::zeros(),
                Inertia::zeros(),
                inertia(5.0, Vector2::new(0.02, 0.01), 0.6),
                inertia(0.5, down * 0.15, 0.004),
                inertia(0.5, down * 0.2, 0.05),
            ],
            [0.0, 0.0, 0.0, 0.01, 0.0],
        )
        .unwrap()
    }

    #[test]
    fn a_body_outside_the_base_s_subtree_keeps_the_general_recursion() {
        // Body 4 hangs from the x slider: the free-body form would read the sliders'
        // velocities and accelerations, which it never computes.
        let tree = sliders_body_hip_leg([None, Some(0), Some(1), Some(2), Some(0)]);
        assert!(!tree.floating_base);
        assert!(sliders_body_hip_leg([None, Some(0), Some(1), Some(2), Some(2)]).floating_base);
    }

    #[test]
    fn floating_base_form_matches_the_fixed_base_recursion() {
        let tree = sliders_body_hip_leg([None, Some(0), Some(1), Some(2), Some(3)]);
        assert!(tree.floating_base);
        let q = SVector::from([0.3, 0.7, 0.4, -0.6, 0.03]);
        let qd = SVector::from([1.2, -0.5, 2.0, -3.0, 0.4]);
        let tau = SVector::from([3.0, 40.0, -2.0, 1.5, -60.0]);
        // One workspace for both forms: neither carries anything into the other.
        let mut w = AbaWorkspace::new();
        // The hip and leg dampers implicit, as the robots' stops are.
        let damping = SVector::from([0.0, 0.0, 0.0, 0.02, 0.5]);
        let trig = q[2].sin_cos();
        let fast = tree.floating_base_dynamics(&mut w, &q, &qd, &tau, &damping, 9.81, trig);
        let general = tree.fixed_base_dynamics(&mut w, &q, &qd, &tau, &damping, 9.81);
        let again = tree.floating_base_dynamics(&mut w, &q, &qd, &tau, &damping, 9.81, trig);
        assert_eq!(fast, again, "a reused workspace changed the result");
        assert!(
            (fast - general).norm() < 1e-10 * general.norm(),
            "{fast} vs {general}"
        );
    }

    #[test]
    fn implicit_damping_solves_the_mass_matrix_with_its_diagonal_added() {
        let tree = sliders_body_hip_leg([None, Some(0), Some(1), Some(2), Some(3)]);
        let q = SVector::from([0.3, 0.7, 0.4, -0.6, 0.03]);
        let qd = SVector::from([1.2, -0.5, 2.0, -3.0, 0.4]);
        let tau = SVector::from([3.0, 40.0, -2.0, 1.5, -60.0]);
        // h·b of a 1 ms step on a 20 N·m·s/rad hip damper and a 500 N·s/m leg damper: the
        // size of the stops' dampers against these joints' inertias.
        let damping = SVector::from([0.0, 0.0, 0.0, 0.02, 0.5]);
        let qdd = tree.forward_dynamics_in(
            &mut AbaWorkspace::new(),
            &q,
            &qd,
            &tau,
            &damping,
            9.81,
            q[2].sin_cos(),
        );
        let h = tree.mass_matrix(&q) + SMatrix::<f64, 5, 5>::from_diagonal(&damping);
        let expected = h
            .lu()
            .solve(&(tau - tree.bias_forces(&q, &qd, 9.81)))
            .unwrap();
        assert!(
            (qdd - expected).norm() < 1e-10 * expected.norm(),
            "{qdd} vs {expected}"
        );
        let undamped = tree.forward_dynamics(&q, &qd, &tau, 9.81);
        assert!(
            (undamped - expected).norm() > 1e-3 * expected.norm(),
            "the damping changed nothing"
        );
    }
}
