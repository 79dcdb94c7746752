"""StanceVecEnv answers as SB3's DummyVecEnv of StanceEnv does: one script runs against both
and every answer is compared (seeding, resets of single envs, attributes, methods, options,
rendering, steps with autoreset, infos)."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import stance  # noqa: F401 - registers the ids
from stance.sb3 import StanceVecEnv

N = 3
CONFIG = {"episode_steps": 5, "speed": (0.5, 1.5)}


def script(venv: Any) -> list[tuple[str, Any]]:
    """Every call a user may make, with its answer (exceptions become their type name)."""
    answers: list[tuple[str, Any]] = []

    def ask(name: str, call: Any) -> Any:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                value = call()
        except Exception as error:  # noqa: BLE001 - the type of failure is an answer too
            value = type(error).__name__
        answers.append((name, value))
        return value

    np.random.seed(0)  # SB3's seed(None) draws from numpy's global generator
    ask("seed(7)", lambda: venv.seed(7))
    ask("reset", venv.reset)
    ask("reset_infos", lambda: venv.reset_infos)
    ask("render_mode", lambda: venv.get_attr("render_mode"))
    ask("observation_space", lambda: venv.get_attr("observation_space", [0, 2]))
    ask("action_space", lambda: venv.get_attr("action_space", 1))
    ask("metadata", lambda: venv.get_attr("metadata"))
    ask("spec", lambda: [(s.id, s.kwargs, s.max_episode_steps) for s in venv.get_attr("spec")])
    ask("np_random", lambda: [g.bit_generator.state for g in venv.get_attr("np_random")])
    ask("missing attr", lambda: venv.get_attr("no_such_attribute"))
    ask("set_attr", lambda: venv.set_attr("tag", "x", indices=[1]))
    ask("get tag", lambda: venv.get_attr("tag", indices=[1]))
    ask("has_attr tag", lambda: venv.has_attr("tag"))
    ask("reset env 1", lambda: venv.env_method("reset", seed=3, indices=[1]))
    ask("np_random 1", lambda: venv.get_attr("np_random", 1)[0].bit_generator.state)
    ask("render env 0", lambda: venv.env_method("render", indices=0))
    ask("env_is_wrapped", lambda: venv.env_is_wrapped(Monitor))
    ask("env_is_wrapped 2", lambda: venv.env_is_wrapped(Monitor, indices=[2]))
    ask("env_is_wrapped TimeLimit", lambda: venv.env_is_wrapped(gym.wrappers.TimeLimit))
    ask("env_is_wrapped Wrapper", lambda: venv.env_is_wrapped(gym.Wrapper, indices=[0]))
    ask("get_images", venv.get_images)
    ask("render rgb", lambda: venv.render("rgb_array"))
    ask("render human mismatch", lambda: venv.render("depth_array"))
    rng = np.random.default_rng(5)
    for t in range(12):
        actions = rng.uniform(-1, 1, size=(N, 2)).astype(np.float32)
        ask(f"step {t}", lambda a=actions: venv.step(a))
        ask(f"reset_infos {t}", lambda: venv.reset_infos)
    ask("seed()", lambda: venv.seed())
    ask("reset after seed()", venv.reset)
    venv.set_options([{"command": (0.6, 0.65)}, {}, {"command": (1.2, 0.7)}])
    ask("reset with options", venv.reset)
    venv.set_options({"command": (0.9, 0.6)})
    ask("reset with one option for all", venv.reset)
    ask("unseeded reset", lambda: venv.reset().shape)
    return answers


def same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True  # an undefined statistic on both sides
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


@pytest.fixture(autouse=True)
def _shared_server(client, monkeypatch):
    monkeypatch.setenv("STANCE_ADDRESS", client.address)


def test_stance_vec_env_answers_as_dummy_vec_env(client):
    def make() -> gym.Env:
        return gym.make("stance/Hopper-v0", render_mode="rgb_array", **CONFIG)

    dummy = DummyVecEnv([make] * N)
    native = StanceVecEnv(N, render_mode="rgb_array", clients=[client], **CONFIG)
    expected, got = script(dummy), script(native)
    assert [name for name, _ in expected] == [name for name, _ in got]
    for (name, a), (_, b) in zip(expected, got, strict=True):
        assert same(a, b), f"{name}: DummyVecEnv {a!r}\n  StanceVecEnv {b!r}"
    dones = [v[2] for name, v in got if name.startswith("step ")]
    assert np.any(dones), "the script crossed an episode end (autoreset compared)"
    dummy.close()
    native.close()


def test_a_sub_environment_cannot_step_alone(client):
    venv = StanceVecEnv(2, clients=[client])
    venv.reset()
    with pytest.raises(NotImplementedError, match="step"):
        venv.env_method("step", np.zeros(2, dtype=np.float32), indices=0)
    venv.close()
