"""``python -m stance.ray_bench``: env-steps/s through Ray and RLlib against direct stepping.

On a local Ray cluster (``--nodes`` raylets on this machine, loopback only) or an existing
one (``--address``), with one Stance server per node, it measures in one run:

- **direct**: one :class:`~stance.envs.StanceVectorEnv` of ``--envs`` hoppers stepped with
  random actions from the driver (no Ray in the loop);
- **in an actor**: the same loop inside a Ray actor on a node (what Ray's placement costs);
- **RLlib sampling** with 1, 2, 4 env runners (``--runners``), each a native vector env of
  ``--envs`` hoppers on its node's server: ``EnvRunnerGroup`` sampling of ``--steps`` env
  steps per runner, timed around the parallel ``sample`` calls (policy inference included).

Prints a markdown table (env-steps/s, medians of ``--repeats``) and the per-vector-step time
RLlib's sampling adds over direct stepping at one runner; ``--out`` writes it to a file.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # keep a local cluster on lo

import ray  # noqa: E402

import stance.ray as stance_ray  # noqa: E402


def _direct_rate(address: str, num_envs: int, seconds: float) -> float:
    """Env-steps/s of a vector env stepped with random actions in this process."""
    from stance.client import Client
    from stance.envs import StanceVectorEnv

    env = StanceVectorEnv(num_envs, client=Client(address))
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (64, num_envs, 2)).astype(np.float32)
    env.step(actions[0])
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(actions[count % 64])
        count += 1
    rate = count * num_envs / (time.perf_counter() - start)
    env.close()
    return rate


def _rllib_rate(runners: int, num_envs: int, steps: int) -> float:
    """Env-steps/s of RLlib's env runners sampling ``steps`` env steps each, in parallel."""
    from ray.rllib.algorithms.ppo import PPOConfig

    config = (
        PPOConfig()
        .environment("stance/Hopper-v0", env_config={"speed": 1.0})
        .env_runners(
            num_env_runners=runners,
            num_envs_per_env_runner=num_envs,
            gym_env_vectorize_mode="vector_entry_point",
            num_cpus_per_env_runner=0.25,
        )
        .training(train_batch_size_per_learner=steps * runners, minibatch_size=256)
    )
    algo = config.build_algo()
    try:
        group = algo.env_runner_group
        group.foreach_env_runner(lambda r: r.sample(num_timesteps=num_envs), local_env_runner=False)
        start = time.perf_counter()
        group.foreach_env_runner(lambda r: r.sample(num_timesteps=steps), local_env_runner=False)
        return runners * steps / (time.perf_counter() - start)
    finally:
        algo.stop()


def main(argv: list[str] | None = None) -> None:
    """Runs the benchmark and prints its table."""
    parser = argparse.ArgumentParser(prog="python -m stance.ray_bench", description=__doc__)
    parser.add_argument("--address", help="an existing Ray cluster (default: a local one)")
    parser.add_argument("--nodes", type=int, default=2, help="raylets of the local cluster")
    parser.add_argument("--envs", type=int, default=16, help="environments per env runner")
    parser.add_argument("--runners", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--steps", type=int, default=4096, help="env steps per runner sample")
    parser.add_argument("--seconds", type=float, default=2.0, help="direct measurement time")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, help="also write the table here (markdown)")
    args = parser.parse_args(argv)

    cluster = None
    if args.address:
        ray.init(address=args.address, log_to_driver=False)
    else:
        from ray.cluster_utils import Cluster

        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
        for _ in range(args.nodes - 1):
            cluster.add_node(num_cpus=2)
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    rows: list[tuple[str, float]] = []
    try:
        with stance_ray.start_servers(threads=1) as servers:
            stance_ray.register_rllib_envs()
            address = servers.addresses[0]
            direct = statistics.median(
                _direct_rate(address, args.envs, args.seconds) for _ in range(args.repeats)
            )
            rows.append((f"direct StanceVectorEnv, {args.envs} envs", direct))
            remote = ray.remote(_direct_rate)
            in_actor = statistics.median(
                ray.get(remote.remote(address, args.envs, args.seconds))
                for _ in range(args.repeats)
            )
            rows.append((f"same loop in a Ray task, {args.envs} envs", in_actor))
            rllib: dict[int, float] = {}
            for runners in args.runners:
                rllib[runners] = statistics.median(
                    _rllib_rate(runners, args.envs, args.steps) for _ in range(args.repeats)
                )
                rows.append(
                    (f"RLlib sampling, {runners} env runner(s) x {args.envs} envs", rllib[runners])
                )
    finally:
        ray.shutdown()
        if cluster is not None:
            cluster.shutdown()
    lines = ["| path | env-steps/s |", "|---|---:|"]
    lines += [f"| {name} | {rate:,.0f} |" for name, rate in rows]
    if 1 in rllib:
        per_step_direct = args.envs / direct * 1e6
        per_step_rllib = args.envs / rllib[1] * 1e6
        lines.append("")
        lines.append(
            f"Per vector step of {args.envs} envs: direct {per_step_direct:.0f} µs, RLlib "
            f"sampling {per_step_rllib:.0f} µs: RLlib adds {per_step_rllib - per_step_direct:.0f}"
            " µs (policy inference, connectors, episode bookkeeping)."
        )
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table + "\n")


if __name__ == "__main__":
    main()
