"""Smoke test of the installed wheel, run by tests/wheel_smoke.sh from a scratch folder."""

from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

import gymnasium as gym
import numpy as np
import stance
import stance.zoo
from stance.client import find_server_binary

package = Path(stance.__file__).resolve()
assert "site-packages" in package.parts, f"stance imported from {package}, not the wheel"
binary = find_server_binary()
assert binary.parent == Path(sysconfig.get_path("scripts")), f"server found at {binary}"

# The rl-baselines3-zoo hyperparameters (README) ship inside the wheel.
assert (
    "site-packages" in stance.zoo.PPO_YML.parts
    and "stance/Biped-v0" in stance.zoo.PPO_YML.read_text()
)

env = gym.make("stance/Hopper-v0")
assert env.spec is not None and env.spec.max_episode_steps == 1000
obs, _ = env.reset(seed=0)
for _ in range(20):
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
assert obs.shape == (16,) and np.isfinite(reward) and not terminated
env.close()
print(f"wheel smoke test passed: stance {package.parent}, server {binary}, python {sys.version}")
