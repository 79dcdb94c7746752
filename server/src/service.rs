//! The `stance.v1.StanceService` service: decode and validate each request, run the work on the
//! rayon pool (small batches inline on the runtime thread: [`crate::placement`]), encode
//! the answer.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use stance_env::task::{Command, EnvConfig};
use stance_env::{AutoresetMode, Batch, ValidConfig};
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_server::StanceService as Stance;
use tonic::{Request, Response, Status};

use crate::convert::{env_config, known_enum};
use crate::placement::{self, Placement};
use crate::registry::{Entry, Owner, Registry};
use crate::seal::Sealer;
use crate::served::{ResetInput, ServedBatch, largest_step_response_len, robot_info};
use crate::status::from_env;
use crate::tensor;

/// The service over a registry of batches.
#[derive(Clone)]
pub struct StanceService {
    registry: Arc<Registry>,
    max_message_bytes: usize,
    max_substeps_per_call: u64,
    sealer: Sealer,
    pools: Pools,
}

impl StanceService {
    /// A service holding its batches in `registry`, answering RESOURCE_EXHAUSTED for any
    /// request or response over `max_message_bytes` (tonic's own limit, set above ours,
    /// would answer OUT_OF_RANGE, and for an oversized response only after the batch had
    /// changed) and for any batch whose step would cost more than `max_substeps_per_call`
    /// physics substeps. Snapshots are sealed by `sealer`; calls run on `pools`.
    pub fn new(
        registry: Arc<Registry>,
        max_message_bytes: usize,
        max_substeps_per_call: u64,
        sealer: Sealer,
        pools: Pools,
    ) -> Self {
        Self {
            registry,
            max_message_bytes,
            max_substeps_per_call,
            sealer,
            pools,
        }
    }

    /// Refuses a batch whose one step would cost more than the per-call work budget.
    fn work_fits(&self, substeps: u64) -> Result<(), Status> {
        if substeps <= self.max_substeps_per_call {
            return Ok(());
        }
        Err(Status::resource_exhausted(format!(
            "one step of this batch would cost {substeps} physics substeps (environments x \
             env_step / substep), over this server's --max-substeps-per-call {}: use fewer \
             environments or a coarser config.timing",
            self.max_substeps_per_call
        )))
    }

    fn request_fits(&self, request: &impl prost::Message) -> Result<(), Status> {
        let size = request.encoded_len();
        if size > self.max_message_bytes {
            return Err(Status::resource_exhausted(format!(
                "the request is {size} bytes, over this server's --max-message-bytes {}",
                self.max_message_bytes
            )));
        }
        Ok(())
    }

    /// Refuses a batch whose largest answer (see [`largest_step_response_len`]) could be
    /// over the message limit: it could be stepped but not answered.
    fn answers_fit(&self, robot: pb::Robot, n: usize) -> Result<(), Status> {
        let (largest, name): (fn(usize) -> usize, _) = match robot {
            pb::Robot::Biped => (largest_step_response_len::<7, 2>, "bipeds"),
            _ => (largest_step_response_len::<5, 1>, "hoppers"),
        };
        let limit = self.max_message_bytes;
        if largest(n) <= limit {
            return Ok(());
        }
        // The largest batch that fits: the bound grows with `n`, so bisect below `n`.
        let (mut fits, mut over) = (0, n);
        while over - fits > 1 {
            let mid = fits + (over - fits) / 2;
            if largest(mid) <= limit {
                fits = mid;
            } else {
                over = mid;
            }
        }
        Err(Status::resource_exhausted(format!(
            "num_envs: a batch of {n} {name} can answer Step with up to {} bytes, over this \
             server's --max-message-bytes {limit}: use at most {fits} environments per batch \
             or raise the limit",
            largest(n)
        )))
    }

    /// The answer to a read-only call, or RESOURCE_EXHAUSTED if it is over the message limit
    /// (calls that change a batch cannot be: [`Self::answers_fit`] bounds them up front).
    fn response<T: prost::Message>(&self, response: T) -> Result<Response<T>, Status> {
        let size = response.encoded_len();
        if size > self.max_message_bytes {
            return Err(Status::resource_exhausted(format!(
                "the response would be {size} bytes, over this server's --max-message-bytes {}: use smaller batches or raise the limit",
                self.max_message_bytes
            )));
        }
        Ok(Response::new(response))
    }
}

