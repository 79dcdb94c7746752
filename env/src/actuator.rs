//! Actuation (SPEC §3, thesis ch. 4): brushed DC motors, the ball-screw leg drive with
//! its spring, the harmonic-drive hip, and the ideal-actuator mode.

use std::fmt::Display;

use serde::{Deserialize, Serialize};

use crate::error::{Result, check};
use crate::lane::{Gather, Lanes, Real, gather_by_field};
use crate::stops::StopForce;

/// Brushed DC motor (thesis §4.1.1, Table 4.1: Faulhaber 3257 024CR).
///
/// `L di/dt + R i = v - K w` (4.3), `I_m dw/dt = K i - tau_c - b_m w` (4.4).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct DcMotorParams<T = f64> {
    /// Armature resistance `R` (Ω). Default 1.63.
    pub resistance: T,
    /// Armature inductance `L` (H). Default 0.27e-3.
    pub inductance: T,
    /// Torque constant = back-EMF constant `K` (N·m/A = V·s/rad). Default 0.0385.
    pub torque_constant: T,
    /// Rotor inertia `I_m` (kg·m²). Default 4.1e-6.
    pub rotor_inertia: T,
    /// Rotor viscous friction `b_m` (N·m·s/rad). Default 8.2e-6 (gives 5900 rpm no-load at 24 V).
    pub viscous_friction: T,
    /// Supply voltage: commands saturate at `±supply_voltage` (V). Default 24.
    pub supply_voltage: T,
}

impl<T: Real> Default for DcMotorParams<T> {
    fn default() -> Self {
        Self {
            resistance: T::splat(1.63),
            inductance: T::splat(0.27e-3),
            torque_constant: T::splat(0.0385),
            rotor_inertia: T::splat(4.1e-6),
            viscous_friction: T::splat(8.2e-6),
            supply_voltage: T::splat(24.0),
        }
    }
}

gather_by_field!(DcMotorParams {
    resistance,
    inductance,
    torque_constant,
    rotor_inertia,
    viscous_friction,
    supply_voltage
});

/// The exact armature-current update of (4.3) over a fixed step `h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurrentStepper<T = f64> {
    pub(crate) h: T,
    pub(crate) tau: T,
    pub(crate) decay: T,
    pub(crate) decay_integral: T,
    pub(crate) decay_square_integral: T,
    pub(crate) resistance: T,
    pub(crate) torque_constant: T,
}

impl<T: Real> CurrentStepper<T> {
    /// Advances current `i0` under voltage `v` with rotor speed `w` held over the step.
    #[inline(always)]
    pub fn advance(&self, i0: T, v: T, w: T) -> CurrentStep<T> {
        let (h, tau) = (self.h, self.tau);
        let zero = T::zero();
        let i_ss = (v - self.torque_constant * w) / self.resistance;
        let d = i0 - i_ss;
        let integral = i_ss * h + d * self.decay_integral;
        let square_integral = i_ss * i_ss * h
            + T::splat(2.0) * i_ss * d * self.decay_integral
            + d * d * self.decay_square_integral;
        let end = i_ss + d * self.decay;
        // i(t) is monotonic, so it changes sign at most once, at t* where i(t*) = 0.
        let positive = T::and(zero.le(i0), zero.le(end));
        let negative = T::and(i0.le(zero), end.le(zero));
        let crossed = if T::any(T::not(T::or(positive, negative))) {
            let t_star = tau * (d / -i_ss).ln();
            let head = i_ss * t_star + d * tau * (T::one() - (-t_star / tau).exp());
            T::select(zero.lt(i0), head, integral - head)
        } else {
            zero
        };
        let positive_integral = T::select(positive, integral, T::select(negative, zero, crossed));
        CurrentStep {
            end,
            integral,
            square_integral,
            positive_integral,
        }
    }
}

/// Exact integrals of the armature current over one substep (see [`DcMotorParams::advance_current`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CurrentStep<T = f64> {
    /// Current at the end of the substep (A).
    pub end: T,
    /// `∫ i dt` (A·s).
    pub integral: T,
    /// `∫ i² dt` (A²·s).
    pub square_integral: T,
    /// `∫ max(i, 0) dt` (A·s).
    pub positive_integral: T,
}

gather_by_field!(CurrentStepper {
    h,
    tau,
    decay,
    decay_integral,
    decay_square_integral,
    resistance,
    torque_constant
});

