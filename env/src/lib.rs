//! # stance-env
//!
//! The Stance simulator: planar running robots (the Raibert-style monopod hopper and a
//! bipedal runner) with the full motor and ground physics of a real machine, after the
//! thesis "Running Robots: Modeling, Control and Energy Efficiency" (ANU, 2009). The
//! reference is `SPEC.md`; section numbers in the docs point there and into the thesis.
//!
//! ## Design
//! - [`lane`]: the lane scalar the physics is generic over: `f64`, or several
//!   environments' values side by side for SIMD, with run-time instruction-set detection.
//! - [`spatial`]: planar spatial algebra (3-vectors, 3×3 transforms and inertias).
//! - [`dynamics`]: kinematic trees; articulated-body forward dynamics, with
//!   composite-rigid-body `H(q)` and recursive Newton–Euler `C(q, qd)` as oracles.
//! - [`model`]: the hopper's and biped's parameters and their kinematic trees.
//! - [`robot`]: their state and the physics step: a fixed substep `h` laid out as named
//!   stages (contact → passive forces → actuators → accelerations → metering →
//!   integration; semi-implicit Euler for the bodies, exact or implicit updates for the
//!   stiff motor currents and contact states), the actuation mode matched once per
//!   control tick, zero-order-hold commands, environment steps.
//! - [`stops`]: the soft joint and nut stops.
//! - [`actuator`]: brushed DC motors, ball screw, harmonic drive, leg springs, ideal mode.
//! - [`ground`]: four normal-force and six friction models as `Copy` enums with params.
//! - [`energy`]: per-motor meters and the energy ledger that every episode reports.
//! - [`control`]: the Raibert hopping controller, the baseline policy (SPEC §8).
//! - [`rollout`]: baseline rollouts with a command schedule, trace, hops and energy report.
//! - [`sweep`]: the baseline across the configuration matrix, and whether each run holds.
//! - [`config`]: the published range of every numeric configuration field, and
//!   [`ValidConfig`], the validated configuration every batch and environment is built from.
//! - [`task`]: observation, reward, termination and reset of the running task (SPEC §7).
//! - [`randomise`]: per-episode domain randomisation of selected physical parameters.
//! - [`batch`]: N environments stepped in parallel into preallocated flat buffers, with the
//!   Raibert baseline acting on any of them, and exact snapshots.
//!
//! Robots are generic over `N` coordinates and `L` legs (`N = 3 + 2L`): [`Hopper`] and
//! [`Biped`]. Nothing allocates inside a step; a state snapshot is a `Copy`.
#![warn(missing_docs)]

pub mod actuator;
pub mod batch;
pub mod config;
pub mod control;
pub mod dynamics;
pub mod energy;
mod error;
pub mod exponential;
pub mod ground;
pub mod lane;
pub mod model;
pub mod randomise;
pub mod robot;
pub mod rollout;
pub mod spatial;
pub mod stops;
pub mod sweep;
pub mod task;
pub mod trig;

pub use batch::{AutoresetMode, Batch};
pub use config::ValidConfig;
pub use error::{Error, Result};
pub use robot::{Biped, Drive, Hopper, Robot, RobotParams, RobotState};
pub use task::{Divergence, Env, EnvConfig, TaskParams};

/// A batch of hoppers.
pub type HopperBatch = Batch<5, 1>;
/// A batch of bipeds.
pub type BipedBatch = Batch<7, 2>;

/// The README's Rust example, compiled and run as a doctest so that it stays true.
#[cfg(doctest)]
#[doc = include_str!("../../README.md")]
pub struct ReadmeDoctests;
