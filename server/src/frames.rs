//! Frames: the unary `stance.v1` calls as length-prefixed messages on a Unix-domain socket,
//! beside gRPC on the same socket, for the local client's hot path.
//!
//! One environment's step costs ~25 µs of physics, and over gRPC ~300 µs more: the
//! grpcio client hands every message between three threads, and HTTP/2 framing, headers
//! and flow control cost both sides. On a Unix socket nothing of that is needed: the
//! kernel already delivers bytes whole and in order to one known local user. A connection
//! whose first byte is `S` (gRPC's connection preface starts `P`, TLS's `0x16`) speaks
//! this protocol instead:
//!
//! - the client sends [`MAGIC`]; the server answers [`MAGIC`];
//! - each call is one request frame, `[u32 LE length][u8 method][message]`, answered by one
//!   response frame, `[u32 LE length][u8 status][body]`, in order; `status` is the gRPC
//!   status code, and `body` the encoded response message (status 0; for
//!   [`Call::StepRaw`], the step's result in [`crate::raw_step`]'s layout) or the status
//!   message (UTF-8);
//! - calls are numbered as [`Call`]; method [`AUTHORIZE`]'s body is the token (UTF-8);
//!   on a server with tokens every call before an accepted one is answered
//!   UNAUTHENTICATED; method [`CANCEL`] (an empty body) cancels the call in progress, which
//!   is then answered CANCELLED (with no call in progress it is ignored and not answered).
//!
//! Every call is answered by the gRPC handler itself ([`StanceService`]), given the
//! connection's [`Peer`] and token, so answers, validation, quotas, ownership and status
//! codes are the gRPC ones by construction ([`Call::StepRaw`]'s answer is `Step`'s result,
//! laid out otherwise). The transport limits are `stance serve`'s:
//!
//! - a message over `--max-message-bytes` is refused at its header (RESOURCE_EXHAUSTED);
//!   one not whole in the read that brought its header takes its length from the
//!   `--max-inflight-bytes` budget (and the client's `--max-inflight-bytes-per-client`
//!   share) while it arrives; a refused request's body is read past, so the connection
//!   (and with `--close-on-disconnect` its batches) lives on;
//! - an answer of more than 16 KiB is held under the same budget while it is written, and
//!   a client whose unread answers fill its share has its calls on batches refused
//!   (RESOURCE_EXHAUSTED) until it reads ([`crate::inflight`]);
//! - while a call runs, the connection is read only up to the next request's header (to
//!   see a cancel or a close), so reading ahead cannot bypass the budget;
//! - a message must arrive within `--request-timeout` of its first byte, a call finish
//!   within it and its answer be taken within it (DEADLINE_EXCEEDED, or the connection
//!   closed: a stalled request or an unread answer);
//! - a client that goes while its call runs cancels the call (it changes nothing, as a
//!   cancelled gRPC call); at shutdown a call in progress is answered within gRPC's drain
//!   time and idle connections close ([`Frames::stop`]).

use std::sync::Arc;
use std::time::Duration;

use prost::Message;
use stance_proto::codec::MALFORMED_REQUEST;
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_server::StanceService as Stance;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::watch;
use tokio::time::{Instant, timeout_at};
use tonic::metadata::MetadataValue;
use tonic::transport::server::Connected;
use tonic::{Code, Request, Status};

use crate::inflight::InFlight;
use crate::service::StanceService;
use crate::status::Refusal;
use crate::transport::{AUTHORIZATION, ClientToken, ConnectionInfo, Peer, TokenCheck};

/// What both sides send first. Its first byte tells a frames connection from gRPC's.
pub const MAGIC: &[u8; 8] = b"STANCEF1";

/// A request or response frame's header: the body's length and the method or status.
const HEADER: usize = 5;

/// The most bytes one read takes from the socket.
const ONE_READ: usize = 16 * 1024;

/// A request frame's method byte that authorizes the connection: its body is the server's
/// token, and it is answered with an empty body or UNAUTHENTICATED.
pub const AUTHORIZE: u8 = 0;

/// A request frame's method byte that cancels the call in progress (its body is empty):
/// the call stops, changing nothing, and is answered CANCELLED. Ignored, and not answered,
/// when no call is in progress (the call it meant was answered first).
pub const CANCEL: u8 = 255;

