//! Transport limits against a real server: running out of file handles, oversized
//! messages, and request bodies that stall.

mod common;

use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use common::*;
use prost::Message;
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_client::StanceServiceClient as StanceClient;
use tonic::Code;
use tonic::codegen::{Bytes, http};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

/// A call sent over raw HTTP/2, so that its body can stop anywhere: the gRPC headers, then
/// `body` (more or fewer bytes than its messages declare), the stream left open.
struct RawCall {
    answer: h2::client::ResponseFuture,
    // Held open: dropping it would end (reset) the stream.
    _body: h2::SendStream<Bytes>,
}

impl RawCall {
    async fn send(addr: &str, method: &str, body: Vec<u8>) -> RawCall {
        RawCall::open("127.0.0.1", addr, method, body, false).await
    }

    /// Sends `body` whole (the stream ended) from the loopback address `from` (to the
    /// server 127.0.0.2 is another client than 127.0.0.1).
    async fn call_from(from: &str, addr: &str, method: &str, body: Vec<u8>) -> RawCall {
        RawCall::open(from, addr, method, body, true).await
    }

    async fn open(from: &str, addr: &str, method: &str, body: Vec<u8>, end: bool) -> RawCall {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(format!("{from}:0").parse().unwrap()).unwrap();
        let tcp = socket
            .connect(addr.parse().unwrap())
            .await
            .expect("connects");
        let (client, connection) = h2::client::handshake(tcp).await.expect("HTTP/2");
        tokio::spawn(async move {
            let _ = connection.await;
        });
        let mut client = client.ready().await.expect("ready");
        let request = grpc_request(addr, method);
        let (answer, mut stream) = client.send_request(request, false).expect("sent");
        stream.send_data(body.into(), end).expect("body queued");
        RawCall {
            answer,
            _body: stream,
        }
    }

    /// The call's gRPC status (from the headers of a trailers-only answer, else the
    /// trailers after any messages), waiting at most `within`.
    async fn status(self, within: Duration) -> (Code, String) {
        let read = async {
            let answer = self.answer.await.expect("an answer");
            let (head, mut body) = answer.into_parts();
            let mut trailers = head.headers;
            if !trailers.contains_key("grpc-status") {
                while let Some(chunk) = body.data().await {
                    let chunk = chunk.expect("answer bytes");
                    let _ = body.flow_control().release_capacity(chunk.len());
                }
                trailers = body.trailers().await.expect("trailers").expect("trailers");
            }
            let code: i32 = trailers["grpc-status"].to_str().unwrap().parse().unwrap();
            let message = trailers
                .get("grpc-message")
                .map(|m| percent_decoded(m.as_bytes()))
                .unwrap_or_default();
            (Code::from_i32(code), message)
        };
        tokio::time::timeout(within, read)
            .await
            .expect("answered in time")
    }
}

