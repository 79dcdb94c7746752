//! Rigid-body dynamics cross-checks (SPEC §2): ABA against CRBA + RNEA, and kinetic
//! energy against `½ qdᵀ H qd`.

use nalgebra::SVector;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use stance_env::{Biped, Hopper, Robot, RobotParams};

fn random_vector<const N: usize>(rng: &mut Pcg64Mcg, scale: f64) -> SVector<f64, N> {
    SVector::from_fn(|_, _| rng.random_range(-scale..scale))
}

fn check_robot<const N: usize, const L: usize>(robot: &Robot<N, L>, seed: u64) {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    for _ in 0..500 {
        let q = random_vector::<N>(&mut rng, 1.0);
        let qd = random_vector::<N>(&mut rng, 3.0);
        let tau = random_vector::<N>(&mut rng, 20.0);
        let state = robot.state_at(q, qd);
        let qdd = robot.forward_dynamics(&state, &tau);
        let h = robot.mass_matrix(&state);
        let c = robot.bias_forces(&state);
        let reproduced = h * qdd + c;
        let rel = (reproduced - tau).norm() / tau.norm().max(1.0);
        assert!(rel < 1e-9, "H qdd + C misses tau by {rel:e} (relative)");
        // H is symmetric positive definite.
        assert!((h - h.transpose()).norm() < 1e-12 * h.norm());
        assert!(h.cholesky().is_some());
        // ½ qdᵀ H qd equals the kinetic energy summed body by body.
        let ke_h = 0.5 * qd.dot(&(h * qd));
        let ke_bodies = robot.tree().kinetic_energy(&q, &qd);
        assert!(
            (ke_h - ke_bodies).abs() < 1e-10 * ke_bodies.max(1.0),
            "{ke_h} vs {ke_bodies}"
        );
    }
}

#[test]
fn hopper_aba_reproduces_tau_through_crba_and_rnea() {
    check_robot(&Hopper::new(RobotParams::default()).unwrap(), 1);
}

#[test]
fn biped_aba_reproduces_tau_through_crba_and_rnea() {
    check_robot(&Biped::new(RobotParams::default()).unwrap(), 2);
}

#[test]
fn hip_armature_is_on_the_hip_diagonal() {
    let dc = Hopper::new(RobotParams::default()).unwrap();
    let mut params = RobotParams::default();
    params.actuators.mode = stance_env::actuator::ActuationMode::Ideal;
    let ideal = Hopper::new(params).unwrap();
    let state = dc.state_at(SVector::from([0.0, 0.6, 0.1, 0.2, -0.05]), SVector::zeros());
    let diff = dc.mass_matrix(&state) - ideal.mass_matrix(&state);
    let armature = 50.0f64.powi(2) * 4.1e-6;
    for i in 0..5 {
        for j in 0..5 {
            let expected = if i == 3 && j == 3 { armature } else { 0.0 };
            assert!(
                (diff[(i, j)] - expected).abs() < 1e-12,
                "H[{i},{j}] differs by {}",
                diff[(i, j)]
            );
        }
    }
}

#[test]
fn free_fall_accelerates_at_g_and_mass_matrix_sees_total_mass() {
    let robot = Hopper::new(RobotParams::default()).unwrap();
    let state = robot.state_at(SVector::from([0.0, 1.0, 0.3, -0.4, 0.02]), SVector::zeros());
    let qdd = robot.forward_dynamics(&state, &SVector::zeros());
    // No joint forces: the COM falls at g, nothing else accelerates from rest.
    let h = robot.mass_matrix(&state);
    assert!((h[(0, 0)] - 6.0).abs() < 1e-12 && (h[(1, 1)] - 6.0).abs() < 1e-12);
    // Body COM is not the robot COM, but the joint accelerations must be consistent with
    // a uniformly falling rigid assembly: all relative coordinates stay put.
    for i in 2..5 {
        assert!(qdd[i].abs() < 1e-10, "qdd[{i}] = {}", qdd[i]);
    }
    assert!((qdd[1] + 9.81).abs() < 1e-10);
}
