//! The budget on message bytes in flight (`--max-inflight-bytes` across all clients,
//! `--max-inflight-bytes-per-client` for one), the message limit (`--max-message-bytes`)
//! applied as a request's bytes arrive, and the deadline on answers a client leaves unread.
//!
//! A gRPC message arrives as a 5-byte header (a compression flag and the message's length)
//! followed by that many bytes, over as many HTTP/2 frames as it takes; tonic allocates the
//! declared length when the header arrives and decodes the message once it is whole. Every
//! request body (of every service) is read through a [`MeteredBody`] that follows this
//! framing:
//!
//! - a message declaring more than `--max-message-bytes` is refused with
//!   RESOURCE_EXHAUSTED naming the flag as soon as its header arrives (tonic's decode
//!   limit, set to the same number, would answer OUT_OF_RANGE);
//! - a message whose rest is not in the frame that brought its header takes its declared
//!   length from the budget and from its client's share, and gives it back once its last
//!   byte has arrived (the decoder then has it whole) or the call ends; one that does not
//!   fit either is refused with RESOURCE_EXHAUSTED naming the flag, before any more of it
//!   is read;
//! - a message that arrives whole in one frame (at most 16 KiB, HTTP/2's default frame
//!   size: a Step of up to ~2000 hoppers) is decoded at once and takes nothing, so a client
//!   that fills the budget with stalled bodies cannot lock out small calls;
//! - a message must arrive within `--request-timeout` of its first byte, else the call is
//!   answered DEADLINE_EXCEEDED and its share freed. tonic's own timeout (CANCELLED) covers
//!   a unary call from its start, so it usually answers a stalled unary call first; this
//!   one also covers a stream's messages (`StepStream`, reflection), which tonic's does not.
//!
//! Answers are held too, until the client takes them: HTTP/2 flow control lets a client
//! that never opens its receive window, or stops reading its socket, keep every answer
//! queued, the physics already done. So:
//!
//! - every answer's body is handed to hyper in slices of 64 KiB ([`MeteredAnswer`]);
//! - a message of more than one frame holds its size from the budget and its client's
//!   share until h2 has written its last slice to the socket (each slice owns a share of
//!   the hold, and h2 drops a slice once written): a unary answer from its handler on
//!   ([`answer`]), a stream's message (`StepStream`) from when hyper first takes it;
//! - a client whose unread answers fill its share has its calls on batches refused with
//!   RESOURCE_EXHAUSTED naming `--max-inflight-bytes-per-client`, at each call's turn on
//!   its batch ([`Gate`]; a `StepStream`'s every step) until it reads. Calls that touch no
//!   batch (health, reflection, `ListRobots`, `CreateBatch`, `CloseBatch`) are served;
//! - a connection on which none of such an answer's slices is written for
//!   `--request-timeout` is hung up ([`crate::transport::Hangup`]) within a quarter of
//!   that more, which frees it; a slow reader that keeps reading is not.
//!
//! An answer is charged whatever the share holds, since its call has already changed the
//! batch. A unary answer is charged before its call releases the batch, so the next call
//! on it counts it: beyond its share a client holds at most one answer per batch it has
//! (its call in progress when the share filled). Over frames an answer is held the same
//! way while it is written, under the frames' own write deadline, and charged only then,
//! so there about two per batch (one that passed its check as the one ahead released the
//! batch).
//!
//! A client is the connection's: a TCP peer's IP address, a Unix peer's user id, as for
//! `--max-connections-per-client`. Bytes HTTP/2 has received but the decoder has not asked
//! for yet are not counted: its flow-control windows bound them (16 MiB a stream, 32 MiB a
//! connection), and a unary call's decoder asks for them as they come.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll, ready};
use std::time::Duration;

use bytes::Bytes;
use http_body::{Frame, SizeHint};
use pin_project_lite::pin_project;
use tokio::sync::oneshot;
use tokio::time::{Instant, Sleep};
use tonic::Status;
use tonic::body::Body;
use tonic::codegen::{Service, http};
use tower_layer::Layer;

use crate::registry::Client;
use crate::status::Refusal;
use crate::transport::ConnectionInfo;

/// The gRPC message header: a compression flag and a big-endian u32 length.
const HEADER: usize = 5;

