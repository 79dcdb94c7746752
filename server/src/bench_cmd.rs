//! `stance bench`: env-steps per second of one batch stepped in-process and through the
//! gRPC service over loopback, at several batch sizes, in the same run; with
//! `--concurrent K`, also K batches stepped at once from K connections; with `--physics`,
//! first the simulator alone (see [`crate::bench_physics`]). Each measurement is repeated
//! `--rounds` times, alternating in-process and gRPC so drift on a noisy machine hits both
//! alike, and the medians are reported.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use stance_env::{AutoresetMode, HopperBatch, ValidConfig};
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_client::StanceServiceClient as StanceClient;

use crate::bench_physics;
use crate::serve_cmd::{DEFAULT_MAX_ENVS_PER_BATCH as MAX_BENCH_ENVS, SIM_THREAD_STACK};

/// Flags of `stance bench`.
#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Batch sizes (environments per batch), comma-separated; at most 65536 (the server's
    /// default --max-envs-per-batch; each size is also stepped in-process).
    #[arg(long, value_delimiter = ',', default_value = "1,16,256,4096")]
    pub sizes: Vec<usize>,
    /// Seconds of stepping per measurement.
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    /// Measurements per size and path; medians are reported.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Benchmark this server instead of starting a local `stance serve` child process.
    #[arg(long)]
    pub server: Option<String>,
    /// Simulation threads, for the in-process batch and the local server alike, at most
    /// 1024; default: one per core.
    #[arg(long, value_parser = crate::thread_count)]
    pub threads: Option<usize>,
    /// Also write the table as CSV to this file.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Also step this many batches of each size at once, each from its own connection,
    /// and report their total env-steps/s (0: skip).
    #[arg(long, default_value_t = 0)]
    pub concurrent: usize,
    /// First measure the simulator alone: substep and env-step cost, and batch throughput
    /// against threads, for hopper and biped on default and stiff ground (about
    /// 16 × rounds × seconds).
    #[arg(long)]
    pub physics: bool,
    /// Write the `--physics` table as CSV to this file.
    #[arg(long, requires = "physics")]
    pub physics_csv: Option<PathBuf>,
}

/// A `stance serve` child on a free loopback port, stopped when dropped.
struct LocalServer {
    child: Child,
    url: String,
}

impl LocalServer {
    fn start(threads: Option<usize>) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the stance binary")?;
        let mut command = Command::new(exe);
        // --exit-with-parent and a piped stdin (held open by `child`): a bench that is
        // killed, and never drops this, takes its server with it.
        command
            .args(["serve", "--addr", "127.0.0.1:0", "--exit-with-parent"])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::piped());
        if let Some(t) = threads {
            command.args(["--threads", &t.to_string()]);
        }
        let mut child = command
            .stdout(Stdio::piped())
            .spawn()
            .context("starting stance serve")?;
        let mut line = String::new();
        BufReader::new(child.stdout.take().context("server stdout")?).read_line(&mut line)?;
        let Some(addr) = line.trim().strip_prefix("stance serve: listening on ") else {
            bail!("stance serve did not report its address (got {line:?})");
        };
        Ok(Self {
            url: format!("http://{addr}"),
            child,
        })
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Median of a non-empty list.
pub fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// `len` fixed actions in [-1, 1]: the same inputs for every measurement.
pub fn fixed_actions(len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| if i % 2 == 0 { 0.3 } else { -0.2 })
        .collect()
}

/// Calls `work` in chunks of `chunk`, after one warm-up call, until `budget` is spent;
/// seconds per call.
pub fn seconds_per_call(budget: Duration, chunk: usize, mut work: impl FnMut()) -> f64 {
    work();
    let start = Instant::now();
    let mut calls = 0usize;
    while start.elapsed() < budget {
        for _ in 0..chunk {
            work();
        }
        calls += chunk;
    }
    start.elapsed().as_secs_f64() / calls as f64
}

/// Env-steps per second of an in-process batch of `n` hoppers over about `budget`.
fn in_process(n: usize, budget: Duration) -> Result<f64> {
    let mut batch = HopperBatch::new(&ValidConfig::default(), n, 0, AutoresetMode::SameStep)?;
    batch.reset(None, None)?;
    let actions = fixed_actions(n * HopperBatch::action_len());
    let per_step = seconds_per_call(budget, 1, || {
        batch
            .step(&actions)
            .expect("fixed actions of the right shape step");
    });
    Ok(n as f64 / per_step)
}

