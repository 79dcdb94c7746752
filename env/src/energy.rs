//! Energy meters and the energy ledger (SPEC §6, thesis §6.3).
//!
//! Per motor: electrical input without regeneration `∫ max(v i, 0) dt` (6.4), the signed
//! `∫ v i dt`, and mechanical output `∫ |K i w| dt` (6.6). For the whole robot, every
//! source and sink is accumulated so that
//! `signed input = Δ(stored) + Σ dissipation + residual`, where the residual is the
//! integrator's energy error: the simulator's self-check.
//!
//! Sinks whose element stores energy (ground, presliding springs) are accumulated as the
//! work the element absorbs; their dissipation is that work less the change of the
//! element's stored energy, taken when the ledger is read.

use serde::{Deserialize, Serialize};
use serde_with::serde_as;

use crate::actuator::{CurrentStep, DcMotorParams, HipMotorStep, LegMotorStep};
use crate::lane::{Real, gather_by_field};

/// Energy through one motor (or, in ideal mode, one joint actuator) (J).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MotorEnergy<T = f64> {
    /// Input without regeneration, `∫ max(v i, 0) dt` (6.4).
    pub input: T,
    /// Signed input, `∫ v i dt` (regeneration allowed).
    pub input_signed: T,
    /// Mechanical output, `∫ |tau_m w| dt` (6.6).
    pub output: T,
}

impl MotorEnergy {
    /// `output / input` (Table 6.1) of a DC motor; `None` when nothing went in, or so little
    /// that the ratio is beyond [`MAX_MAGNITUDE`](crate::task::MAX_MAGNITUDE). (In ideal
    /// mode input and output are both mechanical work and their ratio is no efficiency:
    /// reports say "not applicable" there.)
    ///
    /// With the thesis's definitions the ratio can exceed 1: output (6.6) counts braking,
    /// `|τ ω|` while the motor is back-driven, but input (6.4) counts no regenerated energy,
    /// so a motor that mostly brakes (a policy that lets the hip be driven by the body, say)
    /// reports more out than in. It is kept as defined, to compare with Table 6.1.
    pub fn efficiency(&self) -> Option<f64> {
        crate::task::bounded_ratio(self.output, self.input)
    }

    /// Energy accumulated since `earlier` (J).
    pub fn since(&self, earlier: &MotorEnergy) -> MotorEnergy {
        MotorEnergy {
            input: self.input - earlier.input,
            input_signed: self.input_signed - earlier.input_signed,
            output: self.output - earlier.output,
        }
    }
}

impl<T: Real> MotorEnergy<T> {
    /// Meters a DC motor over one substep at constant voltage `voltage` and rotor speed
    /// `rotor_speed`: input (6.4), signed input, output `K |w| ∫|i| dt` (6.6).
    #[inline(always)]
    pub(crate) fn meter_dc(
        &mut self,
        voltage: T,
        current: &CurrentStep<T>,
        rotor_speed: T,
        torque_constant: T,
    ) {
        self.input += current.positive_power_integral(voltage);
        self.input_signed += voltage * current.integral;
        self.output += torque_constant * rotor_speed.abs() * current.abs_integral();
    }

    /// Meters a DC motor over one substep `h` from its mid-step current `current` and rotor
    /// speed `rotor_speed` (implicit midpoint rule): input `max(v ī, 0) h`, signed input
    /// `v ī h`, output `|K ī w̄| h`.
    #[inline(always)]
    pub(crate) fn meter_dc_midpoint(
        &mut self,
        voltage: T,
        current: T,
        rotor_speed: T,
        torque_constant: T,
        h: T,
    ) {
        let power = voltage * current;
        self.input += power.max(T::zero()) * h;
        self.input_signed += power * h;
        self.output += (torque_constant * current * rotor_speed).abs() * h;
    }
}

impl MotorEnergy {
    /// Meters an ideal actuator doing `work` (J) over one substep.
    #[inline]
    pub(crate) fn meter_ideal(&mut self, work: f64) {
        self.input += work.max(0.0);
        self.input_signed += work;
        self.output += work.abs();
    }
}

gather_by_field!(MotorEnergy {
    input,
    input_signed,
    output
});

impl std::ops::Add for MotorEnergy {
    type Output = MotorEnergy;
    fn add(self, other: MotorEnergy) -> MotorEnergy {
        MotorEnergy {
            input: self.input + other.input,
            input_signed: self.input_signed + other.input_signed,
            output: self.output + other.output,
        }
    }
}