impl<T: Real> CurrentStep<T> {
    /// `∫ |i| dt` (A·s).
    #[inline(always)]
    pub fn abs_integral(&self) -> T {
        T::splat(2.0) * self.positive_integral - self.integral
    }

    /// `∫ max(v i, 0) dt` for a constant voltage `v` (J).
    #[inline(always)]
    pub fn positive_power_integral(&self, v: T) -> T {
        T::select(
            T::zero().le(v),
            v * self.positive_integral,
            v * (self.integral - self.positive_integral),
        )
    }
}

impl DcMotorParams {
    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        check::positive(check::Field(&field, "resistance"), self.resistance)?;
        check::positive(check::Field(&field, "inductance"), self.inductance)?;
        check::positive(
            check::Field(&field, "torque_constant"),
            self.torque_constant,
        )?;
        check::positive(check::Field(&field, "rotor_inertia"), self.rotor_inertia)?;
        check::non_negative(
            check::Field(&field, "viscous_friction"),
            self.viscous_friction,
        )?;
        check::positive(check::Field(&field, "supply_voltage"), self.supply_voltage)
    }

    /// Clamps a voltage command to the supply.
    pub fn saturate(&self, voltage: f64) -> f64 {
        voltage.clamp(-self.supply_voltage, self.supply_voltage)
    }

    /// Electrical time constant `L / R` (s).
    pub fn electrical_time_constant(&self) -> f64 {
        self.inductance / self.resistance
    }

    /// Advances the current by `h` under voltage `v` with rotor speed `w` held: the exact
    /// solution of (4.3), `i(t) = i_ss + (i0 - i_ss) e^{-t R/L}`, stable at any step.
    pub fn advance_current(&self, i0: f64, v: f64, w: f64, h: f64) -> CurrentStep {
        self.current_stepper(h).advance(i0, v, w)
    }

    /// The exact current update for a fixed step `h`, with its exponentials precomputed.
    pub fn current_stepper(&self, h: f64) -> CurrentStepper {
        let tau = self.electrical_time_constant();
        let a = (-h / tau).exp();
        CurrentStepper {
            h,
            tau,
            decay: a,
            decay_integral: tau * (1.0 - a),
            decay_square_integral: 0.5 * tau * (1.0 - a * a),
            resistance: self.resistance,
            torque_constant: self.torque_constant,
        }
    }

    /// No-load speed at voltage `v`: `K v / (K² + R b_m)` (rad/s).
    pub fn no_load_speed(&self, v: f64) -> f64 {
        let k = self.torque_constant;
        k * v / (k * k + self.resistance * self.viscous_friction)
    }

    /// Stall torque at voltage `v`: `K v / R` (N·m).
    pub fn stall_torque(&self, v: f64) -> f64 {
        self.torque_constant * v / self.resistance
    }
}

/// A lossy transmission (ball screw or harmonic drive) with efficiency `e`.
///
/// The torque the load sees is the ideal torque times `η(P)`, with `P` the power the
/// motor side delivers to the load: `η = e` when driving (`P > 0`, (4.15)) and `1/e`
/// when back-driven ((4.16)). **[decided]** The two are blended through the sigmoid
/// `t = x / sqrt(1 + x²)`, `x = P / P_blend`: `η = 1 - (1 - e) t` for `t >= 0` and
/// `η = 1 - (1/e - 1) t` below, so the ODE stays Lipschitz, `η = 1` at `P = 0`, and the
/// loss `(1 - η)·P` is never negative.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct TransmissionEfficiency<T = f64> {
    /// Efficiency `e` in (0, 1]. Default 0.9.
    pub efficiency: T,
    /// Power scale of the driving/back-driven blend (W). Default 0.05.
    pub blend_power: T,
}

impl<T: Real> Default for TransmissionEfficiency<T> {
    fn default() -> Self {
        Self {
            efficiency: T::splat(0.9),
            blend_power: T::splat(0.05),
        }
    }
}

impl TransmissionEfficiency {
    fn validate(&self, field: impl Display) -> Result<()> {
        check::within(
            check::Field(&field, "efficiency"),
            self.efficiency,
            1e-3,
            1.0,
        )?;
        check::positive(check::Field(&field, "blend_power"), self.blend_power)
    }
}

impl<T: Real> TransmissionEfficiency<T> {
    /// Output/ideal factor `η` for motor-side power `power` delivered to the load (W).
    #[inline(always)]
    pub fn factor(&self, power: T) -> T {
        self.blend().factor(power)
    }

