//! `stance serve`: the gRPC service on tonic + tokio, with stepping on a rayon pool, the
//! standard health and reflection services, limits, idle expiry and graceful shutdown.

use std::io::{IsTerminal, Write};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use futures_util::future::Either;
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_server::StanceServiceServer;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic_health::ServingStatus;

use crate::frames::Frames;
use crate::inflight::{InFlight, InFlightLayer};
use crate::listen::{ListenAddr, Listener};
use crate::registry::{Limits, Registry};
use crate::seal::Sealer;
use crate::service::{Pools, StanceService};
use crate::transport::{ConnectionPolicy, TokenCheck, incoming};

/// `--max-envs-per-batch` when not given (`stance bench` steps no larger batch).
pub const DEFAULT_MAX_ENVS_PER_BATCH: usize = 65_536;

/// Flags of `stance serve`.
#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Address to listen on: IP:PORT (port 0 picks a free port), or unix:PATH for a
    /// Unix-domain socket (Linux, macOS), which only this machine's users that may open PATH
    /// can reach. The socket file is created, removed when the server stops, and replaced
    /// at start only if nobody listens on it (a server killed with SIGKILL leaves it); a
    /// live socket or another kind of file there is an error. The address actually bound is
    /// printed on stdout as `stance serve: listening on IP:PORT` (or `unix:/absolute/path`).
    /// A Unix socket without TLS also speaks frames beside gRPC: the unary calls as
    /// length-prefixed messages, the Python client's fast path (the README's "Frames beside
    /// gRPC"; the gRPC handlers' answers and checks under the same limits, except that a
    /// call over `--request-timeout` is DEADLINE_EXCEEDED rather than CANCELLED).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub addr: ListenAddr,
    /// Simulation threads (the rayon pool every step runs on), at most 1024; default: one
    /// per core.
    #[arg(long, value_parser = crate::thread_count)]
    pub threads: Option<usize>,
    /// Batches whose step costs at most this many physics substeps (environments ×
    /// env_step / substep) are stepped inline on the I/O thread, saving the hop to the
    /// simulation pool and back (two thread wake-ups, which cost more than one hopper's
    /// physics); 0 steps every batch on the pool.
    #[arg(long, default_value_t = crate::placement::INLINE_SUBSTEPS)]
    pub inline_substeps: u64,
    /// Most environments one batch may hold (CreateBatch beyond it: RESOURCE_EXHAUSTED).
    #[arg(long, default_value_t = DEFAULT_MAX_ENVS_PER_BATCH)]
    pub max_envs_per_batch: usize,
    /// Most batches open at once.
    #[arg(long, default_value_t = 256)]
    pub max_batches: usize,
    /// Most environments across all open batches.
    #[arg(long, default_value_t = 200_000)]
    pub max_total_envs: usize,
    /// Largest gRPC message accepted or sent, in bytes. A batch whose Step answer could
    /// outgrow it is refused at CreateBatch: at worst (every env ending an episode at once)
    /// a hopper adds 561 B and a biped 857 B, so the default would hold 119k hoppers or 78k
    /// bipeds per batch (above --max-envs-per-batch's default: that limit comes first).
    /// A request message declaring more is refused, as its header arrives, with
    /// RESOURCE_EXHAUSTED (tonic's own decode limit is the same number).
    #[arg(long, default_value_t = 64 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Most bytes of messages in flight at once, across all connections: a request that
    /// spans HTTP/2 frames holds its declared length from its header until its last byte
    /// (one that does not fit is refused with RESOURCE_EXHAUSTED, unread), and an answer of
    /// more than 16 KiB its size until it has been sent. Requests that arrive in one frame
    /// (at most 16 KiB) hold nothing. At least --max-message-bytes.
    #[arg(long, default_value_t = 256 * 1024 * 1024)]
    pub max_inflight_bytes: usize,
    /// Most of --max-inflight-bytes one client may hold (a client as for
    /// --max-connections-per-client): its requests being received, and its answers of
    /// more than 16 KiB until it has read them. A request that would take a client over
    /// its share is refused with RESOURCE_EXHAUSTED, unread; a client whose unread answers
    /// fill its share has its calls on batches (Reset, Step, StepStream's steps, ...)
    /// refused so until it reads; a connection that takes none of such an answer for
    /// --request-timeout is closed. Default over TCP a quarter of
    /// --max-inflight-bytes (at least --max-message-bytes); on a Unix socket, where every
    /// process of the local user is one client, --max-inflight-bytes (set it lower to keep
    /// local users from each other).
    #[arg(long)]
    pub max_inflight_bytes_per_client: Option<usize>,
    /// Most physics substeps one Step or BaselineStep may cost (environments × env_step /
    /// substep); a batch over it is refused at CreateBatch (and a snapshot that would take
    /// it over, at Restore) with RESOURCE_EXHAUSTED. The default would hold 100k hoppers
    /// at the default timing (above --max-envs-per-batch's default: that limit comes
    /// first), about 2-4 s of one core per call at worst.
    #[arg(long, default_value_t = 10_000_000)]
    pub max_substeps_per_call: u64,
    /// Most batches one client may hold open; default --max-batches. A client is one token
    /// when the server takes tokens (--auth-token/--auth-token-file); otherwise one peer IP
    /// address over TCP, one peer user id over a Unix socket.
    #[arg(long)]
    pub max_batches_per_client: Option<usize>,
    /// Most environments across one client's batches (a client as for
    /// --max-batches-per-client); default --max-total-envs.
    #[arg(long)]
    pub max_envs_per_client: Option<usize>,
    /// Close a connection's batches as soon as the connection closes (a crashed client's
    /// batches free their quota at once instead of after --idle-timeout). Clients must then
    /// keep one connection for a batch's life (the Python client does).
    #[arg(long)]
    pub close_on_disconnect: bool,
    /// Require `authorization: Bearer TOKEN` metadata on every stance.v1 call (health and
    /// reflection stay open). Visible in the process list: prefer --auth-token-file.
    #[arg(long, conflicts_with = "auth_token_file")]
    pub auth_token: Option<String>,
    /// Read the tokens this server accepts from this file, one a line (surrounding
    /// whitespace and blank lines dropped): one token per client (or per team), each with
    /// its own per-client quota.
    #[arg(long)]
    pub auth_token_file: Option<std::path::PathBuf>,
    /// Serve TLS only (HTTP/2 over TLS 1.2/1.3, rustls) with this PEM certificate chain;
    /// needs --tls-key. Plaintext connections are then refused. Clients trust the chain's
    /// root (the Python client: Client(tls_root_cert=...) or STANCE_TLS_ROOT_CERT).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
    /// Seconds a call may take, from its first byte to its answer (a stalled request body
    /// included), and a stream's message from its first byte to its last; past it the call
    /// is answered CANCELLED (over frames: DEADLINE_EXCEEDED) and, if it was stepping,
    /// stops at its next control tick having changed nothing. A client's shorter deadline
    /// applies too. A connection whose client takes none of an answer over 16 KiB for this
    /// long is closed.
    #[arg(long, default_value_t = 300.0)]
    pub request_timeout: f64,
    /// Most connections open at once; further ones wait in the listen backlog.
    #[arg(long, default_value_t = 256)]
    pub max_connections: usize,
    /// Most connections one client may hold open at once (one peer IP address over TCP,
    /// one peer user id over a Unix socket: connections are counted before any token), so
    /// that one client's idle connections cannot lock every other client out; a client's
    /// further connections are closed as they come. Default over TCP a quarter of
    /// --max-connections (at least 8); on a Unix socket, where every process of the local
    /// user is one client, --max-connections.
    #[arg(long)]
    pub max_connections_per_client: Option<usize>,
    /// Most concurrent calls (HTTP/2 streams) on one connection.
    #[arg(long, default_value_t = 32)]
    pub max_streams_per_connection: u32,
    /// Seconds between HTTP/2 keepalive pings; a peer that does not answer within 20 s is
    /// dropped (with --close-on-disconnect, its batches too).
    #[arg(long, default_value_t = 30.0)]
    pub keepalive: f64,
    /// Seconds a batch may sit untouched before the server closes it.
    #[arg(long, default_value_t = 600.0)]
    pub idle_timeout: f64,
    /// Seconds between SIGINT/SIGTERM and closing the listener, during which the health
    /// service reports NOT_SERVING so load balancers and clients can drain.
    #[arg(long, default_value_t = 0.5)]
    pub shutdown_grace: f64,
    /// Log format on stderr (the level comes from RUST_LOG, default `info`).
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// For a server started by another program (the Python client does this): shut down,
    /// as on SIGTERM, when standard input reaches end-of-file (the starter closed its end
    /// of the pipe, or died) or when the parent process exits (this process is re-parented).
    /// Keep stdin open (a pipe) when using it: with stdin from /dev/null the server stops at
    /// once.
    #[arg(long)]
    pub exit_with_parent: bool,
}

