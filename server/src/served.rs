//! A batch as the service holds it: one object-safe interface over `Batch<N, L>` for both
//! robots, taking decoded inputs and producing `stance.v1` results. Conversion only: every
//! decision about physics, episodes and autoreset is `stance-env`'s.

use std::sync::atomic::AtomicBool;

use prost::Message;
use stance_env::batch::{Baseline, ResetOptions};
use stance_env::energy::{MotorEnergy, Sink};
use stance_env::task::{
    Divergence, EnvConfig, EpisodeReport, MAX_MAGNITUDE, StepOutcome, action_names,
    observation_bounds, observation_names,
};
use stance_env::{AutoresetMode, Batch};
use stance_proto::v1 as pb;

use crate::convert::env_config_to_proto;
use crate::request::{BaselineInput, ResetInput};
use crate::robot::RobotKind;
use crate::status::Refusal;
use crate::tensor;

/// A batch of either robot. Calls that change it leave it changed only once they are
/// [committed](ServedBatch::commit); a failed one is [rolled back](ServedBatch::rollback).
/// Steps stop early, changing nothing, once `cancel` is set.
pub trait ServedBatch: Send {
    fn num_envs(&self) -> usize;
    /// Substeps one step of the whole batch costs.
    fn substeps_per_step(&self) -> u64;
    fn reset(&mut self, input: &ResetInput) -> Result<pb::ResetResponse, Refusal>;
    fn step(&mut self, actions: &[f32], cancel: &AtomicBool) -> Result<pb::StepResponse, Refusal>;
    fn baseline_step(
        &mut self,
        input: &BaselineInput,
        cancel: &AtomicBool,
    ) -> Result<pb::BaselineStepResponse, Refusal>;
    fn stats(&self, indices: &[usize]) -> Result<pb::GetEpisodeStatsResponse, Refusal>;
    fn snapshot(&self, index: usize) -> Result<Vec<u8>, Refusal>;
    fn restore(&mut self, index: usize, bytes: &[u8]) -> Result<pb::RestoreResponse, Refusal>;
    /// Keeps the last call's changes.
    fn commit(&mut self);
    /// Undoes the last call's changes unless they were committed.
    fn rollback(&mut self);
    /// Whether steps spread over the rayon pool, or stay on the calling thread
    /// ([`Batch::set_parallel`]).
    fn set_parallel(&mut self, parallel: bool);
}

/// Specs, timing and configuration of the robot with `N` coordinates and `L` legs.
/// `config` must be valid (it is the default, or a batch was built with it).
pub fn robot_info<const N: usize, const L: usize>(
    kind: RobotKind,
    config: &EnvConfig,
) -> pb::RobotInfo {
    let (lower, upper) = observation_bounds(L);
    let timing = &config.robot.timing;
    pb::RobotInfo {
        robot: kind.proto(),
        name: kind.name(),
        observation: Some(pb::TensorSpec {
            name: "observation".into(),
            dtype: pb::Dtype::Float32 as i32,
            shape: vec![Batch::<N, L>::observation_len() as u64],
            entry_names: observation_names(L),
            lower,
            upper,
        }),
        action: Some(pb::TensorSpec {
            name: "action".into(),
            dtype: pb::Dtype::Float32 as i32,
            shape: vec![Batch::<N, L>::action_len() as u64],
            entry_names: action_names(L),
            lower: vec![-1.0; 2 * L],
            upper: vec![1.0; 2 * L],
        }),
        step_dt: timing.env_step,
        control_tick: timing.control_tick,
        substep: timing.substep,
        default_config: Some(env_config_to_proto(config)),
    }
}

/// Per-motor energies; `efficiency` gives a motor's efficiency where it applies.
fn motors_of<const L: usize>(
    hips: &[MotorEnergy; L],
    legs: &[MotorEnergy; L],
    efficiency: impl Fn(&MotorEnergy) -> Option<f64>,
) -> Vec<pb::MotorEnergy> {
    let named = |kind: &str, k: usize, m: &MotorEnergy| pb::MotorEnergy {
        motor: format!("{kind}{k}"),
        input: m.input,
        input_signed: m.input_signed,
        output: m.output,
        efficiency: efficiency(m).unwrap_or(0.0),
        efficiency_defined: efficiency(m).is_some(),
    };
    let hips = hips.iter().enumerate().map(|(k, m)| named("hip", k, m));
    let legs = legs.iter().enumerate().map(|(k, m)| named("leg", k, m));
    hips.chain(legs).collect()
}

