"""``python -m stance bench --suite full``: Stance against the field, in one run.

Measures, on this machine and in the same run: the simulator alone for both robots on
default and stiff ground (``stance bench --physics``), Stance in-process and through the
Rust gRPC client with one and several concurrent batches (``stance bench``), through the
Python ``StanceVecEnv``, several concurrent batches from Python,
and, when installed (extra ``bench``: ``gymnasium[mujoco]``, ``envpool``), Gymnasium's
MuJoCo Hopper-v5 (``SyncVectorEnv``, ``AsyncVectorEnv``) and EnvPool's Hopper-v5 at the same
batch sizes; one environment through ``gym.make`` against Hopper-v5, ``StanceVecEnv`` at 8
and 16 envs against in-process, SB3 PPO and SAC with one environment on both, one step's
latency layer by layer and p50/p99 under concurrent batches (:mod:`stance.bench_latency`);
SB3 PPO training throughput on both; memory per environment and server RSS at
100 000 environments. Reports env-steps/s and simulated seconds per wall second (Stance
steps 10 ms with 100 physics substeps; Hopper-v5 steps 8 ms with 4 MuJoCo substeps) and the
ratios Stance/peer measured pairwise here. Writes ``results.md``, ``results.csv``,
``physics.csv`` and ``throughput.png`` into the output folder.
"""

from __future__ import annotations

import csv
import io
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from tqdm import tqdm

from stance import bench_latency
from stance.bench_latency import fixed_actions
from stance.client import Client, LocalServer, find_server_binary

STANCE_DT = 0.01
HOPPER_V5_DT = 0.008
ASYNC_MAX_ENVS = 16  # one process per environment: beyond this a 2-core machine only thrashes