/// A served batch of hoppers, reset and ready to step, on its own connection.
struct ServedBench {
    client: StanceClient<tonic::transport::Channel>,
    request: pb::StepRequest,
}

impl ServedBench {
    async fn open(url: &str, n: usize) -> Result<Self> {
        let channel = tonic::transport::Endpoint::from_shared(url.to_string())?
            .initial_stream_window_size(16 << 20)
            .initial_connection_window_size(32 << 20)
            .tcp_nodelay(true)
            .connect()
            .await
            .with_context(|| format!("connecting to {url}"))?;
        let mut client = StanceClient::new(channel)
            .max_decoding_message_size(256 << 20)
            .max_encoding_message_size(256 << 20);
        let created = client
            .create_batch(pb::CreateBatchRequest {
                robot: pb::Robot::Hopper as i32,
                num_envs: n as u32,
                config: None,
                seed: 0,
                autoreset_mode: pb::AutoresetMode::SameStep as i32,
            })
            .await?
            .into_inner();
        let batch_id = created.batch_id;
        client
            .reset(pb::ResetRequest {
                batch_id: batch_id.clone(),
                ..Default::default()
            })
            .await?;
        let actions = fixed_actions(n * HopperBatch::action_len());
        let request = pb::StepRequest {
            batch_id,
            actions: Some(pb::Tensor {
                dtype: pb::Dtype::Float32 as i32,
                shape: vec![n as u64, HopperBatch::action_len() as u64],
                data: actions.iter().flat_map(|v| v.to_le_bytes()).collect(),
            }),
        };
        client.step(request.clone()).await?; // warm-up
        Ok(Self { client, request })
    }

    /// Steps for about `budget`; env-steps per second. Closes the batch.
    async fn run(mut self, budget: Duration) -> Result<f64> {
        let n = self.request.actions.as_ref().map_or(0, |a| a.shape[0]) as usize;
        let start = Instant::now();
        let mut steps = 0usize;
        while start.elapsed() < budget {
            let response = self.client.step(self.request.clone()).await?.into_inner();
            debug_assert!(response.result.is_some());
            steps += 1;
        }
        let rate = (steps * n) as f64 / start.elapsed().as_secs_f64();
        let batch_id = self.request.batch_id;
        self.client
            .close_batch(pb::CloseBatchRequest { batch_id })
            .await?;
        Ok(rate)
    }
}

/// Total env-steps per second of `batches` served batches of `n` hoppers stepped at once
/// over about `budget`, each from its own connection; all are ready before any is timed.
async fn over_grpc(url: &str, batches: usize, n: usize, budget: Duration) -> Result<f64> {
    let mut ready = Vec::with_capacity(batches);
    for _ in 0..batches {
        ready.push(ServedBench::open(url, n).await?);
    }
    let mut running = tokio::task::JoinSet::new();
    for bench in ready {
        running.spawn(bench.run(budget));
    }
    let mut total = 0.0;
    while let Some(rate) = running.join_next().await {
        total += rate??;
    }
    Ok(total)
}

/// One row of the result table.
struct Row {
    envs: usize,
    in_process: f64,
    grpc: f64,
    /// Total over `--concurrent` batches, when asked for.
    concurrent: Option<f64>,
}

