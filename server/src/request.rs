//! Requests decoded: each `stance.v1` request that carries more than a batch id becomes the
//! inputs its call needs, checked against the batch it names (shapes, lengths, conflicts),
//! every error naming the request field.

use stance_env::task::Command;
use stance_env::{AutoresetMode, ValidConfig};
use stance_proto::v1 as pb;

use crate::convert::{autoreset_from, decode_config};
use crate::robot::RobotKind;
use crate::status::Refusal;
use crate::tensor;

/// A CreateBatch request, decoded and its configuration validated.
pub struct NewBatch {
    /// Which robot.
    pub robot: RobotKind,
    /// The configuration of every environment.
    pub config: ValidConfig,
    /// Number of environments (>= 1).
    pub num_envs: usize,
    /// Environment `i` is seeded `seed + i`.
    pub seed: u64,
    /// The autoreset mode.
    pub mode: AutoresetMode,
}

impl NewBatch {
    /// Decodes `r`.
    pub fn decode(r: &pb::CreateBatchRequest) -> Result<Self, Refusal> {
        let robot = RobotKind::decode(r.robot)?;
        if r.num_envs == 0 {
            return Err(Refusal::field("num_envs", "must be >= 1"));
        }
        let mode = autoreset_from(r.autoreset_mode)?;
        Ok(Self {
            robot,
            config: decode_config(robot, r.config.as_ref())?,
            num_envs: r.num_envs as usize,
            seed: r.seed,
            mode,
        })
    }
}

/// What a Reset asks of a batch of `n` environments, decoded.
pub struct ResetInput {
    /// Which environments (None: all).
    pub mask: Option<Vec<bool>>,
    /// Per-environment seeds (a base seed expanded to `seed + i`).
    pub seeds: Option<Vec<u64>>,
    /// Per-environment commands replacing the sampled ones.
    pub commands: Option<Vec<Command>>,
}

impl ResetInput {
    /// Decodes `r` for a batch of `n` environments.
    pub fn decode(r: &pb::ResetRequest, n: usize) -> Result<Self, Refusal> {
        let mask = mask(r.mask.as_ref(), n)?;
        let seeds = match (r.seed, r.seeds.as_ref()) {
            (Some(_), Some(_)) => {
                return Err(Refusal::field(
                    "seed, seeds",
                    "give a base seed or per-environment seeds, not both",
                ));
            }
            (Some(base), None) => Some((0..n as u64).map(|i| base.wrapping_add(i)).collect()),
            (None, Some(t)) => Some(tensor::to_u64("seeds", t, &[n])?),
            (None, None) => None,
        };
        let commands = match r.commands.len() {
            0 => None,
            len if len == n => Some(
                r.commands
                    .iter()
                    .map(|c| Command {
                        speed: c.speed,
                        height: c.height,
                    })
                    .collect(),
            ),
            len => {
                return Err(Refusal::field(
                    "commands",
                    format!("has {len} entries, expected {n} (one per environment) or none"),
                ));
            }
        };
        Ok(Self {
            mask,
            seeds,
            commands,
        })
    }
}

/// A BaselineStep's inputs for a batch of `shape = [environments, actions]`, decoded.
pub struct BaselineInput {
    /// Actions (residuals with `residual`) for the masked environments, or for all.
    pub actions: Option<Vec<f32>>,
    /// Which environments the baseline drives (None: all).
    pub mask: Option<Vec<bool>>,
    /// Whether `actions` are added to the baseline's.
    pub residual: bool,
}

impl BaselineInput {
    /// Decodes `r` for a batch of `shape = [environments, actions]`.
    pub fn decode(r: &pb::BaselineStepRequest, shape: [usize; 2]) -> Result<Self, Refusal> {
        let mask = mask(r.mask.as_ref(), shape[0])?;
        Ok(Self {
            actions: r
                .actions
                .as_ref()
                .map(|t| tensor::to_f32("actions", t, &shape))
                .transpose()?,
            mask,
            residual: r.residual,
        })
    }
}

/// The actions of a Step for a batch of `shape = [environments, actions]`.
pub fn step_actions(r: &pb::StepRequest, shape: [usize; 2]) -> Result<Vec<f32>, Refusal> {
    let actions = r
        .actions
        .as_ref()
        .ok_or_else(|| Refusal::field("actions", format!("missing; send float32 {shape:?}")))?;
    tensor::to_f32("actions", actions, &shape)
}

/// The environments a GetEpisodeStats asks about (empty: all), refused before anything is
/// built when the list is longer than the batch of `n`.
pub fn stats_indices(r: &pb::GetEpisodeStatsRequest, n: usize) -> Result<Vec<usize>, Refusal> {
    let asked = r.env_indices.len();
    if asked > n {
        return Err(Refusal::field(
            "env_indices",
            format!("has {asked} entries, more than the batch's {n} environments"),
        ));
    }
    Ok(r.env_indices.iter().map(|&i| i as usize).collect())
}

fn mask(t: Option<&pb::Tensor>, n: usize) -> Result<Option<Vec<bool>>, Refusal> {
    t.map(|t| tensor::to_bool("mask", t, &[n])).transpose()
}