    /// The blend's slopes, computed once (see [`EfficiencyBlend`]).
    #[inline(always)]
    pub fn blend(&self) -> EfficiencyBlend<T> {
        let one = T::one();
        EfficiencyBlend {
            driving_slope: one - self.efficiency,
            back_driven_slope: one / self.efficiency - one,
            blend_power: self.blend_power,
        }
    }
}

/// A [`TransmissionEfficiency`]'s blend with its slopes `1 - e` (driving) and `1/e - 1`
/// (back-driven) computed: they depend on the parameters alone, and a substep would
/// otherwise divide for them at every use.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EfficiencyBlend<T = f64> {
    driving_slope: T,
    back_driven_slope: T,
    blend_power: T,
}

impl<T: Real> EfficiencyBlend<T> {
    /// `η` for motor-side power `power` (W) ([`TransmissionEfficiency::factor`]).
    #[inline(always)]
    pub fn factor(&self, power: T) -> T {
        self.factor_over(power, self.blend_power)
    }

    /// `η` blended over the power scale `scale` (W, at least `blend_power`) instead.
    #[inline(always)]
    fn factor_over(&self, power: T, scale: T) -> T {
        let one = T::one();
        let x = power / scale;
        let t = x / (one + x * x).sqrt();
        let slope = T::select(T::zero().le(t), self.driving_slope, self.back_driven_slope);
        one - slope * t
    }
}

gather_by_field!(EfficiencyBlend {
    driving_slope,
    back_driven_slope,
    blend_power
});

gather_by_field!(TransmissionEfficiency {
    efficiency,
    blend_power
});

/// Ball screw of the leg drive (thesis §4.2, eqs. 4.15–4.16): nut travel `s = rho θ_m`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct BallScrewParams<T = f64> {
    /// Screw lead (m per revolution). Default 4e-3.
    pub lead: T,
    /// Driving / back-driving efficiency.
    pub efficiency: TransmissionEfficiency<T>,
}

impl<T: Real> Default for BallScrewParams<T> {
    fn default() -> Self {
        Self {
            lead: T::splat(4e-3),
            efficiency: TransmissionEfficiency::default(),
        }
    }
}

impl<T: Real> BallScrewParams<T> {
    /// `rho = lead / 2π` (m/rad).
    #[inline(always)]
    pub fn rho(&self) -> T {
        self.lead / T::splat(std::f64::consts::TAU)
    }
}

gather_by_field!(BallScrewParams { lead, efficiency });

/// Harmonic drive of the hip (thesis §4.2–4.3): joint speed = rotor speed / `ratio`.
///
/// **[decided]** The driving/back-driven blend of the hip spans at least a joint-speed band
/// `±blend_speed`: `x = P / max(P_blend, |τ_ideal| ω_band)`. The blend acts on the joint as a
/// viscous term of slope up to `|τ_ideal| (1/e − 1) / ω_band` at zero speed, applied
/// explicitly; over a power band alone that slope grows as `τ_ideal²` and a motor stalled in
/// its stop sits beyond the explicit step's stability limit (the joint speed changed sign on
/// every substep). The joint's effective inertia is at least the rotor's armature
/// `N_h² I_m`, so the step is monotone (no sign change from the blend) while
/// `h τ_stall (1/e − 1) / (ω_band N_h² I_m) ≤ 1/2`; for the default motor at the default
/// 0.1 ms substep (`τ_stall = N_h K V/R ≈ 28 N·m`) that asks `ω_band ≥ 0.06 rad/s`. Hip
/// swing speeds are rad/s, so the band leaves running efficiencies unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct GearParams<T = f64> {
    /// Gear ratio `N_h`. Default 50.
    pub ratio: T,
    /// Driving / back-driving efficiency (default 0.9).
    pub efficiency: TransmissionEfficiency<T>,
    /// Joint-speed band of the driving/back-driven blend `ω_band` (rad/s). Default 0.1.
    pub blend_speed: T,
}

impl<T: Real> Default for GearParams<T> {
    fn default() -> Self {
        Self {
            ratio: T::splat(50.0),
            efficiency: TransmissionEfficiency::default(),
            blend_speed: T::splat(0.1),
        }
    }
}

gather_by_field!(GearParams {
    ratio,
    efficiency,
    blend_speed
});