impl std::iter::Sum for MotorEnergy {
    fn sum<I: Iterator<Item = MotorEnergy>>(iter: I) -> MotorEnergy {
        iter.fold(MotorEnergy::default(), |a, b| a + b)
    }
}

/// Energy stored in the machine (J).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StoredEnergy {
    /// Rigid bodies (incl. hip armature) and leg rotors.
    pub kinetic: f64,
    /// Gravitational, `Σ m g y`.
    pub gravitational: f64,
    /// Leg springs and joint/nut soft stops.
    pub spring: f64,
    /// Ground normal compliance.
    pub ground_normal: f64,
    /// Presliding springs / bristles.
    pub ground_friction: f64,
    /// Armature inductance, `½ L i²`.
    pub magnetic: f64,
}

impl StoredEnergy {
    /// Sum of all stores (J).
    pub fn total(&self) -> f64 {
        self.kinetic
            + self.gravitational
            + self.spring
            + self.ground_normal
            + self.ground_friction
            + self.magnetic
    }

    /// `Σ |Δ store|` since `earlier`: the energy the stores exchanged at least, each one's
    /// change counted on its own (J).
    pub fn exchanged_since(&self, earlier: &StoredEnergy) -> f64 {
        (self.kinetic - earlier.kinetic).abs()
            + (self.gravitational - earlier.gravitational).abs()
            + (self.spring - earlier.spring).abs()
            + (self.ground_normal - earlier.ground_normal).abs()
            + (self.ground_friction - earlier.ground_friction).abs()
            + (self.magnetic - earlier.magnetic).abs()
    }
}

/// Running sums of every sink, from the start of the episode (J).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sinks<T = f64> {
    /// Copper loss `∫ i² R dt`.
    pub copper: T,
    /// Rotor viscous loss `∫ b_m w² dt`.
    pub motor_viscous: T,
    /// Ball-screw and harmonic-drive loss.
    pub transmission: T,
    /// Leg damper `∫ b_l (ld - sd)² dt`.
    pub leg_damper: T,
    /// Joint and nut soft-stop damping.
    pub stops: T,
    /// Work absorbed by the ground's normal model (dissipation + storage).
    pub ground_normal_absorbed: T,
    /// Work exchanged with the ground's normal model either way, `∫ |F_n v_y| dt`: the
    /// scale of its metering error (a purely elastic law's metered work differs from its
    /// stored energy by `O(h)` of it), against which its passivity is judged.
    #[serde(default)]
    pub ground_normal_exchanged: T,
    /// Work absorbed by friction (slip work + presliding storage).
    pub friction_absorbed: T,
}

gather_by_field!(Sinks {
    copper,
    motor_viscous,
    transmission,
    leg_damper,
    stops,
    ground_normal_absorbed,
    ground_normal_exchanged,
    friction_absorbed
});

impl<T: Real> Sinks<T> {
    /// The hip motor's copper loss over one substep.
    #[inline(always)]
    pub(crate) fn meter_hip_motor(&mut self, motor: &DcMotorParams<T>, step: &HipMotorStep<T>) {
        self.copper += motor.resistance * step.current.square_integral;
    }

    /// The hip drive's joint side at mid-step joint speed `joint_speed_mid` over `h`: rotor
    /// viscous loss, and gear loss `(1 - η) N_h K ī θ̇ h`, the ideal gear torque less the
    /// joint torque, times the joint's mid-step speed.
    #[inline(always)]
    pub(crate) fn meter_hip_joint(&mut self, step: &HipMotorStep<T>, joint_speed_mid: T, h: T) {
        self.motor_viscous -= step.viscous_torque * joint_speed_mid * h;
        self.transmission += (step.ideal_torque - step.joint_torque) * joint_speed_mid * h;
    }

    /// The leg drive's rotor side over `h` at the mid-step rotor speed: copper, rotor
    /// viscous and screw losses, nut-stop damping (the step's), and the leg damper's
    /// nut-side work for series force `series_force` and damper force `damper_force` (N),
    /// with screw `rho` (m/rad).
    #[inline(always)]
    pub(crate) fn meter_leg_rotor(
        &mut self,
        motor: &DcMotorParams<T>,
        rho: T,
        step: &LegMotorStep<T>,
        series_force: T,
        damper_force: T,
        h: T,
    ) {
        let w_mid = step.rotor_speed_mid();
        self.copper += motor.resistance * step.current_mid * step.current_mid * h;
        self.motor_viscous += motor.viscous_friction * w_mid * w_mid * h;
        self.transmission += (step.counter_torque - rho * series_force) * w_mid * h;
        self.stops -= rho * step.nut_stop_damping * w_mid * h;
        // The damper's nut side: its force on the nut times the nut's mid speed.
        self.leg_damper += damper_force * rho * w_mid * h;
    }
}

