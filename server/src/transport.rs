//! The connection side of `stance serve`: one accept loop, generic over the listener (TCP
//! or a Unix-domain socket), with a cap on open connections and backoff on accept errors;
//! connections that name their client for quotas and close their batches when they go
//! (`--close-on-disconnect`); on a plaintext Unix socket, frames ([`crate::frames`]) beside
//! gRPC, told apart by a connection's first byte; and optional token authentication.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::task::AtomicWaker;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TlsConnectInfo};
use tonic::{Request, Status};

use crate::frames::{self, Frames};
use crate::registry::{Client, Registry};
use crate::status::Refusal;

/// What the accept loop enforces.
#[derive(Clone)]
pub struct ConnectionPolicy {
    /// Most connections open at once; beyond it new ones wait in the listen backlog.
    pub max_connections: usize,
    /// Most connections open at once from one client (the listener's [`Client`]: a TCP
    /// peer's IP address, a Unix peer's user id); beyond it a client's new ones are
    /// closed as they are accepted.
    pub max_connections_per_client: usize,
    /// Close the batches a connection created when it closes.
    pub close_on_disconnect: bool,
    /// The registry whose batches a closing connection frees.
    pub registry: Arc<Registry>,
    /// Serve frames ([`crate::frames`]) to connections that open with its magic (plaintext
    /// Unix sockets only); None: every connection is gRPC's.
    pub frames: Option<Arc<Frames>>,
    /// Time a connection has to send its opening bytes ([`OPENING_BYTES`]) before it is
    /// closed, so that silent or trickling connections cannot hold every slot.
    pub opening_timeout: Duration,
}

/// Bytes every gRPC connection sends at once on connecting, before the server answers: the
/// HTTP/2 preface (24 bytes) and its first frame's header (9), or, over TLS, the start of
/// its ClientHello (a record of more than 33 bytes).
pub const OPENING_BYTES: usize = 33;

/// The longest [`ConnectionPolicy::opening_timeout`]: clients send their opening bytes as
/// they connect, so 10 s is generous on any network.
pub const MAX_OPENING_TIMEOUT: Duration = Duration::from_secs(10);

/// One accepted connection, numbered in accept order (never reused while the process
/// lives): what `--close-on-disconnect` closes batches by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ConnectionId(u64);

impl ConnectionId {
    fn next() -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        Self(NEXT.fetch_add(1, Ordering::Relaxed))
    }
}

/// What the server knows of a call's far end, in the request's extensions (as the
/// connection's `ConnectInfo`): its connection and, for quotas when the server takes no
/// tokens, the client it counts as (a TCP peer's IP address, a Unix peer's user id).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Peer {
    /// The connection the call came on.
    pub connection: ConnectionId,
    /// The client, if the listener can name one.
    pub client: Option<Client>,
}

impl Peer {
    /// The peer of `request`: over gRPC (plaintext or TLS) from its connection's
    /// [`ConnectionInfo`], over frames as [`crate::frames`] put it (None: not served by
    /// [`incoming`]).
    pub fn of<T>(request: &Request<T>) -> Option<Peer> {
        let extensions = request.extensions();
        extensions
            .get::<Peer>()
            .copied()
            .or_else(|| ConnectionInfo::of(extensions).map(|info| info.peer))
    }
}

/// What tonic puts in every gRPC request's extensions about its connection (the
/// connection's `ConnectInfo`): its [`Peer`] and its [`Hangup`].
#[derive(Clone, Debug)]
pub struct ConnectionInfo {
    /// Who is at the far end.
    pub peer: Peer,
    /// Closes the connection.
    pub hangup: Hangup,
}

impl ConnectionInfo {
    /// The connection info in a request's `extensions`, over plaintext or TLS.
    pub fn of(extensions: &tonic::codegen::http::Extensions) -> Option<&ConnectionInfo> {
        extensions.get::<ConnectionInfo>().or_else(|| {
            extensions
                .get::<TlsConnectInfo<ConnectionInfo>>()
                .map(TlsConnectInfo::get_ref)
        })
    }
}

/// A connection's hang-up switch. Thrown, it fails the connection's next read and write
/// (and wakes its pending read to find out), so hyper drops the connection with every
/// call on it: what [`crate::inflight`] does to a connection whose client leaves an answer
/// unread past `--request-timeout`, as HTTP/2 flow control otherwise lets it hold the
/// answer for as long as it likes.
#[derive(Clone, Debug, Default)]
pub struct Hangup(Arc<HangupState>);

