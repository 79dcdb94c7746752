"""gymnasium environments on the service: one robot (`StanceEnv`) and a native vector env
(`StanceVectorEnv`) backed by one server batch.

Per-step ``info``: ``energy_in`` and ``energy_out`` (J, all motors this step) and
``diverged``; :class:`StanceEnv` adds ``episode_stats`` (distance, energies, cost of
transport, efficiencies: :func:`stance.batch.stats_dict`) on the step that ends an episode.
Rewards are Python floats, flags Python bools, observations float32 within the published
bounds; actions are normalised motor commands in [-1, 1].
"""

from __future__ import annotations

import dataclasses
import functools
import struct
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import AutoresetMode, VectorEnv

from stance import render
from stance.batch import (
    INFO_TERMS,
    RAW_COLUMNS,
    RAW_HEADER,
    Batch,
    RawLayout,
    StepResult,
    checked_command,
    make_config,
    stats_dict,
)
from stance.client import Client
from stance.config import DEFAULT_EPISODE_STEPS, is_number
from stance.subproc import exit_when_orphaned, forwarded, forwarded_space, inside_sb3_worker
from stance.v1 import stance_pb2 as pb

_MODES = {
    AutoresetMode.NEXT_STEP: "next-step",
    AutoresetMode.SAME_STEP: "same-step",
    AutoresetMode.DISABLED: "disabled",
}


def spaces(info: pb.RobotInfo) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """Observation and action spaces from a robot's published specs."""
    obs, act = info.observation, info.action
    observation_space = gym.spaces.Box(
        low=np.asarray(obs.lower, dtype=np.float32),
        high=np.asarray(obs.upper, dtype=np.float32),
        dtype=np.float32,
    )
    action_space = gym.spaces.Box(
        low=np.asarray(act.lower, dtype=np.float32),
        high=np.asarray(act.upper, dtype=np.float32),
        dtype=np.float32,
    )
    return observation_space, action_space


def checked_actions(actions: Any, shape: tuple[int, ...] | None) -> np.ndarray:
    """``actions`` as float32, or a ``ValueError`` naming the shape the caller passed."""
    array = np.asarray(actions, dtype=np.float32)
    if array.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got shape {array.shape}")
    return array


def checked_reset_options(options: dict[str, Any] | None, known: set[str]) -> dict[str, Any]:
    """``options`` of a reset, or a ``ValueError`` naming any key it does not know (a
    misspelled option would otherwise be ignored without a word)."""
    options = options or {}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown reset options {unknown}; known: {sorted(known)}")
    return options


def episode_steps_of(config: pb.EnvConfig, info: pb.RobotInfo) -> int:
    """The steps after which the server truncates an episode of ``config``."""
    task = config.task if config.task.HasField("episode_steps") else info.default_config.task
    return task.episode_steps


class _EpisodeLimitSpec:
    """``spec.max_episode_steps`` is the env's ``episode_steps``: the server truncates the
    episodes, so the ids register no time limit (a ``TimeLimit`` at a registered 1000
    would cut a longer ``episode_steps`` short) and ``gymnasium.make`` hands the env a
    spec without one, which this fills in."""

    episode_steps: int | None = None
    _spec: EnvSpec | None = None

    @property
    def spec(self) -> EnvSpec | None:
        return self._spec

    @spec.setter
    def spec(self, spec: EnvSpec | None) -> None:
        if spec is not None and spec.max_episode_steps is None and self.episode_steps:
            spec = dataclasses.replace(spec, max_episode_steps=self.episode_steps)
        self._spec = spec


