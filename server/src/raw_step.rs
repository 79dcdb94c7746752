//! A step's answer as fixed-layout bytes, for the frames call [`Call::StepRaw`]: the local
//! Python client reads every array of the step as a numpy view at a known offset of the
//! answer, instead of decoding a protobuf `StepResult` tensor by tensor (for one hopper
//! that decoding cost the Python client ~32 µs, viewing the raw answer ~9 µs).
//!
//! The answer is the same `StepResult` the `Step` call gives (built by the same handler),
//! laid out as, all little-endian:
//!
//! | section | type | shape |
//! |---|---|---|
//! | header: `num_envs`, `obs_len`, `motors`, `flags` (bit 0: final observations present) | u32 × 4 | |
//! | `step_index` | u64 | |
//! | `rewards`, then the reward terms in field order (`reward_survive` … `reward_fall`), then `x_position` | f64 | [9, num_envs] |
//! | `energy_in`, then `energy_out` | f64 | [2, num_envs, motors] |
//! | `observations`, then `final_observations` if flagged | f32 | [1 or 2, num_envs, obs_len] |
//! | `terminated`, `truncated`, `diverged`, `autoreset` | u8 (0/1) | [4, num_envs] |
//! | the rest: a protobuf `StepResult` holding only `final_stats` (empty when none ended) | bytes | |
//!
//! Every f64 and f32 section starts 8-byte aligned relative to the body's start (the
//! header is 24 bytes, and the f32 section follows whole f64 arrays), so a client that
//! receives the body at an aligned address views those arrays without copying; the u8
//! flags and the statistics need no alignment.
//!
//! [`Call::StepRaw`]: crate::frames::Call::StepRaw

use prost::Message;
use stance_proto::v1 as pb;

use crate::status::Refusal;

/// Bytes of the header (four u32 and the u64 step index).
pub const HEADER_BYTES: usize = 24;

/// Flag bit: the final observations section is present (same-step autoreset).
pub const FINAL_OBSERVATIONS: u32 = 1;

/// The raw layout of `result`, a `StepResult` as [`crate::served`] builds it (its sizes
/// read from the observations' and energies' shapes). It is encoded after the step was
/// applied, so it must not fail for such a result: an error here (INTERNAL) means a
/// `StepResult` that `served` did not build whole, a bug, and the step then stays applied
/// without an answer (`GetEpisodeStats`' `step_index` tells).
pub fn encode(mut result: pb::StepResult) -> Result<Vec<u8>, Refusal> {
    let [num_envs, obs_len] = shape(&result.observations)?;
    let [_, motors] = shape(&result.energy_in)?;
    let columns = [
        &result.rewards,
        &result.reward_survive,
        &result.reward_forward,
        &result.reward_ctrl,
        &result.reward_tracking,
        &result.reward_height,
        &result.reward_attitude,
        &result.reward_fall,
        &result.x_position,
    ];
    let flags = [
        &result.terminated,
        &result.truncated,
        &result.diverged,
        &result.autoreset,
    ];
    let has_final = result.final_observations.is_some();
    let stats = pb::StepResult {
        final_stats: std::mem::take(&mut result.final_stats),
        ..Default::default()
    };
    let observation_rows = if has_final { 2 } else { 1 };
    let len = HEADER_BYTES
        + 8 * num_envs * (columns.len() + 2 * motors)
        + 4 * observation_rows * num_envs * obs_len
        + flags.len() * num_envs
        + stats.encoded_len();
    let mut body = Vec::with_capacity(len);
    for value in [num_envs, obs_len, motors] {
        body.extend_from_slice(&header_u32(value)?.to_le_bytes());
    }
    let flag_bits = if has_final { FINAL_OBSERVATIONS } else { 0 };
    body.extend_from_slice(&flag_bits.to_le_bytes());
    body.extend_from_slice(&result.step_index.to_le_bytes());
    for column in columns {
        body.extend_from_slice(section(column, 8 * num_envs)?);
    }
    body.extend_from_slice(section(&result.energy_in, 8 * num_envs * motors)?);
    body.extend_from_slice(section(&result.energy_out, 8 * num_envs * motors)?);
    body.extend_from_slice(section(&result.observations, 4 * num_envs * obs_len)?);
    if has_final {
        body.extend_from_slice(section(&result.final_observations, 4 * num_envs * obs_len)?);
    }
    for flag in flags {
        body.extend_from_slice(section(flag, num_envs)?);
    }
    stats.encode(&mut body).map_err(|e| {
        Refusal::Internal(format!("encoding a step's episode statistics failed ({e})"))
    })?;
    debug_assert_eq!(body.len(), len);
    Ok(body)
}

/// The shape of a two-dimensional tensor.
fn shape(tensor: &Option<pb::Tensor>) -> Result<[usize; 2], Refusal> {
    match tensor.as_ref().map(|t| t.shape.as_slice()) {
        Some(&[rows, columns]) => Ok([rows as usize, columns as usize]),
        _ => Err(Refusal::Internal(
            "a step answer lacks a two-dimensional tensor the raw layout needs".into(),
        )),
    }
}

fn header_u32(value: usize) -> Result<u32, Refusal> {
    u32::try_from(value).map_err(|_| {
        Refusal::Internal(format!(
            "{value} does not fit a raw step answer's u32 header"
        ))
    })
}

/// The bytes of one section: `tensor`'s data, which must be `bytes` long.
fn section(tensor: &Option<pb::Tensor>, bytes: usize) -> Result<&[u8], Refusal> {
    match tensor {
        Some(tensor) if tensor.data.len() == bytes => Ok(&tensor.data),
        Some(tensor) => Err(Refusal::Internal(format!(
            "a step answer's tensor has {} bytes where the raw layout needs {bytes}",
            tensor.data.len()
        ))),
        None => Err(Refusal::Internal(
            "a step answer lacks a tensor the raw layout needs".into(),
        )),
    }
}