/// Log formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

fn seconds(flag: &str, value: f64) -> Result<Duration> {
    Duration::try_from_secs_f64(value)
        .with_context(|| format!("{flag} must be a number of seconds >= 0, got {value}"))
}

/// A duration that must be above zero: a zero `--request-timeout` would time out every
/// call, a zero `--keepalive` ping without pause, a zero `--idle-timeout` close every batch
/// between two calls.
fn positive_seconds(flag: &str, value: f64) -> Result<Duration> {
    match Duration::try_from_secs_f64(value) {
        Ok(duration) if !duration.is_zero() => Ok(duration),
        _ => anyhow::bail!("{flag} must be a number of seconds > 0, got {value}"),
    }
}

/// Refuses a count limit of zero, which would make the server refuse everything (no
/// batch, no connection, no call) while looking up: with a zero
/// `--max-streams-per-connection`, clients only see "no server".
fn check_counts(args: &ServeArgs) -> Result<()> {
    let counts = [
        ("--max-envs-per-batch", args.max_envs_per_batch as u64),
        ("--max-batches", args.max_batches as u64),
        ("--max-total-envs", args.max_total_envs as u64),
        ("--max-message-bytes", args.max_message_bytes as u64),
        ("--max-substeps-per-call", args.max_substeps_per_call),
        ("--max-connections", args.max_connections as u64),
        (
            "--max-connections-per-client",
            args.max_connections_per_client.unwrap_or(1) as u64,
        ),
        (
            "--max-streams-per-connection",
            u64::from(args.max_streams_per_connection),
        ),
        (
            "--max-batches-per-client",
            args.max_batches_per_client.unwrap_or(1) as u64,
        ),
        (
            "--max-envs-per-client",
            args.max_envs_per_client.unwrap_or(1) as u64,
        ),
    ];
    for (flag, value) in counts {
        anyhow::ensure!(value >= 1, "{flag} must be at least 1, got 0");
    }
    Ok(())
}

