"""A server-side batch of environments, and the configuration keywords users pass.

Everything above this module (gymnasium envs, the SB3 VecEnv, the Raibert baseline) goes
through :class:`Batch`, so there is one code path to the service.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np

from stance.client import Client, StanceError, from_numpy, shared_client, to_numpy
from stance.v1 import stance_pb2 as pb

ROBOTS = {"hopper": pb.ROBOT_HOPPER, "biped": pb.ROBOT_BIPED}
AUTORESET = {
    "next-step": pb.AUTORESET_MODE_NEXT_STEP,
    "same-step": pb.AUTORESET_MODE_SAME_STEP,
    "disabled": pb.AUTORESET_MODE_DISABLED,
}
_GROUNDS = {
    "experiment-1": pb.GROUND_PRESET_EXPERIMENT_1,
    "experiment-2": pb.GROUND_PRESET_EXPERIMENT_2,
}
_ACTUATION = {"dc-motor": pb.ACTUATION_MODE_DC_MOTOR, "ideal": pb.ACTUATION_MODE_IDEAL}
_LEG_CONFIGURATIONS = {1: pb.LEG_CONFIGURATION_SERIES, 2: pb.LEG_CONFIGURATION_SERIES_PARALLEL}
_TASK_FIELDS = (
    "healthy_bonus",
    "energy_weight",
    "tracking_weight",
    "episode_steps",
    "reset_height",
    "reset_speed",
    "reset_noise",
    "max_pitch",
)
_RANDOMIZATION_FIELDS = ("ground_stiffness", "ground_friction", "mass", "motor_resistance")


def entropy_seed() -> int:
    """A seed drawn from OS entropy (as gymnasium's ``np_random`` does without a seed), below
    2**62 so that ``seed + i`` stays a valid uint64 for every environment of a batch."""
    return int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> np.uint64(2))


def _range(value: float | Sequence[float]) -> pb.Range:
    if isinstance(value, (int, float)):
        return pb.Range(low=float(value), high=float(value))
    low, high = value
    return pb.Range(low=float(low), high=float(high))


def _set_field(message: Any, name: str, value: Any) -> None:
    """Sets a numeric config field, naming it when the value does not fit its type."""
    descriptor = message.DESCRIPTOR.fields_by_name[name]
    integral = descriptor.cpp_type in (
        descriptor.CPPTYPE_UINT32,
        descriptor.CPPTYPE_UINT64,
        descriptor.CPPTYPE_INT32,
        descriptor.CPPTYPE_INT64,
    )
    try:
        if integral:
            if isinstance(value, bool) or int(value) != value:
                raise TypeError("not an integer")
            setattr(message, name, int(value))
        else:
            setattr(message, name, float(value))
    except (TypeError, ValueError) as error:
        kind = "a non-negative integer" if integral else "a number"
        raise ValueError(f"{name} must be {kind} in range, got {value!r} ({error})") from None


def make_config(
    ground: str = "experiment-1",
    leg_configuration: int = 1,
    actuation: str = "dc-motor",
    speed: float | Sequence[float] | None = None,
    height: float | Sequence[float] | None = None,
    randomization: dict[str, float | Sequence[float]] | None = None,
    **task: float,
) -> pb.EnvConfig:
    """The service configuration for keyword arguments (those of ``gymnasium.make``).

    ``ground``: ``experiment-1`` or ``experiment-2``; ``leg_configuration``: 1 or 2;
    ``actuation``: ``dc-motor`` or ``ideal``; ``speed``/``height``: commanded forward speed
    (m/s) and apex height (m), a value or a ``(low, high)`` range sampled per episode;
    ``randomization``: factor ranges for ``ground_stiffness``, ``ground_friction``,
    ``mass``, ``motor_resistance``; any of the task fields ``healthy_bonus``,
    ``energy_weight``, ``tracking_weight``, ``episode_steps``, ``reset_height``,
    ``reset_speed``, ``reset_noise``, ``max_pitch``. Unknown names raise ``TypeError``.
    """
    if ground not in _GROUNDS:
        raise ValueError(f"ground must be one of {sorted(_GROUNDS)}, got {ground!r}")
    if actuation not in _ACTUATION:
        raise ValueError(f"actuation must be one of {sorted(_ACTUATION)}, got {actuation!r}")
    if leg_configuration not in _LEG_CONFIGURATIONS:
        raise ValueError(f"leg_configuration must be 1 or 2, got {leg_configuration!r}")
    unknown = set(task) - set(_TASK_FIELDS)
    if unknown:
        raise TypeError(f"unknown configuration keywords {sorted(unknown)}")
    config = pb.EnvConfig(
        actuation=_ACTUATION[actuation],
        leg_configuration=_LEG_CONFIGURATIONS[leg_configuration],
        ground=pb.Ground(preset=_GROUNDS[ground]),
    )
    for name, value in task.items():
        _set_field(config.task, name, value)
    if speed is not None:
        config.task.speed_command.CopyFrom(_range(speed))
    if height is not None:
        config.task.height_command.CopyFrom(_range(height))
    for name, value in (randomization or {}).items():
        if name not in _RANDOMIZATION_FIELDS:
            raise TypeError(f"unknown randomization {name!r}; known: {_RANDOMIZATION_FIELDS}")
        getattr(config.randomization, name).CopyFrom(_range(value))
    return config


@dataclass
class StepResult:
    """One step of a batch, as numpy arrays (observations float32 ``[n, obs]``)."""

    observations: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    diverged: np.ndarray
    autoreset: np.ndarray
    energy_in: np.ndarray
    energy_out: np.ndarray
    final_observations: np.ndarray | None
    final_stats: dict[int, pb.EpisodeStats] = field(default_factory=dict)
    actions: np.ndarray | None = None

    @staticmethod
    def from_proto(result: pb.StepResult, actions: pb.Tensor | None = None) -> StepResult:
        final = (
            to_numpy(result.final_observations) if result.HasField("final_observations") else None
        )
        return StepResult(
            observations=to_numpy(result.observations),
            rewards=to_numpy(result.rewards),
            terminated=to_numpy(result.terminated),
            truncated=to_numpy(result.truncated),
            diverged=to_numpy(result.diverged),
            autoreset=to_numpy(result.autoreset),
            energy_in=to_numpy(result.energy_in),
            energy_out=to_numpy(result.energy_out),
            final_observations=final,
            final_stats={s.env_index: s.last_finished for s in result.final_stats},
            actions=None if actions is None else to_numpy(actions),
        )


def _defined(message: Any, name: str, defined: bool) -> float:
    """``message.name``, or NaN where it is undefined: unset (a field with presence), not
    finite, or ``defined`` is false (the quantity has no meaning for this episode)."""
    field = message.DESCRIPTOR.fields_by_name[name]
    if field.has_presence and not message.HasField(name):
        return math.nan
    value = float(getattr(message, name))
    return value if defined and math.isfinite(value) else math.nan


def stats_dict(stats: pb.EpisodeStats) -> dict[str, Any]:
    """Episode statistics as a plain dict (for ``info``). Cost of transport and specific
    resistance are NaN when the distance is <= 0, efficiencies when no input energy flowed
    (the quantity is undefined, not 0) or in ideal actuation (it does not apply), as the
    server's ``*_defined`` flags say."""
    forward = stats.distance > 0.0 and stats.per_distance_defined
    return {
        "return": stats.episode_return,
        "length": stats.length,
        "distance": stats.distance,
        "energy_in": stats.energy_in,
        "energy_out": stats.energy_out,
        "cost_of_transport": _defined(stats, "cost_of_transport", forward),
        "specific_resistance": _defined(stats, "specific_resistance", forward),
        "efficiency": _defined(
            stats, "efficiency", stats.energy_in > 0.0 and stats.efficiency_defined
        ),
        "ledger_closure": stats.ledger_closure,
        "motors": {
            m.motor: {
                "input": m.input,
                "output": m.output,
                "efficiency": _defined(m, "efficiency", m.input > 0.0 and m.efficiency_defined),
            }
            for m in stats.motors
        },
    }


class Batch:
    """``num_envs`` environments of one robot on one server, created on first use.

    ``seed``: environment ``i`` starts from ``seed + i``; ``None`` draws the base seed from
    OS entropy, so unseeded batches differ (and a seeded one repeats exactly). Picklable: the
    server-side batch is created in the process that first steps it, with the same seed.
    """

    def __init__(
        self,
        robot: str,
        num_envs: int,
        config: pb.EnvConfig | None = None,
        seed: int | None = None,
        autoreset: str = "same-step",
        client: Client | None = None,
    ) -> None:
        if robot not in ROBOTS:
            raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {robot!r}")
        if autoreset not in AUTORESET:
            raise ValueError(f"autoreset must be one of {sorted(AUTORESET)}, got {autoreset!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)):
            raise TypeError(f"num_envs must be an int, got {num_envs!r}")
        if not 1 <= num_envs < 2**32:
            raise ValueError(f"num_envs must be >= 1 (and below 2**32), got {num_envs}")
        if seed is not None and not 0 <= seed < 2**64:
            raise ValueError(f"seed must be in [0, 2**64), got {seed}")
        self.robot = robot
        self.num_envs = num_envs
        self.config = config or pb.EnvConfig()
        self.seed = entropy_seed() if seed is None else seed
        self.autoreset = autoreset
        self._client = client
        self._id: str | None = None
        self.spec: pb.RobotInfo | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_id"] = None
        state["config"] = self.config.SerializeToString()
        state["spec"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        config = pb.EnvConfig()
        config.ParseFromString(state["config"])
        state["config"] = config
        self.__dict__.update(state)

    @property
    def client(self) -> Client:
        if self._client is None:
            self._client = shared_client()
        return self._client

    @property
    def batch_id(self) -> str:
        if self._id is None:
            reply = self.client.call(
                "CreateBatch",
                pb.CreateBatchRequest(
                    robot=ROBOTS[self.robot],
                    num_envs=self.num_envs,
                    config=self.config,
                    seed=self.seed,
                    autoreset_mode=AUTORESET[self.autoreset],
                ),
            )
            self._id = reply.batch_id
            self.spec = reply.spec
        return self._id

    def info(self) -> pb.RobotInfo:
        """Specs, timing and the full configuration of this batch."""
        _ = self.batch_id
        assert self.spec is not None
        return self.spec

    def _call(self, method: str, request: Any) -> Any:
        """Calls ``method`` on this batch; an expired batch is named as such."""
        try:
            return self.client.call(method, request)
        except StanceError as error:
            if error.code == grpc.StatusCode.NOT_FOUND and self._id is not None:
                self._id = None
                raise StanceError(
                    error.code,
                    f"{error.message}: the server at {self.client.address} closed this batch "
                    "(idle longer than its --idle-timeout, or the server restarted); "
                    "reset() starts a new one",
                ) from None
            raise

    def reset(
        self,
        mask: np.ndarray | None = None,
        seeds: Sequence[int] | None = None,
        commands: Sequence[tuple[float, float]] | None = None,
    ) -> np.ndarray:
        """Starts new episodes (all, or where ``mask``); returns observations ``[n, obs]``.

        A batch the server has closed (expired after idling) is created anew first."""
        try:
            return self._reset(mask, seeds, commands)
        except StanceError as error:
            if error.code != grpc.StatusCode.NOT_FOUND:
                raise
            return self._reset(mask, seeds, commands)  # _call forgot the old id

    def _reset(
        self,
        mask: np.ndarray | None,
        seeds: Sequence[int] | None,
        commands: Sequence[tuple[float, float]] | None,
    ) -> np.ndarray:
        request = pb.ResetRequest(batch_id=self.batch_id)
        if mask is not None:
            request.mask.CopyFrom(from_numpy(np.asarray(mask, dtype=bool), "?"))
        if seeds is not None:
            request.seeds.CopyFrom(from_numpy(np.asarray(seeds, dtype=np.uint64), "<u8"))
        for speed, height in commands or ():
            request.commands.add(speed=speed, height=height)
        return to_numpy(self._call("Reset", request).observations)

    def step(self, actions: np.ndarray) -> StepResult:
        """Steps every environment with float32 actions ``[n, action_len]`` in [-1, 1]."""
        request = pb.StepRequest(batch_id=self.batch_id, actions=from_numpy(actions, "<f4"))
        return StepResult.from_proto(self._call("Step", request).result)

    def baseline_step(
        self,
        mask: np.ndarray | None = None,
        actions: np.ndarray | None = None,
        residual: bool = False,
    ) -> StepResult:
        """Steps with the server's Raibert controller (all envs, or where ``mask``)."""
        request = pb.BaselineStepRequest(batch_id=self.batch_id, residual=residual)
        if mask is not None:
            request.mask.CopyFrom(from_numpy(np.asarray(mask, dtype=bool), "?"))
        if actions is not None:
            request.actions.CopyFrom(from_numpy(actions, "<f4"))
        reply = self._call("BaselineStep", request)
        return StepResult.from_proto(reply.result, reply.actions)

    def stats(self) -> list[pb.EnvEpisodeStats]:
        """Current and last finished episode statistics of every environment."""
        reply = self._call("GetEpisodeStats", pb.GetEpisodeStatsRequest(batch_id=self.batch_id))
        return list(reply.stats)

    def snapshot(self, index: int) -> bytes:
        """The exact state of environment ``index``."""
        request = pb.SnapshotRequest(batch_id=self.batch_id, env_index=index)
        return bytes(self._call("Snapshot", request).state)

    def restore(self, index: int, state: bytes) -> np.ndarray:
        """Restores environment ``index``; returns its observation."""
        request = pb.RestoreRequest(batch_id=self.batch_id, env_index=index, state=state)
        return to_numpy(self._call("Restore", request).observation)

    def close(self) -> None:
        """Frees the server-side batch (idempotent)."""
        if self._id is not None and self._client is not None:
            try:
                self._client.call("CloseBatch", pb.CloseBatchRequest(batch_id=self._id))
            except Exception:  # noqa: BLE001 - the server may already be gone at exit
                pass
        self._id = None