/// HTTP/2's default frame size: an answer up to it is written at once.
const ONE_FRAME: usize = 16 * 1024;

/// The budget, the per-client share, and the limits every message is held to.
#[derive(Debug)]
pub struct InFlight {
    budget: usize,
    client_share: usize,
    message_limit: usize,
    deadline: Duration,
    /// Bytes held across all clients, read without the lock on every call.
    held: AtomicUsize,
    /// What each client holds (clients holding nothing are not listed).
    by_client: Mutex<HashMap<Client, Holding>>,
}

/// What one client holds of the budget.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Holding {
    /// Bytes of its requests being received.
    requests: usize,
    /// Bytes of its answers not taken yet.
    answers: usize,
}

impl Holding {
    fn total(self) -> usize {
        self.requests + self.answers
    }

    fn of(&mut self, kind: Kind) -> &mut usize {
        match kind {
            Kind::Request => &mut self.requests,
            Kind::Answer => &mut self.answers,
        }
    }
}

/// What a message is to the budget.
#[derive(Clone, Copy, Debug)]
enum Kind {
    Request,
    Answer,
}

/// Bytes an [`InFlight`] budget holds for one message, given back when dropped.
#[derive(Debug)]
pub struct Held {
    budget: Arc<InFlight>,
    client: Option<Client>,
    kind: Kind,
    bytes: usize,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.budget.give_back(self.client, self.kind, self.bytes);
    }
}

impl InFlight {
    /// A budget of `budget` bytes, at most `client_share` of them one client's, for
    /// messages of at most `message_limit` bytes, each of which must arrive (or, for an
    /// answer, be taken) within `deadline`.
    pub fn new(
        budget: usize,
        client_share: usize,
        message_limit: usize,
        deadline: Duration,
    ) -> Arc<Self> {
        Arc::new(Self {
            budget,
            client_share,
            message_limit,
            deadline,
            held: AtomicUsize::new(0),
            by_client: Mutex::default(),
        })
    }

    fn by_client(&self) -> MutexGuard<'_, HashMap<Client, Holding>> {
        self.by_client
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Takes `bytes` for `client` if they fit the budget and the client's share.
    fn take(self: &Arc<Self>, client: Option<Client>, bytes: usize) -> Result<Held, Refusal> {
        let mut by_client = self.by_client();
        let held = self.held.load(Ordering::Acquire);
        if held.saturating_add(bytes) > self.budget {
            return Err(Refusal::OverLimit(format!(
                "the server holds {held} bytes of messages in flight already, and this \
                 {bytes}-byte request would take it over its --max-inflight-bytes {}: retry \
                 shortly",
                self.budget
            )));
        }
        if let Some(client) = client {
            let mine = by_client.get(&client).copied().unwrap_or_default().total();
            if mine.saturating_add(bytes) > self.client_share {
                return Err(Refusal::OverLimit(format!(
                    "this client holds {mine} bytes of messages in flight already, and this \
                     {bytes}-byte request would take it over the server's \
                     --max-inflight-bytes-per-client {}: retry shortly",
                    self.client_share
                )));
            }
            by_client.entry(client).or_default().requests += bytes;
        }
        self.held.fetch_add(bytes, Ordering::AcqRel);
        Ok(self.held_for(client, Kind::Request, bytes))
    }

    /// Charges an answer of `bytes` to `client`, whatever its share holds: the call that
    /// made it has already changed its batch. While the share is full the client's further
    /// calls are refused ([`Self::check_client`]).
    pub(crate) fn charge(self: &Arc<Self>, client: Option<Client>, bytes: usize) -> Held {
        let mut by_client = self.by_client();
        if let Some(client) = client {
            by_client.entry(client).or_default().answers += bytes;
        }
        self.held.fetch_add(bytes, Ordering::AcqRel);
        self.held_for(client, Kind::Answer, bytes)
    }

    fn held_for(self: &Arc<Self>, client: Option<Client>, kind: Kind, bytes: usize) -> Held {
        Held {
            budget: self.clone(),
            client,
            kind,
            bytes,
        }
    }

    /// Gives `bytes` of `kind` held for `client` back.
    fn give_back(&self, client: Option<Client>, kind: Kind, bytes: usize) {
        if bytes == 0 {
            return;
        }
        let mut by_client = self.by_client();
        if let Some(client) = client
            && let Some(mine) = by_client.get_mut(&client)
        {
            *mine.of(kind) -= bytes;
            if mine.total() == 0 {
                by_client.remove(&client);
            }
        }
        self.held.fetch_sub(bytes, Ordering::AcqRel);
    }

