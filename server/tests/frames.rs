//! Frames (`server/src/frames.rs`) on a plaintext Unix socket: the same answers, errors,
//! ownership and token checks as gRPC on the same socket, and the transport limits
//! (message size, stalled messages, silent connections) answered without disturbing
//! anyone else. A frames client is written here from the protocol's description.
#![cfg(unix)]

mod common;

use std::time::{Duration, Instant};

use common::*;
use prost::Message;
use stance_proto::v1 as pb;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::UnixStream;
use tonic::Code;
use tonic::metadata::MetadataValue;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

const MAGIC: &[u8; 8] = b"STANCEF1";
const AUTHORIZE: u8 = 0;
const CANCEL: u8 = 255;
const LIST_ROBOTS: u8 = 1;
const CREATE_BATCH: u8 = 2;
const RESET: u8 = 3;
const STEP: u8 = 4;
const GET_EPISODE_STATS: u8 = 6;
const STEP_RAW: u8 = 10;

/// An answer: Ok(body) or Err((code, message)).
type Answer = Result<Vec<u8>, (Code, String)>;

/// The next answer on `reader`; None if the server closed.
async fn read_answer<R: tokio::io::AsyncRead + Unpin>(reader: &mut R) -> Option<Answer> {
    let mut header = [0u8; 5];
    reader.read_exact(&mut header).await.ok()?;
    let len = u32::from_le_bytes(header[..4].try_into().unwrap()) as usize;
    let mut body = vec![0u8; len];
    reader.read_exact(&mut body).await.ok()?;
    Some(match header[4] {
        0 => Ok(body),
        code => Err((
            Code::from(i32::from(code)),
            String::from_utf8(body).unwrap(),
        )),
    })
}

/// A frames connection, written from the protocol's description.
struct Frames(UnixStream);

impl Frames {
    async fn open(server: &Server) -> Frames {
        let path = server.addr.strip_prefix("unix:").expect("a Unix socket");
        let mut stream = UnixStream::connect(path).await.expect("connected");
        stream.write_all(MAGIC).await.unwrap();
        let mut answer = [0u8; 8];
        stream
            .read_exact(&mut answer)
            .await
            .expect("the magic back");
        assert_eq!(&answer, MAGIC);
        Frames(stream)
    }

    async fn send(&mut self, method: u8, body: &[u8]) {
        let mut frame = (body.len() as u32).to_le_bytes().to_vec();
        frame.push(method);
        frame.extend_from_slice(body);
        self.0.write_all(&frame).await.unwrap();
    }

    /// The next answer: Ok(body) or Err((code, message)); None if the server closed.
    async fn answer(&mut self) -> Option<Answer> {
        read_answer(&mut self.0).await
    }

    async fn call<M: Message, R: Message + Default>(
        &mut self,
        method: u8,
        request: &M,
    ) -> Result<R, (Code, String)> {
        self.send(method, &request.encode_to_vec()).await;
        let body = self.answer().await.expect("an answer")?;
        Ok(R::decode(body.as_slice()).expect("a response message"))
    }

    /// Whether the server closes this connection within 2 s.
    async fn closed_soon(&mut self) -> bool {
        let mut byte = [0u8; 1];
        matches!(
            tokio::time::timeout(Duration::from_secs(2), self.0.read(&mut byte)).await,
            Ok(Ok(0) | Err(_))
        )
    }
}

fn step_request(id: &str, n: usize, t: usize) -> pb::StepRequest {
    pb::StepRequest {
        batch_id: id.into(),
        actions: Some(f32_tensor(&[n, 2], &actions(n, 2, t))),
    }
}