#[derive(Debug, Default)]
struct HangupState {
    thrown: AtomicBool,
    reader: AtomicWaker,
}

impl Hangup {
    /// Closes the connection: its reads and writes fail from now on.
    pub fn hang_up(&self) {
        self.0.thrown.store(true, Ordering::Release);
        self.0.reader.wake();
    }

    /// The error every read and write of a hung-up connection gets, if it is.
    fn refused(&self) -> Option<io::Error> {
        self.0.thrown.load(Ordering::Acquire).then(|| {
            io::Error::new(
                io::ErrorKind::TimedOut,
                "hung up: the client left an answer unread past --request-timeout",
            )
        })
    }
}

/// A listener [`incoming`] takes connections from: TCP or a Unix-domain socket.
pub trait Accept: Send + 'static {
    /// A connection's byte stream.
    type Stream: AsyncRead + AsyncWrite + Unpin + Send + 'static;
    /// The next connection, ready to serve, and the client it counts as.
    fn accept(&self) -> impl Future<Output = io::Result<(Self::Stream, Option<Client>)>> + Send;
}

impl Accept for TcpListener {
    type Stream = TcpStream;

    /// Nagle's algorithm goes off: a step's small response must not wait for the client's
    /// delayed ACK (~40 ms). The client is the peer's IP address (one machine, whatever
    /// its connections).
    async fn accept(&self) -> io::Result<(TcpStream, Option<Client>)> {
        let (stream, peer) = TcpListener::accept(self).await?;
        if let Err(e) = stream.set_nodelay(true) {
            tracing::warn!(%peer, "cannot set TCP_NODELAY ({e})");
        }
        Ok((stream, Some(Client::Peer(peer.ip()))))
    }
}

#[cfg(unix)]
impl Accept for tokio::net::UnixListener {
    type Stream = tokio::net::UnixStream;

    /// The client is the peer process's user id (one local user, whatever its connections
    /// and processes), from the kernel (`SO_PEERCRED` / `getpeereid`); a peer whose
    /// credentials cannot be read is not served.
    async fn accept(&self) -> io::Result<(tokio::net::UnixStream, Option<Client>)> {
        let (stream, _) = tokio::net::UnixListener::accept(self).await?;
        let user = stream.peer_cred()?.uid();
        Ok((stream, Some(Client::User(user))))
    }
}

/// An accepted connection: its slot under the connection cap, and (with
/// `--close-on-disconnect`) its batches, are released when hyper drops it.
pub struct Connection<S> {
    stream: S,
    /// The opening bytes read before hyper was given the connection (to tell frames from
    /// gRPC, and to hold to the opening deadline), given back to its first reads.
    replay: Vec<u8>,
    peer: Peer,
    hangup: Hangup,
    _release: Release,
}

struct Release {
    _slot: OwnedSemaphorePermit,
    _client_slot: Option<ClientSlot>,
    connection: ConnectionId,
    registry: Option<Arc<Registry>>,
}

/// Connections open per client, for [`ConnectionPolicy::max_connections_per_client`].
type OpenPerClient = Arc<std::sync::Mutex<std::collections::HashMap<Client, usize>>>;

/// One of a client's open connections, counted until it is dropped.
struct ClientSlot {
    open: OpenPerClient,
    client: Client,
}

impl ClientSlot {
    /// A slot for `client`, or None when it already holds `cap` connections.
    fn take(open: &OpenPerClient, client: Client, cap: usize) -> Option<ClientSlot> {
        let mut counts = open.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let count = counts.entry(client).or_insert(0);
        if *count >= cap {
            return None;
        }
        *count += 1;
        Some(ClientSlot {
            open: open.clone(),
            client,
        })
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        let mut counts = self
            .open
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(count) = counts.get_mut(&self.client) {
            *count -= 1;
            if *count == 0 {
                counts.remove(&self.client);
            }
        }
    }
}

impl Drop for Release {
    fn drop(&mut self) {
        if let Some(registry) = &self.registry {
            for id in registry.close_connection(self.connection) {
                tracing::info!(batch_id = %id, connection = self.connection.0, "batch closed with its connection");
            }
        }
    }
}

impl<S> Connected for Connection<S> {
    type ConnectInfo = ConnectionInfo;