impl<T: Real> GearParams<T> {
    /// Joint torque (N·m) from motor torque `motor_torque` at joint speed `joint_speed`,
    /// `blend` being this gear's efficiency blend.
    #[inline(always)]
    pub fn joint_torque(&self, blend: &EfficiencyBlend<T>, motor_torque: T, joint_speed: T) -> T {
        let ideal = self.ratio * motor_torque;
        let scale = blend.blend_power.max(ideal.abs() * self.blend_speed);
        ideal * blend.factor_over(ideal * joint_speed, scale)
    }
}

/// What the hip motor did over one substep (thesis (4.3), through the harmonic drive).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HipMotorStep<T = f64> {
    /// Voltage held over the substep (V).
    pub voltage: T,
    /// Rotor speed `w = N_h θ̇` at the predicted mid-step joint speed (rad/s).
    pub rotor_speed: T,
    /// Armature current and its integrals.
    pub current: CurrentStep<T>,
    /// Ideal gear torque `N_h K ī` (N·m), `ī` the mean current over the substep.
    pub ideal_torque: T,
    /// Joint torque through the gear, `η N_h K ī` (N·m).
    pub joint_torque: T,
    /// Rotor viscous friction reflected to the joint, `-N_h² b_m θ̇` (N·m).
    pub viscous_torque: T,
}

/// What the leg motor and ball screw did over one substep (thesis (4.3)–(4.4), (4.15)).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LegMotorStep<T = f64> {
    /// Voltage held over the substep (V).
    pub voltage: T,
    /// Rotor speed at the start of the substep (rad/s).
    pub rotor_speed: T,
    /// Rotor speed at the end of the substep (rad/s).
    pub rotor_speed_next: T,
    /// Mid-step armature current `(i + i') / 2` (A).
    pub current_mid: T,
    /// Armature current at the end of the substep (A).
    pub current_next: T,
    /// Screw counter torque on the rotor (N·m).
    pub counter_torque: T,
    /// The nut stop's damping force on the nut over the substep (N): at the mid-step
    /// nut speed `ρ w̄` where the stop acts unclipped (it is implicit), else the clipped
    /// stop's damping part.
    pub nut_stop_damping: T,
}

impl<T: Real> LegMotorStep<T> {
    /// Mid-step rotor speed (rad/s).
    #[inline(always)]
    pub fn rotor_speed_mid(&self) -> T {
        T::splat(0.5) * (self.rotor_speed + self.rotor_speed_next)
    }
}

/// What a DC drivetrain's substep computes from the parameters alone, computed once per
/// robot: the screw ratio, both transmissions' efficiency blends and the leg motor's
/// midpoint-rule coefficients. The same operations on the same parameters, so the same
/// bits as computing them at every use, which took ~8 vector divisions per leg and
/// substep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveConstants<T = f64> {
    /// The screw's `rho = lead / 2π` (m/rad).
    pub rho: T,
    /// The hip gear's efficiency blend.
    gear: EfficiencyBlend<T>,
    /// The ball screw's efficiency blend.
    screw: EfficiencyBlend<T>,
    /// `2 L / h` and `2 I_m / h` of the leg motor ([`ActuatorParams::predict_leg`]).
    leg_a: T,
    leg_c: T,
    /// The diagonal `2L/h + R`, `2 I_m/h + b_m` of the leg motor's midpoint system and
    /// its determinant.
    leg_d_i: T,
    leg_d_w: T,
    leg_det: T,
}

impl<T: Real> DriveConstants<T> {
    /// The constants of actuators `a` at substep `h` (s).
    pub fn new(a: &ActuatorParams<T>, h: T) -> Self {
        let m = &a.leg_motor;
        let two = T::splat(2.0);
        let (leg_a, leg_c) = (two * m.inductance / h, two * m.rotor_inertia / h);
        let (d_i, d_w) = (leg_a + m.resistance, leg_c + m.viscous_friction);
        let k = m.torque_constant;
        Self {
            rho: a.leg_screw.rho(),
            gear: a.hip_gear.efficiency.blend(),
            screw: a.leg_screw.efficiency.blend(),
            leg_a,
            leg_c,
            leg_d_i: d_i,
            leg_d_w: d_w,
            leg_det: d_i * d_w + k * k,
        }
    }

    /// Counter torque on the rotor (N·m) when the nut pushes the leg's series element with
    /// force `force` (N, along the leg axis) at nut speed `nut_speed` (m/s), through the
    /// screw (4.15)–(4.16).
    #[inline(always)]
    pub fn counter_torque(&self, force: T, nut_speed: T) -> T {
        self.rho * force / self.screw_factor(force, nut_speed)
    }