#[tokio::test]
async fn frames_answer_bit_for_bit_what_grpc_answers() {
    let folder = Folder::new("frames-same");
    let server = Server::start_at(&unix(&folder.socket()), &[]);
    let mut grpc = server.client().await;
    let mut frames = Frames::open(&server).await;
    let request = hoppers(3, 11, pb::AutoresetMode::NextStep);
    let by_grpc = ready(&mut grpc, request).await;
    let created: pb::CreateBatchResponse = frames.call(CREATE_BATCH, &request).await.unwrap();
    let by_frames = created.batch_id;
    let reset = pb::ResetRequest {
        batch_id: by_frames.clone(),
        ..Default::default()
    };
    let _: pb::ResetResponse = frames.call(RESET, &reset).await.unwrap();
    for t in 0..120 {
        let remote: pb::StepResponse = frames
            .call(STEP, &step_request(&by_frames, 3, t))
            .await
            .unwrap();
        let local = grpc
            .step(step_request(&by_grpc, 3, t))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            remote.encode_to_vec(),
            local.encode_to_vec(),
            "step {t} (through episode ends: next-step autoreset)"
        );
    }
    // The same refusals, naming the same fields; the connection serves on after each.
    let mut nan = step_request(&by_frames, 3, 0);
    let mut values = actions(3, 2, 0);
    values[4] = f32::NAN;
    nan.actions = Some(f32_tensor(&[3, 2], &values));
    let (code, message) = frames
        .call::<_, pb::StepResponse>(STEP, &nan)
        .await
        .unwrap_err();
    assert_eq!(code, Code::InvalidArgument);
    assert!(message.starts_with("actions[4]"), "{message}");
    let mut many_dims = step_request(&by_frames, 3, 0);
    many_dims.actions.as_mut().unwrap().shape = vec![1; 9];
    let (code, message) = frames
        .call::<_, pb::StepResponse>(STEP, &many_dims)
        .await
        .unwrap_err();
    let grpc_error = grpc.step(many_dims).await.unwrap_err();
    assert_eq!(
        (code, grpc_error.code()),
        (Code::InvalidArgument, Code::InvalidArgument)
    );
    assert!(
        message.starts_with("actions.shape: 9 entries, more than 8"),
        "{message}"
    );
    assert_eq!(message, grpc_error.message());
    // A dtype of 2^32 + 1 (merged into `actions` by a second occurrence) would decode as
    // its low 32 bits, float32, and step: it is refused, naming it, as over gRPC.
    let mut wide_dtype = step_request(&by_frames, 3, 0).encode_to_vec();
    let mut tensor = vec![0x08];
    prost::encoding::encode_varint((1 << 32) + 1, &mut tensor);
    prost::encoding::bytes::encode(2, &tensor, &mut wide_dtype);
    frames.send(STEP, &wide_dtype).await;
    let (code, message) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::InvalidArgument, "{message}");
    assert!(
        message.starts_with("actions.dtype: 4294967297 does not fit its field"),
        "{message}"
    );
    let unknown = step_request("no-such-batch", 3, 0);
    let (code, _) = frames
        .call::<_, pb::StepResponse>(STEP, &unknown)
        .await
        .unwrap_err();
    let grpc_code = grpc.step(unknown).await.unwrap_err().code();
    assert_eq!((code, grpc_code), (Code::NotFound, Code::NotFound));
    frames.send(200, b"whatever").await;
    let (code, message) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::Unimplemented, "{message}");
    assert!(message.contains("200"), "{message}");
    frames.send(STEP, &[0xff, 0xff, 0xff]).await;
    let (code, message) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::InvalidArgument, "{message}");
    // gRPC's words for the same bytes.
    assert_eq!(message, stance_proto::codec::MALFORMED_REQUEST);
    let stats: pb::GetEpisodeStatsResponse = frames
        .call(
            GET_EPISODE_STATS,
            &pb::GetEpisodeStatsRequest {
                batch_id: by_frames.clone(),
                env_indices: vec![],
            },
        )
        .await
        .expect("still serving after four refusals");
    assert_eq!(stats.stats.len(), 3);
}

/// A raw step answer cut into its sections by the layout `server/src/raw_step.rs`
/// documents, as the tensors' bytes they must equal.
struct RawAnswer {
    header: [u32; 4],
    step_index: u64,
    columns: Vec<Vec<u8>>,
    energy: [Vec<u8>; 2],
    observations: Vec<u8>,
    final_observations: Option<Vec<u8>>,
    flags: Vec<Vec<u8>>,
    stats: pb::StepResult,
}