    fn connect_info(&self) -> ConnectionInfo {
        ConnectionInfo {
            peer: self.peer,
            hangup: self.hangup.clone(),
        }
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for Connection<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        // Registered before the check, so a hang-up between the two still wakes this read.
        self.hangup.0.reader.register(cx.waker());
        if let Some(refused) = self.hangup.refused() {
            return Poll::Ready(Err(refused));
        }
        if buf.remaining() > 0 && !self.replay.is_empty() {
            let n = buf.remaining().min(self.replay.len());
            buf.put_slice(&self.replay[..n]);
            self.replay.drain(..n);
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Connection<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        if let Some(refused) = self.hangup.refused() {
            return Poll::Ready(Err(refused));
        }
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        if let Some(refused) = self.hangup.refused() {
            return Poll::Ready(Err(refused));
        }
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Shortest interval between two log lines about connections closed over a client's cap.
const LOG_EVERY: Duration = Duration::from_secs(1);

/// Longest pause after repeated accept errors.
const MAX_BACKOFF: Duration = Duration::from_secs(1);

/// Connections accepted from `listener` (TCP or Unix, the same loop), at most
/// `max_connections` open at once and `max_connections_per_client` from one client (its
/// further ones are closed as they come, so that one client's idle connections cannot
/// hold every slot). An accept error (EMFILE: out of file handles) pauses the loop, 5 ms
/// doubling up to 1 s, instead of spinning on a listener that stays readable.
pub fn incoming<L: Accept>(
    listener: L,
    policy: ConnectionPolicy,
) -> ReceiverStream<io::Result<Connection<L::Stream>>> {
    let (sender, receiver) = mpsc::channel(16);
    let slots = Arc::new(Semaphore::new(policy.max_connections.max(1)));
    let open_per_client = OpenPerClient::default();
    tokio::spawn(async move {
        let mut backoff = Duration::from_millis(5);
        let mut last_refusal_logged = None;
        loop {
            let Ok(slot) = slots.clone().acquire_owned().await else {
                return;
            };
            let (stream, client) = match listener.accept().await {
                Ok(accepted) => accepted,
                Err(e) => {
                    tracing::warn!(
                        "accepting a connection failed ({e}); pausing {} ms",
                        backoff.as_millis()
                    );
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(MAX_BACKOFF);
                    continue;
                }
            };
            backoff = Duration::from_millis(5);
            let client_slot = match client {
                Some(client) => {
                    let cap = policy.max_connections_per_client.max(1);
                    let Some(slot) = ClientSlot::take(&open_per_client, client, cap) else {
                        // At most a line a second, whatever the flood.
                        if last_refusal_logged.is_none_or(|t: Instant| t.elapsed() >= LOG_EVERY) {
                            last_refusal_logged = Some(Instant::now());
                            tracing::warn!(
                                ?client,
                                "closed a connection: the client already holds \
                                 --max-connections-per-client ({cap})"
                            );
                        }
                        continue; // dropping the stream closes it, and frees its slot
                    };
                    Some(slot)
                }
                None => None,
            };
            let connection = ConnectionId::next();
            let connection = Connection {
                stream,
                replay: Vec::new(),
                peer: Peer { connection, client },
                hangup: Hangup::default(),
                _release: Release {
                    _slot: slot,
                    _client_slot: client_slot,
                    connection,
                    registry: policy.close_on_disconnect.then(|| policy.registry.clone()),
                },
            };
            if sender.is_closed() {
                return; // the server stopped
            }
            tokio::spawn(route(
                connection,
                policy.frames.clone(),
                policy.opening_timeout,
                sender.clone(),
            ));
        }
    });
    ReceiverStream::new(receiver)
}

/// Serves `connection` frames if `frames` is on and its first byte says so, else hands it
/// to gRPC (through `grpc`) once its [`OPENING_BYTES`] have come, given back. A connection
/// is closed that sends no first byte within `opening_timeout` (with frames on, the
/// request timeout), or not the rest of its opening bytes within `opening_timeout` after. Runs on a task of
/// its own, so a silent connection never holds up the accept loop.
async fn route<S>(
    mut connection: Connection<S>,
    frames: Option<Arc<Frames>>,
    opening_timeout: Duration,
    grpc: mpsc::Sender<io::Result<Connection<S>>>,
) where
    S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    use tokio::io::AsyncReadExt;
    let first_byte_timeout = frames
        .as_ref()
        .map_or(opening_timeout, |frames| frames.first_byte_timeout());
    let mut first = [0u8; 1];
    let read = tokio::time::timeout(first_byte_timeout, connection.stream.read(&mut first));
    if !matches!(read.await, Ok(Ok(1))) {
        return; // closed, failed or silent
    }
    if let Some(frames) = frames.filter(|_| first[0] == frames::MAGIC[0]) {
        frames.serve(connection).await;
        return;
    }
    let mut opening = [0u8; OPENING_BYTES];
    opening[0] = first[0];
    let rest = tokio::time::timeout(
        opening_timeout,
        connection.stream.read_exact(&mut opening[1..]),
    );
    if !matches!(rest.await, Ok(Ok(_))) {
        return; // closed, failed, or trickling
    }
    connection.replay = opening.to_vec();
    let _ = grpc.send(Ok(connection)).await;
}

/// The metadata key clients send their token in: `authorization: Bearer <token>`.
pub const AUTHORIZATION: &str = "authorization";

/// The client a call's token names: the BLAKE3 digest of the token it carried (the server
/// keeps no token). Put in the request's extensions by [`TokenCheck`]; quotas count
/// against it instead of the peer's address.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ClientToken(pub blake3::Hash);

/// The token of an `authorization` value `Bearer <token>`; the scheme's name is
/// case-insensitive (RFC 7235 §2.1), the token exact.
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then_some(token)
}

/// Checks `authorization: Bearer <token>` on every call of a service against the tokens
/// this server accepts (constant-time, by comparing BLAKE3 digests); UNAUTHENTICATED
/// otherwise. Each token is a client of its own. No tokens: no authentication.
#[derive(Clone)]
pub struct TokenCheck {
    expected: Vec<blake3::Hash>,
}

impl TokenCheck {
    /// A check for `tokens` (none: every call passes).
    pub fn new<'a>(tokens: impl IntoIterator<Item = &'a str>) -> Self {
        Self {
            expected: tokens
                .into_iter()
                .map(|t| blake3::hash(t.as_bytes()))
                .collect(),
        }
    }