    /// The screw's factor `η` (4.15)–(4.16) for force `force` (N) at nut speed `nut_speed`.
    #[inline(always)]
    pub fn screw_factor(&self, force: T, nut_speed: T) -> T {
        self.screw.factor(force * nut_speed)
    }
}

gather_by_field!(DriveConstants {
    rho,
    gear,
    screw,
    leg_a,
    leg_c,
    leg_d_i,
    leg_d_w,
    leg_det
});

impl<T: Real> ActuatorParams<T> {
    /// Advances hip motor current `i0` over `h` at voltage `v`, its back-EMF held at the
    /// predicted mid-step joint speed `joint_speed_mid` (the rotor is armature in the body
    /// tree, so its speed is only known after the step; predicting the mid-step value keeps
    /// the motor's electromechanical work equal to the joint's to `O(h²)`). `joint_speed`
    /// is the speed at the start, for the rotor's viscous torque; `stepper` is the hip
    /// motor's exact current update for `h`, `constants` the drivetrain's for `h`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub fn advance_hip(
        &self,
        stepper: &CurrentStepper<T>,
        constants: &DriveConstants<T>,
        i0: T,
        v: T,
        joint_speed: T,
        joint_speed_mid: T,
        h: T,
    ) -> HipMotorStep<T> {
        let m = &self.hip_motor;
        let n = self.hip_gear.ratio;
        let w = n * joint_speed_mid;
        let current = stepper.advance(i0, v, w);
        let motor_torque = m.torque_constant * current.integral / h;
        HipMotorStep {
            voltage: v,
            rotor_speed: w,
            current,
            ideal_torque: n * motor_torque,
            joint_torque: self.hip_gear.joint_torque(
                &constants.gear,
                motor_torque,
                joint_speed_mid,
            ),
            viscous_torque: -n * n * m.viscous_friction * joint_speed,
        }
    }

    /// Starts the leg motor's substep: its current `i0` and rotor speed `w0` advance
    /// together over the substep `h` that `constants` were made for, by the implicit
    /// midpoint rule on (4.3)–(4.4),
    /// `L (i' - i)/h = v - R ī - K w̄`,
    /// `I_m (w' - w)/h = K ī - tau_c - b_m w̄ + rho F_stop` (bars: mid-step values), with the
    /// screw's counter torque `tau_c = rho F / η` for the series force `F` on the leg and
    /// the nut stop `nut_stop`: its spring held, its damper (where it acts unclipped) at
    /// the mid-step nut speed, `-b rho w̄`, in the rotor's row with `b_m` — explicit, it
    /// was unstable on the rotor's small inertia at its largest damping and a 1 ms substep.
    ///
    /// `F` is left open: it holds the leg's damper, which is implicit across the screw
    /// (its force depends on the substep's leg acceleration, known only after the rigid
    /// bodies'), and the solve is linear in it once the screw's factor `η` is held at its
    /// value for `explicit_series_force` (N) at the start nut speed `nut_speed` (m/s).
    /// [`LegMotorPrediction::finish`] closes it. A-stable, and its energy balance is exact:
    /// `v ī h = Δ(½ L i²) + R ī² h + K ī w̄ h` and `K ī w̄ h = Δ(½ I_m w²) + (tau_c - rho
    /// F_stop + b_m w̄) w̄ h`, so the ledger meters the motor with no integration error, and
    /// the implicit nut-stop damper's loss `b rho² w̄² h` is never negative.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub fn predict_leg(
        &self,
        constants: &DriveConstants<T>,
        i0: T,
        v: T,
        w0: T,
        explicit_series_force: T,
        nut_speed: T,
        nut_stop: &StopForce<T>,
    ) -> LegMotorPrediction<T> {
        let m = &self.leg_motor;
        let rho = constants.rho;
        let screw_factor = constants.screw_factor(explicit_series_force, nut_speed);
        // The stop's force less its damper where that is implicit (`rate` = b there, 0
        // elsewhere): `force + b·ṡ` is its spring.
        let held = nut_stop.force + nut_stop.rate * nut_speed;
        // The damper on the rotor, `b rho²` (N·m·s/rad), joins `b_m`: zero while the stop
        // is clear, which leaves `d_w` and `det` as computed once per robot.
        let implicit = rho * rho * nut_stop.rate;
        let (a, c, k) = (constants.leg_a, constants.leg_c, m.torque_constant);
        // (a + R) ī + K w̄ = v + a i0;
        // -K ī + (c + b_m + b rho²) w̄ = c w0 + rho held - rho F / η.
        let (rhs_i, rhs_w) = (v + a * i0, c * w0 + rho * held);
        let d_i = constants.leg_d_i;
        let d_w = constants.leg_d_w + implicit;
        let det = constants.leg_det + d_i * implicit;
        // The counter torque per newton of series force, `rho / η`, through the solve.
        let torque_per_force = rho / screw_factor;
        LegMotorPrediction {
            voltage: v,
            rotor_speed: w0,
            current: i0,
            nut_speed,
            nut_stop_damping: nut_stop.damping,
            nut_stop_rate: nut_stop.rate,
            rho,
            torque_per_force,
            current_mid_free: (rhs_i * d_w - k * rhs_w) / det,
            speed_mid_free: (d_i * rhs_w + k * rhs_i) / det,
            current_per_force: k * torque_per_force / det,
            speed_per_force: -(d_i * torque_per_force) / det,
        }
    }
}