impl RawAnswer {
    fn cut(body: &[u8]) -> Self {
        let u32_at = |at: usize| u32::from_le_bytes(body[at..at + 4].try_into().unwrap());
        let header = [u32_at(0), u32_at(4), u32_at(8), u32_at(12)];
        let [n, d, motors, flags] = header.map(|v| v as usize);
        let step_index = u64::from_le_bytes(body[16..24].try_into().unwrap());
        let mut at = 24;
        let mut take = |len: usize| {
            let section = body[at..at + len].to_vec();
            at += len;
            section
        };
        let columns = (0..9).map(|_| take(8 * n)).collect();
        let energy = [take(8 * n * motors), take(8 * n * motors)];
        let observations = take(4 * n * d);
        let final_observations = (flags & 1 == 1).then(|| take(4 * n * d));
        let flags = (0..4).map(|_| take(n)).collect();
        let stats = pb::StepResult::decode(&body[at..]).expect("the statistics message");
        Self {
            header,
            step_index,
            columns,
            energy,
            observations,
            final_observations,
            flags,
            stats,
        }
    }
}

fn data(tensor: &Option<pb::Tensor>) -> Vec<u8> {
    tensor.as_ref().expect("a tensor").data.clone()
}

#[tokio::test]
async fn raw_steps_answer_the_step_result_in_the_documented_layout() {
    let folder = Folder::new("frames-raw");
    let server = Server::start_at(&unix(&folder.socket()), &[]);
    let mut frames = Frames::open(&server).await;
    let mut ended = 0;
    for (mode, robot, width) in [
        (pb::AutoresetMode::SameStep, pb::Robot::Hopper, 2),
        (pb::AutoresetMode::NextStep, pb::Robot::Hopper, 2),
        (pb::AutoresetMode::SameStep, pb::Robot::Biped, 4),
    ] {
        let mut ids = Vec::new();
        for _ in 0..2 {
            let mut request = hoppers(3, 21, mode);
            request.robot = robot as i32;
            let created: pb::CreateBatchResponse =
                frames.call(CREATE_BATCH, &request).await.unwrap();
            let reset = pb::ResetRequest {
                batch_id: created.batch_id.clone(),
                ..Default::default()
            };
            let _: pb::ResetResponse = frames.call(RESET, &reset).await.unwrap();
            ids.push(created.batch_id);
        }
        for t in 0..400 {
            let request = |id: &str| pb::StepRequest {
                batch_id: id.into(),
                actions: Some(f32_tensor(&[3, width], &actions(3, width, t))),
            };
            let step: pb::StepResponse = frames.call(STEP, &request(&ids[0])).await.unwrap();
            let step = step.result.unwrap();
            frames
                .send(STEP_RAW, &request(&ids[1]).encode_to_vec())
                .await;
            let raw = RawAnswer::cut(&frames.answer().await.unwrap().unwrap());
            let motors = if robot == pb::Robot::Hopper { 2 } else { 4 };
            let obs_len = step.observations.as_ref().unwrap().shape[1] as u32;
            let has_final = mode == pb::AutoresetMode::SameStep;
            assert_eq!(raw.header, [3, obs_len, motors, u32::from(has_final)]);
            assert_eq!(raw.step_index, step.step_index);
            let columns = [
                &step.rewards,
                &step.reward_survive,
                &step.reward_forward,
                &step.reward_ctrl,
                &step.reward_tracking,
                &step.reward_height,
                &step.reward_attitude,
                &step.reward_fall,
                &step.x_position,
            ];
            for (k, column) in columns.into_iter().enumerate() {
                assert_eq!(raw.columns[k], data(column), "column {k}, step {t}");
            }
            assert_eq!(raw.energy, [data(&step.energy_in), data(&step.energy_out)]);
            assert_eq!(raw.observations, data(&step.observations));
            assert_eq!(
                raw.final_observations,
                step.final_observations.as_ref().map(|t| t.data.clone())
            );
            let flags = [
                &step.terminated,
                &step.truncated,
                &step.diverged,
                &step.autoreset,
            ];
            for (k, flag) in flags.into_iter().enumerate() {
                assert_eq!(raw.flags[k], data(flag), "flag {k}, step {t}");
            }
            assert_eq!(raw.stats.final_stats, step.final_stats);
            ended += step.final_stats.len();
        }
    }
    assert!(
        ended > 0,
        "no episode ended: the statistics section went untested"
    );
    // Refusals are Step's: the same code, naming the same field.
    let created: pb::CreateBatchResponse = frames
        .call(CREATE_BATCH, &hoppers(3, 0, pb::AutoresetMode::SameStep))
        .await
        .unwrap();
    let mut nan = step_request(&created.batch_id, 3, 0);
    let mut values = actions(3, 2, 0);
    values[4] = f32::NAN;
    nan.actions = Some(f32_tensor(&[3, 2], &values));
    frames.send(STEP_RAW, &nan.encode_to_vec()).await;
    let (code, message) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::InvalidArgument);
    assert!(message.starts_with("actions[4]"), "{message}");
}