/// All meters of one robot: per motor, per sink, and the episode's starting point.
#[serde_as]
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnergyMeters<const L: usize> {
    /// Hip motors.
    #[serde_as(as = "[_; L]")]
    pub hip: [MotorEnergy; L],
    /// Leg motors.
    #[serde_as(as = "[_; L]")]
    pub leg: [MotorEnergy; L],
    /// Sinks.
    pub sinks: Sinks,
    /// Stored energy when the meters were reset.
    pub stored_start: StoredEnergy,
}

impl<const L: usize> EnergyMeters<L> {
    /// Meters reading zero, starting from `stored`.
    pub fn new(stored: StoredEnergy) -> Self {
        Self {
            hip: [MotorEnergy::default(); L],
            leg: [MotorEnergy::default(); L],
            sinks: Sinks::default(),
            stored_start: stored,
        }
    }

    /// Total no-regeneration input over all motors (J).
    pub fn total_input(&self) -> f64 {
        self.hip.iter().chain(&self.leg).map(|m| m.input).sum()
    }

    /// Total mechanical output over all motors (J).
    pub fn total_output(&self) -> f64 {
        self.hip.iter().chain(&self.leg).map(|m| m.output).sum()
    }

    /// The ledger, given the stored energy now.
    pub fn ledger(&self, stored_now: &StoredEnergy) -> Ledger {
        let s = &self.sinks;
        let input: f64 = self
            .hip
            .iter()
            .chain(&self.leg)
            .map(|m| m.input_signed)
            .sum();
        let ground_normal =
            s.ground_normal_absorbed - (stored_now.ground_normal - self.stored_start.ground_normal);
        let friction =
            s.friction_absorbed - (stored_now.ground_friction - self.stored_start.ground_friction);
        let stored_change = stored_now.total() - self.stored_start.total();
        let dissipated = s.copper
            + s.motor_viscous
            + s.transmission
            + s.leg_damper
            + s.stops
            + ground_normal
            + friction;
        let residual = input - stored_change - dissipated;
        let actuated = self.total_output();
        // The passive elements' flow stands in where the motors did (almost) nothing: an
        // unactuated run, or a step or two of a falling robot whose motors barely turned
        // (a residual set against a vanishing actuated flow would read as a huge closure).
        // Its conservative part is what the stores exchanged — each store's change on its
        // own, since a free fall turns potential into kinetic energy and leaves their sum
        // unchanged — and what the ground's normal law took and gave back.
        let passive = s.leg_damper
            + s.stops
            + ground_normal.abs()
            + friction.abs()
            + stored_now.exchanged_since(&self.stored_start)
            + s.ground_normal_exchanged;
        let mechanical_flow = actuated.max(passive);
        Ledger {
            input,
            stored_change,
            copper: s.copper,
            motor_viscous: s.motor_viscous,
            transmission: s.transmission,
            leg_damper: s.leg_damper,
            stops: s.stops,
            ground_normal,
            friction,
            residual,
            mechanical_flow,
            ground_normal_exchanged: s.ground_normal_exchanged,
        }
    }
}

/// The energy ledger of an episode (J): every source and sink of SPEC §6.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Ledger {
    /// Signed input over all actuators.
    pub input: f64,
    /// Change of stored energy (kinetic + gravitational + spring + contact-elastic + magnetic).
    pub stored_change: f64,
    /// Copper loss.
    pub copper: f64,
    /// Rotor viscous loss.
    pub motor_viscous: f64,
    /// Screw and gear loss.
    pub transmission: f64,
    /// Leg damper.
    pub leg_damper: f64,
    /// Soft-stop damping.
    pub stops: f64,
    /// Ground normal damping.
    pub ground_normal: f64,
    /// Friction slip work.
    pub friction: f64,
    /// `input - stored_change - Σ dissipation`: the integration error.
    pub residual: f64,
    /// The actuators' mechanical flow, `Σ ∫|K i ω| dt` over the motors (`Σ ∫|τ q̇| dt` in
    /// ideal mode); where the passive elements' flow is larger (a run in which no actuator
    /// did work), that flow: damping, stops, ground, friction, the work exchanged with the
    /// ground's normal law and each store's change on its own.
    pub mechanical_flow: f64,
    /// Work exchanged with the ground's normal law either way (`Sinks::ground_normal_exchanged`).
    #[serde(default)]
    pub ground_normal_exchanged: f64,
}