/// `--max-connections-per-client`, never more than `--max-connections`. By default, over
/// TCP a quarter of `--max-connections` (but at least 8, or all of them when fewer); on a
/// Unix socket all of them: there the client is the local user, and every process of a
/// user's training run (SubprocVecEnv workers, Ray env runners, each with a gRPC and up to
/// 8 frames connections) is that one client.
fn connections_per_client(args: &ServeArgs) -> usize {
    let all = args.max_connections;
    let default = match args.addr {
        ListenAddr::Unix(_) => all,
        ListenAddr::Tcp(_) => (all / 4).max(all.min(8)),
    };
    args.max_connections_per_client.unwrap_or(default).min(all)
}

/// `--max-inflight-bytes-per-client`, defaulted as [`connections_per_client`] is: a
/// quarter of the budget over TCP, all of it on a Unix socket; never under the message
/// limit, so that one client can always send (and be sent) the largest message.
fn inflight_bytes_per_client(args: &ServeArgs) -> anyhow::Result<usize> {
    let all = args.max_inflight_bytes;
    let share = match (args.max_inflight_bytes_per_client, &args.addr) {
        (Some(share), _) => share,
        (None, ListenAddr::Unix(_)) => all,
        (None, ListenAddr::Tcp(_)) => (all / 4).max(args.max_message_bytes),
    };
    anyhow::ensure!(
        share <= all,
        "--max-inflight-bytes-per-client ({share}) must be at most --max-inflight-bytes ({all})"
    );
    anyhow::ensure!(
        share >= args.max_message_bytes,
        "--max-inflight-bytes-per-client ({share}) must be at least --max-message-bytes ({}): \
         a message of the largest size could never be received",
        args.max_message_bytes
    );
    Ok(share)
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Colours only on a terminal: a redirected log is read as text.
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Stack of every thread that may step a lane chunk: the simulation and long-call pools,
/// the I/O thread, which steps small batches inline, and `stance bench`'s pools. Unoptimised (debug) builds of the
/// always-inlined 8-lane kernel need more than the 2 MiB default; the stack is reserved,
/// not committed, so the release build's small frames cost nothing more.
pub const SIM_THREAD_STACK: usize = 16 << 20;

/// Runs `stance serve` until SIGINT or SIGTERM.
pub fn run(args: ServeArgs) -> Result<()> {
    init_logging(args.log_format);
    let mut pool = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("stance-sim-{i}"))
        .stack_size(SIM_THREAD_STACK);
    if let Some(threads) = args.threads {
        pool = pool.num_threads(threads);
    }
    pool.build_global()
        .context("starting the simulation thread pool")?;
    let long = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("stance-long-{i}"))
        .stack_size(SIM_THREAD_STACK)
        .num_threads(rayon::current_num_threads())
        .build()
        .context("starting the long-call thread pool")?;
    let pools = Pools {
        long: Arc::new(long),
        inline_substeps: args.inline_substeps,
    };
    // One I/O thread: decoding and encoding are light next to the physics, and on a small
    // machine a second runtime thread only competes with the pool for cores (measured:
    // 1024-env steps lose 16 % over loopback with two, 6 % with one).
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("stance-io")
        .thread_stack_size(SIM_THREAD_STACK)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(serve(args, pools))
}