/// The calls, by their method byte in a request frame (after [`AUTHORIZE`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Call {
    /// `ListRobots`.
    ListRobots = 1,
    /// `CreateBatch`.
    CreateBatch = 2,
    /// `Reset`.
    Reset = 3,
    /// `Step`.
    Step = 4,
    /// `BaselineStep`.
    BaselineStep = 5,
    /// `GetEpisodeStats`.
    GetEpisodeStats = 6,
    /// `Snapshot`.
    Snapshot = 7,
    /// `Restore`.
    Restore = 8,
    /// `CloseBatch`.
    CloseBatch = 9,
    /// `Step`, answered in the fixed layout of [`crate::raw_step`] instead of an encoded
    /// `StepResponse` (frames only: gRPC has no such call).
    StepRaw = 10,
}

impl Call {
    /// Every call, in method-byte order.
    pub const ALL: [Call; 10] = [
        Call::ListRobots,
        Call::CreateBatch,
        Call::Reset,
        Call::Step,
        Call::BaselineStep,
        Call::GetEpisodeStats,
        Call::Snapshot,
        Call::Restore,
        Call::CloseBatch,
        Call::StepRaw,
    ];

    fn from_byte(byte: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|call| *call as u8 == byte)
    }
}

/// What frames connections are served with: the gRPC service and `stance serve`'s limits.
pub struct Frames {
    service: StanceService,
    tokens: TokenCheck,
    in_flight: Arc<InFlight>,
    request_timeout: Duration,
    /// Set when the server stops: idle connections close, busy ones after their call.
    stopping: watch::Sender<bool>,
    /// Connections being served.
    open: watch::Sender<usize>,
}

/// Why a connection ends: its client closed it or went, or it broke the protocol (already
/// answered where an answer could be sent).
struct Closed;

impl Frames {
    /// Frames served by `service` under `tokens`, the shared `in_flight` budget and message
    /// limit, and `request_timeout` per message and per call.
    pub fn new(
        service: StanceService,
        tokens: TokenCheck,
        in_flight: Arc<InFlight>,
        request_timeout: Duration,
    ) -> Arc<Self> {
        Arc::new(Self {
            service,
            tokens,
            in_flight,
            request_timeout,
            stopping: watch::Sender::new(false),
            open: watch::Sender::new(0),
        })
    }

    /// Stops serving: connections close as soon as they are idle (a call in progress is
    /// answered first), and new ones are closed unserved.
    pub fn stop(&self) {
        self.stopping.send_replace(true);
    }

    /// Waits, at most `limit`, for every connection to close after [`Self::stop`].
    pub async fn drained(&self, limit: Duration) {
        let mut open = self.open.subscribe();
        if tokio::time::timeout(limit, open.wait_for(|n| *n == 0))
            .await
            .is_err()
        {
            tracing::info!(
                connections = *open.borrow(),
                "frames connections still busy after the drain time; closing them"
            );
        }
    }

    /// How long a new connection may take to send its first byte (and a frames one its
    /// magic) before it is closed.
    pub fn first_byte_timeout(&self) -> Duration {
        self.request_timeout
    }