/// Most energy a passive element may return beyond what it absorbed over an episode, as
/// a fraction of the episode's mechanical flow, and for the ground's normal law also of
/// the work it exchanged (see [`Ledger::is_passive`]). Every ground
/// preset of both robots, under drops, random voltages and hopping, stays below a fifth
/// of it (9 % at worst, the Hertz ground; `tests/stability.rs`); an integrator driven
/// unstable by a stiff in-range parameter passes it within a few contacts.
pub const PASSIVITY_TOLERANCE: f64 = 0.05;

/// The floor under that tolerance: the robot's weight lifted this far (m). Against the
/// millijoules of a first contact, a discretisation error of microjoules is a large
/// fraction of the flow, and no sign of instability.
pub const PASSIVITY_FLOOR_HEIGHT: f64 = 1e-3;

/// The floor of the same check over a single step (m of the robot's weight lifted). An
/// episode's sink that dissipated much may return that much before its total turns
/// negative; over one step it may return no more than this (plus the tolerance of the
/// step's flow). A stiff but stable ground returns some of it within one impact and
/// dissipates it back: at most 35 % of the allowance (double-state ground, links ×0.1 on
/// ground ×10), 6 % on the Hertz ground at the published masses (0.44 J on the biped).
pub const PASSIVITY_STEP_FLOOR_HEIGHT: f64 = 0.1;

/// A dissipative sink of the ledger: each is `>= 0` in the continuous model, so one that
/// returns energy names the element whose integration went unstable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sink {
    /// Copper loss.
    Copper,
    /// Rotor viscous loss.
    MotorViscous,
    /// Screw and gear loss.
    Transmission,
    /// Leg damper.
    LegDamper,
    /// Soft-stop damping.
    Stops,
    /// Ground normal damping.
    GroundNormal,
    /// Friction slip work.
    Friction,
}

impl Sink {
    /// Every sink, in the ledger's order (that of [`Ledger::dissipation`]).
    pub const ALL: [Sink; 7] = [
        Sink::Copper,
        Sink::MotorViscous,
        Sink::Transmission,
        Sink::LegDamper,
        Sink::Stops,
        Sink::GroundNormal,
        Sink::Friction,
    ];

    /// The ledger field's name (`ground_normal`).
    pub fn name(self) -> &'static str {
        match self {
            Sink::Copper => "copper",
            Sink::MotorViscous => "motor_viscous",
            Sink::Transmission => "transmission",
            Sink::LegDamper => "leg_damper",
            Sink::Stops => "stops",
            Sink::GroundNormal => "ground_normal",
            Sink::Friction => "friction",
        }
    }
}

impl Ledger {
    /// The dissipative sinks, in [`Sink::ALL`]'s order: each is `>= 0` in the continuous
    /// model.
    pub fn dissipation(&self) -> [f64; 7] {
        [
            self.copper,
            self.motor_viscous,
            self.transmission,
            self.leg_damper,
            self.stops,
            self.ground_normal,
            self.friction,
        ]
    }

    /// Whether every dissipative sink took out at least as much energy as it returned,
    /// within [`PASSIVITY_TOLERANCE`] of the mechanical flow plus `floor` (J); the ground's
    /// normal law also within the tolerance of the work it exchanged.
    ///
    /// That work is the scale of the normal law's metering error: on an elastic ground
    /// with nothing else dissipating (ideal actuators, no leg damper) the metered work of
    /// a hard landing differs from the energy stored by ~0.1 % of the landing's energy,
    /// while the mechanical flow is ~0 and the floor is that of a millimetre's drop. An
    /// unstable law returns most of what it exchanges within a few contacts.
    ///
    /// A damper, stop, ground or friction law only dissipates; a sink that returns energy
    /// is an integrator outside its stability region (the explicit damping bound
    /// `h·b/m < 2` of the leg damper at 1e4 N·s/m on the 0.5 kg leg, a ground stiffness of
    /// 1e10). The residual cannot show it: such a sink meters the energy it returns, so
    /// the ledger still closes while the robot is launched with no input.
    pub fn is_passive(&self, floor: f64) -> bool {
        self.returning_sink(floor).is_none()
    }