/// Steps costing more physics substeps than this (about 0.05-0.1 s of one core) run on
/// the long-call pool, so that they never queue ahead of other clients' short calls.
pub const LONG_CALL_SUBSTEPS: u64 = 100_000;

/// The two pools calls run on. rayon gives queued jobs a worker only once its current work
/// is done, so a many-second step on the shared pool would hold every other client's
/// 0.3 ms step back until it finished; long steps get a pool of their own instead (the
/// operating system then shares the cores between the two).
#[derive(Clone)]
pub struct Pools {
    /// Calls on batches whose step costs over [`LONG_CALL_SUBSTEPS`] (the others run on
    /// the global pool).
    pub long: Arc<rayon::ThreadPool>,
    /// Calls on batches whose step costs at most this many substeps run inline on the
    /// runtime thread instead ([`crate::placement`]).
    pub inline_substeps: u64,
}

/// Runs `work` on `pool` (None: the global pool) and waits for it without blocking the
/// runtime. A panic inside is caught (rayon would abort the process), logged and reported
/// as INTERNAL.
async fn on_pool<T: Send + 'static>(
    pool: Option<&rayon::ThreadPool>,
    work: impl FnOnce() -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    let (done, result) = tokio::sync::oneshot::channel();
    let job = move || {
        let outcome = catch_unwind(AssertUnwindSafe(work)).unwrap_or_else(|_| {
            tracing::error!("a call panicked inside the simulator");
            Err(Status::internal(
                "the call failed inside the simulator (see the server log)",
            ))
        });
        // The receiver is gone only if the client went away; nothing to report then.
        let _ = done.send(outcome);
    };
    match pool {
        Some(pool) => pool.spawn(job),
        None => rayon::spawn(job),
    }
    result
        .await
        .map_err(|_| Status::internal("the simulator's worker pool stopped"))?
}

/// Sets its flag when dropped: when the call's future is dropped (the client cancelled,
/// its deadline passed, or its connection went), the work on the pool sees the flag at its
/// next control tick and stops, changing nothing.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Runs `work` on the batch of `entry`, where its [`Placement`] says, holding the batch for
/// its duration. A call that succeeds is committed; one that fails (its answer could not be
/// built, the call was cancelled, or it panicked) is rolled back, so the batch is as it was
/// before the call. Only if rolling back panics too is the batch marked broken.
async fn with_batch<T: Send + 'static>(
    pools: &Pools,
    entry: Arc<Entry>,
    work: impl FnOnce(&mut dyn ServedBatch, &AtomicBool) -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    let mut guard = entry.lock().await?;
    let cancel = Arc::new(AtomicBool::new(false));
    let _cancel_on_drop = CancelOnDrop(cancel.clone());
    let placement = Placement::of(entry.substeps_per_step(), pools.inline_substeps);
    let work = move || {
        let batch = guard.as_mut();
        match catch_unwind(AssertUnwindSafe(|| work(&mut *batch, &cancel))) {
            Ok(Ok(answer)) => {
                batch.commit();
                Ok(answer)
            }
            Ok(Err(status)) => {
                batch.rollback();
                Err(status)
            }
            Err(_) => {
                tracing::error!("a call panicked inside the simulator; its changes were undone");
                if catch_unwind(AssertUnwindSafe(|| batch.rollback())).is_err() {
                    tracing::error!("undoing the call panicked too; the batch is unusable");
                    entry.mark_broken();
                }
                Err(Status::internal(
                    "the call failed inside the simulator and changed nothing (see the server log)",
                ))
            }
        }
    };
    match placement {
        Placement::Inline => placement::inline(work),
        Placement::Shared => on_pool(None, work).await,
        Placement::Long => on_pool(Some(&pools.long), work).await,
    }
}