    /// Serves `connection`, whose first byte (`S`, already read) said it speaks frames,
    /// until it closes.
    pub async fn serve<C>(&self, connection: C)
    where
        C: AsyncRead + AsyncWrite + Connected<ConnectInfo = ConnectionInfo> + Unpin + Send,
    {
        let peer = connection.connect_info().peer;
        let mut stopping = self.stopping.subscribe();
        if *stopping.borrow_and_update() {
            return;
        }
        self.open.send_modify(|n| *n += 1);
        let _open = OpenGuard(&self.open);
        let (reader, mut writer) = tokio::io::split(connection);
        let mut inbox = Inbox::new(reader);
        let magic_by = Instant::now() + self.request_timeout;
        match inbox.fill(MAGIC.len() - 1, Some(magic_by)).await {
            Ok(()) if inbox.buffered()[..MAGIC.len() - 1] == MAGIC[1..] => {
                inbox.consume(MAGIC.len() - 1)
            }
            _ => return, // not ours, or silent: nothing to answer in this protocol
        }
        if self
            .write(&mut writer, Ok(MAGIC.to_vec()), false)
            .await
            .is_err()
        {
            return;
        }
        // No token yet: Ok(None) on a server without tokens, UNAUTHENTICATED on one with.
        let mut authorized = self
            .tokens
            .check(Request::new(()))
            .map(|_| None)
            .map_err(|_| {
                Status::unauthenticated(
                    "authorization: this server requires a token: send it first as a method 0 \
                 frame (the Python client: Client(auth_token=...) or STANCE_AUTH_TOKEN)",
                )
            });
        loop {
            let request = tokio::select! {
                biased;
                _ = stopping.wait_for(|stop| *stop) => return,
                request = self.next_request(&mut inbox, &mut writer, peer) => request,
            };
            let Ok(request) = request else {
                return;
            };
            let Some((method, body)) = request else {
                continue;
            };
            let answer = if method == CANCEL {
                continue; // after the call it meant was answered
            } else if method == AUTHORIZE {
                authorized = self.authorize(&body);
                authorized.clone().map(|_| Vec::new())
            } else if let Some(call) = Call::from_byte(method) {
                match &authorized {
                    Err(status) => Err(status.clone()),
                    Ok(token) => {
                        let answer = self.call(call, body, peer, *token);
                        let deadline = Instant::now() + self.request_timeout;
                        tokio::select! {
                            // The answer first: a call that is done when the client
                            // closes its side is still answered. One still running is not:
                            // a read that ends (a half-close, or the client gone, which
                            // the server cannot tell apart) cancels it, so that a client
                            // that leaves frees the pool at once.
                            biased;
                            answer = timeout_at(deadline, answer) => answer.unwrap_or_else(|_| {
                                Err(Refusal::Stalled(format!(
                                    "the call ran longer than this server's --request-timeout \
                                     ({} s)",
                                    self.request_timeout.as_secs_f64()
                                )).into())
                            }),
                            // Dropping the call cancels it: it stops and changes nothing.
                            interrupted = inbox.until_interrupted() => match interrupted {
                                Interrupted::Closed => return,
                                Interrupted::Cancelled => Err(Refusal::Cancelled.into()),
                            },
                        }
                    }
                }
            } else {
                Err(Status::unimplemented(format!(
                    "method: frame method {method} is not one of 0-{} or {CANCEL}",
                    Call::ALL.len()
                )))
            };
            // Held under the budget while it is written (see crate::inflight).
            let _held = match &answer {
                Ok(bytes) => self.in_flight.hold_answer(peer.client, bytes.len()),
                Err(_) => None,
            };
            if self.write(&mut writer, answer, true).await.is_err() {
                return;
            }
        }
    }

    /// Writes one answer (a response frame, or with `framed` false the raw bytes), within
    /// `--request-timeout`: a client that stops reading its answers loses its connection
    /// instead of holding it.
    async fn write<W: AsyncWrite + Unpin>(
        &self,
        writer: &mut W,
        answer: Result<Vec<u8>, Status>,
        framed: bool,
    ) -> Result<(), Closed> {
        let bytes = match (framed, answer) {
            (false, Ok(raw)) => raw,
            (_, answer) => frame(answer),
        };
        let by = Instant::now() + self.request_timeout;
        match timeout_at(by, writer.write_all(&bytes)).await {
            Ok(Ok(())) => Ok(()),
            _ => Err(Closed),
        }
    }

    /// The next request's method byte and body; None for a request refused here (over a
    /// limit) and read past; Closed (after answering) for one that does not arrive in
    /// time.
    async fn next_request<R, W>(
        &self,
        inbox: &mut Inbox<R>,
        writer: &mut W,
        peer: Peer,
    ) -> Result<Option<(u8, Vec<u8>)>, Closed>
    where
        R: AsyncRead + Unpin,
        W: AsyncWrite + Unpin,
    {
        // An idle connection may wait for its next call as long as it likes (as an idle
        // HTTP/2 connection does; --max-connections bounds them).
        inbox.fill(1, None).await?;
        let by = Instant::now() + self.request_timeout;
        let stalled = || -> Status {
            Refusal::Stalled(format!(
                "the request did not arrive within this server's --request-timeout ({} s) of \
                 its first byte",
                self.request_timeout.as_secs_f64()
            ))
            .into()
        };
        if inbox.fill(HEADER, Some(by)).await.is_err() {
            let _ = self.write(writer, Err(stalled()), true).await;
            return Err(Closed);
        }
        let header = &inbox.buffered()[..HEADER];
        let declared = u32::from_le_bytes(header[..4].try_into().expect("4 bytes")) as usize;
        let method_byte = header[4];
        // At most one read (16 KiB) of it can have come with the header: what a call in
        // progress reads ahead stops at the next header (Inbox::until_closed).
        let held = match self
            .in_flight
            .admit(declared, inbox.len() - HEADER, peer.client)
        {
            Ok(held) => held,
            Err(refusal) => {
                // Answered at once; the body is read past (not kept), so the connection,
                // and with --close-on-disconnect its batches, live on.
                self.write(writer, Err(refusal.into()), true).await?;
                inbox.consume(HEADER);
                inbox.skip(declared, by).await?;
                return Ok(None);
            }
        };
        let arrived = inbox.fill(HEADER + declared, Some(by)).await;
        drop(held);
        if arrived.is_err() {
            let _ = self.write(writer, Err(stalled()), true).await;
            return Err(Closed);
        }
        let body = inbox.buffered()[HEADER..HEADER + declared].to_vec();
        inbox.consume(HEADER + declared);
        Ok(Some((method_byte, body)))
    }

