"""A native stable-baselines3 ``VecEnv`` on one or more servers.

The environments run in server batches in same-step autoreset mode, which is SB3's
convention: a done environment is reset in the same step, ``infos[i]["terminal_observation"]``
holds its last observation and ``infos[i]["TimeLimit.truncated"]`` says it was cut by the time
limit. ``seed()`` and ``set_options()`` apply at the next ``reset()``; the one option is
``{"command": (speed, height)}`` (for every environment or none).

With several addresses the environments are split across the servers (contiguously, env
``i`` keeps seed ``seed + i``) and the batches are stepped concurrently, so the results are
those of one server with the same seeds.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

from stance import render
from stance.batch import Batch, StepResult, entropy_seed, make_config, stats_dict
from stance.client import Client
from stance.envs import checked_actions, spaces


def _split(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


class StanceVecEnv(VecEnv):
    """``num_envs`` hoppers or bipeds for SB3. ``seed``: env ``i`` starts from ``seed + i``
    (``None``: a base seed from OS entropy); ``addresses``: servers to spread over (default:
    one local server); other keywords as :func:`stance.batch.make_config`."""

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
        if clients is None:
            clients = [Client(a) for a in addresses] if addresses else [Client()]
        sizes = _split(num_envs, len(clients))
        if 0 in sizes:
            raise ValueError(f"{num_envs} environments cannot span {len(clients)} servers")
        env_config = make_config(**config)
        if seed is None:
            seed = entropy_seed()  # unseeded: random, as DummyVecEnv of fresh gymnasium envs
        self._offsets = np.cumsum([0, *sizes])
        self.batches = [
            Batch(robot, size, env_config, seed=seed + int(start), client=client)
            for size, start, client in zip(sizes, self._offsets[:-1], clients, strict=True)
        ]
        info = self.batches[0].info()
        observation_space, action_space = spaces(info)
        self.observation_names = list(info.observation.entry_names)
        self.step_dt = info.step_dt
        self.render_mode = render_mode
        super().__init__(num_envs, observation_space, action_space)
        self._seed = seed
        self._pending_seed: int | None = seed
        self._actions = np.zeros((num_envs, *action_space.shape), dtype=np.float32)
        self._observations = np.zeros((num_envs, *observation_space.shape), dtype=np.float32)
        self._pool = (
            ThreadPoolExecutor(max_workers=len(self.batches)) if len(self.batches) > 1 else None
        )
        self.use_baseline = False
        self.last_actions: np.ndarray | None = None

    def _each(self, work: Any) -> list[Any]:
        """``work(batch, rows)`` for every batch, concurrently across servers."""
        jobs = [
            (b, slice(int(s), int(e)))
            for b, s, e in zip(self.batches, self._offsets[:-1], self._offsets[1:], strict=True)
        ]
        if self._pool is None:
            return [work(b, rows) for b, rows in jobs]
        return list(self._pool.map(lambda job: work(*job), jobs))

    def reset(self) -> VecEnvObs:
        seed = self._pending_seed
        self._pending_seed = None
        commands = [options.get("command") for options in self._options]
        if any(c is not None for c in commands) and any(c is None for c in commands):
            raise ValueError("set_options: give a 'command' for every environment or for none")
        self._reset_options()

        def reset_one(batch: Batch, rows: slice) -> np.ndarray:
            seeds = None if seed is None else [seed + i for i in range(rows.start, rows.stop)]
            given = commands[rows] if commands[0] is not None else None
            return batch.reset(seeds=seeds, commands=given)

        self._observations = np.concatenate(self._each(reset_one)).copy()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._observations.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = checked_actions(actions, (self.num_envs, *self.action_space.shape))

    def step_wait(self) -> VecEnvStepReturn:
        def step_one(batch: Batch, rows: slice) -> StepResult:
            if self.use_baseline:
                return batch.baseline_step()
            return batch.step(self._actions[rows])

        results = self._each(step_one)
        obs = np.concatenate([r.observations for r in results]).copy()
        rewards = np.concatenate([r.rewards for r in results]).astype(np.float32)
        terminated = np.concatenate([r.terminated for r in results])
        truncated = np.concatenate([r.truncated for r in results])
        dones = terminated | truncated
        if self.use_baseline:
            self.last_actions = np.concatenate(
                [r.actions for r in results if r.actions is not None]
            )
        # Per-env dicts from whole-batch numpy results (one conversion per field, not per env).
        energy_in = np.concatenate([r.energy_in for r in results]).sum(axis=1).tolist()
        energy_out = np.concatenate([r.energy_out for r in results]).sum(axis=1).tolist()
        diverged = np.concatenate([r.diverged for r in results]).tolist()
        infos: list[dict[str, Any]] = [
            {"energy_in": e_in, "energy_out": e_out, "diverged": d}
            for e_in, e_out, d in zip(energy_in, energy_out, diverged, strict=True)
        ]
        for batch_index, r in enumerate(results):
            start = int(self._offsets[batch_index])
            ended = r.terminated | r.truncated
            for i in np.flatnonzero(ended).tolist():
                assert r.final_observations is not None
                info = infos[start + i]
                info["terminal_observation"] = r.final_observations[i].copy()
                info["TimeLimit.truncated"] = bool(r.truncated[i] and not r.terminated[i])
                if i in r.final_stats:
                    info["episode_stats"] = stats_dict(r.final_stats[i])
        self._observations = obs
        return obs.copy(), rewards, dones, infos

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seeds env ``i`` with ``seed + i`` at the next reset."""
        if seed is None:
            return [None] * self.num_envs
        self._pending_seed = seed
        return [seed + i for i in range(self.num_envs)]

    def close(self) -> None:
        for batch in self.batches:
            batch.close()
        if self._pool is not None:
            self._pool.shutdown()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [render.draw(o, self.observation_names) for o in self._observations]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        frames = self.get_images()
        return np.concatenate([f for f in frames if f is not None], axis=1) if frames else None

    def _indices(self, indices: VecEnvIndices) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*args, **kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]