    /// Refuses a call from `client` while answers it has not taken fill its share (its
    /// requests being received do not: a client stalling a body is still answered small
    /// calls). Nothing held anywhere, the common case, costs one load.
    pub(crate) fn check_client(&self, client: Option<Client>) -> Result<(), Refusal> {
        let Some(client) = client else {
            return Ok(());
        };
        if self.held.load(Ordering::Acquire) == 0 {
            return Ok(());
        }
        let unread = self
            .by_client()
            .get(&client)
            .copied()
            .unwrap_or_default()
            .answers;
        if unread >= self.client_share {
            return Err(Refusal::OverLimit(format!(
                "this client has left {unread} bytes of answers unread, the server's \
                 --max-inflight-bytes-per-client {}: read the answers of the calls already \
                 made before making more; a \
                 connection that leaves an answer unread for --request-timeout ({} s) is \
                 closed",
                self.client_share,
                self.deadline.as_secs_f64()
            )));
        }
        Ok(())
    }

    /// Whether a message declaring `len` bytes may be received from `client`, `arrived` of
    /// them having come in the frame with its header; what it holds of the budget if so.
    pub(crate) fn admit(
        self: &Arc<Self>,
        len: usize,
        arrived: usize,
        client: Option<Client>,
    ) -> Result<Option<Held>, Refusal> {
        if len > self.message_limit {
            return Err(Refusal::OverLimit(format!(
                "the request message is {len} bytes, over this server's --max-message-bytes {}",
                self.message_limit
            )));
        }
        if arrived >= len {
            return Ok(None);
        }
        self.take(client, len).map(Some)
    }

    /// The gate of a gRPC unary call from `client`: checked at its turn, its answer
    /// charged by [`answer`].
    pub(crate) fn gate(self: &Arc<Self>, client: Option<Client>) -> Gate {
        Gate {
            budget: self.clone(),
            client,
            charges_answers: true,
        }
    }

    /// Holds an answer of `bytes` for `client` while it is written, if it spans frames.
    pub(crate) fn hold_answer(
        self: &Arc<Self>,
        client: Option<Client>,
        bytes: usize,
    ) -> Option<Held> {
        (bytes > ONE_FRAME).then(|| self.charge(client, bytes))
    }
}

/// A call's way to the budget, put in its request's extensions by the layer: the
/// handler checks it again when the call's turn on its batch comes ([`Gate::check`]) and
/// charges its answer to it ([`answer`]).
#[derive(Clone, Debug)]
pub struct Gate {
    budget: Arc<InFlight>,
    client: Option<Client>,
    /// Whether [`answer`] charges the answer (false where the path sending it does).
    charges_answers: bool,
}

impl Gate {
    /// The gate of `request` (None: not called through the layer or frames).
    pub fn of<T>(request: &tonic::Request<T>) -> Option<Gate> {
        request.extensions().get::<Gate>().cloned()
    }

    /// Refuses the call while the client's unread answers fill its share.
    pub fn check(&self) -> Result<(), Refusal> {
        self.budget.check_client(self.client)
    }

    /// This gate, checked at the call's turn only: for a path that holds its answers
    /// itself as it sends them (frames, a `StepStream`'s steps).
    pub fn checking_only(&self) -> Gate {
        Gate {
            charges_answers: false,
            ..self.clone()
        }
    }
}

/// An answer's share of the budget, in its response's extensions from the handler until
/// the layer moves it into the answer's body.
#[derive(Clone, Debug)]
struct AnswerHeld(Arc<Held>);

/// `message`, encoded in `bytes`, as a unary call's answer: one that spans HTTP/2 frames
/// is charged to the call's `gate` from now until the client has taken it.
pub fn answer<T: prost::Message>(
    gate: Option<&Gate>,
    message: T,
    bytes: usize,
) -> tonic::Response<T> {
    let mut response = tonic::Response::new(message);
    if let Some(gate) = gate.filter(|gate| gate.charges_answers)
        && let Some(held) = gate.budget.hold_answer(gate.client, bytes)
    {
        response.extensions_mut().insert(AnswerHeld(Arc::new(held)));
    }
    response
}