    /// The sink that returned the most energy beyond what [`is_passive`](Self::is_passive)
    /// allows, if any returned more.
    pub fn returning_sink(&self, floor: f64) -> Option<Sink> {
        let allowed = |sink: Sink| {
            let own_flow = match sink {
                Sink::GroundNormal => self.ground_normal_exchanged,
                _ => 0.0,
            };
            PASSIVITY_TOLERANCE * (self.mechanical_flow + own_flow) + floor
        };
        // Not a number, on either side, is not passive.
        let returned = |sink: Sink, dissipated: f64| {
            let against_allowed = dissipated.partial_cmp(&-allowed(sink));
            !matches!(against_allowed, Some(o) if o.is_ge())
        };
        Sink::ALL
            .into_iter()
            .zip(self.dissipation())
            .filter(|&(sink, dissipated)| returned(sink, dissipated))
            .min_by(|(_, a), (_, b)| a.total_cmp(b))
            .map(|(sink, _)| sink)
    }

    /// What flowed since `earlier`, a ledger of the same episode: every term's change, the
    /// mechanical flow's at least zero.
    pub fn since(&self, earlier: &Ledger) -> Ledger {
        Ledger {
            input: self.input - earlier.input,
            stored_change: self.stored_change - earlier.stored_change,
            copper: self.copper - earlier.copper,
            motor_viscous: self.motor_viscous - earlier.motor_viscous,
            transmission: self.transmission - earlier.transmission,
            leg_damper: self.leg_damper - earlier.leg_damper,
            stops: self.stops - earlier.stops,
            ground_normal: self.ground_normal - earlier.ground_normal,
            friction: self.friction - earlier.friction,
            residual: self.residual - earlier.residual,
            mechanical_flow: (self.mechanical_flow - earlier.mechanical_flow).max(0.0),
            ground_normal_exchanged: (self.ground_normal_exchanged
                - earlier.ground_normal_exchanged)
                .max(0.0),
        }
    }

    /// `|residual| / mechanical_flow` (SPEC §6 asks for < 1 %; the simulator holds
    /// < 0.1 % under hopping, random and bang-bang actions). Measured against the
    /// mechanical flow, not the electrical input: input and copper loss cancel by
    /// construction and would dilute the figure. 0 when nothing flowed; at most
    /// [`MAX_MAGNITUDE`](crate::task::MAX_MAGNITUDE) (a residual over a flow of
    /// femtojoules, as in a drop before any contact).
    pub fn closure(&self) -> f64 {
        if self.mechanical_flow > 0.0 {
            (self.residual.abs() / self.mechanical_flow).min(crate::task::MAX_MAGNITUDE)
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An episode's ledger in which the ground took out `ground` J of `flow` J.
    fn ledger(ground: f64, flow: f64) -> Ledger {
        Ledger {
            ground_normal: ground,
            mechanical_flow: flow,
            ..Ledger::default()
        }
    }

    #[test]
    fn a_sink_returning_energy_fails_the_episode_or_the_step_check() {
        let floor = 0.1;
        // Returning more than it took, beyond 5 % of the flow plus the floor.
        assert!(ledger(-0.04, 1.0).is_passive(floor));
        assert!(!ledger(-0.2, 1.0).is_passive(floor));
        // Late in an episode whose ground dissipated 500 J, an impact that returns 30 J
        // leaves the episode's total positive; the step's own ledger shows the return.
        let (before, after) = (ledger(500.0, 1000.0), ledger(470.0, 1035.0));
        assert!(after.is_passive(floor));
        let step = after.since(&before);
        assert_eq!((step.ground_normal, step.mechanical_flow), (-30.0, 35.0));
        assert!(!step.is_passive(10.0));
        assert!(step.is_passive(30.0));
    }

    #[test]
    fn the_returning_sink_is_the_one_that_returned_most_beyond_the_allowance() {
        let mut returned = ledger(-0.2, 1.0);
        assert_eq!(returned.returning_sink(0.1), Some(Sink::GroundNormal));
        returned.friction = -0.5;
        assert_eq!(returned.returning_sink(0.1), Some(Sink::Friction));
        returned.leg_damper = f64::NAN;
        assert!(
            !returned.is_passive(0.1),
            "a sink that is not a number is not passive"
        );
        let mut unmeasured = ledger(0.0, f64::NAN);
        assert!(
            !unmeasured.is_passive(0.1),
            "nor one against a flow that is not"
        );
        unmeasured.mechanical_flow = 1.0;
        assert!(unmeasured.is_passive(0.1));
        assert_eq!(ledger(-0.04, 1.0).returning_sink(0.1), None);
        let names: Vec<_> = Sink::ALL.iter().map(|s| s.name()).collect();
        let serialised: Vec<_> = Sink::ALL
            .iter()
            .map(|s| {
                serde_json::to_string(s)
                    .unwrap()
                    .trim_matches('"')
                    .to_owned()
            })
            .collect();
        assert_eq!(
            names, serialised,
            "a sink's name is the one its ledger field has"
        );
    }
}
