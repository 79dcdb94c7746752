//! The batches a server holds, their owners, its limits (server-wide and per client), idle
//! expiry and closing with a connection.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use stance_proto::v1 as pb;

use crate::robot::RobotKind;
use crate::served::ServedBatch;
use crate::status::{Refusal, echo};
use crate::transport::{ClientToken, ConnectionId, Peer};

/// What one server accepts.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Environments in one batch.
    pub max_envs_per_batch: usize,
    /// Batches open at once.
    pub max_batches: usize,
    /// Environments across all open batches.
    pub max_total_envs: usize,
    /// Batches one client may hold open at once.
    pub max_batches_per_client: usize,
    /// Environments across one client's open batches.
    pub max_envs_per_client: usize,
    /// A batch no call has touched for this long is closed.
    pub idle_timeout: Duration,
}

/// The client a batch's quota is counted against: the token its calls carry when the
/// server takes tokens (each token is one client, whatever its machines); otherwise, over
/// TCP, the peer's IP address (one machine is one client, whatever its connections), and
/// over a Unix-domain socket the peer's user id (one local user is one client, whatever
/// its processes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Client {
    /// A token, by its digest.
    Token(blake3::Hash),
    /// A TCP peer's IP address.
    Peer(IpAddr),
    /// A Unix-domain socket peer's user id.
    User(u32),
}

/// Who created a batch: the client its quota is counted against and the connection it
/// came on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Owner {
    /// The client, for quotas (None: neither a token nor a peer the listener could name).
    pub client: Option<Client>,
    /// The connection, for closing its batches when it closes.
    pub connection: Option<ConnectionId>,
}

impl Owner {
    /// The owner of a request carrying `token` (None: the server takes no tokens)
    /// arriving from `peer` (None: not through the server's accept loop).
    pub fn of(token: Option<&ClientToken>, peer: Option<Peer>) -> Self {
        let client = match token {
            Some(token) => Some(Client::Token(token.0)),
            None => peer.and_then(|p| p.client),
        };
        Self {
            client,
            connection: peer.map(|p| p.connection),
        }
    }
}

/// One open batch.
pub struct Entry {
    /// Who created it.
    pub owner: Owner,
    /// Which robot.
    pub robot: RobotKind,
    /// Its specs and configuration, as CreateBatch returned them.
    pub info: pb::RobotInfo,
    /// Number of environments.
    pub num_envs: usize,
    /// Calls on one batch run one at a time: the lock is taken on the async side, before
    /// the work goes to the rayon pool, so no pool thread ever waits for a batch (a worker
    /// waiting inside a parallel step could otherwise pick up a second call on the same
    /// batch and deadlock on it).
    batch: Arc<tokio::sync::Mutex<Box<dyn ServedBatch>>>,
    /// Physics substeps one step of the batch costs.
    substeps_per_step: AtomicU64,
    /// A call panicked inside the simulator: the batch may be half-updated.
    broken: AtomicBool,
    /// CloseBatch has begun: a call that gets the batch from now on is refused.
    closing: AtomicBool,
    /// The cancel flag of the latest call to get the batch, for CloseBatch to stop it.
    running: Mutex<Option<Arc<AtomicBool>>>,
    last_used: Mutex<Instant>,
}

/// Exclusive access to one batch, movable onto the pool.
pub type BatchGuard = tokio::sync::OwnedMutexGuard<Box<dyn ServedBatch>>;

impl Entry {
    /// Waits for exclusive access to the batch for a call whose cancel flag is `cancel`
    /// (set by CloseBatch, see [`Registry::close`]). A batch being closed, or broken by an
    /// earlier failure, is refused.
    pub async fn lock(&self, cancel: &Arc<AtomicBool>) -> Result<BatchGuard, Refusal> {
        let guard = self.batch.clone().lock_owned().await;
        // Registered before `closing` is read, as `close` sets `closing` before it reads
        // the flag: a call either sees the close, or is seen and cancelled by it.
        *self.running.lock().unwrap_or_else(|p| p.into_inner()) = Some(cancel.clone());
        if self.closing.load(Ordering::SeqCst) {
            return Err(Refusal::NoBatch(
                "batch_id: the batch was closed while this call waited for it".into(),
            ));
        }
        if self.broken.load(Ordering::Acquire) {
            return Err(Refusal::Internal(
                "this batch failed in an earlier call and cannot be used: close it and create another"
                    .into(),
            ));
        }
        Ok(guard)
    }