/// A `grpc-message` header's text (percent-encoded on the wire).
fn percent_decoded(bytes: &[u8]) -> String {
    let mut out = Vec::with_capacity(bytes.len());
    let mut rest = bytes;
    while let Some((&b, tail)) = rest.split_first() {
        let hex = tail.get(..2).and_then(|h| std::str::from_utf8(h).ok());
        match (b, hex.and_then(|h| u8::from_str_radix(h, 16).ok())) {
            (b'%', Some(decoded)) => {
                out.push(decoded);
                rest = &tail[2..];
            }
            _ => {
                out.push(b);
                rest = tail;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// A gRPC message header declaring `len` bytes, then `sent` of them.
fn declared(len: usize, sent: usize) -> Vec<u8> {
    let mut bytes = vec![0];
    bytes.extend_from_slice(&(len as u32).to_be_bytes());
    bytes.resize(5 + sent, 0);
    bytes
}

/// One framed gRPC message.
fn framed(message: &impl Message) -> Vec<u8> {
    let encoded = message.encode_to_vec();
    let mut bytes = declared(encoded.len(), 0);
    bytes.extend_from_slice(&encoded);
    bytes
}

/// Waits (up to 10 s) until the server answers a health check on a new connection.
async fn healthy_again(server: &Server) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let attempt = async {
            let channel = tonic::transport::Channel::from_shared(server.url())
                .unwrap()
                .connect()
                .await
                .ok()?;
            HealthClient::new(channel)
                .check(HealthCheckRequest::default())
                .await
                .ok()
        };
        if let Ok(Some(_)) = tokio::time::timeout(Duration::from_secs(2), attempt).await {
            return;
        }
        assert!(Instant::now() < deadline, "the server did not recover");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn out_of_file_handles_the_accept_loop_backs_off_and_recovers() {
    const FDS: u32 = 64;
    let server = Server::start_with_fd_limit(FDS, &[]);
    // Far more connections than the server has handles for: it accepts until EMFILE, the
    // rest wait in the listen backlog, and the listener stays readable.
    let flood: Vec<TcpStream> = (0..150)
        .map(|_| TcpStream::connect(&server.addr).expect("the backlog takes it"))
        .collect();
    let deadline = Instant::now() + Duration::from_secs(10);
    while server.open_fds() < FDS as usize {
        assert!(
            Instant::now() < deadline,
            "the server never ran out of file handles ({} open)",
            server.open_fds()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let before = server.cpu_ticks();
    let flood_time = Duration::from_secs(2);
    tokio::time::sleep(flood_time).await;
    let used = server.cpu_ticks() - before;
    println!(
        "EMFILE flood: {} connections on {FDS} handles; server CPU {} ms over {} ms",
        flood.len(),
        used * 10,
        flood_time.as_millis()
    );
    // An accept loop that retried at once would spin a core: ~2 s of CPU in 2 s.
    assert!(
        used * 10 < 250,
        "the server used {} ms of CPU in a {} ms flood",
        used * 10,
        flood_time.as_millis()
    );
    drop(flood);
    healthy_again(&server).await;
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    step(&mut client, &id, [1, 2], &[0.0, 0.0])
        .await
        .expect("steps after the flood");
}

#[tokio::test]
async fn silent_and_trickling_connections_cannot_hold_every_slot() {
    use std::io::Write;
    // Two slots, both taken: one connection that says nothing, one that sends half the
    // HTTP/2 preface and stops. Neither may keep a third client out for longer than the
    // opening deadline (here the 1 s request timeout).
    let server = Server::start(&["--max-connections", "2", "--request-timeout", "1"]);
    let silent = TcpStream::connect(&server.addr).expect("connects");
    let mut trickling = TcpStream::connect(&server.addr).expect("connects");
    trickling.write_all(b"PRI * HTTP/2.0\r\n").expect("writes");
    let started = Instant::now();
    healthy_again(&server).await;
    let waited = started.elapsed();
    assert!(
        waited < Duration::from_secs(5),
        "a new client waited {waited:?} behind silent connections"
    );
    drop((silent, trickling));
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    step(&mut client, &id, [1, 2], &[0.0, 0.0])
        .await
        .expect("steps");
}

#[tokio::test]
async fn one_client_cannot_hold_more_than_its_share_of_connections() {
    // Two connections per client: the idle ones of one client (here every client is
    // 127.0.0.1) keep its third out, not the server's other six slots, and a slot it gives
    // back is its own again.
    let server = Server::start(&[
        "--max-connections",
        "8",
        "--max-connections-per-client",
        "2",
    ]);
    let health = |channel: tonic::transport::Channel| async move {
        HealthClient::new(channel)
            .check(HealthCheckRequest::default())
            .await
    };
    let (first, second) = (server.channel().await, server.channel().await);
    health(first.clone()).await.expect("the first connection");
    health(second.clone()).await.expect("the second connection");
    let third = tonic::transport::Endpoint::from_shared(server.url())
        .unwrap()
        .connect()
        .await;
    let refused = match third {
        Err(_) => true,
        Ok(channel) => health(channel).await.is_err(),
    };
    assert!(refused, "a third connection of one client was served");
    drop((first, second));
    healthy_again(&server).await;
}

#[tokio::test]
async fn messages_over_the_limit_are_refused_as_their_header_arrives() {
    const LIMIT: usize = 100_000;
    let limit = LIMIT.to_string();
    let server = Server::start(&["--max-message-bytes", &limit]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    // Just over the limit and far over it (once answered OUT_OF_RANGE by tonic): the same
    // status, naming the flag, and nothing changes.
    for floats in [LIMIT / 4, 4 * LIMIT] {
        let err = step(&mut client, &id, [floats / 2, 2], &vec![0.0; floats])
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
        assert!(
            err.message()
                .contains(&format!("--max-message-bytes {LIMIT}")),
            "{}",
            err.message()
        );
    }
    // A header declaring one byte over the limit is answered before any of the message.
    let refused = RawCall::send(&server.addr, "Step", declared(LIMIT + 1, 0)).await;
    let (code, message) = refused.status(Duration::from_secs(5)).await;
    assert_eq!(code, Code::ResourceExhausted, "{message}");
    assert!(message.contains("--max-message-bytes"), "{message}");
    let stepped = step(&mut client, &id, [1, 2], &[0.0, 0.0])
        .await
        .expect("still steps");
    assert_eq!(stepped.step_index, 1, "the refused calls applied no step");
}

#[tokio::test]
async fn stalled_bodies_hold_a_bounded_budget_and_are_freed_within_the_request_timeout() {
    const MESSAGE: usize = 8 << 20;
    const BUDGET: usize = 32 << 20;
    const TIMEOUT: Duration = Duration::from_secs(3);
    let (message, budget) = (MESSAGE.to_string(), BUDGET.to_string());
    let server = Server::start(&[
        "--max-message-bytes",
        &message,
        "--max-inflight-bytes",
        &budget,
        // All of it one client's (every call here is 127.0.0.1's): the budget is tested.
        "--max-inflight-bytes-per-client",
        &budget,
        "--request-timeout",
        "3",
    ]);
    let mut client = server.client().await;
    let small = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    // A victim whose Step (24 kB of actions) spans HTTP/2 frames, so it needs the budget.
    let large = ready(&mut client, hoppers(3000, 0, pb::AutoresetMode::SameStep)).await;
    let large_actions = vec![0.0; 6000];
    let rss_before = server.status_kb("VmRSS");

    // Three unary calls declare a full message each and send 7/8 of it; a stream sends one
    // whole step, then does the same. Together they hold the whole budget.
    let started = Instant::now();
    let mut stalled = Vec::new();
    for _ in 0..3 {
        stalled.push(RawCall::send(&server.addr, "Step", declared(MESSAGE, MESSAGE * 7 / 8)).await);
    }
    let first = pb::StepStreamRequest {
        batch_id: small.clone(),
        actions: Some(f32_tensor(&[1, 2], &[0.0, 0.0])),
    };
    let mut stream_body = framed(&first);
    stream_body.extend(declared(MESSAGE, MESSAGE * 7 / 8));
    stalled.push(RawCall::send(&server.addr, "StepStream", stream_body).await);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let rss_during = server.status_kb("VmRSS");

    // Beyond the budget a message that spans frames is refused unread, naming the flag...
    let refused = RawCall::send(&server.addr, "Step", declared(MESSAGE, MESSAGE / 2)).await;
    let (code, why) = refused.status(TIMEOUT).await;
    assert_eq!(code, Code::ResourceExhausted, "{why}");
    assert!(
        why.contains(&format!("--max-inflight-bytes {BUDGET}")),
        "{why}"
    );
    let err = step(&mut client, &large, [3000, 2], &large_actions)
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    // ...while a small call, whole in one frame, is served.
    step(&mut client, &small, [1, 2], &[0.0, 0.0])
        .await
        .expect("small calls pass a full budget");
    let rss_peak = server.status_kb("VmHWM");

    // Every stalled call is answered within the request timeout (plus slack for a loaded
    // machine): CANCELLED by tonic's timeout of the whole call or DEADLINE_EXCEEDED by the
    // meter's of the message, whichever fires first; the stream's second message, which
    // only the meter's covers, DEADLINE_EXCEEDED. The budget is free again.
    let stream = stalled.pop().unwrap();
    for call in stalled {
        let (code, why) = call.status(TIMEOUT + Duration::from_secs(5)).await;
        assert!(
            matches!(code, Code::Cancelled | Code::DeadlineExceeded),
            "{code:?} {why}"
        );
    }
    let (code, why) = stream.status(TIMEOUT + Duration::from_secs(5)).await;
    assert_eq!(code, Code::DeadlineExceeded, "{why}");
    assert!(why.contains("--request-timeout"), "{why}");
    let freed = started.elapsed();
    step(&mut client, &large, [3000, 2], &large_actions)
        .await
        .expect("the budget is free again");
    let rss_after = server.status_kb("VmRSS");
    println!(
        "stalled bodies: 4 x {} MiB declared, {} MiB sent, budget {} MiB: server RSS {} MiB \
         before, {} MiB during, peak {} MiB, {} MiB after; all freed after {freed:?} \
         (--request-timeout {TIMEOUT:?})",
        MESSAGE >> 20,
        (4 * (MESSAGE * 7 / 8)) >> 20,
        BUDGET >> 20,
        rss_before >> 10,
        rss_during >> 10,
        rss_peak >> 10,
        rss_after >> 10,
    );
    // What the stalled calls hold is what they sent (tonic allocates the declared length,
    // touching what arrives): RSS grows by about the budget, not without bound.
    let growth = (rss_peak.saturating_sub(rss_before) as usize) << 10;
    assert!(
        growth < 2 * BUDGET,
        "RSS grew {} MiB under a {} MiB budget",
        growth >> 20,
        BUDGET >> 20
    );
}

/// A gRPC request head for `method` on `addr`.
fn grpc_request(addr: &str, method: &str) -> http::Request<()> {
    http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}/stance.v1.StanceService/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap()
}

/// The status and message of a trailers-only answer (a refusal), None for an answer with
/// a body (`grpc-status` comes after it).
fn refusal(head: &http::Response<h2::RecvStream>) -> Option<(Code, String)> {
    let code: i32 = head
        .headers()
        .get("grpc-status")?
        .to_str()
        .ok()?
        .parse()
        .ok()?;
    let message = head
        .headers()
        .get("grpc-message")
        .map(|m| percent_decoded(m.as_bytes()))
        .unwrap_or_default();
    Some((Code::from_i32(code), message))
}

/// An HTTP/2 connection to `addr` that never opens its receive window: the server can
/// send it headers (not flow-controlled) but none of an answer's body. Its task ends when
/// the connection closes.
async fn never_reading(
    addr: &str,
) -> (
    h2::client::SendRequest<Bytes>,
    tokio::task::JoinHandle<Result<(), h2::Error>>,
) {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (client, connection) = h2::client::Builder::new()
        .initial_window_size(0)
        .handshake::<_, Bytes>(tcp)
        .await
        .expect("HTTP/2");
    (client, tokio::spawn(connection))
}

#[tokio::test]
async fn answers_left_unread_hold_a_bounded_share_and_their_connection_is_closed() {
    const SHARE: usize = 4 << 20;
    let share = SHARE.to_string();
    let server = Server::start(&[
        "--max-message-bytes",
        &share,
        "--max-inflight-bytes",
        "33554432",
        "--max-inflight-bytes-per-client",
        &share,
        "--request-timeout",
        "6",
    ]);
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(5_000, 0, pb::AutoresetMode::SameStep)).await;
    let reset = pb::ResetRequest {
        batch_id: id.clone(),
        ..Default::default()
    };
    let answer_bytes = client
        .reset(reset.clone())
        .await
        .expect("resets")
        .into_inner()
        .encoded_len();
    assert!(
        answer_bytes > 16 << 10 && answer_bytes < SHARE / 2,
        "{answer_bytes}"
    );

    let (hoarder, connection) = never_reading(&server.addr).await;
    // One Reset at a time, each answered (its headers) before the next: the client's share
    // fills with the answers it leaves unread, and its next call is refused, saying why.
    let mut unread = Vec::new();
    let mut refused = None;
    for _ in 0..(SHARE / answer_bytes + 4) {
        let mut ready = hoarder.clone().ready().await.expect("ready");
        let (answer, mut body) = ready
            .send_request(grpc_request(&server.addr, "Reset"), false)
            .unwrap();
        body.send_data(framed(&reset).into(), true).unwrap();
        let head = tokio::time::timeout(Duration::from_secs(10), answer)
            .await
            .expect("answered in time")
            .expect("an answer");
        if let Some(status) = refusal(&head) {
            refused = Some(status);
            break;
        }
        unread.push(head);
    }
    let (code, why) = refused.expect("a client leaving its answers unread is refused");
    assert_eq!(code, Code::ResourceExhausted, "{why}");
    assert!(
        why.contains(&format!("--max-inflight-bytes-per-client {SHARE}")),
        "{why}"
    );
    // It was refused once its unread answers filled its share, not before.
    let held = unread.len() * answer_bytes;
    assert!(
        held >= SHARE && held < SHARE + answer_bytes,
        "{} answers",
        unread.len()
    );
    // The same client's other connections are refused too (it is one client)...
    let err = client.reset(reset.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    // ...while another client (another loopback address) is served.
    let other = RawCall::call_from("127.0.0.2", &server.addr, "Reset", framed(&reset));
    let (code, why) = other.await.status(Duration::from_secs(10)).await;
    assert_eq!(code, Code::Ok, "{why}");

    // The hoarding connection is closed within the request timeout (plus slack), which
    // frees its answers: the client is served again.
    let closed = tokio::time::timeout(Duration::from_secs(15), connection).await;
    assert!(
        closed.is_ok(),
        "the connection holding unread answers stayed open"
    );
    drop(unread);
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match client.reset(reset.clone()).await {
            Ok(_) => break,
            Err(err) if err.code() == Code::ResourceExhausted && Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(err) => panic!("not served again: {err:?}"),
        }
    }

    // Sent all at once, the calls queue behind the batch having all passed the check on
    // arrival; each is checked again at its turn, and each answer is charged before the
    // batch is released, so the share bounds the answers to within one.
    let (hoarder, _connection) = never_reading(&server.addr).await;
    let calls: Vec<_> = (0..24)
        .map(|_| {
            let (hoarder, addr, body) = (hoarder.clone(), server.addr.clone(), framed(&reset));
            tokio::spawn(async move {
                let mut ready = hoarder.ready().await.expect("ready");
                let (answer, mut stream) = ready
                    .send_request(grpc_request(&addr, "Reset"), false)
                    .unwrap();
                stream.send_data(body.into(), true).unwrap();
                answer.await.expect("an answer")
            })
        })
        .collect();
    let mut answered = Vec::new();
    for call in calls {
        let head = call.await.unwrap();
        if refusal(&head).is_none() {
            answered.push(head);
        }
    }
    let unread = answered.len() * answer_bytes;
    assert!(
        unread < SHARE + answer_bytes,
        "{} of 24 answers unread at once",
        answered.len()
    );
}

#[tokio::test]
async fn one_client_stalling_request_bodies_holds_only_its_share() {
    const MESSAGE: usize = 8 << 20;
    let message = MESSAGE.to_string();
    // The default share over TCP: a quarter of the 32 MiB budget.
    let server = Server::start(&[
        "--max-message-bytes",
        &message,
        "--max-inflight-bytes",
        "33554432",
        "--request-timeout",
        "3",
    ]);
    let mut client = server.client().await;
    let large = ready(&mut client, hoppers(3000, 0, pb::AutoresetMode::SameStep)).await;
    let _stalled = RawCall::send(&server.addr, "Step", declared(MESSAGE, MESSAGE / 2)).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    // Its next message spanning frames is refused, naming the share...
    let refused = RawCall::send(&server.addr, "Step", declared(MESSAGE / 2, 1000)).await;
    let (code, why) = refused.status(Duration::from_secs(5)).await;
    assert_eq!(code, Code::ResourceExhausted, "{why}");
    assert!(
        why.contains("--max-inflight-bytes-per-client 8388608"),
        "{why}"
    );
    // ...while another client's (a Step of 3000 hoppers: 24 kB, over one frame) is not.
    let step = pb::StepRequest {
        batch_id: large,
        actions: Some(f32_tensor(&[3000, 2], &vec![0.0; 6000])),
    };
    let other = RawCall::call_from("127.0.0.2", &server.addr, "Step", framed(&step)).await;
    let (code, why) = other.status(Duration::from_secs(10)).await;
    assert_eq!(code, Code::Ok, "{why}");
}

/// A socket read only while `reading` is set: once it is not, reads wait forever; writes
/// go through.
struct Unread {
    socket: tokio::net::TcpStream,
    reading: Arc<AtomicBool>,
}

impl tokio::io::AsyncRead for Unread {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        if self.reading.load(Ordering::Acquire) {
            std::pin::Pin::new(&mut self.socket).poll_read(cx, buf)
        } else {
            std::task::Poll::Pending
        }
    }
}

impl tokio::io::AsyncWrite for Unread {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.socket).poll_write(cx, buf)
    }

    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.socket).poll_flush(cx)
    }

    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.socket).poll_shutdown(cx)
    }
}