fn episode_stats<const L: usize>(report: &EpisodeReport<L>) -> pb::EpisodeStats {
    let all = || report.hip_energy.iter().chain(&report.leg_energy);
    let energy_in: f64 = all().map(|m| m.input).sum();
    let energy_out: f64 = all().map(|m| m.output).sum();
    pb::EpisodeStats {
        episode_return: report.episode_return,
        length: report.length,
        distance: report.distance,
        motors: motors_of(&report.hip_energy, &report.leg_energy, |m| {
            report.efficiency_of(m)
        }),
        energy_in,
        energy_out,
        cost_of_transport: report.cost_of_transport.unwrap_or(0.0),
        specific_resistance: report.specific_resistance.unwrap_or(0.0),
        per_distance_defined: report.cost_of_transport.is_some(),
        efficiency: report.efficiency().unwrap_or(0.0),
        efficiency_defined: report.efficiency().is_some(),
        ledger_closure: report.ledger.closure(),
        ledger_residual: report.ledger.residual,
        divergence: report
            .divergence
            .map_or(pb::Divergence::Unspecified, divergence) as i32,
    }
}

/// The proto's name for why an episode diverged.
fn divergence(cause: Divergence) -> pb::Divergence {
    match cause {
        Divergence::State => pb::Divergence::State,
        Divergence::Statistics => pb::Divergence::Statistics,
        Divergence::StopOverrun => pb::Divergence::StopOverrun,
        Divergence::Returned(sink) => match sink {
            Sink::Copper => pb::Divergence::ReturnedCopper,
            Sink::MotorViscous => pb::Divergence::ReturnedMotorViscous,
            Sink::Transmission => pb::Divergence::ReturnedTransmission,
            Sink::LegDamper => pb::Divergence::ReturnedLegDamper,
            Sink::Stops => pb::Divergence::ReturnedStops,
            Sink::GroundNormal => pb::Divergence::ReturnedGroundNormal,
            Sink::Friction => pb::Divergence::ReturnedFriction,
        },
    }
}

/// Refuses statistics with a value that is not finite or beyond `MAX_MAGNITUDE` (a bug:
/// validated configurations and states cannot produce one).
fn checked_stats(stats: pb::EnvEpisodeStats) -> Result<pb::EnvEpisodeStats, Refusal> {
    let finite = |s: &pb::EpisodeStats| {
        let motors = s
            .motors
            .iter()
            .flat_map(|m| [m.input, m.input_signed, m.output, m.efficiency]);
        [
            s.episode_return,
            s.distance,
            s.energy_in,
            s.energy_out,
            s.cost_of_transport,
            s.specific_resistance,
            s.efficiency,
            s.ledger_closure,
            s.ledger_residual,
        ]
        .into_iter()
        .chain(motors)
        .all(|v| v.is_finite() && v.abs() <= MAX_MAGNITUDE)
    };
    if stats.current.iter().chain(&stats.last_finished).all(finite) {
        Ok(stats)
    } else {
        Err(Refusal::Internal(format!(
            "the episode statistics of environment {} are not finite; the server refused to \
             send them (a bug: please report it)",
            stats.env_index
        )))
    }
}

fn env_stats<const N: usize, const L: usize>(
    batch: &Batch<N, L>,
    index: usize,
) -> Result<pb::EnvEpisodeStats, Refusal> {
    let env = &batch.envs()[index];
    checked_stats(pb::EnvEpisodeStats {
        env_index: index as u32,
        current: Some(episode_stats(&env.episode_report())),
        last_finished: env.last_episode().map(episode_stats),
    })
}

fn observations_tensor<const N: usize, const L: usize>(
    batch: &Batch<N, L>,
) -> Result<pb::Tensor, Refusal> {
    let shape = [batch.len(), Batch::<N, L>::observation_len()];
    tensor::from_f32("observations", &shape, batch.observations())
}