async fn serve(args: ServeArgs, pools: Pools) -> Result<()> {
    check_counts(&args)?;
    stance_proto::repeated::bound_per_env_fields(args.max_envs_per_batch);
    let limits = Limits {
        max_envs_per_batch: args.max_envs_per_batch,
        max_batches: args.max_batches,
        max_total_envs: args.max_total_envs,
        max_batches_per_client: args.max_batches_per_client.unwrap_or(args.max_batches),
        max_envs_per_client: args.max_envs_per_client.unwrap_or(args.max_total_envs),
        idle_timeout: positive_seconds("--idle-timeout", args.idle_timeout)?,
    };
    let grace = seconds("--shutdown-grace", args.shutdown_grace)?;
    let request_timeout = positive_seconds("--request-timeout", args.request_timeout)?;
    let keepalive = positive_seconds("--keepalive", args.keepalive)?;
    let tokens: Vec<String> = match (&args.auth_token, &args.auth_token_file) {
        (Some(token), _) => vec![token.clone()],
        (None, Some(path)) => std::fs::read_to_string(path)
            .with_context(|| format!("reading --auth-token-file {}", path.display()))?
            .lines()
            .map(str::trim)
            .filter(|line| !line.is_empty())
            .map(String::from)
            .collect(),
        (None, None) => vec![],
    };
    anyhow::ensure!(
        tokens.iter().all(|t| !t.is_empty())
            && (args.auth_token_file.is_none() || !tokens.is_empty()),
        "the auth token is empty"
    );
    let authenticated = !tokens.is_empty();
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => Some(tls_config(cert, key)?),
        _ => None,
    };
    let bound = crate::listen::bind(&args.addr).await?;
    let (listener, local, _socket_file) = (bound.listener, bound.local, bound.socket_file);
    if authenticated && tls.is_none() && !bound.is_local {
        tracing::warn!(
            %local,
            "listening beyond this machine with a token but without TLS: the token crosses \
             the network in the clear (use --tls-cert/--tls-key)"
        );
    }
    if !authenticated && !bound.is_local {
        tracing::warn!(
            %local,
            "listening beyond this machine without authentication: anyone who can reach \
             {local} can create, step and close batches (use --auth-token-file, and TLS or a \
             trusted network)"
        );
        eprintln!(
            "stance serve: WARNING: {local} is reachable from other machines and no \
             --auth-token/--auth-token-file is set"
        );
    }

    let registry = Arc::new(Registry::new(limits));
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_serving::<StanceServiceServer<StanceService>>()
        .await;
    // Reflection in both versions: grpc.reflection.v1 and the v1alpha most tools still use.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("building the reflection service")?;
    let reflection_alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .context("building the reflection service")?;
    anyhow::ensure!(
        args.max_inflight_bytes >= args.max_message_bytes,
        "--max-inflight-bytes ({}) must be at least --max-message-bytes ({}): a message of \
         the largest size could never be received",
        args.max_inflight_bytes,
        args.max_message_bytes
    );
    // Requests over the message limit are refused by the meter as their header arrives, with
    // RESOURCE_EXHAUSTED; tonic's decode limit, the same number, is never reached first.
    // Its encode limit sits above ours: the service checks, before a batch changes, every
    // answer that could outgrow the limit, and tonic's check would come only after.
    let encode_limit = args.max_message_bytes.saturating_mul(2).max(1 << 20);
    let in_flight = InFlight::new(
        args.max_inflight_bytes,
        inflight_bytes_per_client(&args)?,
        args.max_message_bytes,
        request_timeout,
    );
    let frames_served = listener.is_unix() && tls.is_none();
    let sealer = Sealer::random().context("drawing the snapshot key")?;
    let service = StanceService::new(
        registry.clone(),
        args.max_message_bytes,
        args.max_substeps_per_call,
        sealer,
        pools,
    );
    let check = TokenCheck::new(tokens.iter().map(String::as_str));
    // Frames (the local client's fast path) on a plaintext Unix socket, answered by the same
    // service under the same token check and transport limits.
    let frames = frames_served.then(|| {
        Frames::new(
            service.clone(),
            check.clone(),
            in_flight.clone(),
            request_timeout,
        )
    });
    let stance = StanceServiceServer::new(service)
        .max_decoding_message_size(args.max_message_bytes)
        .max_encoding_message_size(encode_limit);
    let stance = InterceptedService::new(stance, move |request| check.check(request));
    let (frames_to_stop, frames_to_drain) = (frames.clone(), frames.clone());
    let policy = ConnectionPolicy {
        max_connections: args.max_connections,
        max_connections_per_client: connections_per_client(&args),
        close_on_disconnect: args.close_on_disconnect,
        registry: registry.clone(),
        frames,
        opening_timeout: request_timeout.min(crate::transport::MAX_OPENING_TIMEOUT),
    };

    let expiry = registry.clone();
    let period = (limits.idle_timeout / 4).clamp(Duration::from_millis(50), Duration::from_secs(5));
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(period);
        loop {
            tick.tick().await;
            for id in expiry.expire_idle() {
                tracing::info!(batch_id = %id, "batch expired after idling");
            }
        }
    });

    let (closing, closed) = tokio::sync::oneshot::channel::<()>();
    let exit_with_parent = args.exit_with_parent;
    let shutdown = async move {
        if exit_with_parent {
            tokio::select! {
                () = wait_for_signal() => {}
                () = wait_for_owner_to_go() => tracing::info!("the starting process has gone"),
            }
        } else {
            wait_for_signal().await;
        }
        tracing::info!(
            grace_seconds = grace.as_secs_f64(),
            "shutting down: health is NOT_SERVING"
        );
        reporter
            .set_not_serving::<StanceServiceServer<StanceService>>()
            .await;
        reporter
            .set_service_status("", ServingStatus::NotServing)
            .await;
        tokio::time::sleep(grace).await;
        if let Some(frames) = frames_to_stop {
            frames.stop(); // as the listener closes: idle frames connections close now
        }
        let _ = closing.send(());
    };

    // TLS is configured (its key and chain parsed) before the listening line, which the
    // starting process takes as "serving": a bad key fails the start, not the first call.
    let with_tls = tls.is_some();
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder
            .tls_config(tls)
            .context("configuring TLS from --tls-cert/--tls-key")?;
    }
    tracing::info!(%local, threads = rayon::current_num_threads(), ?limits, tls = with_tls, "serving stance.v1");
    println!("stance serve: listening on {local}");
    std::io::stdout().flush()?;
    let router = builder
        .initial_stream_window_size(Some(WINDOW))
        .initial_connection_window_size(Some(2 * WINDOW))
        .timeout(request_timeout)
        .max_concurrent_streams(Some(args.max_streams_per_connection))
        .http2_keepalive_interval(Some(keepalive))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .layer(InFlightLayer(in_flight))
        .add_service(health)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(stance);
    let server = match listener {
        Listener::Tcp(listener) => {
            Either::Left(router.serve_with_incoming_shutdown(incoming(listener, policy), shutdown))
        }
        #[cfg(unix)]
        Listener::Unix(listener) => {
            Either::Right(router.serve_with_incoming_shutdown(incoming(listener, policy), shutdown))
        }
    };
    // After the grace period the listener closes and in-flight calls get DRAIN to finish;
    // clients that keep idle connections open do not hold the process up beyond that.
    let drained = async {
        if closed.await.is_ok() {
            tokio::time::sleep(DRAIN).await;
        } else {
            std::future::pending::<()>().await;
        }
    };
    tokio::select! {
        served = server => served.context("serving")?,
        () = drained => tracing::info!(drain_seconds = DRAIN.as_secs_f64(), "connections still open after the drain time; closing them"),
    }
    // Frames calls in progress get the same drain time to be answered.
    if let Some(frames) = frames_to_drain {
        frames.drained(DRAIN).await;
    }
    tracing::info!("stopped");
    Ok(())
}