/// The tower layer that meters every call (see the module docs).
#[derive(Clone)]
pub struct InFlightLayer(pub Arc<InFlight>);

impl<S> Layer<S> for InFlightLayer {
    type Service = Metered<S>;

    fn layer(&self, inner: S) -> Metered<S> {
        Metered {
            inner,
            budget: self.0.clone(),
        }
    }
}

/// A service whose calls are metered.
#[derive(Clone)]
pub struct Metered<S> {
    inner: S,
    budget: Arc<InFlight>,
}

impl<S> Service<http::Request<Body>> for Metered<S>
where
    S: Service<http::Request<Body>, Response = http::Response<Body>>,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = MeteredCall<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        let connection = ConnectionInfo::of(request.extensions()).cloned();
        let client = connection.as_ref().and_then(|c| c.peer.client);
        let budget = self.budget.clone();
        let mut request =
            request.map(|body| Body::new(MeteredBody::new(body, budget.clone(), client)));
        request.extensions_mut().insert(budget.gate(client));
        MeteredCall {
            inner: self.inner.call(request),
            budget,
            connection,
        }
    }
}

pin_project! {
    /// A metered call, whose answer is sent under the budget.
    pub struct MeteredCall<F> {
        #[pin]
        inner: F,
        budget: Arc<InFlight>,
        connection: Option<ConnectionInfo>,
    }
}

impl<F, E> Future for MeteredCall<F>
where
    F: Future<Output = Result<http::Response<Body>, E>>,
{
    type Output = F::Output;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<F::Output> {
        let this = self.project();
        let mut response = ready!(this.inner.poll(cx))?;
        let held = response
            .extensions_mut()
            .remove::<AnswerHeld>()
            .map(|AnswerHeld(held)| held);
        let (budget, connection) = (this.budget.clone(), this.connection.take());
        Poll::Ready(Ok(response.map(|body| {
            Body::new(MeteredAnswer::new(body, budget, connection, held))
        })))
    }
}

/// The most of an answer handed to hyper at once: hyper takes the next slice only once
/// h2 has room for it (400 KiB of send buffer a stream, and the client's window).
const SLICE: usize = 64 * 1024;

/// An answer's body (every call's), handed to hyper in [`SLICE`]s. A message of more than a
/// frame is held ([`MessageHold`]) until HTTP/2 has written (and dropped) its last slice: a
/// unary answer from its handler on ([`answer`]), a stream's message from when hyper first
/// takes it; a connection that lets none of its slices be written for the deadline is hung
/// up.
struct MeteredAnswer {
    inner: Body,
    budget: Arc<InFlight>,
    connection: Option<ConnectionInfo>,
    /// A unary answer's share, charged by its handler: the first message's.
    charged: Option<Arc<Held>>,
    /// The rest of the message being handed out.
    pending: Bytes,
    /// What its slices hold, while it is being handed out.
    hold: Option<Arc<MessageHold>>,
}

/// What the slices of one held message share, given up when HTTP/2 has dropped the last
/// of them (written to the socket, or the stream gone): its share of the budget, and the
/// watch that hangs the connection up while none of them is written.
struct MessageHold {
    _held: Arc<Held>,
    /// Slices written so far, for the watch ([`watch_progress`]).
    written: Arc<AtomicUsize>,
    /// Dropped with the hold, which ends the watch.
    _watched: Option<oneshot::Sender<()>>,
}

/// One slice of a held message: its bytes, and the message's hold.
struct Slice {
    bytes: Bytes,
    hold: Arc<MessageHold>,
}

impl AsRef<[u8]> for Slice {
    fn as_ref(&self) -> &[u8] {
        &self.bytes
    }
}

impl Drop for Slice {
    fn drop(&mut self) {
        self.hold.written.fetch_add(1, Ordering::AcqRel);
    }
}

impl MeteredAnswer {
    fn new(
        inner: Body,
        budget: Arc<InFlight>,
        connection: Option<ConnectionInfo>,
        charged: Option<Arc<Held>>,
    ) -> Self {
        Self {
            inner,
            budget,
            connection,
            charged,
            pending: Bytes::new(),
            hold: None,
        }
    }