    /// The interceptor: passes a call carrying one of the tokens, marked with its
    /// [`ClientToken`].
    pub fn check(&self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if self.expected.is_empty() {
            return Ok(request);
        }
        let given = request
            .metadata()
            .get(AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(bearer_token)
            .map(|token| blake3::hash(token.as_bytes()));
        let Some(given) = given else {
            return Err(Refusal::Unauthenticated(
                "authorization: this server requires `authorization: Bearer <token>` metadata \
                 (the Python client: Client(auth_token=...) or STANCE_AUTH_TOKEN)"
                    .into(),
            )
            .into());
        };
        // Every accepted digest is compared (each comparison constant-time), so the time
        // taken does not say which token came close.
        let known = self
            .expected
            .iter()
            .fold(false, |found, expected| found | (*expected == given));
        if !known {
            return Err(Refusal::Unauthenticated(
                "authorization: the token is not one of this server's".into(),
            )
            .into());
        }
        request.extensions_mut().insert(ClientToken(given));
        Ok(request)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_checked_exactly() {
        let check = TokenCheck::new(["s3cret"]);
        let with = |value: &str| {
            let mut request = Request::new(());
            request
                .metadata_mut()
                .insert(AUTHORIZATION, value.parse().unwrap());
            request
        };
        let passed = check.check(with("Bearer s3cret")).unwrap();
        assert_eq!(
            passed.extensions().get::<ClientToken>(),
            Some(&ClientToken(blake3::hash(b"s3cret")))
        );
        for scheme in ["bearer", "BEARER"] {
            assert!(
                check.check(with(&format!("{scheme} s3cret"))).is_ok(),
                "{scheme}"
            );
        }
        for wrong in [
            "Bearer s3cre",
            "Bearer s3cret ",
            "s3cret",
            "Bearer ",
            "Basic s3cret",
        ] {
            let err = check.check(with(wrong)).unwrap_err();
            assert_eq!(err.code(), tonic::Code::Unauthenticated, "{wrong}");
        }
        assert!(check.check(Request::new(())).is_err());
        assert!(TokenCheck::new([]).check(Request::new(())).is_ok());
        let two = TokenCheck::new(["a", "b"]);
        for token in ["a", "b"] {
            assert!(
                two.check(with(&format!("Bearer {token}"))).is_ok(),
                "{token}"
            );
        }
        assert!(two.check(with("Bearer c")).is_err());
    }
}