/// A server with a 1 MiB message limit, a 2 MiB in-flight budget and `request_timeout`.
fn limited_server(folder: &Folder, request_timeout: &str) -> Server {
    Server::start_at(
        &unix(&folder.socket()),
        &[
            "--max-message-bytes",
            "1048576",
            "--max-inflight-bytes",
            "2097152",
            "--request-timeout",
            request_timeout,
        ],
    )
}

/// A new connection that sends a Step declaring 900 KiB and only `body` of it.
async fn stalled_step(server: &Server, body: &[u8]) -> Frames {
    let mut frames = Frames::open(server).await;
    let mut start = (900u32 << 10).to_le_bytes().to_vec();
    start.push(STEP);
    start.extend_from_slice(body);
    frames.0.write_all(&start).await.unwrap();
    frames
}

#[tokio::test]
async fn transport_limits_hold_and_others_are_served_meanwhile() {
    let folder = Folder::new("frames-limits");
    let server = limited_server(&folder, "0.5");
    // A message declared over the limit: refused at its header, its body read past, the
    // connection serving on.
    let mut big = Frames::open(&server).await;
    big.0.write_all(&(2u32 << 20).to_le_bytes()).await.unwrap();
    big.0.write_all(&[STEP]).await.unwrap();
    let (code, message) = big.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::ResourceExhausted);
    assert!(message.contains("--max-message-bytes"), "{message}");
    big.0.write_all(&vec![0u8; 2 << 20]).await.unwrap();
    let request = hoppers(1, 0, pb::AutoresetMode::SameStep);
    let _: pb::CreateBatchResponse = big.call(CREATE_BATCH, &request).await.unwrap();

    // Stalled bodies: two 900 KiB messages fill most of the 2 MiB budget...
    let mut stalled = Vec::new();
    for _ in 0..2 {
        stalled.push(stalled_step(&server, &[1, 2, 3]).await);
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    // ...so a third is refused unread, while a small call is still served, over both
    // protocols.
    let mut third = stalled_step(&server, &[1]).await;
    let (code, message) = third.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::ResourceExhausted);
    assert!(message.contains("--max-inflight-bytes"), "{message}");
    assert!(
        third.closed_soon().await,
        "a refused body that never comes closes at --request-timeout"
    );
    let mut small = Frames::open(&server).await;
    let _: pb::CreateBatchResponse = small.call(CREATE_BATCH, &request).await.unwrap();
    let mut health = HealthClient::new(server.channel().await);
    health.check(HealthCheckRequest::default()).await.unwrap();
    // The stalled ones are answered at --request-timeout and closed; their share is freed.
    let started = Instant::now();
    for frames in &mut stalled {
        let (code, message) = frames.answer().await.unwrap().unwrap_err();
        assert_eq!(code, Code::DeadlineExceeded);
        assert!(message.contains("--request-timeout"), "{message}");
        assert!(frames.closed_soon().await);
    }
    assert!(started.elapsed() < Duration::from_secs(2));
    let mut again = stalled_step(&server, &[]).await;
    let (code, message) = again.answer().await.unwrap().unwrap_err();
    assert_eq!(
        code,
        Code::DeadlineExceeded,
        "admitted once the budget was freed, then stalled: {message}"
    );

    // A connection that never says what it speaks is closed after --request-timeout.
    let path = server.addr.strip_prefix("unix:").unwrap();
    let mut silent = Frames(UnixStream::connect(path).await.unwrap());
    assert!(
        silent.closed_soon().await,
        "a silent connection stayed open"
    );
}

