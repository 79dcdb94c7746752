"""rl-baselines3-zoo trains on stance/Hopper-v0 with the shipped hyperparameter file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import stance.zoo

pytest.importorskip("rl_zoo3", reason="rl_zoo3 is not installed: pip install 'stance-rl[zoo]'")


def test_shipped_yml_names_both_robots_with_the_default_reward_and_a_speed_range() -> None:
    config = yaml.safe_load(stance.zoo.PPO_YML.read_text())
    assert set(config) == {"stance/Hopper-v0", "stance/Biped-v0"}
    for hyperparameters in config.values():
        kwargs = hyperparameters["env_kwargs"]
        # The environment's own reward trains: no weight is overridden.
        assert set(kwargs) == {"speed", "height"}
        assert kwargs["speed"] == [0.5, 1.5] and kwargs["height"] == 0.6


def test_rl_zoo3_trains_a_short_run(tmp_path: Path) -> None:
    command = [
        sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "stance/Hopper-v0",
        "--gym-packages", "stance", "--conf-file", str(stance.zoo.PPO_YML), "-n", "256",
        "--hyperparams", "n_envs:2", "n_steps:64", "batch_size:64",
        "--log-folder", str(tmp_path), "--seed", "0",
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    run = tmp_path / "ppo" / "stance-Hopper-v0_1"
    assert (run / "stance-Hopper-v0.zip").stat().st_size > 10_000
    assert (run / "stance-Hopper-v0" / "vecnormalize.pkl").is_file()
    recorded = (run / "stance-Hopper-v0" / "config.yml").read_text()
    assert "speed" in recorded and "n_envs" in recorded
    assert "total_timesteps      | 256" in done.stdout
