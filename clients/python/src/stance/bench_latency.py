"""``python -m stance bench --suite latency``: where one small step's time goes, and step
latency under concurrent batches.

:func:`breakdown` times each layer a single environment's step crosses, innermost first,
interleaved round by round (so that a noisy, shared machine slows all of them alike), and
reports the median over rounds of the mean time per call:

- a health ``Check`` (the grpcio round trip with no work behind it),
- a unary ``Step`` with a prebuilt request, on a server that hops to the simulation pool
  (``--inline-substeps 0``) and on one that steps small batches inline (the default),
  one message on a ``StepStream``, one ``Step`` frame (:mod:`stance.frames`) and one raw
  ``Step`` frame (its answer in a fixed layout, :data:`stance.frames.STEP_RAW`),
- the health ``Check`` and the ``StepStream`` message again on a server listening on TCP
  loopback, against the Unix-domain socket the local servers use by default,
- building a ``StepRequest``, decoding a ``StepResponse`` into numpy, and viewing a raw
  answer in numpy,
- :meth:`stance.Batch.step` (which steps with raw frames), and ``step`` of
  ``gymnasium.make("stance/Hopper-v0")`` with frames and over gRPC (``frames=False``),
- ``step`` of ``gymnasium.make("Hopper-v5")`` when MuJoCo is installed (for the ratio).

:func:`concurrent_latency` steps several batches from as many threads at once and reports
the p50 and p99 of one step's latency per batch size.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from stance.batch import Batch, StepResult
from stance.client import Client, LocalServer, StepStream, from_numpy, open_channel
from stance.v1 import stance_pb2 as pb


def fixed_actions(n: int) -> np.ndarray:
    """The actions every ``stance bench`` steps hoppers with (``fixed_actions`` in
    ``server/src/bench_cmd.rs``: 0.3 and -0.2 for every hopper), so that in-process, gRPC
    and Python rows compare the same physics."""
    actions = np.empty((n, 2), dtype=np.float32)
    actions[:, 0], actions[:, 1] = 0.3, -0.2
    return actions


STANCE_DT = 0.01
HOPPER_V5_DT = 0.008


@dataclass
class Layer:
    """The median time per call of one layer, in microseconds."""

    name: str
    microseconds: float


def run_concurrently(run: Callable[[int], None], count: int) -> None:
    """Runs ``run(0)`` … ``run(count - 1)`` on their own threads and waits for all of them."""
    threads = [threading.Thread(target=run, args=(k,)) for k in range(count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()


def _timed(call: Callable[[], object], calls: int) -> float:
    """Mean seconds per call over ``calls`` calls."""
    start = time.perf_counter()
    for _ in range(calls):
        call()
    return (time.perf_counter() - start) / calls


def _gym_stepper(env: Any) -> Callable[[], object]:
    """One ``env.step`` with zero actions, resetting when an episode ends."""
    action = np.zeros(env.action_space.shape, dtype=np.float32)

    def step() -> None:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()

    return step


def _unary_step(client: Client) -> tuple[Batch, Callable[[], object]]:
    batch = Batch("hopper", 1, client=client, seed=0, autoreset="next-step")
    batch.reset()
    request = pb.StepRequest(batch_id=batch.batch_id, actions=from_numpy(fixed_actions(1), "<f4"))
    stub = client.stub
    return batch, lambda: stub.Step(request)


def _stream_step(client: Client, batch: Batch) -> tuple[StepStream, pb.StepStreamRequest]:
    """A ``StepStream`` of ``client`` and a prebuilt message stepping ``batch``."""
    stream = client.open_step_stream()
    assert stream is not None
    request = pb.StepStreamRequest(
        batch_id=batch.batch_id, actions=from_numpy(fixed_actions(1), "<f4")
    )
    return stream, request


def breakdown(rounds: int = 15, calls: int = 200) -> list[Layer]:
    """The layers of one hopper's step (see the module docs), each the median over
    ``rounds`` rounds of ``calls`` calls."""
    import gymnasium as gym

    import stance  # noqa: F401 - registers stance/Hopper-v0

    pooled_server = LocalServer(extra_args=["--inline-substeps", "0"])
    tcp_server = LocalServer(transport="tcp")
    try:
        with (
            Client() as inline,
            Client(inline.address, frames=False) as grpc_only,
            Client(pooled_server.address, frames=False) as pooled,
            Client(tcp_server.address) as tcp,
        ):
            print(f"local servers: {inline.address}; TCP: {tcp.address}", flush=True)
            channel = open_channel(inline.address)
            tcp_channel = open_channel(tcp.address)
            health = health_pb2_grpc.HealthStub(channel)
            tcp_health = health_pb2_grpc.HealthStub(tcp_channel)
            check = health_pb2.HealthCheckRequest(service="")
            pooled_batch, pooled_step = _unary_step(pooled)
            inline_batch, inline_step = _unary_step(inline)
            tcp_batch, _ = _unary_step(tcp)
            stream, streamed = _stream_step(inline, inline_batch)
            tcp_stream, tcp_streamed = _stream_step(tcp, tcp_batch)
            actions = fixed_actions(1)
            prebuilt = pb.StepRequest(
                batch_id=inline_batch.batch_id, actions=from_numpy(actions, "<f4")
            )
            answer = inline.stub.Step(prebuilt)
            prebuilt_bytes = prebuilt.SerializeToString()
            raw_answer = inline.step_raw(prebuilt_bytes)
            assert raw_answer is not None, "the local server answers raw steps"
            env = gym.make("stance/Hopper-v0", client=inline)
            env.reset(seed=0)
            grpc_env = gym.make("stance/Hopper-v0", client=grpc_only)
            grpc_env.reset(seed=0)
            layers: dict[str, Callable[[], object]] = {
                "grpcio round trip (health Check)": lambda: health.Check(check),
                "grpcio round trip (health Check), TCP loopback": lambda: tcp_health.Check(check),
                "unary Step, prebuilt request, on the pool (--inline-substeps 0)": pooled_step,
                "unary Step, prebuilt request, inline (default)": inline_step,
                "StepStream message, prebuilt request, inline": lambda: stream.step(streamed),
                "StepStream message, prebuilt request, inline, TCP loopback": lambda: (
                    tcp_stream.step(tcp_streamed)
                ),
                "Step frame, prebuilt request, inline (Client.call)": lambda: inline.call(
                    "Step", prebuilt
                ),
                "raw Step frame, prebuilt request, inline (Client.step_raw)": lambda: (
                    inline.step_raw(prebuilt_bytes)
                ),
                "build a StepRequest": lambda: pb.StepRequest(
                    batch_id=inline_batch.batch_id, actions=from_numpy(actions, "<f4")
                ),
                "decode a StepResponse into numpy": lambda: StepResult.from_proto(answer.result),
                "view a raw step answer in numpy": lambda: StepResult.from_raw(raw_answer),
                "Batch.step": lambda: inline_batch.step(actions),
                'gym.make("stance/Hopper-v0").step (frames)': _gym_stepper(env),
                'gym.make("stance/Hopper-v0").step, gRPC (frames=False)': _gym_stepper(grpc_env),
            }
            try:
                peer = gym.make("Hopper-v5")
                peer.reset(seed=0)
                layers['gym.make("Hopper-v5").step (MuJoCo)'] = _gym_stepper(peer)
            except Exception:  # noqa: BLE001 - the peer is optional
                print("Gymnasium MuJoCo Hopper-v5 not installed: pip install 'gymnasium[mujoco]'")
            times: dict[str, list[float]] = {name: [] for name in layers}
            for call in layers.values():
                _timed(call, calls // 4)  # warm-up
            for _ in range(rounds):
                for name, call in layers.items():
                    times[name].append(_timed(call, calls))
            env.close()
            grpc_env.close()
            stream.close()
            tcp_stream.close()
            channel.close()
            tcp_channel.close()
            pooled_batch.close()
            inline_batch.close()
            tcp_batch.close()
    finally:
        pooled_server.stop()
        tcp_server.stop()
    return [Layer(name, statistics.median(t) * 1e6) for name, t in times.items()]


@dataclass
class Latency:
    """Percentiles of one step's latency with ``batches`` batches of ``envs`` stepping at
    once, one thread each."""

    envs: int
    batches: int
    p50_us: float
    p99_us: float
    env_steps_per_second: float


def _step_times(client: Client, n: int, batches: int, seconds: float) -> np.ndarray:
    """Seconds per step of ``batches`` batches of ``n`` hoppers stepping at once."""
    samples: list[list[float]] = [[] for _ in range(batches)]
    start = threading.Barrier(batches)

    def run(k: int) -> None:
        batch = Batch("hopper", n, client=client, seed=k * n)
        batch.reset()
        actions = fixed_actions(n)
        batch.step(actions)
        start.wait()
        end = time.perf_counter() + seconds
        while (now := time.perf_counter()) < end:
            batch.step(actions)
            samples[k].append(time.perf_counter() - now)
        batch.close()

    run_concurrently(run, batches)
    return np.concatenate([np.asarray(s) for s in samples])


def concurrent_latency(
    client: Client, sizes: list[int], batches: int = 4, seconds: float = 2.0
) -> list[Latency]:
    """p50/p99 step latency with ``batches`` concurrent batches per size in ``sizes``."""
    results = []
    for n in sizes:
        every = _step_times(client, n, batches, seconds)
        results.append(
            Latency(
                envs=n,
                batches=batches,
                p50_us=float(np.percentile(every, 50)) * 1e6,
                p99_us=float(np.percentile(every, 99)) * 1e6,
                env_steps_per_second=len(every) * n / seconds,
            )
        )
    return results


def report(layers: list[Layer], latencies: list[Latency]) -> str:
    """Markdown tables of :func:`breakdown` and :func:`concurrent_latency`."""
    lines = [
        "One hopper's step, layer by layer (median over interleaved rounds):",
        "",
        "| layer | µs per call |",
        "|---|---:|",
        *[f"| {layer.name} | {layer.microseconds:,.0f} |" for layer in layers],
    ]
    by_name = {layer.name: layer.microseconds for layer in layers}
    ours = by_name.get('gym.make("stance/Hopper-v0").step')
    peer = by_name.get('gym.make("Hopper-v5").step (MuJoCo)')
    if ours and peer:
        ratio = (STANCE_DT / ours) / (HOPPER_V5_DT / peer)
        lines += [
            "",
            f"Simulated seconds per wall second, one env through gym.make: Stance "
            f"{STANCE_DT / ours * 1e6:,.1f}, Hopper-v5 {HOPPER_V5_DT / peer * 1e6:,.1f} "
            f"(ratio {ratio:.2f}).",
        ]
    if latencies:
        lines += [
            "",
            "Step latency with concurrent batches (one Python thread per batch):",
            "",
            "| envs per batch | batches | p50 µs | p99 µs | env-steps/s |",
            "|---:|---:|---:|---:|---:|",
            *[
                f"| {x.envs} | {x.batches} | {x.p50_us:,.0f} | {x.p99_us:,.0f} | "
                f"{x.env_steps_per_second:,.0f} |"
                for x in latencies
            ],
        ]
    return "\n".join(lines)


def run(sizes: list[int], seconds: float) -> str:
    """The latency suite: the breakdown, then concurrent latency at ``sizes``."""
    layers = breakdown()
    with Client() as client:
        latencies = concurrent_latency(client, sizes, seconds=seconds)
    return report(layers, latencies)