#[tokio::test]
async fn tokens_ownership_and_disconnects_are_grpcs() {
    let folder = Folder::new("frames-tokens");
    let server = Server::start_at(
        &unix(&folder.socket()),
        &["--auth-token", "s3cret", "--close-on-disconnect"],
    );
    let mut frames = Frames::open(&server).await;
    let request = hoppers(2, 0, pb::AutoresetMode::SameStep);
    let (code, message) = frames
        .call::<_, pb::CreateBatchResponse>(CREATE_BATCH, &request)
        .await
        .unwrap_err();
    assert_eq!(code, Code::Unauthenticated, "{message}");
    assert!(
        message.contains("method 0"),
        "says how to authorize: {message}"
    );
    frames.send(AUTHORIZE, b"wrong").await;
    let (code, _) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::Unauthenticated);
    // Bytes no token can be are refused in the frames' terms, not gRPC metadata's.
    frames.send(AUTHORIZE, b"s3cret\r\n\xff").await;
    let (code, message) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::Unauthenticated);
    assert!(message.contains("Authorize token"), "{message}");
    frames.send(AUTHORIZE, b"s3cret").await;
    assert_eq!(frames.answer().await.unwrap(), Ok(vec![]));
    let created: pb::CreateBatchResponse = frames.call(CREATE_BATCH, &request).await.unwrap();
    let id = created.batch_id;

    // The token's batch, seen over gRPC with the token; it closes with its frames
    // connection (--close-on-disconnect).
    let mut grpc = server.client().await;
    let stats = || {
        let mut request = tonic::Request::new(pb::GetEpisodeStatsRequest {
            batch_id: id.clone(),
            env_indices: vec![],
        });
        request
            .metadata_mut()
            .insert("authorization", MetadataValue::from_static("Bearer s3cret"));
        request
    };
    grpc.get_episode_stats(stats())
        .await
        .expect("the batch, over gRPC");
    drop(frames);
    let closed = answers_not_found_soon(|| {
        let (mut grpc, request) = (grpc.clone(), stats());
        async move { grpc.get_episode_stats(request).await }
    })
    .await;
    assert!(closed, "the batch outlived its frames connection");
}

#[tokio::test]
async fn tcp_listeners_speak_only_grpc() {
    let server = Server::start(&[]);
    let mut stream = tokio::net::TcpStream::connect(&server.addr).await.unwrap();
    stream.write_all(MAGIC).await.unwrap();
    let mut answer = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(5), stream.read_to_end(&mut answer)).await;
    assert!(
        !answer.starts_with(MAGIC),
        "a TCP listener answered frames ({read:?})"
    );
}

/// A batch of `n` hoppers made and reset over `frames`; its id.
async fn frames_batch(frames: &mut Frames, n: u32) -> String {
    let request = hoppers(n, 0, pb::AutoresetMode::SameStep);
    let created: pb::CreateBatchResponse = frames.call(CREATE_BATCH, &request).await.unwrap();
    let reset = pb::ResetRequest {
        batch_id: created.batch_id.clone(),
        ..Default::default()
    };
    let _: pb::ResetResponse = frames.call(RESET, &reset).await.unwrap();
    created.batch_id
}

