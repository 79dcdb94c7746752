//! The `stance.v1.StanceService` service: each handler decodes its request
//! ([`crate::request`]), runs the call on the rayon pool (small batches inline on the
//! runtime thread: [`crate::placement`]) and answers; every refusal becomes a gRPC status
//! in one place ([`crate::status`]).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use stance_env::Batch;
use stance_env::task::EnvConfig;
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_server::StanceService as Stance;
use tonic::{Request, Response, Status};

use crate::convert::autoreset_to;
use crate::inflight::{Gate, answer};
use crate::placement::{self, Placement};
use crate::registry::{Entry, Owner, Registry};
use crate::request::{self, BaselineInput, NewBatch, ResetInput};
use crate::robot::{ForRobot, RobotKind};
use crate::seal::Sealer;
use crate::served::{ServedBatch, largest_step_response_len, robot_info};
use crate::status::Refusal;
use crate::transport::Peer;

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
    /// response over `max_message_bytes` (checked before a batch changes: tonic's own
    /// encoding limit would refuse an oversized answer only after it had) and for any batch
    /// whose step would cost more than `max_substeps_per_call` physics substeps. Requests
    /// over the limit never get here: [`crate::inflight`] refuses them as their header
    /// arrives. Snapshots are sealed by `sealer`; calls run on `pools`.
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
    fn work_fits(&self, substeps: u64) -> Result<(), Refusal> {
        if substeps <= self.max_substeps_per_call {
            return Ok(());
        }
        Err(Refusal::OverLimit(format!(
            "one step of this batch would cost {substeps} physics substeps (environments x \
             env_step / substep), over this server's --max-substeps-per-call {}: use fewer \
             environments or a coarser config.timing",
            self.max_substeps_per_call
        )))
    }

    /// Refuses a batch whose largest answer (see [`largest_step_response_len`]) could be
    /// over the message limit: it could be stepped but not answered.
    fn answers_fit(&self, robot: RobotKind, n: usize) -> Result<(), Refusal> {
        let largest = |n| robot.dispatch(LargestAnswer(n));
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
        Err(Refusal::OverLimit(format!(
            "num_envs: a batch of {n} {}s can answer Step with up to {} bytes, over this \
             server's --max-message-bytes {limit}: use at most {fits} environments per batch \
             or raise the limit",
            robot.name(),
            largest(n)
        )))
    }

    /// The answer to a read-only call, or RESOURCE_EXHAUSTED if it is over the message limit
    /// (calls that change a batch cannot be: [`Self::answers_fit`] bounds them up front).
    fn response<T: prost::Message>(
        &self,
        gate: Option<&Gate>,
        response: T,
    ) -> Result<Response<T>, Refusal> {
        let size = response.encoded_len();
        within_message_limit(size, self.max_message_bytes)?;
        Ok(answer(gate, response, size))
    }

    /// [`with_batch`] for a call whose answer is `work`'s message: the answer is charged to
    /// the call's `gate` before the batch is released, so that the client's next call on
    /// the batch, checked at its turn, counts it. An answer over `--max-message-bytes` (a
    /// read-only call's: [`Self::answers_fit`] bounds the others up front) is
    /// RESOURCE_EXHAUSTED.
    async fn answered_on_batch<T: prost::Message + Send + 'static>(
        &self,
        entry: Arc<Entry>,
        gate: Option<&Gate>,
        work: impl FnOnce(&mut dyn ServedBatch, &AtomicBool) -> Result<T, Refusal> + Send + 'static,
    ) -> Result<Response<T>, Status> {
        let (charged_to, max_bytes) = (gate.cloned(), self.max_message_bytes);
        let response = with_batch(&self.pools, entry, gate, move |batch, cancel| {
            let message = work(batch, cancel)?;
            let size = message.encoded_len();
            within_message_limit(size, max_bytes)?;
            Ok(answer(charged_to.as_ref(), message, size))
        })
        .await?;
        Ok(response)
    }
}