fn step_result<const N: usize, const L: usize>(
    batch: &Batch<N, L>,
) -> Result<pb::StepResult, Refusal> {
    let n = batch.len();
    let outcomes = batch.outcomes();
    let motors = 2 * L;
    let mut energy_in = Vec::with_capacity(n * motors);
    let mut energy_out = Vec::with_capacity(n * motors);
    for o in outcomes {
        for m in o.hip_energy.iter().chain(&o.leg_energy) {
            energy_in.push(m.input);
            energy_out.push(m.output);
        }
    }
    let per_env = |name: &str, value: fn(&StepOutcome<L>) -> f64| {
        let values: Vec<f64> = outcomes.iter().map(value).collect();
        tensor::from_f64(name, &[n], &values).map(Some)
    };
    let same_step = batch.autoreset_mode() == AutoresetMode::SameStep;
    let ended: Vec<usize> = (0..n)
        .filter(|&i| same_step && batch.autoreset_now()[i])
        .collect();
    let final_observations = if same_step {
        let d = Batch::<N, L>::observation_len();
        let mut rows = vec![0.0f32; n * d];
        for &i in &ended {
            rows[i * d..(i + 1) * d]
                .copy_from_slice(&batch.final_observations()[i * d..(i + 1) * d]);
        }
        Some(tensor::from_f32("final_observations", &[n, d], &rows)?)
    } else {
        None
    };
    Ok(pb::StepResult {
        observations: Some(observations_tensor(batch)?),
        rewards: per_env("rewards", |o| o.reward)?,
        reward_survive: per_env("reward_survive", |o| o.terms.survive)?,
        reward_forward: per_env("reward_forward", |o| o.terms.forward)?,
        reward_ctrl: per_env("reward_ctrl", |o| o.terms.ctrl)?,
        reward_tracking: per_env("reward_tracking", |o| o.terms.tracking)?,
        reward_height: per_env("reward_height", |o| o.terms.height)?,
        reward_attitude: per_env("reward_attitude", |o| o.terms.attitude)?,
        reward_fall: per_env("reward_fall", |o| o.terms.fall)?,
        x_position: per_env("x_position", |o| o.x_position)?,
        terminated: Some(tensor::from_bool(
            &[n],
            outcomes.iter().map(|o| o.terminated),
        )),
        truncated: Some(tensor::from_bool(
            &[n],
            outcomes.iter().map(|o| o.truncated),
        )),
        diverged: Some(tensor::from_bool(&[n], outcomes.iter().map(|o| o.diverged))),
        autoreset: Some(tensor::from_bool(
            &[n],
            batch.autoreset_now().iter().copied(),
        )),
        energy_in: Some(tensor::from_f64("energy_in", &[n, motors], &energy_in)?),
        energy_out: Some(tensor::from_f64("energy_out", &[n, motors], &energy_out)?),
        final_observations,
        final_stats: ended
            .iter()
            .map(|&i| env_stats(batch, i))
            .collect::<Result<_, _>>()?,
        step_index: batch.steps_applied(),
    })
}

/// The largest `BaselineStepResponse` (the largest answer a batch gives to a call that
/// changes it) that a batch of `n` environments of this robot can produce: every tensor
/// present, every environment finishing an episode at once, every statistic non-zero. The
/// service refuses, at `CreateBatch`, a batch whose answers could outgrow the message limit,
/// so that no `Reset` or `Step` ever changes a batch and then fails to answer.
pub fn largest_step_response_len<const N: usize, const L: usize>(n: usize) -> usize {
    // The varints that grow with `n` in a step answer: 21 tensor lengths and 19 leading
    // dimensions.
    const GROWING_VARINTS: usize = 40;
    let d = Batch::<N, L>::observation_len();
    let a = Batch::<N, L>::action_len();
    let motors = 2 * L;
    // Bytes each environment adds: its rows of every tensor, and its final statistics.
    let stats = worst_env_stats::<L>().encoded_len();
    // Observations and final observations, rewards, their seven terms and x_position (f64),
    // four flags, energies in and out, actions, and the final statistics.
    let per_env = 2 * d * 4
        + 9 * 8
        + 4
        + 2 * motors * 8
        + a * 4
        + 1
        + prost::length_delimiter_len(stats)
        + stats;
    // What one environment's answer holds besides that is tags, shapes and lengths; as `n`
    // grows only their varints do, by at most 4 bytes each.
    let overhead = worst_step_response::<N, L>(1).encoded_len() - per_env;
    overhead + n * per_env + GROWING_VARINTS * 4
}