@dataclass
class Measurement:
    """One throughput measurement: env-steps/s of a system at a batch size."""

    system: str
    envs: int
    steps_per_second: float
    dt: float

    @property
    def sim_seconds_per_second(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.steps_per_second * self.dt


def _rate(step: Any, n: int, seconds: float) -> float:
    step()
    start = time.perf_counter()
    count = 0
    while time.perf_counter() - start < seconds:
        step()
        count += 1
    return count * n / (time.perf_counter() - start)


CONCURRENT_BATCHES = 4


def _stance_bench(sizes: list[int], seconds: float, extra: list[str]) -> str:
    """The output of one round of ``stance bench`` over ``sizes`` (its CSV on stdout, after
    its tables), with ``extra`` arguments."""
    command = [str(find_server_binary()), "bench", *extra, "--sizes", ",".join(map(str, sizes))]
    command += ["--seconds", str(seconds), "--rounds", "1", "--csv", "/dev/stdout"]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout


def _csv_rows(stdout: str) -> list[list[str]]:
    """The CSV data rows (those starting with a batch size) of ``stance bench``'s output."""
    rows = [line for line in stdout.splitlines() if line and line[0].isdigit() and "," in line]
    return list(csv.reader(io.StringIO("\n".join(rows))))


def _rust(sizes: list[int], seconds: float, out: Path) -> tuple[list[Measurement], str]:
    """``stance bench``: the simulator alone (both robots, both grounds, threads), then one
    batch in-process, over gRPC, and several batches at once from the Rust client."""
    physics_csv = out / "physics.csv"
    stdout = _stance_bench(
        sizes,
        seconds,
        ["--physics", "--physics-csv", str(physics_csv), "--concurrent", str(CONCURRENT_BATCHES)],
    )
    results = []
    for row in _csv_rows(stdout):
        n, local, grpc_rate, concurrent = int(row[0]), *map(float, row[1:4])
        results.append(Measurement("stance in-process (Rust)", n, local, STANCE_DT))
        results.append(Measurement("stance gRPC (Rust client)", n, grpc_rate, STANCE_DT))
        results.append(
            Measurement(
                f"stance gRPC, {CONCURRENT_BATCHES} concurrent batches (Rust client)",
                CONCURRENT_BATCHES * n,
                concurrent,
                STANCE_DT,
            )
        )
    physics = "\n".join(line for line in stdout.splitlines() if line.startswith("|")).split(
        "\n| envs per batch"
    )[0]
    return results, physics


def _python(client: Client, sizes: list[int], seconds: float) -> list[Measurement]:
    from stance.sb3 import StanceVecEnv

    results = []
    for n in sizes:
        venv = StanceVecEnv(n, clients=[client], seed=0)
        venv.reset()
        actions = fixed_actions(n)
        results.append(
            Measurement(
                "stance StanceVecEnv (Python)",
                n,
                _rate(lambda v=venv, a=actions: v.step(a), n, seconds),
                STANCE_DT,
            )
        )
        venv.close()
    return results


def _concurrent(client: Client, batches: int, n: int, seconds: float) -> Measurement:
    from stance.batch import Batch

    totals = [0.0] * batches

    def run(k: int) -> None:
        batch = Batch("hopper", n, client=client, seed=k * n)
        batch.reset()
        actions = fixed_actions(n)
        totals[k] = _rate(lambda: batch.step(actions), n, seconds)
        batch.close()

    bench_latency.run_concurrently(run, batches)
    return Measurement(
        f"stance gRPC, {batches} concurrent batches (Python)", batches * n, sum(totals), STANCE_DT
    )


def _peers(sizes: list[int], seconds: float) -> list[Measurement]:
    results = []
    try:
        import gymnasium as gym

        gym.make("Hopper-v5").close()
    except Exception:  # noqa: BLE001 - peers are optional
        print("Gymnasium MuJoCo Hopper-v5 not installed: pip install 'gymnasium[mujoco]'")
    else:
        for mode in ("sync", "async"):
            for n in sizes:
                if mode == "async" and n > ASYNC_MAX_ENVS:
                    continue
                # Spawned workers: forking a parent that has torch loaded can fail (ENOMEM).
                vector_kwargs = {"context": "spawn"} if mode == "async" else {}
                env = gym.make_vec(
                    "Hopper-v5", num_envs=n, vectorization_mode=mode, vector_kwargs=vector_kwargs
                )
                env.reset(seed=0)
                actions = np.zeros(env.action_space.shape or (), dtype=np.float32)
                rate = _rate(lambda e=env, a=actions: e.step(a), n, seconds)
                results.append(
                    Measurement(
                        f"Gymnasium Hopper-v5 {mode.capitalize()}VectorEnv", n, rate, HOPPER_V5_DT
                    )
                )
                env.close()
    try:
        import envpool
    except ImportError:
        print("EnvPool not installed: pip install envpool")
    else:
        for n in sizes:
            pool = envpool.make("Hopper-v5", env_type="gymnasium", num_envs=n)
            pool.reset()
            actions = np.zeros((n, *pool.action_space.shape), dtype=np.float32)
            rate = _rate(lambda p=pool, a=actions: p.step(a), n, seconds)
            results.append(Measurement("EnvPool Hopper-v5", n, rate, HOPPER_V5_DT))
            pool.close()
    return results


if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

_Model = TypeVar("_Model", bound="BaseAlgorithm")


def _unlogged(model: _Model) -> _Model:
    """``model``, logging nowhere: without a logger of its own SB3 makes an empty
    ``/tmp/SB3-<time>`` folder at every ``learn``."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _ppo_fps(client: Client, timesteps: int) -> dict[str, float]:
    """SB3 PPO fps, same hyperparameters, 8 environments, each after a warm-up."""
    from stable_baselines3 import PPO

    from stance.sb3 import StanceVecEnv

    fps = {}

    def fps_of(env: Any) -> float:
        """Timed after one untimed warm-up rollout and update (torch's first calls, page
        faults and the server's first steps measured 737 fps cold against 3 000+ warm)."""
        model = _unlogged(PPO("MlpPolicy", env, n_steps=256, batch_size=256, seed=0, device="cpu"))
        model.learn(256 * env.num_envs)
        warm = model.num_timesteps
        start = time.perf_counter()
        model.learn(timesteps, reset_num_timesteps=False)
        return (model.num_timesteps - warm) / (time.perf_counter() - start)

    venv = StanceVecEnv(8, clients=[client])
    fps["stance/Hopper-v0"] = fps_of(venv)
    venv.close()
    try:
        from stable_baselines3.common.env_util import make_vec_env

        peer = make_vec_env("Hopper-v5", n_envs=8, seed=0)
    except Exception:  # noqa: BLE001 - peers are optional
        return fps
    fps["Hopper-v5 (DummyVecEnv)"] = fps_of(peer)
    peer.close()
    return fps


def _in_process(sizes: list[int], seconds: float) -> dict[int, float]:
    """Env-steps/s of one in-process batch per size (``stance bench``, Rust, no service)."""
    return {int(row[0]): float(row[1]) for row in _csv_rows(_stance_bench(sizes, seconds, []))}


SMALL_VEC_SIZES = [8, 16]


def _small_vec(client: Client, seconds: float, rounds: int = 5) -> list[tuple[int, float, float]]:
    """``StanceVecEnv`` at 8 and 16 envs against the same batch in-process (same seeds and
    actions), as (envs, StanceVecEnv env-steps/s, in-process env-steps/s): the medians of
    ``rounds`` rounds, each measuring both paths back to back (a shared machine's load
    then moves both alike)."""
    local: dict[int, list[float]] = {n: [] for n in SMALL_VEC_SIZES}
    served: dict[int, list[float]] = {n: [] for n in SMALL_VEC_SIZES}
    for _ in range(rounds):
        for n, rate in _in_process(SMALL_VEC_SIZES, seconds).items():
            local[n].append(rate)
        for m in _python(client, SMALL_VEC_SIZES, seconds):
            served[m.envs].append(m.steps_per_second)
    return [(n, float(np.median(served[n])), float(np.median(local[n]))) for n in SMALL_VEC_SIZES]


SINGLE_ENV = "stance/Hopper-v0 (gym.make, one env)"
SINGLE_ENV_GRPC = "stance/Hopper-v0 over gRPC on the same socket (gym.make, one env)"
SINGLE_ENV_TCP = "stance/Hopper-v0 over TCP loopback (gym.make, one env)"
SINGLE_PEER = "Gymnasium Hopper-v5 (gym.make, one env)"


def _single_env(
    client: Client, others: dict[str, Client] | None = None, rounds: int = 9, steps: int = 300
) -> list[Measurement]:
    """One environment through ``gymnasium.make``: ``stance/Hopper-v0`` on ``client`` (and
    on each of ``others``, by row name: the same server over gRPC, or over TCP) and (if
    installed) MuJoCo's Hopper-v5, interleaved round by round; the median round of each."""
    import gymnasium as gym

    import stance  # noqa: F401 - registers stance/Hopper-v0

    ours = gym.make("stance/Hopper-v0", client=client)
    envs = {SINGLE_ENV: (ours, STANCE_DT)}
    for name, other in (others or {}).items():
        envs[name] = (gym.make("stance/Hopper-v0", client=other), STANCE_DT)
    try:
        envs[SINGLE_PEER] = (gym.make("Hopper-v5"), HOPPER_V5_DT)
    except Exception:  # noqa: BLE001 - the peer is optional
        print("Gymnasium MuJoCo Hopper-v5 not installed: pip install 'gymnasium[mujoco]'")
    rates: dict[str, list[float]] = {name: [] for name in envs}
    steppers = {}
    for name, (env, _) in envs.items():
        env.reset(seed=0)
        action = np.zeros(env.action_space.shape or (), dtype=np.float32)

        def step(env: Any = env, action: np.ndarray = action) -> None:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()

        steppers[name] = step
    for _ in range(rounds):
        for name, step in steppers.items():
            start = time.perf_counter()
            for _ in range(steps):
                step()
            rates[name].append(steps / (time.perf_counter() - start))
    for env, _ in envs.values():
        env.close()
    return [
        Measurement(name, 1, float(np.median(rates[name])), dt) for name, (_, dt) in envs.items()
    ]


def _sb3_one_env(client: Client, timesteps: int, rounds: int = 3) -> dict[str, dict[str, float]]:
    """SB3 PPO and SAC fps with one environment (``gym.make`` in a ``DummyVecEnv``, as
    rl-baselines3-zoo's Hopper configurations run), same hyperparameters and one torch
    thread on ``stance/Hopper-v0`` and Hopper-v5, each timed after an untimed warm-up: the
    median of ``rounds`` interleaved runs of each."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    import stance  # noqa: F401 - registers stance/Hopper-v0

    def fps_of(algorithm: str, env: Any) -> float:
        if algorithm == "PPO":
            model: Any = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=0, device="cpu")
            warm_up = 512
        else:
            model = SAC("MlpPolicy", env, learning_starts=256, seed=0, device="cpu")
            warm_up = 512
        _unlogged(model)
        model.learn(warm_up)
        warm = model.num_timesteps
        start = time.perf_counter()
        model.learn(timesteps, reset_num_timesteps=False)
        return float(model.num_timesteps - warm) / (time.perf_counter() - start)

    makers = {"stance/Hopper-v0": lambda: gym.make("stance/Hopper-v0", client=client)}
    try:
        gym.make("Hopper-v5").close()
        makers["Hopper-v5"] = lambda: gym.make("Hopper-v5")
    except Exception:  # noqa: BLE001 - the peer is optional
        pass
    # One torch thread for both: on a small shared machine more threads only contend.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    runs: dict[str, dict[str, list[float]]] = {}
    for algorithm in ("PPO", "SAC"):
        for _ in range(rounds):  # interleaved, so that the machine's load moves both alike
            for name, make in makers.items():
                env = DummyVecEnv([make])
                runs.setdefault(algorithm, {}).setdefault(name, []).append(fps_of(algorithm, env))
                env.close()
    torch.set_num_threads(threads)
    return {
        algorithm: {name: float(np.median(values)) for name, values in by_env.items()}
        for algorithm, by_env in runs.items()
    }


def single_env_report(
    single: list[Measurement],
    small_vec: list[tuple[int, float, float]],
    sb3: dict[str, dict[str, float]],
) -> list[str]:
    """Markdown for the small-batch rows: one env against Hopper-v5, StanceVecEnv at 8 and
    16 envs against in-process, SB3 with one env."""
    lines = [
        "One environment through gym.make (interleaved rounds, median):",
        "",
        "| environment | env-steps/s | simulated s / wall s |",
        "|---|---:|---:|",
        *[
            f"| {m.system} | {m.steps_per_second:,.0f} | {m.sim_seconds_per_second:,.1f} |"
            for m in single
        ],
    ]
    by_name = {m.system: m for m in single}
    if (peer := by_name.get(SINGLE_PEER)) is not None:
        lines.append("")
        labels = (
            (SINGLE_ENV, ""),
            (SINGLE_ENV_GRPC, " (gRPC on the socket)"),
            (SINGLE_ENV_TCP, " (TCP loopback)"),
        )
        for name, label in labels:
            if (ours := by_name.get(name)) is not None:
                lines.append(
                    f"Stance{label} / Hopper-v5, simulated seconds per wall second: "
                    f"{ours.sim_seconds_per_second / peer.sim_seconds_per_second:.2f}"
                )
    lines += [
        "",
        "StanceVecEnv against the same batch in-process (Rust):",
        "",
        "| envs | StanceVecEnv env-steps/s | in-process env-steps/s | ratio |",
        "|---:|---:|---:|---:|",
        *[f"| {n} | {v:,.0f} | {p:,.0f} | {v / p:.2f} |" for n, v, p in small_vec],
        "",
        "SB3 with one environment, same hyperparameters (fps after a warm-up):",
        "",
        "| algorithm | stance/Hopper-v0 | Hopper-v5 | ratio |",
        "|---|---:|---:|---:|",
    ]
    for algorithm, by_env in sb3.items():
        ours_fps, peer_fps = by_env.get("stance/Hopper-v0", 0.0), by_env.get("Hopper-v5")
        ratio = f"{ours_fps / peer_fps:.2f}" if peer_fps else "-"
        peer_text = f"{peer_fps:,.0f}" if peer_fps else "-"
        lines.append(f"| {algorithm} | {ours_fps:,.0f} | {peer_text} | {ratio} |")
    return lines


def run_single(seconds: float, sb3_steps: int) -> str:
    """``--suite single``: only the small-batch rows (:func:`single_env_report`); the
    environment rows are printed before SB3 trains (slow on a loaded machine)."""
    with Client() as client:
        tcp_server = LocalServer(transport="tcp")  # the same server over TCP, for the row
        try:
            with (
                Client(tcp_server.address) as tcp,
                Client(client.address, frames=False) as grpc_only,
            ):
                print(f"local server: {client.address}; TCP: {tcp.address}", flush=True)
                single = _single_env(client, {SINGLE_ENV_GRPC: grpc_only, SINGLE_ENV_TCP: tcp})
        finally:
            tcp_server.stop()
        small_vec = _small_vec(client, seconds)
        print("\n".join(single_env_report(single, small_vec, {})), flush=True)
        sb3 = _sb3_one_env(client, sb3_steps)
    return "\n".join(single_env_report(single, small_vec, sb3))


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _memory(envs: int) -> tuple[float, float]:
    """Server RSS (MiB) with ``envs`` hoppers in one batch, and bytes per environment."""
    from stance.batch import Batch

    server = LocalServer(
        extra_args=["--max-envs-per-batch", str(envs), "--max-total-envs", str(envs)]
    )
    try:
        client = Client(server.address)
        before = _rss_kib(server.process.pid)
        batch = Batch("hopper", envs, client=client)
        batch.reset()
        batch.step(np.zeros((envs, 2), dtype=np.float32))
        after = _rss_kib(server.process.pid)
        client.close()
    finally:
        server.stop()
    return after / 1024, (after - before) * 1024 / envs


def run(out: Path, sizes: list[int], seconds: float, ppo_steps: int) -> None:
    """Runs the suite and writes the results into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    results: list[Measurement] = []
    with tqdm(total=8, desc="bench suite", unit="part") as bar:
        rust, physics = _rust(sizes, seconds, out)
        results += rust
        bar.update()
        with Client() as client:
            results += _python(client, sizes, seconds)
            bar.update()
            results.append(_concurrent(client, CONCURRENT_BATCHES, 256, seconds))
            bar.update()
            results += _peers(sizes, seconds)
            bar.update()
            fps = _ppo_fps(client, ppo_steps)
            bar.update()
            single = _single_env(client)
            small_vec = _small_vec(client, seconds)
            sb3_one = _sb3_one_env(client, ppo_steps // 4)
            bar.update()
            layers = bench_latency.breakdown()
            latencies = bench_latency.concurrent_latency(client, [1, 16, 256], seconds=seconds)
            bar.update()
        rss_mib, per_env = _memory(100_000)
        bar.update()

    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["system", "envs", "env_steps_per_s", "step_dt_s", "sim_s_per_s"])
        for m in results:
            writer.writerow(
                [
                    m.system,
                    m.envs,
                    f"{m.steps_per_second:.1f}",
                    m.dt,
                    f"{m.sim_seconds_per_second:.2f}",
                ]
            )
    lines = [
        "Simulator alone, in-process (`stance bench --physics`; substep and env step on one "
        "core; 1024 environments against threads):",
        "",
        physics,
        "",
        "Throughput (for concurrent batches, envs is the total over all batches):",
        "",
        "| system | envs | env-steps/s | simulated s / wall s |",
        "|---|---:|---:|---:|",
        *[
            f"| {m.system} | {m.envs} | {m.steps_per_second:,.0f} | "
            f"{m.sim_seconds_per_second:,.1f} |"
            for m in results
        ],
    ]
    stance_py = {m.envs: m for m in results if m.system == "stance StanceVecEnv (Python)"}
    ratios = []
    for m in results:
        if m.system.startswith(("EnvPool", "Gymnasium")) and m.envs in stance_py:
            s = stance_py[m.envs]
            ratios.append(
                f"| {m.system} | {m.envs} | {s.steps_per_second / m.steps_per_second:.2f} | "
                f"{s.sim_seconds_per_second / m.sim_seconds_per_second:.2f} |"
            )
    if ratios:
        lines += [
            "",
            "Stance (Python StanceVecEnv) / peer, same run:",
            "",
            "| peer | envs | env-steps ratio | simulated-seconds ratio |",
            "|---|---:|---:|---:|",
            *ratios,
        ]
    lines += [
        "",
        "SB3 PPO training throughput (8 envs, same hyperparameters, after a warm-up rollout):",
        "",
        "| environment | fps |",
        "|---|---:|",
        *[f"| {k} | {v:,.0f} |" for k, v in fps.items()],
    ]
    lines += ["", *single_env_report(single, small_vec, sb3_one)]
    lines += ["", bench_latency.report(layers, latencies)]
    lines += [
        "",
        f"Server RSS with 100 000 hoppers: {rss_mib:,.0f} MiB ({per_env:,.0f} B per environment).",
        "",
        "Stance steps 10 ms of simulated time with 100 physics substeps; Hopper-v5 steps "
        "8 ms with 4 MuJoCo substeps: compare simulated seconds, not only steps.",
    ]
    table = "\n".join(lines)
    (out / "results.md").write_text(table + "\n")
    print(table)
    _plot(results, out / "throughput.png")
    print(f"\nresults in {out}: results.md, results.csv, physics.csv, throughput.png")


def _plot(results: list[Measurement], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for system in dict.fromkeys(m.system for m in results):
        points = sorted((m.envs, m.sim_seconds_per_second) for m in results if m.system == system)
        if len(points) > 1:
            ax.plot(*zip(*points, strict=True), marker="o", label=system)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("environments (per batch; for concurrent batches, their total)")
    ax.set_ylabel("simulated seconds per wall second")
    ax.set_title("Throughput against batch size")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
