"""A native stable-baselines3 ``VecEnv`` on one or more servers.

The environments run in server batches in same-step autoreset mode, which is SB3's
convention: a done environment is reset in the same step, ``infos[i]["terminal_observation"]``
holds its last observation, ``infos[i]["TimeLimit.truncated"]`` says it was cut by the time
limit and ``infos[i]["episode_stats"]`` carries the ended episode's energy statistics.

It answers as a ``DummyVecEnv`` of :class:`stance.envs.StanceEnv` does, call for call (a test
runs one script against both): ``seed()`` and ``set_options()`` apply at the next
``reset()`` (options: ``{"command": (speed, height)}``, or the command as
``{"speed": ..., "height": ...}``); ``get_attr``, ``set_attr`` and ``env_method`` act on
per-environment views (:class:`SubEnv`) with ``indices``;
``env_method("reset", seed=..., indices=...)`` resets only those environments;
``render(mode)`` and ``get_images()`` follow SB3's contract (frames need
``render_mode="rgb_array"``); ``env_is_wrapped`` answers as for ``gym.make``'s envs.

With several addresses the environments are split across the servers (contiguously, env
``i`` keeps seed ``seed + i``) and the batches are stepped concurrently, so the results are
those of one server with the same seeds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

from stance import render
from stance.batch import (
    Batch,
    StepResult,
    checked_command,
    checked_seed,
    entropy_seed,
    make_config,
    stats_dict,
)
from stance.client import Client
from stance.envs import checked_actions, checked_reset_options, episode_steps_of, spaces

_IDS = {"hopper": "stance/Hopper-v0", "biped": "stance/Biped-v0"}


#: The wrappers ``gym.make`` puts around a Stance env with its default arguments (the ids
#: register no time limit: the server truncates).
_GYM_MAKE_WRAPPERS: tuple[type, ...] = (gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker)


def _split(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


class SubEnv:
    """Environment ``index`` of a :class:`StanceVecEnv`, as ``get_attr``/``set_attr``/
    ``env_method`` see it: the attributes of a :class:`stance.envs.StanceEnv` (spaces,
    ``render_mode``, ``metadata``, ``spec``, ``np_random``, ``observation_names``) and its
    ``reset``, ``render`` and ``get_wrapper_attr``. It cannot step alone: step the VecEnv."""

    def __init__(
        self, owner: StanceVecEnv, index: int, spec: gym.envs.registration.EnvSpec
    ) -> None:
        self._owner = owner
        self.index = index
        self.observation_space = owner.observation_space
        self.action_space = owner.action_space
        self.render_mode = owner.render_mode
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": round(1.0 / owner.step_dt)}
        self.spec = spec
        self.observation_names = owner.observation_names
        self._np_random: np.random.Generator | None = None

    @property
    def np_random(self) -> np.random.Generator:
        """As ``gymnasium.Env.np_random``: seeded by ``reset(seed=...)``, else from entropy."""
        if self._np_random is None:
            self._np_random, _ = seeding.np_random()
        return self._np_random

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        self._np_random = value

    @property
    def unwrapped(self) -> SubEnv:
        """This view itself (it has no wrappers)."""
        return self

    def get_wrapper_attr(self, name: str) -> Any:
        """The attribute ``name`` (there are no wrappers)."""
        return getattr(self, name)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets this environment only; returns its observation and an empty info."""
        observations = self._owner._reset_envs([self.index], [seed], [options or {}])
        return observations[0], {}

    def render(self) -> np.ndarray | None:
        """This environment's frame (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        return render.draw(self._owner._observations[self.index], self.observation_names)

    def step(self, action: np.ndarray) -> Any:
        """Not available: a batch steps together."""
        raise NotImplementedError(
            "a StanceVecEnv environment cannot step alone (its batch steps together): "
            "call step() on the VecEnv with actions for every environment"
        )


class StanceVecEnv(VecEnv):
    """``num_envs`` hoppers or bipeds for SB3. ``seed``: env ``i`` starts from ``seed + i``
    (``None``: a base seed from OS entropy); ``addresses``: servers to spread over (default:
    one local server); ``render_mode``: ``None`` or ``"rgb_array"``; other keywords as
    :func:`stance.config.make_config`."""

    def __init__(
        self,
        num_envs: int,
        robot: str = "hopper",
        seed: int | None = None,
        addresses: Sequence[str] | None = None,
        render_mode: str | None = None,
        clients: Sequence[Client] | None = None,
        **config: Any,
    ) -> None:
        render.check_render_mode(render_mode)
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)):
            raise ValueError(f"num_envs must be an integer, got {num_envs!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        num_envs = int(num_envs)
        if seed is not None:
            seed = checked_seed(seed)
        if clients is None:
            clients = [Client(a) for a in addresses] if addresses else [Client()]
        sizes = _split(num_envs, len(clients))
        if 0 in sizes:
            raise ValueError(f"num_envs={num_envs} environments cannot span {len(clients)} servers")
        env_config = make_config(**config)
        base_seed = entropy_seed() if seed is None else seed
        self._offsets = np.cumsum([0, *sizes])
        self.batches = [
            Batch(robot, size, env_config, seed=base_seed + int(start), client=client)
            for size, start, client in zip(sizes, self._offsets[:-1], clients, strict=True)
        ]
        info = self.batches[0].info()
        observation_space, action_space = spaces(info)
        self.observation_names = list(info.observation.entry_names)
        self.step_dt = info.step_dt
        self.render_mode = render_mode
        self.observation_space, self.action_space = observation_space, action_space
        registered = gym.spec(_IDS[robot])
        # As gym.make records it: render_mode is always among the keywords.
        kwargs = {**registered.kwargs, "robot": robot, **config, "render_mode": render_mode}
        # As gym.make's env reports it: the server's truncation as the time limit.
        spec = dataclasses.replace(
            registered, kwargs=kwargs, max_episode_steps=episode_steps_of(env_config, info)
        )
        self.envs = [SubEnv(self, i, spec) for i in range(num_envs)]
        super().__init__(num_envs, observation_space, action_space)
        self.metadata = self.envs[0].metadata  # type: ignore[assignment]
        if seed is not None:
            self.seed(seed)
        self._actions = np.zeros((num_envs, *action_space.shape), dtype=np.float32)
        self._observations = np.zeros((num_envs, *observation_space.shape), dtype=np.float32)
        self._pool = (
            ThreadPoolExecutor(max_workers=len(self.batches)) if len(self.batches) > 1 else None
        )
        self.use_baseline = False
        self.last_actions: np.ndarray | None = None

    def _each(self, work: Callable[[Batch, slice], Any]) -> list[Any]:
        """``work(batch, rows)`` for every batch, concurrently across servers."""
        jobs = [
            (b, slice(int(s), int(e)))
            for b, s, e in zip(self.batches, self._offsets[:-1], self._offsets[1:], strict=True)
        ]
        if self._pool is None:
            return [work(b, rows) for b, rows in jobs]
        return list(self._pool.map(lambda job: work(*job), jobs))

    def _reset_envs(
        self,
        indices: Sequence[int],
        seeds: Sequence[int | None],
        options: Sequence[dict[str, Any]],
    ) -> np.ndarray:
        """Resets environments ``indices`` (env ``indices[k]`` with ``seeds[k]`` and
        ``options[k]``) as their ``reset(seed=, options=)`` would; returns their observations.
        Environments that share the kind of reset (seeded or not, commanded or not) are reset
        in one call per batch."""
        for options_k in options:
            checked_reset_options(options_k, {"command"})
        seed_of = dict(zip(indices, seeds, strict=True))
        command_of = {
            i: checked_command(o["command"], f"options[{i}]['command']")
            for i, o in zip(indices, options, strict=True)
            if o.get("command") is not None
        }
        for i, s in seed_of.items():
            if s is not None:
                self.envs[i].np_random, _ = seeding.np_random(s)
        groups: dict[tuple[bool, bool], list[int]] = {}
        for i in indices:
            groups.setdefault((seed_of[i] is not None, i in command_of), []).append(i)

        def reset_rows(batch: Batch, rows: slice) -> None:
            for (seeded, commanded), members in groups.items():
                local = [i - rows.start for i in members if rows.start <= i < rows.stop]
                if not local:
                    continue
                size = rows.stop - rows.start
                mask = np.zeros(size, dtype=bool)
                mask[local] = True
                every = len(local) == size
                # Ints, checked as the request is built: `seed() + i` may pass 2**64 - 1.
                batch_seeds: list[int] | None = None
                if seeded:
                    batch_seeds = [0] * size
                    for k in local:
                        seed = seed_of[rows.start + k]
                        assert seed is not None  # a seeded group
                        batch_seeds[k] = seed
                # The server validates every command row, so rows outside the mask repeat one.
                batch_commands = None
                if commanded:
                    filler = command_of[rows.start + local[0]]
                    batch_commands = [command_of.get(rows.start + k, filler) for k in range(size)]
                observations = batch.reset(
                    mask=None if every else mask,
                    seeds=batch_seeds,
                    commands=batch_commands,
                )
                self._observations[rows][mask] = observations[mask]

        self._each(reset_rows)
        chosen: np.ndarray = self._observations[list(indices)].copy()
        return chosen

    def reset(self) -> VecEnvObs:
        """Resets every environment with the pending seeds and options (SB3 semantics)."""
        everyone = list(range(self.num_envs))
        self._reset_envs(everyone, self._seeds, self._options)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        observations: np.ndarray = self._observations.copy()
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        """Takes actions ``[num_envs, action_len]`` for the next ``step_wait``."""
        shape = self.action_space.shape or ()
        self._actions = checked_actions(actions, (self.num_envs, *shape))

    def step_wait(self) -> VecEnvStepReturn:
        """Steps every batch; done environments are reset in the same step (SB3's convention)."""

        def step_one(batch: Batch, rows: slice) -> StepResult:
            if self.use_baseline:
                return batch.baseline_step()
            return batch.step(self._actions[rows])

        results = self._each(step_one)
        # One batch (one server): its arrays as they are; several: joined in env order.
        join = (lambda arrays: arrays[0]) if len(results) == 1 else np.concatenate
        obs = join([r.observations for r in results])
        rewards = join([r.rewards for r in results]).astype(np.float32)
        terminated = join([r.terminated for r in results])
        truncated = join([r.truncated for r in results])
        dones = terminated | truncated
        if self.use_baseline:
            self.last_actions = join([r.actions for r in results if r.actions is not None])
        # Per-env dicts from whole-batch numpy results (one conversion per field, not per env).
        energy_in = join([r.energy_in for r in results]).sum(axis=1).tolist()
        energy_out = join([r.energy_out for r in results]).sum(axis=1).tolist()
        diverged = join([r.diverged for r in results]).tolist()
        cut = (truncated & ~terminated).tolist()
        infos: list[dict[str, Any]] = [
            {"energy_in": e_in, "energy_out": e_out, "diverged": d, "TimeLimit.truncated": t}
            for e_in, e_out, d, t in zip(energy_in, energy_out, diverged, cut, strict=True)
        ]
        for name in results[0].terms:
            column = join([r.terms[name] for r in results]).tolist()
            for info, value in zip(infos, column, strict=True):
                info[name] = value
        for batch_index, r in enumerate(results):
            start = int(self._offsets[batch_index])
            ended = r.terminated | r.truncated
            for i in np.flatnonzero(ended).tolist():
                assert r.final_observations is not None
                info = infos[start + i]
                if i in r.final_stats:
                    info["episode_stats"] = stats_dict(r.final_stats[i])
                info["terminal_observation"] = r.final_observations[i].copy()
                self.reset_infos[start + i] = {}
        self._observations = obs.copy()  # the views of one batch's answer are read-only
        return obs.copy(), rewards, dones, infos

    def close(self) -> None:
        """Frees the server-side batches."""
        for batch in self.batches:
            batch.close()
        if self._pool is not None:
            self._pool.shutdown()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Every environment's frame (``render_mode="rgb_array"``), else ``None`` each."""
        if self.render_mode != "rgb_array":
            import warnings

            warnings.warn(
                f"The render mode is {self.render_mode}, but this method assumes it is "
                "`rgb_array` to obtain images.",
                stacklevel=2,
            )
            return [None for _ in self.envs]
        return [env.render() for env in self.envs]

    def _get_target_envs(self, indices: VecEnvIndices) -> list[SubEnv]:
        return [self.envs[i] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute ``attr_name`` of each sub-environment view in ``indices``."""
        return [env.get_wrapper_attr(attr_name) for env in self._get_target_envs(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Sets attribute ``attr_name`` on each sub-environment view in ``indices``."""
        for env in self._get_target_envs(indices):
            setattr(env, attr_name, value)

    def env_method(
        self, method_name: str, *args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        """Calls method ``method_name`` of each sub-environment view in ``indices``."""
        return [
            env.get_wrapper_attr(method_name)(*args, **kwargs)
            for env in self._get_target_envs(indices)
        ]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """Per environment, as ``DummyVecEnv`` answers for ``gym.make``'s envs: ``True`` for
        the wrappers ``gym.make`` applies (``OrderEnforcing``, ``PassiveEnvChecker``) and
        their bases, whose behaviour the batch has (a batch is reset before its first step,
        the spaces are the published ones); ``False`` for any other (e.g. ``Monitor``, and
        ``TimeLimit``: the server truncates at ``episode_steps``)."""
        applied = any(issubclass(w, wrapper_class) for w in _GYM_MAKE_WRAPPERS)
        return [applied for _ in self._get_target_envs(indices)]