/// The TLS configuration of `--tls-cert`/`--tls-key`: both files read now, so a missing or
/// unreadable one stops the server before it listens (a malformed one, when tonic builds
/// the acceptor).
fn tls_config(cert: &Path, key: &Path) -> Result<ServerTlsConfig> {
    let read = |path: &Path, flag: &str| {
        std::fs::read(path).with_context(|| format!("reading {flag} {}", path.display()))
    };
    let identity = Identity::from_pem(read(cert, "--tls-cert")?, read(key, "--tls-key")?);
    Ok(ServerTlsConfig::new().identity(identity))
}

/// HTTP/2 flow-control window (bytes): a step of a large batch (4096 hoppers: ~0.6 MB)
/// then crosses in one go instead of waiting for window updates.
const WINDOW: u32 = 16 << 20;

/// Time in-flight calls get to finish once the listener has closed.
const DRAIN: Duration = Duration::from_secs(2);

/// How long a keepalive ping may go unanswered before the connection is dropped.
const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// Returns when standard input reaches end-of-file (or fails) or the parent process changes
/// (`--exit-with-parent`). Stdin is read on a plain thread: tokio's stdin would hold a
/// runtime blocking thread for the life of the server either way.
async fn wait_for_owner_to_go() {
    let (eof_tx, mut eof_rx) = tokio::sync::oneshot::channel::<()>();
    let reader = std::thread::Builder::new()
        .name("stance-stdin".into())
        .spawn(move || {
            let mut sink = [0u8; 256];
            let mut stdin = std::io::stdin().lock();
            while let Ok(n) = std::io::Read::read(&mut stdin, &mut sink) {
                if n == 0 {
                    break;
                }
            }
            let _ = eof_tx.send(());
        });
    // Without the reader its sender is gone and the receiver would resolve at once: watch
    // stdin only if the reader runs.
    let mut watching_stdin = true;
    if let Err(e) = reader {
        tracing::warn!("cannot watch stdin ({e}); only the parent process is watched");
        watching_stdin = false;
    }
    #[cfg(unix)]
    let parent = std::os::unix::process::parent_id();
    let mut tick = tokio::time::interval(PARENT_POLL);
    loop {
        tokio::select! {
            _ = &mut eof_rx, if watching_stdin => return,
            _ = tick.tick() => {
                #[cfg(unix)]
                if std::os::unix::process::parent_id() != parent {
                    return;
                }
            }
        }
    }
}

/// How often `--exit-with-parent` checks that the parent process is still there.
const PARENT_POLL: Duration = Duration::from_millis(200);

async fn wait_for_signal() {
    let interrupt = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut terminate =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(signal) => signal,
                Err(e) => {
                    tracing::warn!("cannot watch SIGTERM ({e}); only SIGINT stops the server");
                    let _ = interrupt.await;
                    return;
                }
            };
        tokio::select! {
            _ = interrupt => {}
            _ = terminate.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = interrupt.await;
    }
}