fn robot_enum(value: i32) -> Result<pb::Robot, Status> {
    match known_enum::<pb::Robot>("robot", value)? {
        pb::Robot::Unspecified => Err(Status::invalid_argument(
            "robot: choose ROBOT_HOPPER or ROBOT_BIPED (ListRobots lists them)",
        )),
        robot => Ok(robot),
    }
}

fn build(
    robot: pb::Robot,
    config: &ValidConfig,
    n: usize,
    seed: u64,
    mode: AutoresetMode,
) -> Result<(Box<dyn ServedBatch>, pb::RobotInfo), Status> {
    Ok(match robot {
        pb::Robot::Biped => (
            Box::new(Batch::<7, 2>::new(config, n, seed, mode).map_err(from_env)?),
            robot_info::<7, 2>(config.get()),
        ),
        _ => (
            Box::new(Batch::<5, 1>::new(config, n, seed, mode).map_err(from_env)?),
            robot_info::<5, 1>(config.get()),
        ),
    })
}

fn optional_mask(t: Option<&pb::Tensor>, n: usize) -> Result<Option<Vec<bool>>, Status> {
    t.map(|t| tensor::to_bool("mask", t, &[n])).transpose()
}

#[tonic::async_trait]
impl Stance for StanceService {
    async fn list_robots(
        &self,
        _: Request<pb::ListRobotsRequest>,
    ) -> Result<Response<pb::ListRobotsResponse>, Status> {
        let config = EnvConfig::default();
        Ok(Response::new(pb::ListRobotsResponse {
            robots: vec![robot_info::<5, 1>(&config), robot_info::<7, 2>(&config)],
        }))
    }