    /// Starts handing out `message`: held and watched if it spans frames.
    fn begin(&mut self, message: Bytes) {
        if message.len() > ONE_FRAME {
            let held = self.charged.take().unwrap_or_else(|| {
                let client = self.connection.as_ref().and_then(|c| c.peer.client);
                Arc::new(self.budget.charge(client, message.len()))
            });
            let written = Arc::new(AtomicUsize::new(0));
            let watched = self.connection.as_ref().map(|connection| {
                let (watched, done) = oneshot::channel();
                tokio::spawn(watch_progress(
                    written.clone(),
                    done,
                    self.budget.deadline,
                    connection.clone(),
                    message.len(),
                ));
                watched
            });
            self.hold = Some(Arc::new(MessageHold {
                _held: held,
                written,
                _watched: watched,
            }));
        }
        self.pending = message;
    }
}

/// Hangs `connection` up once none of a `bytes`-byte answer's slices has been written for
/// `deadline` (a slow reader that keeps reading is not); ends when `done` does (the
/// message written, or its stream gone).
async fn watch_progress(
    written: Arc<AtomicUsize>,
    mut done: oneshot::Receiver<()>,
    deadline: Duration,
    connection: ConnectionInfo,
    bytes: usize,
) {
    let (mut seen, mut since) = (written.load(Ordering::Acquire), Instant::now());
    // Looked at four times a deadline: a stall is caught within 1.25 deadlines.
    while tokio::time::timeout(deadline / 4, &mut done).await.is_err() {
        let now = written.load(Ordering::Acquire);
        if now != seen {
            (seen, since) = (now, Instant::now());
        } else if since.elapsed() >= deadline {
            tracing::warn!(
                client = ?connection.peer.client,
                bytes,
                "hung up a connection whose client took none of an answer for \
                 --request-timeout"
            );
            connection.hangup.hang_up();
            return;
        }
    }
}

impl http_body::Body for MeteredAnswer {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        loop {
            if !this.pending.is_empty() {
                let bytes = this.pending.split_to(SLICE.min(this.pending.len()));
                let slice = match &this.hold {
                    Some(hold) => Bytes::from_owner(Slice {
                        bytes,
                        hold: hold.clone(),
                    }),
                    None => bytes,
                };
                if this.pending.is_empty() {
                    this.hold = None; // the slices hold it now
                }
                return Poll::Ready(Some(Ok(Frame::data(slice))));
            }
            match ready!(Pin::new(&mut this.inner).poll_frame(cx)) {
                Some(Ok(frame)) => match frame.into_data() {
                    Ok(message) => this.begin(message),
                    Err(trailers) => return Poll::Ready(Some(Ok(trailers))),
                },
                ended => return Poll::Ready(ended),
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.pending.is_empty() && self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        let inner = self.inner.size_hint();
        let pending = self.pending.len() as u64;
        let mut hint = SizeHint::new();
        hint.set_lower(inner.lower() + pending);
        if let Some(upper) = inner.upper() {
            hint.set_upper(upper + pending);
        }
        hint
    }
}

/// Where the body is in its stream of messages.
#[derive(Clone, Copy)]
enum Framing {
    /// In a message's header, `filled` of its bytes read.
    Header { bytes: [u8; HEADER], filled: usize },
    /// In a message's body, `remaining` bytes to come.
    Body { remaining: usize },
}

const NEXT_MESSAGE: Framing = Framing::Header {
    bytes: [0; HEADER],
    filled: 0,
};

/// A request body read under the budget (see the module docs).
pub struct MeteredBody {
    inner: Body,
    budget: Arc<InFlight>,
    client: Option<Client>,
    framing: Framing,
    /// What the message being received holds of the budget.
    held: Option<Held>,
    /// When the message being received began, while it is incomplete.
    started: Option<Instant>,
    /// Armed once an incomplete message has to wait for more bytes.
    deadline: Option<Pin<Box<Sleep>>>,
    /// A message was refused: the body ends.
    refused: bool,
}

impl MeteredBody {
    fn new(inner: Body, budget: Arc<InFlight>, client: Option<Client>) -> Self {
        Self {
            inner,
            budget,
            client,
            framing: NEXT_MESSAGE,
            held: None,
            started: None,
            deadline: None,
            refused: false,
        }
    }