/// An HTTP/2 connection to `addr` that advertises the largest windows and reads its socket
/// only while `reading` is set: the server may send it everything, and once it stops
/// nothing more is taken beyond the sockets' buffers (the receive buffer kept small, as
/// the kernel may grow it to 32 MB).
async fn reads_while(addr: &str, reading: Arc<AtomicBool>) -> h2::client::SendRequest<Bytes> {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(64 << 10).unwrap();
    let tcp = socket.connect(addr.parse().unwrap()).await.unwrap();
    let (client, connection) = h2::client::Builder::new()
        .initial_window_size(i32::MAX as u32)
        .initial_connection_window_size(i32::MAX as u32)
        .handshake::<_, Bytes>(Unread {
            socket: tcp,
            reading,
        })
        .await
        .expect("HTTP/2");
    tokio::spawn(connection);
    client
}

/// Polls `call` until it gives what `done` accepts, for at most `within`.
async fn eventually<T, F: std::future::Future<Output = T>>(
    within: Duration,
    mut call: impl FnMut() -> F,
    done: impl Fn(&T) -> bool,
) -> T {
    let deadline = Instant::now() + within;
    loop {
        let outcome = call().await;
        if done(&outcome) || Instant::now() >= deadline {
            return outcome;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn answers_to_a_client_that_stops_reading_its_socket_are_held_until_sent() {
    // A client with the largest windows that stops reading: hyper hands each answer to
    // h2 at once, so only handing it out in slices keeps it held until it has gone.
    let (server, client, reset) = hoarded_server(20_000, 16 << 20).await;
    hoard_and_recover(&server, &client, &reset, "Reset", framed(&reset), false).await;
}

#[tokio::test]
async fn answers_smaller_than_http2_buffers_to_a_client_that_stops_reading_are_held_too() {
    // 320 kB answers, each of which h2 takes whole into its 400 KiB send buffer: they are
    // held until h2 has written them, not until hyper has handed them over.
    let (server, client, reset) = hoarded_server(5_000, 4 << 20).await;
    hoard_and_recover(&server, &client, &reset, "Reset", framed(&reset), false).await;
}

#[tokio::test]
async fn step_streams_to_a_client_that_stops_reading_hold_only_its_share() {
    // A stream's answers are held as it sends them, and each step is checked at its turn.
    let (server, client, reset) = hoarded_server(20_000, 16 << 20).await;
    let step = pb::StepStreamRequest {
        batch_id: reset.batch_id.clone(),
        actions: Some(f32_tensor(&[20_000, 2], &vec![0.0; 40_000])),
    };
    let steps: Vec<u8> = (0..3).flat_map(|_| framed(&step)).collect();
    // Read while the steps are sent (the client's sending window needs the server's
    // updates), then not: the steps take long enough that most answers come after.
    hoard_and_recover(&server, &client, &reset, "StepStream", steps, true).await;
}

/// A server whose clients' shares (and message limit) are `share` bytes, with a batch of
/// `hoppers_in_batch` (a `Reset` answers 64 B a hopper); its client, and a `Reset` of it.
async fn hoarded_server(
    hoppers_in_batch: u32,
    share: usize,
) -> (
    Server,
    StanceClient<tonic::transport::Channel>,
    pb::ResetRequest,
) {
    let share = share.to_string();
    let server = Server::start(&[
        "--max-message-bytes",
        &share,
        "--max-inflight-bytes-per-client",
        &share,
        "--request-timeout",
        "4",
    ]);
    let mut client = server.client().await;
    let batch = hoppers(hoppers_in_batch, 0, pb::AutoresetMode::SameStep);
    let id = ready(&mut client, batch).await;
    let reset = pb::ResetRequest {
        batch_id: id,
        ..Default::default()
    };
    (server, client, reset)
}

/// Sends 60 `method` calls with `body` from two connections that never read (with
/// `read_first`, that read until the calls are sent), and checks that the client's next `reset` is refused
/// naming its share, health is served, and once the connections have taken nothing for
/// the request timeout (they are closed) the client is served again.
async fn hoard_and_recover(
    server: &Server,
    client: &StanceClient<tonic::transport::Channel>,
    reset: &pb::ResetRequest,
    method: &str,
    body: Vec<u8>,
    read_first: bool,
) {
    let (mut unread, reading) = (Vec::new(), Arc::new(AtomicBool::new(read_first)));
    for _ in 0..2 {
        let hoarder = reads_while(&server.addr, reading.clone()).await;
        for _ in 0..30 {
            let mut ready = hoarder.clone().ready().await.expect("ready");
            let (answer, mut stream) = ready
                .send_request(grpc_request(&server.addr, method), false)
                .unwrap();
            // A unary call's body ends; a stream's stays open.
            let end = method != "StepStream";
            stream.send_data(body.clone().into(), end).unwrap();
            unread.push((answer, stream)); // dropping either would cancel the call
        }
    }
    if read_first {
        tokio::time::sleep(Duration::from_millis(300)).await; // the calls sent
        reading.store(false, Ordering::Release);
    }
    // More answers than the sockets' buffers take: the rest fills the share, and the
    // client's next call on the batch is refused...
    let refused = eventually(
        Duration::from_secs(20),
        || {
            let (mut client, reset) = (client.clone(), reset.clone());
            async move { client.reset(reset).await.map(|_| ()) }
        },
        |outcome| outcome.is_err(),
    )
    .await;
    let err = refused.expect_err("a client that stopped reading was still served");
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert!(
        err.message().contains("--max-inflight-bytes-per-client"),
        "{}",
        err.message()
    );
    // ...its health checks are not...
    HealthClient::new(server.channel().await)
        .check(HealthCheckRequest::default())
        .await
        .expect("health is served whatever the share");
    // ...and once the connections have taken nothing for the request timeout they are
    // closed, freeing the share.
    let served = eventually(
        Duration::from_secs(20),
        || {
            let (mut client, reset) = (client.clone(), reset.clone());
            async move { client.reset(reset).await.map(|_| ()) }
        },
        |outcome| outcome.is_ok(),
    )
    .await;
    served.expect("served again once the hoarding connections were closed");
    drop(unread);
}