    async fn create_batch(
        &self,
        request: Request<pb::CreateBatchRequest>,
    ) -> Result<Response<pb::CreateBatchResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let owner = Owner::of(request.remote_addr());
        let r = request.into_inner();
        let robot = robot_enum(r.robot)?;
        let n = r.num_envs as usize;
        if n == 0 {
            return Err(Status::invalid_argument("num_envs: must be >= 1"));
        }
        let mode = match known_enum("autoreset_mode", r.autoreset_mode)? {
            pb::AutoresetMode::Unspecified | pb::AutoresetMode::NextStep => AutoresetMode::NextStep,
            pb::AutoresetMode::SameStep => AutoresetMode::SameStep,
            pb::AutoresetMode::Disabled => AutoresetMode::Disabled,
        };
        let config = ValidConfig::new(env_config(r.config.as_ref())?).map_err(from_env)?;
        self.work_fits(config.substeps_per_step().saturating_mul(n as u64))?;
        self.registry.check_capacity(&owner, n)?;
        self.answers_fit(robot, n)?;
        let (batch, info) = on_pool(None, move || build(robot, &config, n, r.seed, mode)).await?;
        let id = self.registry.insert(owner, robot, info.clone(), batch)?;
        tracing::info!(batch_id = %id, robot = info.name, num_envs = n, ?mode, "batch created");
        let mode = match mode {
            AutoresetMode::NextStep => pb::AutoresetMode::NextStep,
            AutoresetMode::SameStep => pb::AutoresetMode::SameStep,
            AutoresetMode::Disabled => pb::AutoresetMode::Disabled,
        };
        Ok(Response::new(pb::CreateBatchResponse {
            batch_id: id,
            spec: Some(info),
            num_envs: n as u32,
            autoreset_mode: mode as i32,
        }))
    }

    async fn reset(
        &self,
        request: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let n = entry.num_envs;
        let mask = optional_mask(r.mask.as_ref(), n)?;
        let seeds = match (r.seed, r.seeds.as_ref()) {
            (Some(_), Some(_)) => {
                return Err(Status::invalid_argument(
                    "seed, seeds: give a base seed or per-environment seeds, not both",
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
                return Err(Status::invalid_argument(format!(
                    "commands: has {len} entries, expected {n} (one per environment) or none"
                )));
            }
        };
        let input = ResetInput {
            mask,
            seeds,
            commands,
        };
        let response = with_batch(&self.pools, entry, move |b, _| b.reset(&input)).await?;
        Ok(Response::new(response))
    }

    async fn step(
        &self,
        request: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let shape = [
            entry.num_envs,
            entry
                .info
                .action
                .as_ref()
                .map_or(0, |a| a.shape[0] as usize),
        ];
        let actions = r.actions.as_ref().ok_or_else(|| {
            Status::invalid_argument(format!("actions: missing; send float32 {shape:?}"))
        })?;
        let actions = tensor::to_f32("actions", actions, &shape)?;
        let response = with_batch(&self.pools, entry, move |b, cancel| {
            b.step(&actions, cancel)
        })
        .await?;
        Ok(Response::new(response))
    }

    type StepStreamStream = crate::step_stream::Responses;

    async fn step_stream(
        &self,
        request: Request<tonic::Streaming<pb::StepStreamRequest>>,
    ) -> Result<Response<Self::StepStreamStream>, Status> {
        let inbound = request.into_inner();
        Ok(Response::new(crate::step_stream::responses(
            self.clone(),
            inbound,
        )))
    }

    async fn baseline_step(
        &self,
        request: Request<pb::BaselineStepRequest>,
    ) -> Result<Response<pb::BaselineStepResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let n = entry.num_envs;
        let shape = [
            n,
            entry
                .info
                .action
                .as_ref()
                .map_or(0, |a| a.shape[0] as usize),
        ];
        let mask = optional_mask(r.mask.as_ref(), n)?;
        let actions = r
            .actions
            .as_ref()
            .map(|t| tensor::to_f32("actions", t, &shape))
            .transpose()?;
        let residual = r.residual;
        let response = with_batch(&self.pools, entry, move |b, cancel| {
            b.baseline_step(actions.as_deref(), mask.as_deref(), residual, cancel)
        })
        .await?;
        Ok(Response::new(response))
    }

    async fn get_episode_stats(
        &self,
        request: Request<pb::GetEpisodeStatsRequest>,
    ) -> Result<Response<pb::GetEpisodeStatsResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let (asked, n) = (r.env_indices.len(), entry.num_envs);
        if asked > n {
            return Err(Status::invalid_argument(format!(
                "env_indices: has {asked} entries, more than the batch's {n} environments"
            )));
        }
        let indices: Vec<usize> = r.env_indices.iter().map(|&i| i as usize).collect();
        let stats = with_batch(&self.pools, entry, move |b, _| b.stats(&indices)).await?;
        self.response(stats)
    }

    async fn snapshot(
        &self,
        request: Request<pb::SnapshotRequest>,
    ) -> Result<Response<pb::SnapshotResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let robot = entry.robot;
        let index = r.env_index as usize;
        let state = with_batch(&self.pools, entry, move |b, _| b.snapshot(index)).await?;
        self.response(pb::SnapshotResponse {
            robot: robot as i32,
            state: self.sealer.seal(robot, &state),
        })
    }

    async fn restore(
        &self,
        request: Request<pb::RestoreRequest>,
    ) -> Result<Response<pb::RestoreResponse>, Status> {
        self.request_fits(request.get_ref())?;
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let body = self.sealer.open(entry.robot, &r.state)?;
        let (index, body) = (r.env_index as usize, body.to_vec());
        let budget = self.max_substeps_per_call;
        let costs = entry.clone();
        let response = with_batch(&self.pools, entry, move |b, _| {
            let restored = b.restore(index, &body)?;
            // The snapshot's timing is its own: the batch must still fit the work budget.
            let cost = b.substeps_per_step();
            if cost > budget {
                return Err(Status::resource_exhausted(format!(
                    "state: with this snapshot a step of the batch would cost {cost} physics \
                     substeps, over this server's --max-substeps-per-call {budget}"
                )));
            }
            costs.set_substeps_per_step(cost);
            Ok(restored)
        })
        .await?;
        Ok(Response::new(response))
    }

    async fn close_batch(
        &self,
        request: Request<pb::CloseBatchRequest>,
    ) -> Result<Response<pb::CloseBatchResponse>, Status> {
        let id = request.into_inner().batch_id;
        self.registry.remove(&id)?;
        tracing::info!(batch_id = %id, "batch closed");
        Ok(Response::new(pb::CloseBatchResponse {}))
    }
}
