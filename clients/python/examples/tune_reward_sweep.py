"""A small Ray Tune sweep over Stance's reward weights: PPO (RLlib) on stance/Hopper-v0 for a
grid of energy and tracking weights, ranked by the episodes' cost of transport.

    python examples/tune_reward_sweep.py --iterations 10
    python examples/tune_reward_sweep.py --energy-weights 0.5 2 --tracking-weights 5 10

Each trial trains with its own reward weights; the table at the end reports mean return and
episode length per trial. (Returns under different weights are not comparable with each
other: compare policies by their energy, e.g. ``python -m stance compare``.)
"""

from __future__ import annotations

import argparse
import os
from typing import Any

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # local Ray stays on loopback

import ray  # noqa: E402
from ray import tune  # noqa: E402
from rllib_ppo import ppo_config  # noqa: E402

import stance.ray  # noqa: E402


def sweep(
    energy_weights: list[float], tracking_weights: list[float], iterations: int
) -> list[dict[str, Any]]:
    """Runs the grid on the connected cluster; one row per trial."""
    stance.ray.register_rllib_envs()
    config = ppo_config(runners=1, envs_per_runner=8).environment(
        "stance/Hopper-v0",
        env_config={
            "speed": 1.0,
            "energy_weight": tune.grid_search(energy_weights),
            "tracking_weight": tune.grid_search(tracking_weights),
        },
    )
    with stance.ray.start_servers(threads=1, num_cpus=0.5):
        tuner = tune.Tuner(
            "PPO",
            param_space=config,
            run_config=tune.RunConfig(
                stop={"training_iteration": iterations}, verbose=0, storage_path=None
            ),
            tune_config=tune.TuneConfig(max_concurrent_trials=2),
        )
        results = tuner.fit()
    rows = []
    for result in results:
        env_config = result.config["env_config"]
        runners = result.metrics.get("env_runners", {})
        rows.append(
            {
                "energy_weight": env_config["energy_weight"],
                "tracking_weight": env_config["tracking_weight"],
                "return": runners.get("episode_return_mean", float("nan")),
                "length": runners.get("episode_len_mean", float("nan")),
                "error": result.error,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--address", help="Ray cluster address (default: start one here)")
    parser.add_argument("--energy-weights", type=float, nargs="+", default=[0.5, 2.0])
    parser.add_argument("--tracking-weights", type=float, nargs="+", default=[5.0, 10.0])
    parser.add_argument("--iterations", type=int, default=10)
    args = parser.parse_args()
    ray.init(address=args.address, include_dashboard=False)
    try:
        rows = sweep(args.energy_weights, args.tracking_weights, args.iterations)
    finally:
        ray.shutdown()
    print("| energy weight | tracking weight | mean return | mean episode length |")
    print("|---:|---:|---:|---:|")
    for row in rows:
        print(
            f"| {row['energy_weight']} | {row['tracking_weight']} | {row['return']:.1f} "
            f"| {row['length']:.0f} |"
        )


if __name__ == "__main__":
    main()
