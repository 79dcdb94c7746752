"""Every reward term is in the step info under stable keys, and they add up to the reward."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import stance  # noqa: F401 - registers the ids
from stance.batch import REWARD_TERMS
from stance.sb3 import StanceVecEnv

KEYS = (*REWARD_TERMS, "x_position")
POSSIBLY_POSITIVE = ("reward_survive", "reward_forward")


def test_gym_info_terms_sum_to_the_reward(client) -> None:
    env = gym.make("stance/Hopper-v0", client=client, healthy_bonus=2.0, tracking_weight=1.0)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    x = 0.0
    for _ in range(300):
        _, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        assert set(KEYS) <= info.keys()
        assert np.isclose(reward, sum(info[k] for k in REWARD_TERMS), rtol=0, atol=1e-9)
        assert all(info[k] <= 0.0 for k in REWARD_TERMS if k not in POSSIBLY_POSITIVE)
        assert info["reward_survive"] == (0.0 if terminated else 2.0)
        assert info["reward_fall"] == (-12_000.0 if terminated else 0.0)
        # forward = mean speed over the 10 ms step = change of x_position / dt
        assert np.isclose(info["reward_forward"], (info["x_position"] - x) / 0.01, atol=1e-6)
        x = info["x_position"]
        if terminated or truncated:
            break
    else:
        raise AssertionError("random actions never ended an episode in 3 s")
    env.close()


def test_vec_env_infos_carry_the_terms(client) -> None:
    venv = StanceVecEnv(3, seed=0, clients=[client])
    venv.reset()
    for _ in range(20):
        _, rewards, _, infos = venv.step(np.zeros((3, 2), np.float32))
        for reward, info in zip(rewards, infos, strict=True):
            assert np.isclose(reward, sum(info[k] for k in REWARD_TERMS), atol=1e-5)  # float32
            assert "x_position" in info
    venv.close()