class StanceEnv(_EpisodeLimitSpec, gym.Env[np.ndarray, np.ndarray]):
    """One hopper or biped (``robot``) on the server; keywords as :func:`make_config`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        robot: str = "hopper",
        render_mode: str | None = None,
        client: Client | None = None,
        **config: Any,
    ) -> None:
        render.check_render_mode(render_mode)
        self.render_mode = render_mode
        self._broken: Exception | None = None
        in_sb3_worker = inside_sb3_worker()
        if in_sb3_worker:
            exit_when_orphaned()
        try:
            env_config = make_config(**config)
            self.batch = Batch(robot, 1, env_config, autoreset="disabled", client=client)
            info = self.batch.info()
            self.episode_steps = episode_steps_of(env_config, info)
        except Exception as error:
            if not in_sb3_worker:
                raise
            # SB3's parent asks for the spaces first: they raise the error there.
            self._broken = error
            self.observation_space = self.action_space = forwarded_space(error)
            self.observation_names = []
            self._observation = np.zeros(1, dtype=np.float32)
            return
        self.observation_space, self.action_space = spaces(info)
        self.observation_names = list(info.observation.entry_names)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / info.step_dt)}
        self._observation = np.zeros(self.observation_space.shape, dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode (gymnasium semantics); ``options={"command": (speed, height)}`` (or
        ``{"speed": ..., "height": ...}``) sets the episode's command."""
        super().reset(seed=seed)
        command = checked_reset_options(options, {"command"}).get("command")
        if self._broken is not None:
            return self._forward(self._broken), {}
        try:
            commands = None if command is None else [checked_command(command, "options['command']")]
            observations = self.batch.reset(
                seeds=None if seed is None else [seed], commands=commands
            )
        except Exception as error:
            return self._forward(error), {}
        self._observation = observations[0].copy()
        return self._observation.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Steps with normalised actions in [-1, 1] (gymnasium semantics)."""
        if self._broken is not None:
            return self._forward(self._broken), 0.0, False, False, {}
        try:
            actions = checked_actions(action, self.action_space.shape).reshape(1, -1)
            # One environment: its scalars straight from the answer's bytes (decoding
            # every tensor into numpy would cost more than the rest of the step's Python).
            body = self.batch.step_raw(actions)
            if body is not None:
                observation, reward, terminated, truncated, info = _single_raw(
                    body, self._observation.shape[0]
                )
                self._observation = observation
            else:
                result = self.batch.step_message(actions)
                self._observation = _observation(result.observations, self._observation.shape)
                info = _single_info(result)
                terminated = result.terminated.data[0] == 1
                truncated = result.truncated.data[0] == 1
                reward = _FLOAT64.unpack_from(result.rewards.data)[0]
            if terminated or truncated:
                info["episode_stats"] = stats_dict(self.batch.stats()[0].last_finished)
        except Exception as error:
            return self._forward(error), 0.0, False, False, {}
        return self._observation.copy(), reward, terminated, truncated, info

    def _forward(self, error: Exception) -> np.ndarray:
        """Raises ``error``, or, under SB3's ``SubprocVecEnv``, returns it as an observation that
        raises it in the parent process (:mod:`stance.subproc`)."""
        if not inside_sb3_worker():
            raise error
        space = self.observation_space
        assert isinstance(space, gym.spaces.Box)
        return forwarded(error, space.low, space.high)

    def render(self) -> np.ndarray | None:
        """Frames drawn from the observation (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        return render.draw(self._observation, self.observation_names)

    def close(self) -> None:
        """Frees the server-side batch."""
        if self._broken is None:
            self.batch.close()
        super().close()


_FLOAT64 = struct.Struct("<d")


def _observation(tensor: pb.Tensor, shape: tuple[int, ...]) -> np.ndarray:
    """A writable float32 copy of a one-environment observation tensor."""
    if tensor.dtype != pb.DTYPE_FLOAT32:
        raise ValueError(f"observations: expected float32, got dtype {tensor.dtype}")
    observation: np.ndarray = np.frombuffer(tensor.data, dtype="<f4").reshape(shape).copy()
    return observation


def _sequential_sum(values: tuple[float, ...]) -> float:
    """``values`` added left to right from the first, as numpy sums so few elements (its
    pairwise summation starts at 8): the same bits as ``np.sum``, -0.0 included."""
    total = values[0]
    for value in values[1:]:
        total += value
    return total


def _single_info(result: pb.StepResult) -> dict[str, Any]:
    """:func:`step_info` of a one-environment ``StepResult`` message, read from its bytes
    (the same values: sums of the same float64s in the same order)."""
    energy_in = result.energy_in.data
    energy_out = result.energy_out.data
    unpack = struct.Struct(f"<{len(energy_in) // 8}d").unpack
    info: dict[str, Any] = {
        "energy_in": _sequential_sum(unpack(energy_in)),
        "energy_out": _sequential_sum(unpack(energy_out)),
        "diverged": result.diverged.data[0] == 1,
    }
    for name in INFO_TERMS:
        if result.HasField(name):
            info[name] = _FLOAT64.unpack_from(getattr(result, name).data)[0]
    return info


@functools.cache
def _raw_floats(motors: int) -> struct.Struct:
    """The float64 section of a one-environment raw answer: the reward, its terms and
    ``x_position``, then every motor's input and output energy."""
    return struct.Struct(f"<{RAW_COLUMNS + 2 * motors}d")


def _single_raw(body: bytes, obs_len: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
    """Observation, reward, terminated, truncated and :func:`step_info` of a
    one-environment raw step answer (:meth:`stance.batch.StepResult.from_raw`'s layout) of
    ``obs_len`` observations, read from its bytes: the same values as decoding it."""
    layout = RawLayout.of(body)
    if (layout.num_envs, layout.obs_len) != (1, obs_len):
        raise ValueError(
            f"a raw step answer for {layout.num_envs} environments of {layout.obs_len} "
            f"observations, expected 1 of {obs_len}"
        )
    motors = layout.motors
    values = _raw_floats(motors).unpack_from(body, RAW_HEADER.size)
    observation: np.ndarray = np.frombuffer(body, "<f4", obs_len, layout.observations).copy()
    terminated, truncated, diverged = (body[layout.flags + k] == 1 for k in range(3))
    info: dict[str, Any] = {
        "energy_in": _sequential_sum(values[RAW_COLUMNS : RAW_COLUMNS + motors]),
        "energy_out": _sequential_sum(values[RAW_COLUMNS + motors :]),
        "diverged": diverged,
        **dict(zip(INFO_TERMS, values[1:RAW_COLUMNS], strict=True)),
    }
    return observation, values[0], terminated, truncated, info


def step_info(result: StepResult, i: int) -> dict[str, Any]:
    """The single environment's ``info`` for environment ``i`` of a step."""
    return {
        "energy_in": float(result.energy_in[i].sum()),
        "energy_out": float(result.energy_out[i].sum()),
        "diverged": bool(result.diverged[i]),
        **{name: float(values[i]) for name, values in result.terms.items()},
    }


class StanceVectorEnv(_EpisodeLimitSpec, VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` environments in one server batch, with gymnasium's autoreset semantics
    (next-step, same-step or disabled) handled by the server. ``max_episode_steps``
    (``gymnasium.make_vec(..., max_episode_steps=N)``; the ids register none) truncates
    episodes at the shorter of it and ``episode_steps``; other keywords as
    :class:`StanceEnv`.

    Results match ``SyncVectorEnv`` of :class:`StanceEnv` on the same seeds, infos included.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        num_envs: int,
        robot: str = "hopper",
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        client: Client | None = None,
        max_episode_steps: int | None = None,
        **config: Any,
    ) -> None:
        render.check_render_mode(render_mode)
        mode = AutoresetMode(autoreset_mode)
        if max_episode_steps is not None:
            # A time limit given to gymnasium.make_vec: episodes end at the shorter of it
            # and episode_steps (by default the server's), as a TimeLimit around an env
            # would end them.
            episode_steps = config.get("episode_steps")
            if episode_steps is None:
                episode_steps = DEFAULT_EPISODE_STEPS
            if is_number(episode_steps):
                # An integral float is an integer to make_config, which refuses a fraction.
                config["episode_steps"] = min(max_episode_steps, episode_steps)
            # else: make_config names the malformed value
        self.num_envs = num_envs
        self.render_mode = render_mode
        env_config = make_config(**config)
        self.batch = Batch(robot, num_envs, env_config, autoreset=_MODES[mode], client=client)
        info = self.batch.info()
        self.episode_steps = episode_steps_of(env_config, info)
        self.single_observation_space, self.single_action_space = spaces(info)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.observation_names = list(info.observation.entry_names)
        self.metadata = {
            **self.metadata,
            "autoreset_mode": mode,
            "render_fps": round(1.0 / info.step_dt),
        }
        self._observations = np.zeros((num_envs, *self.single_observation_space.shape), np.float32)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts episodes in every env, or where ``options={"reset_mask": mask}``; an int
        ``seed`` seeds env ``i`` with ``seed + i``, a list one seed per env.
        ``options={"command": (speed, height)}`` (or ``{"speed": ..., "height": ...}``)
        sets the command of every env it resets, as ``SyncVectorEnv`` passes the options
        to each env; without it, commands are sampled."""
        if isinstance(seed, bool):
            raise ValueError(f"seed must be an integer or a list of them, got {seed!r}")
        if isinstance(seed, (int, np.integer)):
            seeds: list[int] | None = [int(seed) + i for i in range(self.num_envs)]
        elif seed is None or all(s is None for s in seed):
            seeds = None
        else:
            if any(s is None for s in seed):
                raise ValueError("give a seed for every environment or for none")
            seeds = [int(s) for s in seed if s is not None]
        known = checked_reset_options(options, {"reset_mask", "command"})
        mask = known.get("reset_mask")
        command = known.get("command")
        commands = (
            None
            if command is None
            else [checked_command(command, "options['command']")] * self.num_envs
        )
        self._observations = self.batch.reset(mask=mask, seeds=seeds, commands=commands).copy()
        return self._observations.copy(), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Steps with normalised actions in [-1, 1] (gymnasium semantics)."""
        result = self.batch.step(checked_actions(actions, self.action_space.shape))
        self._observations = result.observations.copy()
        mode = self.metadata["autoreset_mode"]
        infos = self._infos(result, mode)
        return (
            self._observations.copy(),
            result.rewards.astype(np.float64),
            result.terminated.copy(),
            result.truncated.copy(),
            infos,
        )

    def _infos(self, result: StepResult, mode: AutoresetMode) -> dict[str, Any]:
        """Infos as ``SyncVectorEnv`` assembles them from :func:`step_info`."""
        n = self.num_envs
        ended = result.autoreset
        # Envs reset in this step report the reset's (empty) info instead of a step info.
        has_step_info = (
            ~ended
            if mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
            else np.ones(n, bool)
        )

        def per_env(mask: np.ndarray) -> dict[str, Any]:
            terms: dict[str, Any] = {}
            for name, values in result.terms.items():
                terms[name] = np.where(mask, values, 0.0)
                terms[f"_{name}"] = mask.copy()
            return {
                "energy_in": np.where(mask, result.energy_in.sum(axis=1), 0.0),
                "_energy_in": mask.copy(),
                "energy_out": np.where(mask, result.energy_out.sum(axis=1), 0.0),
                "_energy_out": mask.copy(),
                "diverged": result.diverged & mask,
                "_diverged": mask.copy(),
                **terms,
            }

        infos: dict[str, Any] = {}
        if mode == AutoresetMode.SAME_STEP and ended.any():
            assert result.final_observations is not None
            final_obs = np.full(n, None, dtype=object)
            for i in np.flatnonzero(ended):
                final_obs[i] = result.final_observations[i].copy()
            infos["final_obs"] = final_obs
            infos["_final_obs"] = ended.copy()
            infos["final_info"] = per_env(ended)
            infos["_final_info"] = ended.copy()
        if has_step_info.any():
            infos.update(per_env(has_step_info))
        # The step info of an env whose episode ended in this step carries its statistics.
        ended_now = (result.terminated | result.truncated) & (
            ended if mode == AutoresetMode.SAME_STEP else ~ended
        )
        if ended_now.any():
            if mode == AutoresetMode.SAME_STEP:
                finished = result.final_stats
            else:
                every = self.batch.stats()
                finished = {int(i): every[i].last_finished for i in np.flatnonzero(ended_now)}
            target = infos["final_info"] if mode == AutoresetMode.SAME_STEP else infos
            for i in np.flatnonzero(ended_now).tolist():
                self._add_info(target, {"episode_stats": stats_dict(finished[i])}, i)
        return infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Frames drawn from the observation (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        return tuple(render.draw(o, self.observation_names) for o in self._observations)

    def close_extras(self, **kwargs: Any) -> None:
        """Frees the server-side batch."""
        self.batch.close()


def _robot_of_id(id_robot: str, robot: str) -> str:
    """``robot``, or a ``ValueError`` when it is not ``id_robot``, the robot of the id
    being made: the id's registered reward weights are that robot's."""
    if robot != id_robot:
        raise ValueError(
            f"stance/{id_robot.title()}-v0 is the {id_robot}: the id sets the robot (and "
            f"its reward weights), so robot={robot!r} cannot be given to it; make "
            "stance/Hopper-v0 or stance/Biped-v0, or StanceEnv(robot=...) for your own"
        )
    return robot


class HopperEnv(StanceEnv):
    """``stance/Hopper-v0``'s entry point: a :class:`StanceEnv` of the hopper."""

    def __init__(self, robot: str = "hopper", **kwargs: Any) -> None:
        super().__init__(robot=_robot_of_id("hopper", robot), **kwargs)


class BipedEnv(StanceEnv):
    """``stance/Biped-v0``'s entry point: a :class:`StanceEnv` of the biped."""

    def __init__(self, robot: str = "biped", **kwargs: Any) -> None:
        super().__init__(robot=_robot_of_id("biped", robot), **kwargs)


class HopperVectorEnv(StanceVectorEnv):
    """``stance/Hopper-v0``'s vector entry point: a :class:`StanceVectorEnv` of hoppers."""

    def __init__(self, num_envs: int, robot: str = "hopper", **kwargs: Any) -> None:
        super().__init__(num_envs, robot=_robot_of_id("hopper", robot), **kwargs)


class BipedVectorEnv(StanceVectorEnv):
    """``stance/Biped-v0``'s vector entry point: a :class:`StanceVectorEnv` of bipeds."""

    def __init__(self, num_envs: int, robot: str = "biped", **kwargs: Any) -> None:
        super().__init__(num_envs, robot=_robot_of_id("biped", robot), **kwargs)
