"""PPO (RLlib's new API stack) on stance/Hopper-v0 with several env runners, each stepping
one native vector env on the Stance server of its own node.

    python examples/rllib_ppo.py --runners 2 --envs-per-runner 8 --iterations 20
    python examples/rllib_ppo.py --address auto          # on a running Ray cluster

Without ``--address`` a single-node Ray instance is started on this machine.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # local Ray stays on loopback

import ray  # noqa: E402
from ray.rllib.algorithms.ppo import PPOConfig  # noqa: E402

import stance.ray  # noqa: E402


def ppo_config(runners: int, envs_per_runner: int, **env_config: Any) -> PPOConfig:
    """PPO on stance/Hopper-v0: ``runners`` env runners × ``envs_per_runner`` environments."""
    return (
        PPOConfig()
        .environment("stance/Hopper-v0", env_config={"speed": 1.0, **env_config})
        .env_runners(
            num_env_runners=runners,
            num_envs_per_env_runner=envs_per_runner,
            gym_env_vectorize_mode="vector_entry_point",  # one server batch per runner
            num_cpus_per_env_runner=0.5,
        )
        .training(
            train_batch_size_per_learner=runners * envs_per_runner * 128,
            minibatch_size=256,
            num_epochs=4,
            lr=3e-4,
            gamma=0.99,
        )
    )


def train(runners: int, envs_per_runner: int, iterations: int) -> list[float]:
    """Trains on the connected cluster (servers started and stopped here); returns the mean
    episode return after each iteration (NaN before the first episode ends)."""
    stance.ray.register_rllib_envs()
    returns = []
    with stance.ray.start_servers(threads=1, num_cpus=0.5):
        algo = ppo_config(runners, envs_per_runner).build_algo()
        try:
            for iteration in range(iterations):
                result = algo.train()
                mean = result["env_runners"].get("episode_return_mean", float("nan"))
                steps = result["env_runners"]["num_env_steps_sampled_lifetime"]
                print(f"iteration {iteration + 1}: {steps} env steps, mean return {mean:.1f}")
                returns.append(float(mean))
        finally:
            algo.stop()
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--address", help="Ray cluster address (default: start one here)")
    parser.add_argument("--runners", type=int, default=2)
    parser.add_argument("--envs-per-runner", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=20)
    args = parser.parse_args()
    ray.init(address=args.address, include_dashboard=False)
    try:
        train(args.runners, args.envs_per_runner, args.iterations)
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