    /// The connection's client after an Authorize with `token`.
    fn authorize(&self, token: &[u8]) -> Result<Option<ClientToken>, Status> {
        let mut request = Request::new(());
        let bearer = std::str::from_utf8(token)
            .ok()
            .and_then(|token| MetadataValue::try_from(format!("Bearer {token}")).ok());
        let Some(bearer) = bearer else {
            // No server token is such bytes: where tokens are required, say so in the
            // frames' terms rather than gRPC metadata's.
            self.tokens.check(request).map_err(|_| {
                Status::from(Refusal::Unauthenticated(
                    "authorization: the Authorize token is not printable ASCII, so it is not \
                     one of this server's"
                        .into(),
                ))
            })?;
            return Ok(None);
        };
        request.metadata_mut().insert(AUTHORIZATION, bearer);
        let checked = self.tokens.check(request)?;
        Ok(checked.extensions().get::<ClientToken>().copied())
    }

    /// Calls `call` with `body` as the gRPC handler would be called on `peer`'s
    /// connection with `token`, answering the encoded response (for [`Call::StepRaw`], the
    /// step's result in [`crate::raw_step`]'s layout).
    async fn call(
        &self,
        call: Call,
        body: Vec<u8>,
        peer: Peer,
        token: Option<ClientToken>,
    ) -> Result<Vec<u8>, Status> {
        macro_rules! response {
            ($handler:ident, $request:ty) => {{
                stance_proto::codec::check_request::<$request>(&body)?;
                let message = <$request>::decode(body.as_slice())
                    .map_err(|_| Status::invalid_argument(MALFORMED_REQUEST))?;
                let mut request = Request::new(message);
                request.extensions_mut().insert(peer);
                request
                    .extensions_mut()
                    .insert(self.in_flight.gate(peer.client).checking_only());
                if let Some(token) = token {
                    request.extensions_mut().insert(token);
                }
                Stance::$handler(&self.service, request).await?.into_inner()
            }};
        }
        macro_rules! unary {
            ($handler:ident, $request:ty) => {{ Ok(response!($handler, $request).encode_to_vec()) }};
        }
        match call {
            Call::ListRobots => unary!(list_robots, pb::ListRobotsRequest),
            Call::CreateBatch => unary!(create_batch, pb::CreateBatchRequest),
            Call::Reset => unary!(reset, pb::ResetRequest),
            Call::Step => unary!(step, pb::StepRequest),
            Call::BaselineStep => unary!(baseline_step, pb::BaselineStepRequest),
            Call::GetEpisodeStats => unary!(get_episode_stats, pb::GetEpisodeStatsRequest),
            Call::Snapshot => unary!(snapshot, pb::SnapshotRequest),
            Call::Restore => unary!(restore, pb::RestoreRequest),
            Call::CloseBatch => unary!(close_batch, pb::CloseBatchRequest),
            Call::StepRaw => {
                let result = response!(step, pb::StepRequest).result.unwrap_or_default();
                crate::raw_step::encode(result).map_err(Status::from)
            }
        }
    }
}

