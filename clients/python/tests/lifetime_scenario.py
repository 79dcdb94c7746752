"""Run by test_lifetime.py in a fresh interpreter: makes Stance environments the way one
vectorisation mode does (each starting or sharing auto-started servers), steps them, prints
``ready`` and then either exits normally or waits to be killed."""

from __future__ import annotations

import signal
import sys
import time

import gymnasium as gym
import numpy as np

import stance  # noqa: F401 - registers the ids


def make() -> gym.Env:
    return gym.make("stance/Hopper-v0")


def main(mode: str, ending: str) -> None:
    # The test's SIGINT means KeyboardInterrupt, a normal end. A shell starts background jobs
    # with SIGINT ignored, and Python then installs no handler: put Python's back.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if mode == "dummy":
        from stable_baselines3.common.vec_env import DummyVecEnv

        venv = DummyVecEnv([make, make])
    elif mode in ("subproc-forkserver", "subproc-fork", "subproc-spawn"):
        from stable_baselines3.common.vec_env import SubprocVecEnv

        venv = SubprocVecEnv([make, make], start_method=mode.split("-")[1])
    elif mode == "async":
        venv = gym.make_vec("stance/Hopper-v0", num_envs=2, vectorization_mode="async")
    else:
        raise SystemExit(f"unknown mode {mode}")
    venv.reset()
    actions = np.zeros((2, 2), dtype=np.float32)
    for _ in range(3):
        venv.step(actions)
    print("ready", flush=True)
    if ending == "exit":
        return  # no close(): the interpreter's exit must clean up
    time.sleep(600)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