fn worst_env_stats<const L: usize>() -> pb::EnvEpisodeStats {
    let energy = MotorEnergy {
        input: 1.0,
        input_signed: 1.0,
        output: 1.0,
    };
    let full = pb::EpisodeStats {
        episode_return: 1.0,
        length: u32::MAX,
        distance: 1.0,
        motors: motors_of::<L>(&[energy; L], &[energy; L], MotorEnergy::efficiency),
        energy_in: 1.0,
        energy_out: 1.0,
        cost_of_transport: 1.0,
        specific_resistance: 1.0,
        efficiency: 1.0,
        ledger_closure: 1.0,
        ledger_residual: 1.0,
        per_distance_defined: true,
        efficiency_defined: true,
        // Every value encodes in one byte; the largest is as long as any.
        divergence: pb::Divergence::StopOverrun as i32,
    };
    pb::EnvEpisodeStats {
        env_index: u32::MAX,
        current: Some(full.clone()),
        last_finished: Some(full),
    }
}

fn worst_step_response<const N: usize, const L: usize>(n: usize) -> pb::BaselineStepResponse {
    let d = Batch::<N, L>::observation_len();
    let motors = 2 * L;
    let zeros = |dtype: pb::Dtype, shape: &[usize], width: usize| pb::Tensor {
        dtype: dtype as i32,
        shape: shape.iter().map(|&s| s as u64).collect(),
        data: vec![0; shape.iter().product::<usize>() * width],
    };
    let stats = worst_env_stats::<L>();
    let bools = || Some(zeros(pb::Dtype::Bool, &[n], 1));
    pb::BaselineStepResponse {
        result: Some(pb::StepResult {
            observations: Some(zeros(pb::Dtype::Float32, &[n, d], 4)),
            rewards: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_survive: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_forward: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_ctrl: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_tracking: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_height: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_attitude: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            reward_fall: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            x_position: Some(zeros(pb::Dtype::Float64, &[n], 8)),
            terminated: bools(),
            truncated: bools(),
            diverged: bools(),
            autoreset: bools(),
            energy_in: Some(zeros(pb::Dtype::Float64, &[n, motors], 8)),
            energy_out: Some(zeros(pb::Dtype::Float64, &[n, motors], 8)),
            final_observations: Some(zeros(pb::Dtype::Float32, &[n, d], 4)),
            final_stats: vec![stats; n],
            step_index: u64::MAX,
        }),
        actions: Some(zeros(
            pb::Dtype::Float32,
            &[n, Batch::<N, L>::action_len()],
            4,
        )),
    }
}

fn check_index<const N: usize, const L: usize>(
    batch: &Batch<N, L>,
    index: usize,
) -> Result<(), Refusal> {
    if index < batch.len() {
        Ok(())
    } else {
        Err(Refusal::field(
            "env_index",
            format!(
                "{index} is out of range for a batch of {} environments",
                batch.len()
            ),
        ))
    }
}

/// A refused snapshot: what `stance-env` found wrong, under the request's `state` field
/// (a configuration error in it names the snapshot's parameter as `stance-env` does).
fn restore_error(error: stance_env::Error) -> Refusal {
    if let stance_env::Error::Snapshot(why) = error {
        return Refusal::field(
            "state",
            format!("not a valid snapshot of this batch's robot ({why})"),
        );
    }
    match Refusal::from(error) {
        Refusal::BadField { field, reason } if field != "state" && field != "env_index" => {
            Refusal::field("state", format!("{field}: {reason}"))
        }
        other => other,
    }
}

