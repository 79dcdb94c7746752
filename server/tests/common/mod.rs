//! Starting a real `stance serve` on a free port and talking to it through the generated
//! client, as any user would.

#![allow(dead_code)] // each test binary uses its own subset

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_client::StanceServiceClient as StanceClient;
use tonic::transport::Channel;

/// A server process, killed when dropped.
pub struct Server {
    child: Child,
    pub addr: String,
}

impl Server {
    /// Starts `stance serve --addr 127.0.0.1:0 <extra>` and waits for its address line.
    pub fn start(extra: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_stance"))
            .args(["serve", "--addr", "127.0.0.1:0", "--threads", "2"])
            .args(extra)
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

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.url())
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