/// The response frame of `answer`.
fn frame(answer: Result<Vec<u8>, Status>) -> Vec<u8> {
    let (code, body) = match answer {
        Ok(body) if u32::try_from(body.len()).is_ok() => (Code::Ok, body),
        Ok(body) => (
            Code::ResourceExhausted,
            format!(
                "the answer is {} bytes, more than a frame carries (4 GiB): use smaller batches",
                body.len()
            )
            .into_bytes(),
        ),
        Err(status) => (status.code(), status.message().as_bytes().to_vec()),
    };
    let mut frame = Vec::with_capacity(HEADER + body.len());
    frame.extend_from_slice(&(body.len() as u32).to_le_bytes());
    frame.push(code as u8);
    frame.extend_from_slice(&body);
    frame
}

/// Counts a connection as open while it lives.
struct OpenGuard<'a>(&'a watch::Sender<usize>);

impl Drop for OpenGuard<'_> {
    fn drop(&mut self) {
        self.0.send_modify(|n| *n -= 1);
    }
}

/// The bytes a connection has sent and not yet consumed.
struct Inbox<R> {
    reader: R,
    bytes: Vec<u8>,
    /// Where the unconsumed bytes start in `bytes`.
    start: usize,
}

/// Consumed bytes are dropped from the front of an inbox once this many have gathered
/// (so that consuming is linear, not a move of the rest every time).
const COMPACT_AT: usize = 64 * 1024;

impl<R: AsyncRead + Unpin> Inbox<R> {
    fn new(reader: R) -> Self {
        Self {
            reader,
            bytes: Vec::new(),
            start: 0,
        }
    }

    /// The bytes received and not consumed.
    fn buffered(&self) -> &[u8] {
        &self.bytes[self.start..]
    }

    fn len(&self) -> usize {
        self.bytes.len() - self.start
    }

    /// Reads until at least `len` bytes are in (at most one read more), by `deadline` if
    /// one is given; Closed if the client closes or goes first, or the deadline passes.
    async fn fill(&mut self, len: usize, deadline: Option<Instant>) -> Result<(), Closed> {
        while self.len() < len {
            let mut chunk = [0u8; ONE_READ];
            let read = self.reader.read(&mut chunk);
            let read = match deadline {
                Some(deadline) => timeout_at(deadline, read).await.map_err(|_| Closed)?,
                None => read.await,
            };
            match read {
                Ok(0) | Err(_) => return Err(Closed),
                Ok(n) => self.bytes.extend_from_slice(&chunk[..n]),
            }
        }
        Ok(())
    }

    fn consume(&mut self, len: usize) {
        self.start += len;
        if self.start == self.bytes.len() {
            self.bytes.clear();
            self.start = 0;
            // A large message's buffer is not kept for the connection's life.
            self.bytes.shrink_to(COMPACT_AT);
        } else if self.start >= COMPACT_AT {
            self.bytes.drain(..self.start);
            self.start = 0;
        }
    }

    /// Reads past the next `len` bytes by `deadline`, keeping none of them.
    async fn skip(&mut self, len: usize, deadline: Instant) -> Result<(), Closed> {
        let buffered = self.len().min(len);
        self.consume(buffered);
        let mut left = len - buffered;
        let mut chunk = [0u8; ONE_READ];
        while left > 0 {
            let read = timeout_at(deadline, self.reader.read(&mut chunk))
                .await
                .map_err(|_| Closed)?;
            match read {
                Ok(0) | Err(_) => return Err(Closed),
                Ok(n) if n > left => {
                    self.bytes.extend_from_slice(&chunk[left..n]);
                    left = 0;
                }
                Ok(n) => left -= n,
            }
        }
        Ok(())
    }

    /// Returns once the client closes, goes, or sends [`CANCEL`]. What it sends meanwhile
    /// is kept, up to the next request's header (and the rest of the read that brought it);
    /// beyond that it stops reading, so a client that sends ahead is held back by the
    /// socket.
    async fn until_interrupted(&mut self) -> Interrupted {
        while self.len() < HEADER {
            let want = self.len() + 1;
            if self.fill(want, None).await.is_err() {
                return Interrupted::Closed;
            }
        }
        if self.buffered()[..HEADER] == [0, 0, 0, 0, CANCEL] {
            self.consume(HEADER);
            return Interrupted::Cancelled;
        }
        std::future::pending().await
    }
}

/// Why a call in progress was interrupted.
enum Interrupted {
    /// The client closed its connection or went.
    Closed,
    /// The client sent [`CANCEL`].
    Cancelled,
}