/// The leg motor's substep with the series force still open ([`ActuatorParams::predict_leg`]):
/// the mid-step current and rotor speed without it, and their change per newton of it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LegMotorPrediction<T = f64> {
    voltage: T,
    rotor_speed: T,
    current: T,
    nut_speed: T,
    nut_stop_damping: T,
    nut_stop_rate: T,
    rho: T,
    /// `rho / η` (m): counter torque on the rotor per newton of series force.
    torque_per_force: T,
    current_mid_free: T,
    speed_mid_free: T,
    current_per_force: T,
    speed_per_force: T,
}

impl<T: Real> LegMotorPrediction<T> {
    /// The nut's end-of-substep speed under series force `series_force` (N) on the leg.
    #[inline(always)]
    pub fn nut_speed_next(&self, series_force: T) -> T {
        let speed_mid = self.speed_mid_free + self.speed_per_force * series_force;
        self.rho * (T::splat(2.0) * speed_mid - self.rotor_speed)
    }

    /// How much the nut's end speed falls per newton of series force (m/s/N, `> 0`).
    #[inline(always)]
    pub fn nut_compliance(&self) -> T {
        -(T::splat(2.0) * self.rho * self.speed_per_force)
    }

    /// The substep closed with the series force `series_force` (N) the leg took.
    #[inline(always)]
    pub fn finish(&self, series_force: T) -> LegMotorStep<T> {
        let two = T::splat(2.0);
        let current_mid = self.current_mid_free + self.current_per_force * series_force;
        let speed_mid = self.speed_mid_free + self.speed_per_force * series_force;
        LegMotorStep {
            voltage: self.voltage,
            rotor_speed: self.rotor_speed,
            rotor_speed_next: two * speed_mid - self.rotor_speed,
            current_mid,
            current_next: two * current_mid - self.current,
            counter_torque: self.torque_per_force * series_force,
            // `-b ṡ` becomes `-b rho w̄` where implicit.
            nut_stop_damping: self.nut_stop_damping
                + self.nut_stop_rate * (self.nut_speed - self.rho * speed_mid),
        }
    }
}

/// Forces of one leg's spring and damper (SPEC §3.2), on the leg along its axis (N).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LegSpringForce<T = f64> {
    /// Damper, `-b_l (l̇ - ṡ)`: at the start-of-substep speeds until the substep's leg
    /// acceleration is known, then as it acted ([`LegSpringParams::implicit_damper`]).
    pub damper: T,
    /// Series spring between nut and leg, `-k_series (l - s)`.
    pub elastic: T,
    /// Series element (spring + damper) between nut and leg, `elastic + damper`.
    pub series: T,
    /// Parallel spring from hip to leg, `-k_parallel l`.
    pub parallel: T,
}

/// The leg damper's force over a substep, `held - implicit · l̈` (N), `l̈` the leg's
/// acceleration ([`LegSpringParams::implicit_damper`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImplicitDamper<T = f64> {
    /// The force at the start-of-substep leg speed (N).
    pub held: T,
    /// `h` times the effective damping (N·s²/m): the leg's implicit joint damping.
    pub implicit: T,
}

impl<T: Real> ImplicitDamper<T> {
    /// The force once the leg's acceleration `legdd` (m/s²) is known (N).
    #[inline(always)]
    pub fn force(&self, legdd: T) -> T {
        self.held - self.implicit * legdd
    }
}

/// How the leg spring is arranged (SPEC §3.2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LegConfiguration {
    /// Configuration 1 (thesis Fig. 2.3): the whole spring in series between nut and leg.
    #[default]
    Series,
    /// Configuration 2 (thesis §6.4, Fig. 6.13): half the stiffness in parallel from hip to
    /// leg, half in series to the nut.
    SeriesParallel,
}

