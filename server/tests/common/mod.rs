//! Starting a real `stance serve` on a free port and talking to it through the generated
//! client, as any user would.

#![allow(dead_code)] // each test binary uses its own subset

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_client::StanceServiceClient as StanceClient;
use tonic::transport::Channel;

/// `stance serve` flags for a test server on a free loopback port, then `extra`.
fn serve_args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    serve_args_at("127.0.0.1:0", extra)
}

/// `stance serve` flags for a test server on `addr`, then `extra`.
fn serve_args_at<'a>(addr: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec!["serve", "--addr", addr, "--threads", "2"];
    args.extend_from_slice(extra);
    args
}

/// A server process, killed when dropped.
pub struct Server {
    child: Child,
    pub addr: String,
}

impl Server {
    /// Starts `stance serve --addr 127.0.0.1:0 <extra>` and waits for its address line.
    pub fn start(extra: &[&str]) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_stance"));
        command.args(serve_args(extra));
        Server::spawn(command)
    }

    /// Starts `stance serve --addr <addr> <extra>` (e.g. `unix:/path`) and waits for its
    /// address line.
    pub fn start_at(addr: &str, extra: &[&str]) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_stance"));
        command.args(serve_args_at(addr, extra));
        Server::spawn(command)
    }

    /// Starts `stance serve` as [`Server::start`] does, allowed at most `fds` open file
    /// handles (`ulimit -n`, set by a shell that then becomes the server: the pid is the
    /// server's).
    pub fn start_with_fd_limit(fds: u32, extra: &[&str]) -> Server {
        let mut command = Command::new("sh");
        command
            .arg("-c")
            .arg(format!("ulimit -n {fds} && exec \"$0\" \"$@\""))
            .arg(env!("CARGO_BIN_EXE_stance"))
            .args(serve_args(extra));
        Server::spawn(command)
    }

    /// Runs `command` (a `stance serve`) and waits for its address line.
    fn spawn(mut command: Command) -> Server {
        let mut child = command
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the stance binary starts");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut line = String::new();
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("an address line");
        let addr = line
            .trim()
            .strip_prefix("stance serve: listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .to_string();
        Server { child, addr }
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// A line of the server's `/proc/<pid>/status` in kB (`VmRSS`, `VmHWM`: peak RSS).
    pub fn status_kb(&self, key: &str) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.pid()))
            .expect("the server's /proc status");
        status
            .lines()
            .find_map(|line| line.strip_prefix(key)?.strip_prefix(':'))
            .and_then(|value| value.trim().strip_suffix("kB")?.trim().parse().ok())
            .unwrap_or_else(|| panic!("no {key} in /proc status"))
    }

    /// CPU time (user + system) the server has used so far, in clock ticks (1/100 s on
    /// Linux: `getconf CLK_TCK`).
    pub fn cpu_ticks(&self) -> u64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.pid()))
            .expect("the server's /proc stat");
        // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
        let after_name = &stat[stat.rfind(')').expect("a command name") + 2..];
        let fields: Vec<&str> = after_name.split(' ').collect();
        fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap()
    }

    /// How many file handles the server has open.
    pub fn open_fds(&self) -> usize {
        std::fs::read_dir(format!("/proc/{}/fd", self.pid()))
            .map(Iterator::count)
            .unwrap_or(0)
    }

    /// What tonic's `Endpoint` dials: `http://IP:PORT`, or the `unix:/path` as printed.
    pub fn url(&self) -> String {
        if self.addr.starts_with("unix:") {
            self.addr.clone()
        } else {
            format!("http://{}", self.addr)
        }
    }

    pub async fn channel(&self) -> Channel {
        tonic::transport::Endpoint::from_shared(self.url())
            .unwrap()
            .connect()
            .await
            .expect("connects")
    }

    pub async fn client(&self) -> StanceClient<Channel> {
        StanceClient::new(self.channel().await)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }

    /// Sends SIGTERM (graceful shutdown).
    pub fn terminate(&self) {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// Waits for the process to exit and returns whether it exited cleanly.
    pub fn wait(mut self) -> bool {
        let status = self.child.wait().unwrap();
        std::mem::forget(self);
        status.success()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn f32_tensor(shape: &[usize], values: &[f32]) -> pb::Tensor {
    pb::Tensor {
        dtype: pb::Dtype::Float32 as i32,
        shape: shape.iter().map(|&d| d as u64).collect(),
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

pub fn bool_tensor(values: &[bool]) -> pb::Tensor {
    pb::Tensor {
        dtype: pb::Dtype::Bool as i32,
        shape: vec![values.len() as u64],
        data: values.iter().map(|&b| u8::from(b)).collect(),
    }
}

pub fn u64_tensor(values: &[u64]) -> pb::Tensor {
    pb::Tensor {
        dtype: pb::Dtype::Uint64 as i32,
        shape: vec![values.len() as u64],
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

pub fn f32s(t: &Option<pb::Tensor>) -> Vec<f32> {
    let t = t.as_ref().expect("tensor present");
    assert_eq!(t.dtype, pb::Dtype::Float32 as i32);
    t.data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

pub fn f64s(t: &Option<pb::Tensor>) -> Vec<f64> {
    let t = t.as_ref().expect("tensor present");
    assert_eq!(t.dtype, pb::Dtype::Float64 as i32);
    t.data
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

pub fn bools(t: &Option<pb::Tensor>) -> Vec<bool> {
    let t = t.as_ref().expect("tensor present");
    assert_eq!(t.dtype, pb::Dtype::Bool as i32);
    t.data.iter().map(|&b| b == 1).collect()
}

/// A CreateBatch request for `n` hoppers.
pub fn hoppers(n: u32, seed: u64, mode: pb::AutoresetMode) -> pb::CreateBatchRequest {
    pb::CreateBatchRequest {
        robot: pb::Robot::Hopper as i32,
        num_envs: n,
        config: None,
        seed,
        autoreset_mode: mode as i32,
    }
}

/// One Step of `n` hoppers at the finest timing (1 µs substeps, 1 s steps).
pub fn slow_batch(n: u32) -> pb::CreateBatchRequest {
    pb::CreateBatchRequest {
        config: Some(pb::EnvConfig {
            timing: Some(pb::Timing {
                substep: Some(1e-6),
                control_tick: Some(1e-3),
                env_step: Some(1.0),
            }),
            ..Default::default()
        }),
        ..hoppers(n, 0, pb::AutoresetMode::SameStep)
    }
}

/// Deterministic, varied actions in [-1, 1] for step `t`.
pub fn actions(n: usize, width: usize, t: usize) -> Vec<f32> {
    (0..n * width)
        .map(|i| (((i * 7 + t * 13) % 17) as f32 / 8.0 - 1.0) * 0.8)
        .collect()
}

/// Creates a batch and resets it; returns its id.
pub async fn ready(client: &mut StanceClient<Channel>, request: pb::CreateBatchRequest) -> String {
    let id = client
        .create_batch(request)
        .await
        .expect("created")
        .into_inner()
        .batch_id;
    let reset = pb::ResetRequest {
        batch_id: id.clone(),
        ..Default::default()
    };
    client.reset(reset).await.expect("reset");
    id
}

/// Steps `id` with `actions`.
pub async fn step(
    client: &mut StanceClient<Channel>,
    id: &str,
    shape: [usize; 2],
    actions: &[f32],
) -> Result<pb::StepResult, tonic::Status> {
    let request = pb::StepRequest {
        batch_id: id.into(),
        actions: Some(f32_tensor(&shape, actions)),
    };
    Ok(client
        .step(request)
        .await?
        .into_inner()
        .result
        .expect("result"))
}

/// Whether `probe` (a call on a batch, e.g. GetEpisodeStats) answers NOT_FOUND within 2 s,
/// polled every 10 ms: how a test sees a batch closed behind its back.
pub async fn answers_not_found_soon<
    R,
    F: std::future::Future<Output = Result<R, tonic::Status>>,
>(
    mut probe: impl FnMut() -> F,
) -> bool {
    for _ in 0..200 {
        if probe()
            .await
            .is_err_and(|e| e.code() == tonic::Code::NotFound)
        {
            return true;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    false
}

/// A fresh folder for one test's socket, removed when dropped.
pub struct Folder(pub PathBuf);

impl Folder {
    /// A new empty folder for the test named `test`.
    pub fn new(test: &str) -> Folder {
        let path = std::env::temp_dir().join(format!("stance-uds-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir(&path).unwrap();
        Folder(path)
    }

    /// The socket's path in it.
    pub fn socket(&self) -> PathBuf {
        self.0.join("serve.sock")
    }
}

impl Drop for Folder {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The `--addr` of a Unix socket at `path`.
pub fn unix(path: &Path) -> String {
    format!("unix:{}", path.display())
}