impl<const N: usize, const L: usize> ServedBatch for Batch<N, L> {
    fn num_envs(&self) -> usize {
        self.len()
    }

    fn substeps_per_step(&self) -> u64 {
        Batch::substeps_per_step(self)
    }

    fn commit(&mut self) {
        Batch::commit(self);
    }

    fn rollback(&mut self) {
        Batch::rollback(self);
    }

    fn set_parallel(&mut self, parallel: bool) {
        Batch::set_parallel(self, parallel);
    }

    fn reset(&mut self, input: &ResetInput) -> Result<pb::ResetResponse, Refusal> {
        let options = ResetOptions {
            mask: input.mask.as_deref(),
            seeds: input.seeds.as_deref(),
            commands: input.commands.as_deref(),
        };
        self.reset_with(options)?;
        Ok(pb::ResetResponse {
            observations: Some(observations_tensor(self)?),
        })
    }

    fn step(&mut self, actions: &[f32], cancel: &AtomicBool) -> Result<pb::StepResponse, Refusal> {
        self.step_unless(actions, cancel)?;
        Ok(pb::StepResponse {
            result: Some(step_result(self)?),
        })
    }

    fn baseline_step(
        &mut self,
        input: &BaselineInput,
        cancel: &AtomicBool,
    ) -> Result<pb::BaselineStepResponse, Refusal> {
        let baseline = Baseline {
            mask: input.mask.as_deref(),
            residual: input.residual,
        };
        self.step_baseline_unless(input.actions.as_deref(), baseline, cancel)?;
        let shape = [self.len(), Self::action_len()];
        Ok(pb::BaselineStepResponse {
            result: Some(step_result(self)?),
            actions: Some(tensor::from_f32("actions", &shape, self.applied_actions())?),
        })
    }

    fn stats(&self, indices: &[usize]) -> Result<pb::GetEpisodeStatsResponse, Refusal> {
        let stats = if indices.is_empty() {
            (0..self.len())
                .map(|i| env_stats(self, i))
                .collect::<Result<_, _>>()?
        } else {
            for (k, &i) in indices.iter().enumerate() {
                check_index(self, i).map_err(|refusal| match refusal {
                    Refusal::BadField { reason, .. } => {
                        Refusal::field(format!("env_indices[{k}]"), reason)
                    }
                    other => other,
                })?;
            }
            indices
                .iter()
                .map(|&i| env_stats(self, i))
                .collect::<Result<_, _>>()?
        };
        Ok(pb::GetEpisodeStatsResponse {
            stats,
            step_index: self.steps_applied(),
        })
    }

    fn snapshot(&self, index: usize) -> Result<Vec<u8>, Refusal> {
        check_index(self, index)?;
        Batch::snapshot(self, index).map_err(|e| Refusal::Internal(e.to_string()))
    }

    fn restore(&mut self, index: usize, bytes: &[u8]) -> Result<pb::RestoreResponse, Refusal> {
        check_index(self, index)?;
        Batch::restore(self, index, bytes).map_err(restore_error)?;
        let d = Self::observation_len();
        let row = &self.observations()[index * d..(index + 1) * d];
        Ok(pb::RestoreResponse {
            observation: Some(tensor::from_f32("observation", &[d], row)?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_largest_step_response_bound_is_tight_and_never_below() {
        for n in [1, 2, 3, 127, 128, 1000, 20_000] {
            let exact = worst_step_response::<5, 1>(n).encoded_len();
            let bound = largest_step_response_len::<5, 1>(n);
            assert!(
                bound >= exact && bound <= exact + 40 * 4,
                "hopper n={n}: {bound} vs {exact}"
            );
            let exact = worst_step_response::<7, 2>(n).encoded_len();
            let bound = largest_step_response_len::<7, 2>(n);
            assert!(
                bound >= exact && bound <= exact + 40 * 4,
                "biped n={n}: {bound} vs {exact}"
            );
        }
        println!(
            "per env: hopper {} B, biped {} B",
            largest_step_response_len::<5, 1>(2) - largest_step_response_len::<5, 1>(1),
            largest_step_response_len::<7, 2>(2) - largest_step_response_len::<7, 2>(1)
        );
    }
}
