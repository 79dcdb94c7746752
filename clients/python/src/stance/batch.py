"""A server-side batch of environments (configured by :func:`stance.config.make_config`).

Everything above this module (gymnasium envs, the SB3 VecEnv, the Raibert baseline) goes
through :class:`Batch`, so there is one code path to the service.
"""

from __future__ import annotations

import math
import os
import struct
import warnings
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import grpc
import numpy as np

from stance.client import (
    Client,
    StanceError,
    StepStream,
    from_numpy,
    shared_client,
    to_numpy,
)
from stance.config import AUTORESET, ROBOTS, is_number, make_config
from stance.v1 import stance_pb2 as pb

__all__ = [
    "INFO_TERMS",
    "REWARD_TERMS",
    "Batch",
    "DivergenceWarning",
    "StepResult",
    "divergence_name",
    "entropy_seed",
    "make_config",
    "stats_dict",
]


def checked_seed(seed: Any, name: str = "seed") -> int:
    """``seed`` as an int, or a ``ValueError`` naming ``name`` when it is not an integer in
    [0, 2**64) (the uint64 a request carries; numpy raised ``OverflowError``)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"{name} must be integers in [0, 2**64), got {seed!r}")
    if not 0 <= int(seed) < 2**64:
        raise ValueError(f"{name} must lie in [0, 2**64), got {seed}")
    return int(seed)


def seed_array(seeds: Sequence[int]) -> np.ndarray:
    """``seeds`` as the uint64 array a ``Reset`` carries, each checked (:func:`checked_seed`)."""
    return np.asarray([checked_seed(s, "seeds") for s in seeds], dtype=np.uint64)


def checked_command(command: Any, name: str = "command") -> tuple[float, float]:
    """A reset's ``(speed, height)`` from a pair or a ``{"speed": ..., "height": ...}`` dict,
    or a ``ValueError`` naming ``name`` (the server then holds both to the published
    ``task.speed_command``/``task.height_command`` ranges)."""
    if isinstance(command, Mapping):
        unknown = sorted(set(command) - {"speed", "height"})
        if unknown or len(command) != 2:
            raise ValueError(
                f"{name} must give both 'speed' and 'height' and nothing else, got {command!r}"
            )
        pair: Any = (command["speed"], command["height"])
    else:
        pair = command
    if isinstance(pair, (str, bytes)):
        raise ValueError(f"{name} must be (speed, height) in (m/s, m), got {command!r}")
    try:
        speed, height = pair
        values = (_number(speed), _number(height))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (speed, height) in (m/s, m), got {command!r}") from None
    return values


def _number(value: Any) -> float:
    """``value`` as a float when it is a real number (not a bool or a string)."""
    if not is_number(value):
        raise TypeError(f"not a number: {value!r}")
    return float(value)


def entropy_seed() -> int:
    """A seed drawn from OS entropy (as gymnasium's ``np_random`` does without a seed), below
    2**62 so that ``seed + i`` stays a valid uint64 for every environment of a batch."""
    return int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> np.uint64(2))


REWARD_TERMS = (
    "reward_survive",
    "reward_forward",
    "reward_ctrl",
    "reward_tracking",
    "reward_height",
    "reward_attitude",
    "reward_fall",
)
"""The terms of the reward, as they add up to it (see the README's "Reward"), named as
Gymnasium's Hopper-v5 names its info entries; each a per-step ``info`` entry, beside
``x_position``."""

INFO_TERMS = (*REWARD_TERMS, "x_position")
"""The per-step ``info`` entries a step result carries beside the energies: the reward's
terms and ``x_position``, in the order of their ``StepResult`` fields (and of a raw answer's
float64 columns after ``rewards``)."""


@dataclass
class StepResult:
    """One step of a batch, as numpy arrays (observations float32 ``[n, obs]``); ``terms``
    holds the reward's terms and ``x_position`` (float64 ``[n]`` each)."""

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
    terms: dict[str, np.ndarray] = field(default_factory=dict)

    @staticmethod
    def from_proto(result: pb.StepResult, actions: pb.Tensor | None = None) -> StepResult:
        """The step result of a ``StepResult`` message (arrays view its bytes)."""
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
            terms={
                name: to_numpy(getattr(result, name))
                for name in INFO_TERMS
                if result.HasField(name)
            },
        )

    @staticmethod
    def from_raw(body: bytes) -> StepResult:
        """The step result of a :data:`stance.frames.STEP_RAW` answer (arrays view its
        bytes): a header, then every array at a fixed offset, then a ``StepResult`` message
        holding only the ended episodes' statistics (``server/src/raw_step.rs``)."""
        layout = RawLayout.of(body)
        n, d, motors = layout.num_envs, layout.obs_len, layout.motors
        floats = np.frombuffer(body, "<f8", (RAW_COLUMNS + 2 * motors) * n, RAW_HEADER.size)
        columns = floats[: RAW_COLUMNS * n].reshape(RAW_COLUMNS, n)
        energy = floats[RAW_COLUMNS * n :].reshape(2, n, motors)
        rows = 2 if layout.has_final else 1
        observations = np.frombuffer(body, "<f4", rows * n * d, layout.observations)
        observations = observations.reshape(rows, n, d)
        bits = np.frombuffer(body, np.bool_, 4 * n, layout.flags).reshape(4, n)
        final_stats: dict[int, pb.EpisodeStats] = {}
        if layout.stats < len(body):
            stats = pb.StepResult.FromString(body[layout.stats :]).final_stats
            final_stats = {s.env_index: s.last_finished for s in stats}
        return StepResult(
            observations=observations[0],
            rewards=columns[0],
            terminated=bits[0],
            truncated=bits[1],
            diverged=bits[2],
            autoreset=bits[3],
            energy_in=energy[0],
            energy_out=energy[1],
            final_observations=observations[1] if layout.has_final else None,
            final_stats=final_stats,
            terms=dict(zip(INFO_TERMS, columns[1:], strict=True)),
        )


RAW_HEADER = struct.Struct("<IIIIQ")
"""A raw step answer's header: ``num_envs``, ``obs_len``, ``motors``, flags, ``step_index``."""
RAW_COLUMNS = 1 + len(INFO_TERMS)
"""A raw step answer's float64 columns of ``num_envs`` each: ``rewards``, then
:data:`INFO_TERMS`."""
RAW_FINAL_OBSERVATIONS = 1
"""The header flag bit saying a raw step answer holds final observations."""


class RawLayout(NamedTuple):
    """Where a raw step answer's sections are (``server/src/raw_step.rs``): its header's
    sizes and the byte offsets of the sections after the float64 ones, which start right
    after the header."""

    num_envs: int
    obs_len: int
    motors: int
    has_final: bool
    observations: int
    flags: int
    stats: int

    @staticmethod
    def of(body: bytes) -> RawLayout:
        """The layout of ``body``, read from its header."""
        n, d, motors, flags, _step_index = RAW_HEADER.unpack_from(body)
        has_final = bool(flags & RAW_FINAL_OBSERVATIONS)
        observations = RAW_HEADER.size + 8 * (RAW_COLUMNS + 2 * motors) * n
        flag_bytes = observations + 4 * (2 if has_final else 1) * n * d
        return RawLayout(n, d, motors, has_final, observations, flag_bytes, flag_bytes + 4 * n)


def _defined(message: Any, name: str, defined: bool) -> float:
    """``message.name``, or NaN where it is undefined: unset (a field with presence), not
    finite, or ``defined`` is false (the quantity has no meaning for this episode)."""
    field = message.DESCRIPTOR.fields_by_name[name]
    if field.has_presence and not message.HasField(name):
        return math.nan
    value = float(getattr(message, name))
    return value if defined and math.isfinite(value) else math.nan


_SUBSTEP_ADVICE = (
    "A stiff parameter at too coarse a substep does this, most often: a smaller "
    "timing.substep (or a softer value) keeps it stable"
)

_DIVERGENCE_ADVICE = {
    "state": f"the state stopped being finite or left its bound. {_SUBSTEP_ADVICE}",
    "statistics": "the return or an energy statistic would have left its bound",
    "stop_overrun": (
        "a joint was driven through its soft stop: more actuator force or load than the stop "
        "holds. A lower mechanics.supply_voltage, mechanics.ideal_leg_force or "
        "mechanics.ideal_hip_torque, or a lighter body, weaker gravity or lower "
        "task.reset_height, keeps it within"
    ),
}


def divergence_name(value: int) -> str | None:
    """Why an episode diverged (``EpisodeStats.divergence``) as a short name: ``None`` for
    one that did not, else ``"state"``, ``"statistics"``, ``"stop_overrun"`` or
    ``"returned_<sink>"`` (the energy ledger's sink that returned energy it never absorbed:
    ``returned_ground_normal``, ``returned_friction``, ``returned_leg_damper``, ...)."""
    if value == pb.DIVERGENCE_UNSPECIFIED:
        return None
    try:
        name = pb.Divergence.Name(value)
    except ValueError:  # a newer server's cause
        return f"unknown_{value}"
    return name.removeprefix("DIVERGENCE_").lower()


class DivergenceWarning(RuntimeWarning):
    """An episode ended diverged (``info["episode_stats"]["divergence"]`` says why): shown
    once per cause and call site; ``warnings.simplefilter("ignore", DivergenceWarning)``
    silences it, ``"error"`` makes it raise where the episode's statistics are read."""


def _warn_divergence(name: str) -> None:
    """Tells the user once per cause (Python's default warning filter) why episodes end
    diverged, and what keeps them from it; ``info["diverged"]`` alone says neither."""
    sink = name.removeprefix("returned_")
    returned = f"the {sink} sink returned energy it never absorbed. {_SUBSTEP_ADVICE}"
    warnings.warn(
        f"a Stance episode diverged ({name}): {_DIVERGENCE_ADVICE.get(name, returned)}; "
        "see the README's 'Divergence'.",
        DivergenceWarning,
        stacklevel=3,
    )


def stats_dict(stats: pb.EpisodeStats) -> dict[str, Any]:
    """Episode statistics as a plain dict (for ``info``). Undefined figures are NaN, not 0:
    cost of transport and specific resistance when the robot moved less than 1 cm either
    way (it stood, hopped in place or drifted), efficiencies in ideal actuation (not
    applicable) or when no input energy flowed. The server decides and marks them
    (``per_distance_defined``, ``efficiency_defined``); the client trusts its marks, so
    the rule lives in one place (``stance_env::task::per_distance``). ``divergence``
    names why the episode ended diverged (:func:`divergence_name`; ``None`` if it did
    not), and such an episode warns (:class:`DivergenceWarning`, once per cause)."""
    divergence = divergence_name(stats.divergence)
    if divergence is not None:
        _warn_divergence(divergence)
    return {
        "return": stats.episode_return,
        "length": stats.length,
        "distance": stats.distance,
        "energy_in": stats.energy_in,
        "energy_out": stats.energy_out,
        "cost_of_transport": _defined(stats, "cost_of_transport", stats.per_distance_defined),
        "specific_resistance": _defined(stats, "specific_resistance", stats.per_distance_defined),
        "efficiency": _defined(stats, "efficiency", stats.efficiency_defined),
        "ledger_closure": stats.ledger_closure,
        "divergence": divergence,
        "motors": {
            m.motor: {
                "input": m.input,
                "output": m.output,
                "efficiency": _defined(m, "efficiency", m.efficiency_defined),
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
        if seed is not None:
            seed = checked_seed(seed)
        if client is not None and not isinstance(client, Client):
            raise TypeError(
                f"client must be a stance.Client, got {client!r}; for an address, pass "
                f"client=stance.Client({client!r})"
                if isinstance(client, str)
                else f"client must be a stance.Client, got {client!r}"
            )
        self.robot = robot
        self.num_envs = num_envs
        self.config = config or pb.EnvConfig()
        self.seed = entropy_seed() if seed is None else seed
        self.autoreset = autoreset
        self._client = client
        self._id: str | None = None
        self._closed = False
        self.spec: pb.RobotInfo | None = None
        self._stream: StepStream | None = None
        self._request_prefix: tuple[tuple[str, tuple[int, ...]], bytes | None] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_id"] = None
        state["config"] = self.config.SerializeToString()
        state["spec"] = None
        state["_stream"] = None
        state["_request_prefix"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        config = pb.EnvConfig()
        config.ParseFromString(state["config"])
        state["config"] = config
        state.setdefault("_request_prefix", None)  # pickled by a version without it
        state.setdefault("_closed", False)
        self.__dict__.update(state)

    @property
    def client(self) -> Client:
        """The client of this batch (a process-wide shared one if none was given)."""
        if self._client is None:
            self._client = shared_client()
        return self._client

    @property
    def batch_id(self) -> str:
        """The server-side batch's id, creating the batch on first use (and in each process
        a batch is unpickled into); after :meth:`close`, a ``FAILED_PRECONDITION``
        :class:`StanceError` instead of a new batch."""
        if self._id is None:
            if self._closed:
                raise StanceError(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    "this batch (or the environment over it) is closed; make a new one",
                )
            reply = self.client.call(
                "CreateBatch",
                pb.CreateBatchRequest(
                    robot=ROBOTS[self.robot],  # type: ignore[arg-type]
                    num_envs=self.num_envs,
                    config=self.config,
                    seed=self.seed,
                    autoreset_mode=AUTORESET[self.autoreset],  # type: ignore[arg-type]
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
        return self._named(lambda: self.client.call(method, request))

    def _named(self, call: Callable[[], Any]) -> Any:
        """``call()``, naming an expired batch as such."""
        try:
            return call()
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
        commands: Sequence[tuple[float, float] | Mapping[str, float]] | None = None,
    ) -> np.ndarray:
        """Starts new episodes (all, or where ``mask``); returns observations ``[n, obs]``.
        ``seeds``: one per environment; ``commands``: one ``(speed, height)`` (or
        ``{"speed": ..., "height": ...}``) per environment of the batch, masked ones
        included (:func:`checked_command`).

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
        commands: Sequence[tuple[float, float] | Mapping[str, float]] | None,
    ) -> np.ndarray:
        request = pb.ResetRequest(batch_id=self.batch_id)
        if mask is not None:
            request.mask.CopyFrom(from_numpy(np.asarray(mask, dtype=bool), "?"))
        if seeds is not None:
            request.seeds.CopyFrom(from_numpy(seed_array(seeds), "<u8"))
        for i, command in enumerate(commands or ()):
            speed, height = checked_command(command, f"commands[{i}]")
            request.commands.add(speed=speed, height=height)
        return to_numpy(self._call("Reset", request).observations)

    def step(self, actions: np.ndarray) -> StepResult:
        """Steps every environment with float32 actions ``[n, action_len]`` in [-1, 1].

        Steps go as ``Step`` frames when the client speaks them (a local server on a Unix
        socket: :mod:`stance.frames`); else over this batch's own ``StepStream`` (one
        message each way, no call setup: about half the time of a unary ``Step`` for one
        environment), or with unary calls when the client has no stream to spare
        (:data:`stance.client.MAX_STEP_STREAMS`). A frame's answer comes in the fixed
        layout of :meth:`StepResult.from_raw` (from a server that has it), read without
        decoding."""
        body = self.step_raw(actions)
        if body is not None:
            if self._stream is not None:  # opened while frames were not yet spoken
                self._close_stream()
            return StepResult.from_raw(body)
        return StepResult.from_proto(self.step_message(actions))

    def step_raw(self, actions: np.ndarray) -> bytes | None:
        """:meth:`step` as a raw frame: the answer's bytes (:meth:`StepResult.from_raw`), or
        ``None`` when the client cannot send one: not on frames, an older server, or no
        frames connection to be had (all busy, or connecting failed; the call then goes
        over gRPC)."""
        if not self.client.frames_due:
            return None
        request = self._encoded_step_request(actions)
        body: bytes | None = self._named(lambda: self.client.step_raw(request))
        return body

    def _encoded_step_request(self, actions: np.ndarray) -> bytes:
        """The encoded ``StepRequest`` of ``actions``: the bytes before the actions' data
        (the id, the tensor's dtype and shape) are encoded once per batch and shape, since
        the data is the last field of the last field (checked on a request of a sentinel
        value)."""
        converted = np.ascontiguousarray(actions, dtype="<f4")
        key = (self.batch_id, converted.shape)
        if self._request_prefix is None or self._request_prefix[0] != key:
            sentinel = np.full_like(converted, 1.25)
            blank = pb.StepRequest(batch_id=key[0], actions=from_numpy(sentinel, "<f4"))
            encoded = blank.SerializeToString()
            tail = sentinel.tobytes()
            prefix = encoded[: len(encoded) - len(tail)] if encoded.endswith(tail) else None
            self._request_prefix = (key, prefix)
        prefix = self._request_prefix[1]
        if prefix is None:  # another field order: encode it whole
            return pb.StepRequest(
                batch_id=key[0], actions=from_numpy(converted, "<f4")
            ).SerializeToString()
        return prefix + converted.tobytes()

    def step_message(self, actions: np.ndarray) -> pb.StepResult:
        """:meth:`step`, answering the ``StepResult`` message itself (for callers that read
        a few scalars and would spend more on decoding every tensor into numpy)."""
        tensor = from_numpy(actions, "<f4")
        batch_id = self.batch_id
        stream = None if self.client.speaks_frames else self._step_stream()
        if stream is None:
            request = pb.StepRequest(batch_id=batch_id, actions=tensor)
            answer: pb.StepResponse | pb.StepStreamResponse = self._call("Step", request)
        else:
            streamed = pb.StepStreamRequest(batch_id=batch_id, actions=tensor)
            answer = self._named(lambda: stream.step(streamed))
        return answer.result

    def _step_stream(self) -> StepStream | None:
        """This batch's open stream in this process, opened on first use; ``None`` when
        the client has none to spare (then unary calls; asked again at the next step)."""
        stream = self._stream
        if stream is not None and stream.open and stream.pid == os.getpid():
            return stream
        self._stream = self.client.open_step_stream()
        if self._stream is not None:
            # A batch dropped without close() gives its stream (a client slot) back.
            weakref.finalize(self, self._stream.close)
        return self._stream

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

    def _close_stream(self) -> None:
        """Closes this batch's ``StepStream`` (one of the client's slots), if this process
        opened it."""
        if self._stream is not None and self._stream.pid == os.getpid():
            self._stream.close()
        self._stream = None

    def close(self) -> None:
        """Frees the server-side batch (idempotent); the batch cannot be used after."""
        self._closed = True
        self._close_stream()
        if self._id is not None and self._client is not None:
            try:
                self._client.call("CloseBatch", pb.CloseBatchRequest(batch_id=self._id))
            except Exception:  # noqa: BLE001 - the server may already be gone at exit
                pass
        self._id = None