    /// Follows the framing through `data`, admitting each message whose header completes.
    fn account(&mut self, mut data: &[u8]) -> Result<(), Refusal> {
        while !data.is_empty() {
            match self.framing {
                Framing::Header { mut bytes, filled } => {
                    if filled == 0 {
                        self.started = Some(Instant::now());
                    }
                    let n = (HEADER - filled).min(data.len());
                    bytes[filled..filled + n].copy_from_slice(&data[..n]);
                    data = &data[n..];
                    if filled + n < HEADER {
                        self.framing = Framing::Header {
                            bytes,
                            filled: filled + n,
                        };
                        continue;
                    }
                    let len = u32::from_be_bytes([bytes[1], bytes[2], bytes[3], bytes[4]]);
                    let len = len as usize;
                    self.held = self.budget.admit(len, data.len(), self.client)?;
                    self.framing = Framing::Body { remaining: len };
                    if len == 0 {
                        self.message_done();
                    }
                }
                Framing::Body { remaining } => {
                    let n = remaining.min(data.len());
                    data = &data[n..];
                    self.framing = Framing::Body {
                        remaining: remaining - n,
                    };
                    if remaining == n {
                        self.message_done();
                    }
                }
            }
        }
        Ok(())
    }

    /// The message being received is whole: its share goes back.
    fn message_done(&mut self) {
        self.held = None;
        self.framing = NEXT_MESSAGE;
        self.started = None;
        self.deadline = None;
    }

    /// Ends the body with `refusal`, its share given back.
    fn refuse(&mut self, refusal: Refusal) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        self.message_done();
        self.refused = true;
        Poll::Ready(Some(Err(refusal.into())))
    }
}

