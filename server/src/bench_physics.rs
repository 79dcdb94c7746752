//! `stance bench --physics`: the simulator alone, in-process, for both robots on the default
//! (experiment-1) and a stiff (Wight normal force, LuGre friction) ground — the cost of one
//! physics substep, of one 10 ms environment step, and the throughput of a batch against
//! the number of simulation threads. The same workloads as the criterion benches in
//! `env/benches/physics.rs`, measured as medians of timed rounds so that one command can
//! put them beside the service numbers. The batch is measured twice per round, on the
//! scalar path (one environment at a time) and on the lane path (W environments per
//! instruction, issue 13), so that their ratio comes from one run on one machine state.

use std::time::Duration;

use anyhow::Result;
use nalgebra::SVector;
use stance_env::ground::Ground;
use stance_env::lane::LanePath;
use stance_env::{AutoresetMode, Batch, Drive, EnvConfig, Robot, RobotParams, ValidConfig};

use crate::bench_cmd::{fixed_actions, median, seconds_per_call};
use crate::serve_cmd::SIM_THREAD_STACK;

/// Environments in the batch-throughput measurement.
pub const BATCH_ENVS: usize = 1024;

/// One robot on one ground.
pub struct PhysicsRow {
    pub robot: &'static str,
    pub ground: &'static str,
    /// One physics substep on one core (ns).
    pub substep_ns: f64,
    /// One 10 ms environment step of the bare robot (µs).
    pub env_step_us: f64,
    /// Env-steps per second of a batch of [`BATCH_ENVS`], per thread count: the scalar
    /// path, the lane path, and the median of the rounds' lanes/scalar ratios.
    pub batch: Vec<BatchRate>,
}

/// A batch's throughput on both paths at one thread count.
pub struct BatchRate {
    pub threads: usize,
    /// Env-steps/s, one environment at a time.
    pub scalar: f64,
    /// Env-steps/s, in lanes.
    pub lanes: f64,
    /// Median over rounds of lanes/scalar measured back to back.
    pub ratio: f64,
}

fn grounds() -> [(&'static str, Ground); 2] {
    [("default", Ground::default()), ("stiff", Ground::STIFF)]
}

fn measure<const N: usize, const L: usize>(
    robot: &'static str,
    ground_name: &'static str,
    ground: Ground,
    threads: &[usize],
    budget: Duration,
    rounds: usize,
) -> Result<PhysicsRow> {
    let params = RobotParams {
        ground,
        ..Default::default()
    };
    let model = Robot::<N, L>::new(params)?;
    // Standing on the leg, so that every substep runs the contact path; restored every
    // 100 substeps (one 10 ms step) so the workload does not drift into flight or a fall.
    let mut q = SVector::<f64, N>::zeros();
    q[1] = 0.49;
    let standing = model.state_at(q, SVector::zeros());
    let drive = model.saturate(&Drive {
        hip: [2.0; L],
        leg: [5.0; L],
    });
    let mut state = standing;
    let mut count = 0usize;
    let substep = (0..rounds)
        .map(|_| {
            seconds_per_call(budget, 1000, || {
                count += 1;
                if count.is_multiple_of(100) {
                    state = standing;
                }
                model.substep(&mut state, &drive);
            })
        })
        .collect();
    let env_step = (0..rounds)
        .map(|_| {
            seconds_per_call(budget, 10, || {
                state = standing;
                model.step(&mut state, &drive);
            })
        })
        .collect();

    let config = EnvConfig {
        robot: params,
        ..Default::default()
    };
    let mut batch = Batch::<N, L>::new(
        &ValidConfig::new(config)?,
        BATCH_ENVS,
        0,
        AutoresetMode::SameStep,
    )?;
    batch.reset(None, None)?;
    let actions = fixed_actions(BATCH_ENVS * Batch::<N, L>::action_len());
    let mut throughput = Vec::new();
    let lanes = LanePath::detect();
    for &t in threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .stack_size(SIM_THREAD_STACK)
            .build()?;
        let mut rate = |path: Option<LanePath>| {
            batch.set_lane_path(path);
            let per_step = seconds_per_call(budget, 1, || {
                pool.install(|| batch.step(&actions))
                    .expect("a valid action batch steps");
            });
            BATCH_ENVS as f64 / per_step
        };
        let (mut scalar, mut lane, mut ratio) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..rounds {
            let s = rate(None);
            let l = rate(Some(lanes));
            scalar.push(s);
            lane.push(l);
            ratio.push(l / s);
        }
        throughput.push(BatchRate {
            threads: t,
            scalar: median(scalar),
            lanes: median(lane),
            ratio: median(ratio),
        });
    }
    Ok(PhysicsRow {
        robot,
        ground: ground_name,
        substep_ns: median(substep) * 1e9,
        env_step_us: median(env_step) * 1e6,
        batch: throughput,
    })
}

/// Measures both robots on both grounds; `progress` is called after each row.
pub fn measure_all(
    budget: Duration,
    rounds: usize,
    mut progress: impl FnMut(&str),
) -> Result<Vec<PhysicsRow>> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads: Vec<usize> = if cores > 1 { vec![1, cores] } else { vec![1] };
    let mut rows = Vec::new();
    for (name, ground) in grounds() {
        rows.push(measure::<5, 1>(
            "hopper", name, ground, &threads, budget, rounds,
        )?);
        progress(&format!("hopper, {name} ground"));
        rows.push(measure::<7, 2>(
            "biped", name, ground, &threads, budget, rounds,
        )?);
        progress(&format!("biped, {name} ground"));
    }
    Ok(rows)
}

/// The lane path this machine runs, as the table's heading names it.
pub fn lane_path_line() -> String {
    let path = LanePath::detect();
    format!(
        "lane path: {} ({} environments per chunk; scalar = one at a time)",
        path.name(),
        path.width()
    )
}

/// The rows as a markdown table.
pub fn table(rows: &[PhysicsRow]) -> String {
    let threads: Vec<usize> = rows
        .first()
        .map(|r| r.batch.iter().map(|b| b.threads).collect())
        .unwrap_or_default();
    let mut out = String::from("| robot | ground | substep (ns) | 10 ms env step (µs) |");
    let mut rule = String::from("|---|---|---:|---:|");
    for t in &threads {
        out.push_str(&format!(
            " {BATCH_ENVS} envs, {t} thread(s), scalar (env-steps/s) | lanes (env-steps/s) | lanes / scalar |"
        ));
        rule.push_str("---:|---:|---:|");
    }
    out.push('\n');
    out.push_str(&rule);
    for r in rows {
        out.push_str(&format!(
            "\n| {} | {} | {:.0} | {:.1} |",
            r.robot, r.ground, r.substep_ns, r.env_step_us
        ));
        for b in &r.batch {
            out.push_str(&format!(
                " {:.0} | {:.0} | {:.2} |",
                b.scalar, b.lanes, b.ratio
            ));
        }
    }
    out.push('\n');
    out
}

/// The rows as CSV, one line per robot, ground and thread count.
pub fn csv(rows: &[PhysicsRow]) -> String {
    let mut out = String::from(
        "robot,ground,substep_ns,env_step_us,threads,batch_steps_per_s,lanes_steps_per_s,lane_width\n",
    );
    let width = LanePath::detect().width();
    for r in rows {
        for b in &r.batch {
            out.push_str(&format!(
                "{},{},{:.1},{:.2},{},{:.1},{:.1},{width}\n",
                r.robot, r.ground, r.substep_ns, r.env_step_us, b.threads, b.scalar, b.lanes
            ));
        }
    }
    out
}