    /// Physics substeps one step of the batch costs.
    pub fn substeps_per_step(&self) -> u64 {
        self.substeps_per_step.load(Ordering::Relaxed)
    }

    /// Records a new step cost (a restored environment brought its own timing).
    pub fn set_substeps_per_step(&self, substeps: u64) {
        self.substeps_per_step.store(substeps, Ordering::Relaxed);
    }

    /// Marks the batch unusable (a call panicked while holding it).
    pub fn mark_broken(&self) {
        self.broken.store(true, Ordering::Release);
    }

    /// Whether a call holds the batch, or waits for it: such a batch is in use, however
    /// long ago that call began.
    fn in_use(&self) -> bool {
        self.batch.try_lock().is_err()
    }

    /// Refuses every call that gets the batch from now on, and cancels the one running.
    fn begin_close(&self) {
        self.closing.store(true, Ordering::SeqCst);
        let running = self
            .running
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        if let Some(cancel) = running {
            cancel.store(true, Ordering::Relaxed);
        }
    }

    /// Marks the batch as used now (a call on it began, or answered).
    pub fn touch(&self) {
        *self.last_used.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
    }

    fn idle_for(&self, now: Instant) -> Duration {
        now.saturating_duration_since(*self.last_used.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// All open batches of a server.
pub struct Registry {
    limits: Limits,
    batches: Mutex<HashMap<String, Arc<Entry>>>,
}

/// A fresh batch id: 128 bits from the operating system's random source, in hex. Ids are
/// capabilities: holding one is what lets a client use the batch, so they must not be
/// guessable from others.
fn random_id() -> Result<String, Refusal> {
    let mut bits = [0u8; 16];
    getrandom::fill(&mut bits).map_err(|e| {
        tracing::error!("no random bits for a batch id: {e}");
        Refusal::Internal("the server could not draw a batch id (see the server log)".into())
    })?;
    Ok(format!("b-{:032x}", u128::from_le_bytes(bits)))
}

impl Registry {
    /// An empty registry with `limits`.
    pub fn new(limits: Limits) -> Self {
        Self {
            limits,
            batches: Mutex::new(HashMap::new()),
        }
    }

    fn map(&self) -> MutexGuard<'_, HashMap<String, Arc<Entry>>> {
        // The map is only ever inserted into or removed from: a panic cannot leave it
        // half-updated, so a poisoned lock is safe to use.
        self.batches.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether `num_envs` more environments in one more batch of `owner` fit the limits.
    pub fn check_capacity(&self, owner: &Owner, num_envs: usize) -> Result<(), Refusal> {
        check(&self.limits, &self.map(), owner, num_envs)
    }

    /// Adds a batch of `owner` (re-checking the limits) and returns its id.
    pub fn insert(
        &self,
        owner: Owner,
        robot: RobotKind,
        info: pb::RobotInfo,
        batch: Box<dyn ServedBatch>,
    ) -> Result<String, Refusal> {
        let num_envs = batch.num_envs();
        let id = random_id()?;
        let mut map = self.map();
        check(&self.limits, &map, &owner, num_envs)?;
        let entry = Entry {
            owner,
            robot,
            info,
            num_envs,
            substeps_per_step: AtomicU64::new(batch.substeps_per_step()),
            batch: Arc::new(tokio::sync::Mutex::new(batch)),
            broken: AtomicBool::new(false),
            closing: AtomicBool::new(false),
            running: Mutex::new(None),
            last_used: Mutex::new(Instant::now()),
        };
        map.insert(id.clone(), Arc::new(entry));
        Ok(id)
    }

    /// The batch `id`, marked as used now.
    pub fn get(&self, id: &str) -> Result<Arc<Entry>, Refusal> {
        let entry = self.map().get(id).cloned().ok_or_else(|| not_found(id))?;
        entry.touch();
        Ok(entry)
    }

    /// Closes the batch `id` (CloseBatch): cancels the call running on it (a step answers
    /// CANCELLED having changed nothing; the other calls are short and finish), refuses the
    /// calls waiting for it, and returns once they have let go. The batch counts against
    /// the limits until then, so closing never lets more calls run at once than
    /// `--max-batches` open batches could. (A closed connection's batches are removed at
    /// once, their running calls cancelled: see [`Registry::close_connection`].)
    pub async fn close(&self, id: &str) -> Result<(), Refusal> {
        let entry = self.get(id)?;
        entry.begin_close();
        drop(entry.batch.lock().await);
        self.map()
            .remove(id)
            .map(|_| ())
            .ok_or_else(|| not_found(id))
    }

    /// Closes every batch created over `connection`, cancelling any call still running on
    /// one (from another connection); returns their ids.
    pub fn close_connection(&self, connection: ConnectionId) -> Vec<String> {
        let mut map = self.map();
        let owned: Vec<String> = map
            .iter()
            .filter(|(_, e)| e.owner.connection == Some(connection))
            .map(|(id, _)| id.clone())
            .collect();
        for id in &owned {
            if let Some(entry) = map.remove(id) {
                entry.begin_close();
            }
        }
        owned
    }

    /// Closes every batch idle for longer than the timeout (neither touched since, nor held
    /// by a call still running); returns their ids.
    pub fn expire_idle(&self) -> Vec<String> {
        let now = Instant::now();
        let mut map = self.map();
        let idle: Vec<String> = map
            .iter()
            .filter(|(_, e)| e.idle_for(now) > self.limits.idle_timeout && !e.in_use())
            .map(|(id, _)| id.clone())
            .collect();
        for id in &idle {
            map.remove(id);
        }
        idle
    }
}

fn check(
    limits: &Limits,
    map: &HashMap<String, Arc<Entry>>,
    owner: &Owner,
    num_envs: usize,
) -> Result<(), Refusal> {
    if num_envs > limits.max_envs_per_batch {
        return Err(Refusal::OverLimit(format!(
            "num_envs: {num_envs} exceeds this server's limit of {} environments per batch (--max-envs-per-batch)",
            limits.max_envs_per_batch
        )));
    }
    if map.len() >= limits.max_batches {
        return Err(Refusal::OverLimit(format!(
            "this server already holds its limit of {} batches (--max-batches): close one first",
            limits.max_batches
        )));
    }
    let total: usize = map.values().map(|e| e.num_envs).sum();
    if total + num_envs > limits.max_total_envs {
        return Err(Refusal::OverLimit(format!(
            "num_envs: {num_envs} more environments would exceed this server's limit of {} in total (--max-total-envs; {total} in use)",
            limits.max_total_envs
        )));
    }
    let Some(client) = owner.client else {
        return Ok(());
    };
    let (batches, envs) = map
        .values()
        .filter(|e| e.owner.client == Some(client))
        .fold((0, 0), |(b, n), e| (b + 1, n + e.num_envs));
    if batches >= limits.max_batches_per_client {
        return Err(Refusal::OverLimit(format!(
            "this client already holds its limit of {} batches (--max-batches-per-client): \
             close one first",
            limits.max_batches_per_client
        )));
    }
    if envs + num_envs > limits.max_envs_per_client {
        return Err(Refusal::OverLimit(format!(
            "num_envs: {num_envs} more environments would exceed this client's limit of {} \
             (--max-envs-per-client; {envs} in use)",
            limits.max_envs_per_client
        )));
    }
    Ok(())
}

fn not_found(id: &str) -> Refusal {
    Refusal::NoBatch(format!(
        "batch_id: no open batch {} (never created, closed, or expired after idling)",
        echo(id)
    ))
}