impl http_body::Body for MeteredBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        if this.refused {
            return Poll::Ready(None);
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref()
                    && let Err(refusal) = this.account(data)
                {
                    return this.refuse(refusal);
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Pending => {
                if let Some(started) = this.started {
                    let limit = this.budget.deadline;
                    let deadline = this
                        .deadline
                        .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(started + limit)));
                    if deadline.as_mut().poll(cx).is_ready() {
                        return this.refuse(Refusal::Stalled(format!(
                            "a request message did not arrive within this server's \
                             --request-timeout ({} s)",
                            limit.as_secs_f64()
                        )));
                    }
                }
                Poll::Pending
            }
            ended => ended,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.refused || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(len: u32) -> Vec<u8> {
        let mut bytes = vec![0];
        bytes.extend_from_slice(&len.to_be_bytes());
        bytes.resize(HEADER + len as usize, 7);
        bytes
    }

    fn body(budget: &Arc<InFlight>, client: Option<Client>) -> MeteredBody {
        MeteredBody::new(Body::empty(), budget.clone(), client)
    }

    fn held(budget: &InFlight) -> usize {
        budget.held.load(Ordering::Acquire)
    }

    fn held_by(budget: &InFlight, client: Client) -> usize {
        budget
            .by_client()
            .get(&client)
            .copied()
            .unwrap_or_default()
            .total()
    }

    const ONE: Client = Client::User(1);
    const TWO: Client = Client::User(2);

    #[test]
    fn a_message_holds_its_declared_length_until_its_last_byte() {
        let budget = InFlight::new(100, 100, 60, Duration::from_secs(1));
        let mut one = body(&budget, None);
        let whole = message(50);
        // The header split over two frames, then the body in pieces.
        for piece in [&whole[..2], &whole[2..20], &whole[20..54]] {
            one.account(piece).unwrap();
            assert_eq!(held(&budget), if piece.len() == 2 { 0 } else { 50 });
        }
        // A second message of 50 fits beside it; a third does not, and names the flag.
        let mut two = body(&budget, None);
        two.account(&message(50)[..10]).unwrap();
        let refused = body(&budget, None).account(&message(10)[..6]).unwrap_err();
        assert!(
            matches!(&refused, Refusal::OverLimit(why) if why.contains("--max-inflight-bytes 100")),
            "{refused:?}"
        );
        assert_eq!(held(&budget), 100);
        one.account(&whole[54..]).unwrap();
        assert_eq!(held(&budget), 50, "a whole message gives its share back");
        drop(two);
        assert_eq!(
            held(&budget),
            0,
            "an abandoned message gives its share back"
        );
    }

    #[test]
    fn whole_frames_take_nothing_and_oversized_messages_are_refused_at_the_header() {
        let budget = InFlight::new(10, 10, 60, Duration::from_secs(1));
        let mut stream = body(&budget, Some(ONE));
        // Three whole messages of 40 bytes in one frame: none waits, none holds.
        let frame: Vec<u8> = (0..3).flat_map(|_| message(40)).collect();
        stream.account(&frame).unwrap();
        assert_eq!(held(&budget), 0);
        let err = body(&budget, None)
            .account(&message(61)[..HEADER])
            .unwrap_err();
        assert!(
            matches!(&err, Refusal::OverLimit(why) if why.contains("--max-message-bytes 60")),
            "{err:?}"
        );
        // An empty message is whole at its header.
        stream.account(&message(0)).unwrap();
        assert_eq!(held(&budget), 0);
    }

    #[test]
    fn one_client_holds_at_most_its_share_and_the_others_keep_the_rest() {
        let budget = InFlight::new(100, 40, 40, Duration::from_secs(1));
        let mut first = body(&budget, Some(ONE));
        first.account(&message(30)[..10]).unwrap();
        // The same client's second stalled message would take it past its share of 40.
        let refused = body(&budget, Some(ONE))
            .account(&message(20)[..10])
            .unwrap_err();
        assert!(
            matches!(&refused, Refusal::OverLimit(why) if why.contains("--max-inflight-bytes-per-client 40")),
            "{refused:?}"
        );
        // Its stalled request does not refuse its calls: only unread answers do.
        assert!(budget.check_client(Some(ONE)).is_ok());
        // Another client's is received, and so are messages whose client is unknown.
        let mut other = body(&budget, Some(TWO));
        other.account(&message(40)[..10]).unwrap();
        let mut unknown = body(&budget, None);
        unknown.account(&message(30)[..10]).unwrap();
        assert_eq!(
            (held_by(&budget, ONE), held_by(&budget, TWO), held(&budget)),
            (30, 40, 100)
        );
        drop((first, other, unknown));
        assert_eq!(held(&budget), 0);
        assert!(
            budget.by_client().is_empty(),
            "clients holding nothing are forgotten"
        );
    }

    #[test]
    fn unread_answers_refuse_their_clients_calls_only() {
        let budget = InFlight::new(100, 40, 40, Duration::from_secs(1));
        assert!(budget.check_client(Some(ONE)).is_ok());
        // Small answers are written at once and held by nobody.
        assert!(budget.hold_answer(Some(ONE), ONE_FRAME).is_none());
        // Answers are charged even past the share (the calls are done); the client's next
        // call is then refused, saying what to do, and another client's is not.
        let answers: Vec<Held> = (0..2).map(|_| budget.charge(Some(ONE), 30)).collect();
        assert_eq!(held_by(&budget, ONE), 60);
        let refused = budget.check_client(Some(ONE)).unwrap_err();
        assert!(
            matches!(&refused, Refusal::OverLimit(why)
                if why.contains("--max-inflight-bytes-per-client 40") && why.contains("read the answers")),
            "{refused:?}"
        );
        assert!(budget.check_client(Some(TWO)).is_ok());
        assert!(budget.check_client(None).is_ok());
        drop(answers);
        assert!(
            budget.check_client(Some(ONE)).is_ok(),
            "read, the client is served again"
        );
        assert_eq!(held(&budget), 0);
    }

    #[test]
    fn answers_over_a_frame_are_charged_to_their_call() {
        let budget = InFlight::new(1 << 20, 1 << 20, 1 << 20, Duration::from_secs(1));
        let gate = budget.gate(Some(ONE));
        let small = prost_types::Duration {
            seconds: 1,
            nanos: 0,
        };
        let small = answer(Some(&gate), small, prost::Message::encoded_len(&small));
        assert!(small.extensions().get::<AnswerHeld>().is_none());
        let big = prost_types::Any {
            type_url: String::new(),
            value: vec![0; 2 * ONE_FRAME],
        };
        let size = prost::Message::encoded_len(&big);
        let big = answer(Some(&gate), big, size);
        assert_eq!(held_by(&budget, ONE), size);
        drop(big);
        assert_eq!(
            held(&budget),
            0,
            "an answer dropped unsent gives its share back"
        );
    }
}