/// The leg spring and its damper (SPEC §3.2).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct LegSpringParams<T = f64> {
    /// Total leg stiffness `k_s` (N/m). Default 2000.
    pub stiffness: T,
    /// Damper in parallel with the series spring, nut to leg, `b_l` (N·s/m). Default 5.
    pub damping: T,
    /// Spring arrangement. Default configuration 1.
    pub configuration: LegConfiguration,
}

impl<T: Real> Default for LegSpringParams<T> {
    fn default() -> Self {
        Self {
            stiffness: T::splat(2000.0),
            damping: T::splat(5.0),
            configuration: LegConfiguration::Series,
        }
    }
}

impl<const W: usize> LegSpringParams<Lanes<W>> {
    /// `W` environments' leg springs side by side; `None` unless all are arranged alike.
    pub fn gather(springs: [&LegSpringParams; W]) -> Option<Self> {
        let configuration = springs[0].configuration;
        springs
            .iter()
            .all(|s| s.configuration == configuration)
            .then(|| Self {
                stiffness: Lanes(springs.map(|s| s.stiffness)),
                damping: Lanes(springs.map(|s| s.damping)),
                configuration,
            })
    }
}

impl<T: Real> LegSpringParams<T> {
    /// Spring and damper forces at leg extension `leg` (m, speed `legd`) with the nut at
    /// `s` (m, speed `sd`).
    #[inline(always)]
    pub fn forces(&self, leg: T, legd: T, s: T, sd: T) -> LegSpringForce<T> {
        let (k_series, k_parallel) = self.split();
        let damper = -self.damping * (legd - sd);
        let elastic = -k_series * (leg - s);
        LegSpringForce {
            damper,
            elastic,
            series: elastic + damper,
            parallel: -(k_parallel * leg),
        }
    }

    /// The damper implicit at the substep's end speeds, `F = -b_l (l̇' - ṡ')`, for a leg at
    /// speed `legd` whose nut ends the substep at `nut_speed_next - nut_compliance F`
    /// ([`LegMotorPrediction`]; 0 and 0 without a nut): solved for `F`, a damper
    /// `b_l / (1 + b_l c)` on the leg against the nut's predicted speed, which the rigid
    /// bodies' solve takes as an implicit joint damper. Explicit, it was unstable on the
    /// leg's small mass from `h b_l / m` ≈ 2 (`b_l` = 1e4 diverged in the first substep).
    #[inline(always)]
    pub fn implicit_damper(
        &self,
        legd: T,
        nut_speed_next: T,
        nut_compliance: T,
        h: T,
    ) -> ImplicitDamper<T> {
        let rate = self.damping / (T::one() + self.damping * nut_compliance);
        ImplicitDamper {
            held: -(rate * (legd - nut_speed_next)),
            implicit: h * rate,
        }
    }

    /// `(series, parallel)` stiffnesses (N/m).
    #[inline(always)]
    pub fn split(&self) -> (T, T) {
        match self.configuration {
            LegConfiguration::Series => (self.stiffness, T::zero()),
            LegConfiguration::SeriesParallel => {
                let half = T::splat(0.5) * self.stiffness;
                (half, half)
            }
        }
    }
}

/// Whether joints are driven by DC motors through their transmissions or by ideal force sources.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActuationMode {
    /// Voltages to brushed DC motors (SPEC §3.1–3.3).
    #[default]
    DcMotor,
    /// Joint efforts directly (SPEC §3.4): energy is mechanical only.
    Ideal,
}

/// Everything that drives the joints.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[serde(bound(deserialize = "T: Real + Deserialize<'de>"))]
pub struct ActuatorParams<T = f64> {
    /// DC motors or ideal efforts.
    pub mode: ActuationMode,
    /// Hip motor (default: Faulhaber 3257 024CR).
    pub hip_motor: DcMotorParams<T>,
    /// Leg motor (default: Faulhaber 3257 024CR).
    pub leg_motor: DcMotorParams<T>,
    /// Hip harmonic drive.
    pub hip_gear: GearParams<T>,
    /// Leg ball screw.
    pub leg_screw: BallScrewParams<T>,
    /// Ideal mode: hip torque at action ±1 (N·m). Default 20.
    pub ideal_hip_torque: T,
    /// Ideal mode: leg force at action ±1 (N). Default 300.
    pub ideal_leg_force: T,
}