/// Runs `stance bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    // Every size is also stepped in-process, so the cap holds with --server too: it is the
    // default --max-envs-per-batch, and bounds the in-process batch's memory.
    if args.sizes.is_empty() || args.sizes.iter().any(|&n| n == 0 || n > MAX_BENCH_ENVS) {
        bail!(
            "--sizes must list batch sizes in [1, {MAX_BENCH_ENVS}] (the server's default \
             --max-envs-per-batch; every size is also stepped in-process)"
        );
    }
    if !args.seconds.is_finite() || args.seconds <= 0.0 || args.rounds == 0 {
        bail!("--seconds must be > 0 and --rounds >= 1");
    }
    let mut pool = rayon::ThreadPoolBuilder::new().stack_size(SIM_THREAD_STACK);
    if let Some(t) = args.threads {
        pool = pool.num_threads(t);
    }
    pool.build_global()?;
    let budget = Duration::from_secs_f64(args.seconds);
    let mut out = std::io::stdout().lock();
    if args.physics {
        physics(&args, budget, &mut out)?;
    }
    let local = match &args.server {
        Some(_) => None,
        None => Some(LocalServer::start(args.threads)?),
    };
    let url = match (&args.server, &local) {
        (Some(addr), _) if addr.starts_with("http") => addr.clone(),
        (Some(addr), _) => format!("http://{addr}"),
        (None, Some(server)) => server.url.clone(),
        (None, None) => unreachable!("a local server was started"),
    };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let paths = if args.concurrent > 0 { 3 } else { 2 };
    let bar = progress_bar((args.sizes.len() * args.rounds * paths) as u64);
    let mut rows = Vec::new();
    for &n in &args.sizes {
        let (mut local_rates, mut grpc_rates, mut concurrent_rates) =
            (Vec::new(), Vec::new(), Vec::new());
        for round in 0..args.rounds {
            bar.set_message(format!("{n} envs, round {}", round + 1));
            local_rates.push(in_process(n, budget)?);
            bar.inc(1);
            grpc_rates.push(runtime.block_on(over_grpc(&url, 1, n, budget))?);
            bar.inc(1);
            if args.concurrent > 0 {
                concurrent_rates.push(runtime.block_on(over_grpc(
                    &url,
                    args.concurrent,
                    n,
                    budget,
                ))?);
                bar.inc(1);
            }
        }
        rows.push(Row {
            envs: n,
            in_process: median(local_rates),
            grpc: median(grpc_rates),
            concurrent: (!concurrent_rates.is_empty()).then(|| median(concurrent_rates)),
        });
    }
    bar.finish_and_clear();
    writeln!(
        out,
        "hopper, default config, {} simulation threads, medians of {} × {:.1} s; server: {}",
        rayon::current_num_threads(),
        args.rounds,
        args.seconds,
        args.server
            .as_deref()
            .unwrap_or("local child process over loopback")
    )?;
    let concurrent_header = if args.concurrent > 0 {
        format!(
            " {} concurrent batches, total env-steps/s |",
            args.concurrent
        )
    } else {
        String::new()
    };
    writeln!(
        out,
        "| envs per batch | in-process env-steps/s | gRPC env-steps/s | gRPC / in-process | service cost |{concurrent_header}"
    )?;
    writeln!(
        out,
        "|---:|---:|---:|---:|---:|{}",
        if args.concurrent > 0 { "---:|" } else { "" }
    )?;
    for r in &rows {
        let ratio = r.grpc / r.in_process;
        write!(
            out,
            "| {} | {:.0} | {:.0} | {:.3} | {:.1} % |",
            r.envs,
            r.in_process,
            r.grpc,
            ratio,
            (1.0 - ratio) * 100.0
        )?;
        match r.concurrent {
            Some(total) => writeln!(out, " {total:.0} |")?,
            None => writeln!(out)?,
        }
    }
    if let Some(path) = &args.csv {
        let mut csv = String::from("envs,in_process_steps_per_s,grpc_steps_per_s");
        if args.concurrent > 0 {
            csv.push_str(&format!(
                ",grpc_{}_concurrent_batches_steps_per_s",
                args.concurrent
            ));
        }
        csv.push('\n');
        for r in &rows {
            csv.push_str(&format!("{},{:.1},{:.1}", r.envs, r.in_process, r.grpc));
            if let Some(total) = r.concurrent {
                csv.push_str(&format!(",{total:.1}"));
            }
            csv.push('\n');
        }
        std::fs::write(path, csv).with_context(|| format!("writing {}", path.display()))?;
        writeln!(out, "csv: {}", path.display())?;
    }
    Ok(())
}

fn progress_bar(len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{spinner} benchmarking [{bar:30}] {pos}/{len} {msg}")
            .expect("static template"),
    );
    bar
}

/// The `--physics` part: the simulator alone, before any server is started.
fn physics(args: &BenchArgs, budget: Duration, out: &mut impl Write) -> Result<()> {
    let bar = progress_bar(4);
    let rows = bench_physics::measure_all(budget, args.rounds, |done| {
        bar.set_message(done.to_string());
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    writeln!(
        out,
        "simulator alone, in-process, medians of {} × {:.1} s (substep and env step: one core)",
        args.rounds, args.seconds
    )?;
    writeln!(out, "{}", bench_physics::lane_path_line())?;
    writeln!(out, "{}", bench_physics::table(&rows))?;
    if let Some(path) = &args.physics_csv {
        std::fs::write(path, bench_physics::csv(&rows))
            .with_context(|| format!("writing {}", path.display()))?;
        writeln!(out, "physics csv: {}\n", path.display())?;
    }
    Ok(())
}