/// Refuses an answer of `size` bytes over `--max-message-bytes` (`max`).
fn within_message_limit(size: usize, max: usize) -> Result<(), Refusal> {
    if size > max {
        return Err(Refusal::OverLimit(format!(
            "the response would be {size} bytes, over this server's --max-message-bytes {max}: use smaller batches or raise the limit"
        )));
    }
    Ok(())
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
    work: impl FnOnce() -> Result<T, Refusal> + Send + 'static,
) -> Result<T, Refusal> {
    let (done, result) = tokio::sync::oneshot::channel();
    let job = move || {
        let outcome = catch_unwind(AssertUnwindSafe(work)).unwrap_or_else(|_| {
            tracing::error!("a call panicked inside the simulator");
            Err(Refusal::Internal(
                "the call failed inside the simulator (see the server log)".into(),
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
        .map_err(|_| Refusal::Internal("the simulator's worker pool stopped".into()))?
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
    gate: Option<&Gate>,
    work: impl FnOnce(&mut dyn ServedBatch, &AtomicBool) -> Result<T, Refusal> + Send + 'static,
) -> Result<T, Refusal> {
    let cancel = Arc::new(AtomicBool::new(false));
    let _cancel_on_drop = CancelOnDrop(cancel.clone());
    let mut guard = entry.lock(&cancel).await?;
    // Checked at the call's turn, not on arrival: calls sent at once queue here, and the
    // answers of those ahead of a call may fill its client's share while it waits.
    if let Some(gate) = gate {
        gate.check()?;
    }
    let placement = Placement::of(entry.substeps_per_step(), pools.inline_substeps);
    let work = move || {
        let batch = guard.as_mut();
        // Inline means on this thread throughout: a parallel step from here would hand its
        // chunks to the pool and wait (placement.rs).
        batch.set_parallel(placement != Placement::Inline);
        let outcome = catch_unwind(AssertUnwindSafe(|| work(&mut *batch, &cancel)));
        // Idle time counts from the answer: a call longer than --idle-timeout does not
        // leave its batch to expire at once.
        entry.touch();
        match outcome {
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
                Err(Refusal::Internal(
                    "the call failed inside the simulator and changed nothing (see the server log)"
                        .into(),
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

/// The bound [`largest_step_response_len`] of a batch of this many environments.
struct LargestAnswer(usize);

impl ForRobot for LargestAnswer {
    type Output = usize;
    fn run<const N: usize, const L: usize>(self, _: RobotKind) -> usize {
        largest_step_response_len::<N, L>(self.0)
    }
}

/// The specs of a robot under a configuration.
struct Info<'a>(&'a EnvConfig);

impl ForRobot for Info<'_> {
    type Output = pb::RobotInfo;
    fn run<const N: usize, const L: usize>(self, kind: RobotKind) -> pb::RobotInfo {
        robot_info::<N, L>(kind, self.0)
    }
}

/// Builds a batch: its environments and its specs.
struct Build<'a>(&'a NewBatch);

impl ForRobot for Build<'_> {
    type Output = Result<(Box<dyn ServedBatch>, pb::RobotInfo), Refusal>;
    fn run<const N: usize, const L: usize>(self, kind: RobotKind) -> Self::Output {
        let b = self.0;
        let batch = Batch::<N, L>::new(&b.config, b.num_envs, b.seed, b.mode)?;
        Ok((Box::new(batch), robot_info::<N, L>(kind, b.config.get())))
    }
}

/// The number of actions per environment of the batch `entry`.
fn action_shape(entry: &Entry) -> [usize; 2] {
    let per_env = entry
        .info
        .action
        .as_ref()
        .map_or(0, |a| a.shape[0] as usize);
    [entry.num_envs, per_env]
}

#[tonic::async_trait]
impl Stance for StanceService {
    async fn list_robots(
        &self,
        _: Request<pb::ListRobotsRequest>,
    ) -> Result<Response<pb::ListRobotsResponse>, Status> {
        let robots = RobotKind::ALL
            .map(|robot| robot.dispatch(Info(&EnvConfig::default_for_legs(robot.legs()))));
        Ok(Response::new(pb::ListRobotsResponse {
            robots: robots.to_vec(),
        }))
    }

    async fn create_batch(
        &self,
        request: Request<pb::CreateBatchRequest>,
    ) -> Result<Response<pb::CreateBatchResponse>, Status> {
        let owner = Owner::of(request.extensions().get(), Peer::of(&request));
        let new = NewBatch::decode(request.get_ref())?;
        let (robot, n, mode) = (new.robot, new.num_envs, new.mode);
        self.work_fits(new.config.substeps_per_step().saturating_mul(n as u64))?;
        self.registry.check_capacity(&owner, n)?;
        self.answers_fit(robot, n)?;
        let (batch, info) = on_pool(None, move || robot.dispatch(Build(&new))).await?;
        let id = self.registry.insert(owner, robot, info.clone(), batch)?;
        tracing::info!(batch_id = %id, robot = info.name, num_envs = n, ?mode, "batch created");
        Ok(Response::new(pb::CreateBatchResponse {
            batch_id: id,
            spec: Some(info),
            num_envs: n as u32,
            autoreset_mode: autoreset_to(mode) as i32,
        }))
    }

    async fn reset(
        &self,
        request: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetResponse>, Status> {
        let gate = Gate::of(&request);
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let input = ResetInput::decode(&r, entry.num_envs)?;
        self.answered_on_batch(entry, gate.as_ref(), move |b, _| b.reset(&input))
            .await
    }

    async fn step(
        &self,
        request: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        let gate = Gate::of(&request);
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let actions = request::step_actions(&r, action_shape(&entry))?;
        self.answered_on_batch(entry, gate.as_ref(), move |b, cancel| {
            b.step(&actions, cancel)
        })
        .await
    }

    type StepStreamStream = crate::step_stream::Responses;

    async fn step_stream(
        &self,
        request: Request<tonic::Streaming<pb::StepStreamRequest>>,
    ) -> Result<Response<Self::StepStreamStream>, Status> {
        // Each step's answer is held by the stream as it sends it, not by the step.
        let gate = Gate::of(&request).map(|gate| gate.checking_only());
        let inbound = request.into_inner();
        Ok(Response::new(crate::step_stream::responses(
            self.clone(),
            inbound,
            gate,
        )))
    }

    async fn baseline_step(
        &self,
        request: Request<pb::BaselineStepRequest>,
    ) -> Result<Response<pb::BaselineStepResponse>, Status> {
        let gate = Gate::of(&request);
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let input = BaselineInput::decode(&r, action_shape(&entry))?;
        self.answered_on_batch(entry, gate.as_ref(), move |b, cancel| {
            b.baseline_step(&input, cancel)
        })
        .await
    }

    async fn get_episode_stats(
        &self,
        request: Request<pb::GetEpisodeStatsRequest>,
    ) -> Result<Response<pb::GetEpisodeStatsResponse>, Status> {
        let gate = Gate::of(&request);
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let indices = request::stats_indices(&r, entry.num_envs)?;
        self.answered_on_batch(entry, gate.as_ref(), move |b, _| b.stats(&indices))
            .await
    }

    async fn snapshot(
        &self,
        request: Request<pb::SnapshotRequest>,
    ) -> Result<Response<pb::SnapshotResponse>, Status> {
        let gate = Gate::of(&request);
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let (robot, index) = (entry.robot, r.env_index as usize);
        let state = with_batch(&self.pools, entry, gate.as_ref(), move |b, _| {
            b.snapshot(index)
        })
        .await?;
        Ok(self.response(
            gate.as_ref(),
            pb::SnapshotResponse {
                robot: robot.proto(),
                state: self.sealer.seal(robot, &state),
            },
        )?)
    }

    async fn restore(
        &self,
        request: Request<pb::RestoreRequest>,
    ) -> Result<Response<pb::RestoreResponse>, Status> {
        let gate = Gate::of(&request);
        let r = request.into_inner();
        let entry = self.registry.get(&r.batch_id)?;
        let body = self.sealer.open(entry.robot, &r.state)?.to_vec();
        let (index, budget, costs) = (
            r.env_index as usize,
            self.max_substeps_per_call,
            entry.clone(),
        );
        let response = with_batch(&self.pools, entry, gate.as_ref(), move |b, _| {
            let restored = b.restore(index, &body)?;
            // The snapshot's timing is its own: the batch must still fit the work budget.
            let cost = b.substeps_per_step();
            if cost > budget {
                return Err(Refusal::OverLimit(format!(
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
        // On a task of its own, so that the close completes even if this call is dropped
        // (its deadline passing while a step stops) instead of leaving the batch half-closed.
        let registry = self.registry.clone();
        let closing = id.clone();
        tokio::spawn(async move { registry.close(&closing).await })
            .await
            .map_err(|_| Refusal::Internal("closing the batch failed".into()))??;
        tracing::info!(batch_id = %id, "batch closed");
        Ok(Response::new(pb::CloseBatchResponse {}))
    }
}