impl<T: Real> Default for ActuatorParams<T> {
    fn default() -> Self {
        Self {
            mode: ActuationMode::DcMotor,
            hip_motor: DcMotorParams::default(),
            leg_motor: DcMotorParams::default(),
            hip_gear: GearParams::default(),
            leg_screw: BallScrewParams::default(),
            ideal_hip_torque: T::splat(20.0),
            ideal_leg_force: T::splat(300.0),
        }
    }
}

impl<const W: usize> ActuatorParams<Lanes<W>> {
    /// `W` environments' actuators side by side; `None` unless all are in one mode.
    pub fn gather(actuators: [&ActuatorParams; W]) -> Option<Self> {
        let mode = actuators[0].mode;
        actuators.iter().all(|a| a.mode == mode).then(|| Self {
            mode,
            hip_motor: DcMotorParams::gather(actuators.map(|a| &a.hip_motor)),
            leg_motor: DcMotorParams::gather(actuators.map(|a| &a.leg_motor)),
            hip_gear: GearParams::gather(actuators.map(|a| &a.hip_gear)),
            leg_screw: BallScrewParams::gather(actuators.map(|a| &a.leg_screw)),
            ideal_hip_torque: Lanes(actuators.map(|a| a.ideal_hip_torque)),
            ideal_leg_force: Lanes(actuators.map(|a| a.ideal_leg_force)),
        })
    }
}

impl ActuatorParams {
    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        self.hip_motor.validate(check::Field(&field, "hip_motor"))?;
        self.leg_motor.validate(check::Field(&field, "leg_motor"))?;
        check::positive(check::Field(&field, "hip_gear.ratio"), self.hip_gear.ratio)?;
        check::non_negative(
            check::Field(&field, "hip_gear.blend_speed"),
            self.hip_gear.blend_speed,
        )?;
        self.hip_gear
            .efficiency
            .validate(check::Field(&field, "hip_gear.efficiency"))?;
        check::positive(check::Field(&field, "leg_screw.lead"), self.leg_screw.lead)?;
        self.leg_screw
            .efficiency
            .validate(check::Field(&field, "leg_screw.efficiency"))?;
        check::positive(
            check::Field(&field, "ideal_hip_torque"),
            self.ideal_hip_torque,
        )?;
        check::positive(
            check::Field(&field, "ideal_leg_force"),
            self.ideal_leg_force,
        )
    }
}

impl LegSpringParams {
    pub(crate) fn validate(&self, field: impl Display) -> Result<()> {
        check::positive(check::Field(&field, "stiffness"), self.stiffness)?;
        check::non_negative(check::Field(&field, "damping"), self.damping)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn current_integrals_match_fine_quadrature() {
        let m = DcMotorParams::default();
        for &(i0, v, w) in &[(2.0, -24.0, 100.0), (-3.0, 24.0, 0.0), (0.5, 3.0, 10.0)] {
            let h = 1e-3;
            let step = m.advance_current(i0, v, w, h);
            let n = 200_000;
            let dt = h / n as f64;
            let (mut i, mut int, mut sq, mut pos) = (i0, 0.0, 0.0, 0.0);
            for _ in 0..n {
                let next = m.advance_current(i, v, w, dt).end;
                let mid = 0.5 * (i + next);
                int += mid * dt;
                sq += mid * mid * dt;
                pos += mid.max(0.0) * dt;
                i = next;
            }
            assert!((step.end - i).abs() < 1e-9);
            assert!(
                (step.integral - int).abs() < 1e-8,
                "{} vs {}",
                step.integral,
                int
            );
            assert!((step.square_integral - sq).abs() < 1e-7);
            assert!(
                (step.positive_integral - pos).abs() < 1e-8,
                "{} vs {pos}",
                step.positive_integral
            );
        }
    }

    #[test]
    fn efficiency_blend_is_bounded_and_lossy() {
        let t = TransmissionEfficiency::default();
        for p in [-100.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 100.0] {
            let eta = t.factor(p);
            assert!((0.9 - 1e-12..=1.0 / 0.9 + 1e-12).contains(&eta));
            // Loss (1 - η) P is never negative.
            assert!((1.0 - eta) * p >= -1e-15, "p = {p}, eta = {eta}");
        }
        assert!((t.factor(1e4) - 0.9).abs() < 1e-7);
        assert!((t.factor(-1e4) - 1.0 / 0.9).abs() < 1e-7);
        assert_eq!(t.factor(0.0), 1.0);
    }
}