#[tokio::test]
async fn what_a_call_in_progress_reads_ahead_still_counts_against_the_budget() {
    let folder = Folder::new("frames-ahead");
    let server = limited_server(&folder, "2");
    let mut frames = Frames::open(&server).await;
    let id = frames_batch(&mut frames, 1500).await;
    // Two stalled 900 KiB messages hold most of the budget...
    let mut stalled = Vec::new();
    for _ in 0..2 {
        stalled.push(stalled_step(&server, &[]).await);
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    // ...and a whole 900 KiB message sent behind a slow step is refused as its header is
    // read, not taken as already arrived.
    frames
        .send(STEP, &step_request(&id, 1500, 0).encode_to_vec())
        .await;
    let mut ahead = (900u32 << 10).to_le_bytes().to_vec();
    ahead.push(STEP);
    ahead.resize(ahead.len() + (900 << 10), 0);
    let (mut reader, mut writer) = frames.0.split();
    let (sent, (step, refused)) = tokio::join!(writer.write_all(&ahead), async {
        (
            read_answer(&mut reader).await,
            read_answer(&mut reader).await,
        )
    });
    sent.unwrap();
    assert!(
        matches!(step, Some(Ok(_))),
        "the slow step is answered: {step:?}"
    );
    let (code, message) = refused.unwrap().unwrap_err();
    assert_eq!(code, Code::ResourceExhausted, "{message}");
    assert!(message.contains("--max-inflight-bytes"), "{message}");
    drop(stalled);
}

#[tokio::test]
async fn a_cancel_stops_the_call_a_half_close_still_gets_its_answer() {
    let folder = Folder::new("frames-cancel");
    let server = Server::start_at(&unix(&folder.socket()), &[]);
    let mut frames = Frames::open(&server).await;
    let id = frames_batch(&mut frames, 20_000).await;
    // A step of ~0.3 s, cancelled 30 ms in: CANCELLED, and it changed nothing.
    frames
        .send(STEP, &step_request(&id, 20_000, 0).encode_to_vec())
        .await;
    tokio::time::sleep(Duration::from_millis(30)).await;
    frames.send(CANCEL, &[]).await;
    let (code, message) = frames.answer().await.unwrap().unwrap_err();
    assert_eq!(code, Code::Cancelled, "{message}");
    let stats: pb::GetEpisodeStatsResponse = frames
        .call(
            GET_EPISODE_STATS,
            &pb::GetEpisodeStatsRequest {
                batch_id: id.clone(),
                env_indices: vec![0],
            },
        )
        .await
        .unwrap();
    assert_eq!(stats.step_index, 0, "the cancelled step changed the batch");
    // A cancel with no call in progress is not answered: the next answer is the next call's.
    frames.send(CANCEL, &[]).await;
    let listed: pb::ListRobotsResponse = frames
        .call(LIST_ROBOTS, &pb::ListRobotsRequest {})
        .await
        .unwrap();
    assert_eq!(listed.robots.len(), 2);

    // A client that sends its last request and closes its side gets the answer, every time.
    for _ in 0..20 {
        let mut once = Frames::open(&server).await;
        once.send(LIST_ROBOTS, &pb::ListRobotsRequest {}.encode_to_vec())
            .await;
        once.0.shutdown().await.unwrap();
        assert!(matches!(once.answer().await, Some(Ok(_))));
    }
}

#[tokio::test]
async fn a_client_that_reads_no_answers_loses_its_connection() {
    let folder = Folder::new("frames-noread");
    let server = Server::start_at(&unix(&folder.socket()), &["--request-timeout", "0.5"]);
    let mut frames = Frames::open(&server).await;
    let request = pb::ListRobotsRequest {}.encode_to_vec();
    // Requests sent without reading one answer, until the socket stops taking them.
    let mut sent = 0;
    while sent < 100_000 {
        let mut frame = (request.len() as u32).to_le_bytes().to_vec();
        frame.push(LIST_ROBOTS);
        frame.extend_from_slice(&request);
        match tokio::time::timeout(Duration::from_millis(200), frames.0.write_all(&frame)).await {
            Ok(Ok(())) => sent += 1,
            _ => break,
        }
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let mut rest = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(5), frames.0.read_to_end(&mut rest)).await;
    assert!(
        read.is_ok(),
        "the server kept a connection that read none of its {sent} answers"
    );
    let mut health = HealthClient::new(server.channel().await);
    health.check(HealthCheckRequest::default()).await.unwrap();
}

#[tokio::test]
async fn a_stopping_server_answers_the_frames_call_in_progress() {
    let folder = Folder::new("frames-stop");
    let server = Server::start_at(&unix(&folder.socket()), &["--shutdown-grace", "0"]);
    let mut frames = Frames::open(&server).await;
    let id = frames_batch(&mut frames, 20_000).await;
    let mut idle = Frames::open(&server).await;
    frames
        .send(STEP, &step_request(&id, 20_000, 0).encode_to_vec())
        .await;
    tokio::time::sleep(Duration::from_millis(30)).await;
    server.terminate();
    let answer = frames.answer().await;
    assert!(
        matches!(answer, Some(Ok(_))),
        "the step in progress was cut off: {answer:?}"
    );
    assert!(
        idle.closed_soon().await,
        "an idle connection outlived the stop"
    );
    assert!(server.wait(), "a clean exit");
}
