"""The stance.v1 contract, promise by promise. Each test's docstring quotes the proto field
or comment it holds the server to; a failure message names the promise that broke."""

from __future__ import annotations

import hashlib
import json
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from conftest import channel, pb, pb_grpc

GOLDEN = Path(__file__).with_name("golden.json")
DTYPES = {
    pb.DTYPE_FLOAT32: "<f4",
    pb.DTYPE_FLOAT64: "<f8",
    pb.DTYPE_BOOL: "?",
    pb.DTYPE_UINT64: "<u8",
}
ITEMSIZE = {pb.DTYPE_FLOAT32: 4, pb.DTYPE_FLOAT64: 8, pb.DTYPE_BOOL: 1, pb.DTYPE_UINT64: 8}


def array(t: Any) -> np.ndarray:
    """Tensor: "row-major (C) order, little-endian, with no padding: len(data) ==
    product(shape) * itemsize(dtype)"."""
    expected = math.prod(t.shape) * ITEMSIZE[t.dtype]
    assert len(t.data) == expected, (
        f"Tensor layout promise broken: {len(t.data)} bytes for shape {list(t.shape)}"
    )
    if t.dtype == pb.DTYPE_BOOL:
        assert set(t.data) <= {0, 1}, "Tensor DTYPE_BOOL promise broken: bytes other than 0/1"
    return np.frombuffer(t.data, dtype=DTYPES[t.dtype]).reshape(tuple(t.shape))


def tensor(values: np.ndarray, dtype: int) -> Any:
    return pb.Tensor(
        dtype=dtype,
        shape=list(values.shape),
        data=np.ascontiguousarray(values, DTYPES[dtype]).tobytes(),
    )


def create(stub: Any, n: int = 4, seed: int = 0, mode: int = 0, robot: int = 1, **task: Any) -> Any:
    config = pb.EnvConfig(task=pb.Task(**task)) if task else None
    return stub.CreateBatch(
        pb.CreateBatchRequest(
            robot=robot, num_envs=n, config=config, seed=seed, autoreset_mode=mode
        )
    )


def ready(stub: Any, **kw: Any) -> tuple[str, Any]:
    created = create(stub, **kw)
    stub.Reset(pb.ResetRequest(batch_id=created.batch_id))
    return created.batch_id, created


def step(stub: Any, batch_id: str, actions: np.ndarray) -> Any:
    return stub.Step(
        pb.StepRequest(batch_id=batch_id, actions=tensor(actions, pb.DTYPE_FLOAT32))
    ).result


def code_of(call: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as error:
        call()
    return error.value.code(), error.value.details() or ""


def robots(stub: Any) -> dict[str, Any]:
    return {r.name: r for r in stub.ListRobots(pb.ListRobotsRequest()).robots}


# --- Discovery and specs ---------------------------------------------------------------


def test_specs_match_the_tensors_returned(stub):
    """RobotInfo.observation/action: "per-entry names, bounds, dtype, shape"; StepResult
    "observations float32 [num_envs, obs_len]"."""
    for name, info in robots(stub).items():
        obs, act = info.observation, info.action
        assert obs.dtype == pb.DTYPE_FLOAT32 and act.dtype == pb.DTYPE_FLOAT32, (
            f"{name}: spec dtype"
        )
        d, a = obs.shape[0], act.shape[0]
        assert len(obs.entry_names) == d == len(obs.lower) == len(obs.upper), (
            f"{name}: spec lengths"
        )
        assert (
            len(act.entry_names) == a
            and list(act.lower) == [-1.0] * a
            and list(act.upper) == [1.0] * a
        )
        assert all(math.isfinite(b) for b in [*obs.lower, *obs.upper]), (
            "TensorSpec: bounds are always finite"
        )
        batch_id, created = ready(stub, n=3, robot=info.robot)
        assert created.spec.observation == obs, "CreateBatchResponse.spec is the robot's spec"
        result = step(stub, batch_id, np.zeros((3, a), np.float32))
        assert list(result.observations.shape) == [3, d], "StepResult.observations shape"
        assert list(result.energy_in.shape) == [3, a], "StepResult.energy_in [num_envs, motors]"
        for field in ("terminated", "truncated", "diverged", "autoreset"):
            assert getattr(result, field).dtype == pb.DTYPE_BOOL, f"StepResult.{field} is bool"
        assert result.rewards.dtype == pb.DTYPE_FLOAT64, "StepResult.rewards float64"


def test_default_config_has_every_field_set(stub):
    """RobotInfo.default_config: "every field set"."""
    for info in robots(stub).values():
        config = info.default_config
        for part in ("ground", "timing", "task", "randomization", "mechanics"):
            assert config.HasField(part), f"default_config.{part} missing"
        assert config.actuation != 0 and config.leg_configuration != 0, "enums never UNSPECIFIED"
        for message in (config.timing, config.task, config.mechanics):
            for field in message.DESCRIPTOR.fields:
                assert message.HasField(field.name), f"default_config field {field.name} unset"
        assert math.isclose(info.step_dt, config.timing.env_step), "step_dt is the env step"


def test_observations_stay_within_published_bounds(stub):
    """TensorSpec: "every value the server sends lies within them"."""
    info = robots(stub)["hopper"]
    lower, upper = np.array(info.observation.lower), np.array(info.observation.upper)
    batch_id, _ = ready(stub, n=8, mode=pb.AUTORESET_MODE_SAME_STEP)
    rng = np.random.default_rng(0)
    for _ in range(100):
        obs = array(
            step(stub, batch_id, rng.uniform(-1, 1, (8, 2)).astype(np.float32)).observations
        )
        assert np.all(obs >= lower) and np.all(obs <= upper), (
            "observation outside its published bounds"
        )


# --- Autoreset --------------------------------------------------------------------------


def test_next_step_autoreset(stub):
    """AUTORESET_MODE_NEXT_STEP: "The step after the end resets it: its action is ignored,
    reward 0, flags false, autoreset true"."""
    batch_id, _ = ready(stub, n=2, mode=pb.AUTORESET_MODE_NEXT_STEP, episode_steps=3)
    zeros = np.zeros((2, 2), np.float32)
    flags = [array(step(stub, batch_id, zeros).truncated).tolist() for _ in range(3)]
    assert flags == [[False, False], [False, False], [True, True]], "truncated after episode_steps"
    after = step(stub, batch_id, zeros)
    assert array(after.autoreset).all() and not array(after.truncated).any()
    assert np.all(array(after.rewards) == 0.0), "reward 0 on the resetting step"
    assert not after.HasField("final_observations"), "final_observations: absent in other modes"


def test_same_step_autoreset(stub):
    """AUTORESET_MODE_SAME_STEP: "observations holds the new episode's first observation,
    final_observations and final_stats the ended episode's last"."""
    batch_id, _ = ready(stub, n=3, mode=pb.AUTORESET_MODE_SAME_STEP, episode_steps=2)
    zeros = np.zeros((3, 2), np.float32)
    first = step(stub, batch_id, zeros)
    assert np.all(array(first.final_observations) == 0), "rows of envs that did not end are zero"
    assert len(first.final_stats) == 0
    end = step(stub, batch_id, zeros)
    assert array(end.autoreset).all() and array(end.truncated).all()
    finals, fresh = array(end.final_observations), array(end.observations)
    assert not np.array_equal(finals, fresh), (
        "final observation differs from the new episode's first"
    )
    assert [s.env_index for s in end.final_stats] == [0, 1, 2], (
        "final_stats in increasing env_index order"
    )
    assert all(s.last_finished.length == 2 for s in end.final_stats)


def test_disabled_autoreset(stub):
    """AUTORESET_MODE_DISABLED: "stepping the batch is FAILED_PRECONDITION until it is reset"."""
    batch_id, _ = ready(stub, n=2, mode=pb.AUTORESET_MODE_DISABLED, episode_steps=1)
    zeros = np.zeros((2, 2), np.float32)
    step(stub, batch_id, zeros)
    code, _ = code_of(lambda: step(stub, batch_id, zeros))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    stub.Reset(pb.ResetRequest(batch_id=batch_id))
    step(stub, batch_id, zeros)


# --- Reset, seeding, masks ----------------------------------------------------------------


def test_seeding_determinism(stub):
    """CreateBatchRequest.seed: "environment i is seeded seed + i"; same seed → same bytes."""
    a, _ = ready(stub, n=4, seed=7, mode=pb.AUTORESET_MODE_SAME_STEP)
    b, _ = ready(stub, n=4, seed=7, mode=pb.AUTORESET_MODE_SAME_STEP)
    c, _ = ready(stub, n=4, seed=8, mode=pb.AUTORESET_MODE_SAME_STEP)
    actions = np.tile(np.array([0.3, -0.4], np.float32), (4, 1))  # one action for every env
    ra, rb, rc = (step(stub, x, actions) for x in (a, b, c))
    assert ra.observations.data == rb.observations.data, "same seed, byte-identical observations"
    assert ra.observations.data != rc.observations.data, "different seed, different observations"
    oa, oc = array(ra.observations), array(rc.observations)
    assert np.array_equal(oa[1], oc[0]), "env i of seed s is env i-1 of seed s+1"


def test_reset_mask_per_env_seeds_and_commands(stub):
    """ResetRequest.mask ("absent: every environment"), seeds ("one seed per environment"),
    commands ("one command per environment"); ResetResponse: "rows of unmasked environments
    are their current ones"."""
    batch_id, _ = ready(stub, n=3, mode=pb.AUTORESET_MODE_SAME_STEP)
    current = array(step(stub, batch_id, np.full((3, 2), 0.2, np.float32)).observations).copy()
    request = pb.ResetRequest(
        batch_id=batch_id,
        mask=tensor(np.array([False, True, True]), pb.DTYPE_BOOL),
        seeds=tensor(np.array([1, 5, 5], dtype=np.uint64), pb.DTYPE_UINT64),
        commands=[
            pb.Command(speed=1, height=0.6),
            pb.Command(speed=0.4, height=0.7),
            pb.Command(speed=1.2, height=0.55),
        ],
    )
    obs = array(stub.Reset(request).observations)
    assert np.array_equal(obs[0], current[0]), "unmasked row unchanged"
    assert np.array_equal(obs[1][:-2], obs[2][:-2]), "same per-env seed, same start"
    assert np.allclose(obs[1:, -2:], [[0.4, 0.7], [1.2, 0.55]]), "commands are observed"
    code, message = code_of(
        lambda: stub.Reset(pb.ResetRequest(batch_id=batch_id, seed=1, seeds=request.seeds))
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "seed" in message, (
        "seed is exclusive with seeds"
    )


# --- Snapshot, statistics, baseline ---------------------------------------------------------


def test_snapshot_restore_round_trip(stub):
    """Snapshot: "exact, self-contained"; Restore: "into any batch of the same robot"."""
    a, _ = ready(stub, n=2, seed=3, mode=pb.AUTORESET_MODE_SAME_STEP)
    b, _ = ready(stub, n=2, seed=99, mode=pb.AUTORESET_MODE_SAME_STEP)
    act = np.array([[0.3, -0.2], [0.1, 0.4]], np.float32)
    for _ in range(5):
        step(stub, a, act)
    snap = stub.Snapshot(pb.SnapshotRequest(batch_id=a, env_index=1))
    assert snap.robot == pb.ROBOT_HOPPER
    expected = [array(step(stub, a, act).observations)[1].copy() for _ in range(10)]
    restored = stub.Restore(pb.RestoreRequest(batch_id=b, env_index=0, state=snap.state))
    assert list(restored.observation.shape) == [16]
    replay = np.stack([act[1], act[1]])
    for k in range(10):
        assert np.array_equal(array(step(stub, b, replay).observations)[0], expected[k]), (
            f"replay step {k}"
        )


def test_episode_statistics_match_the_per_step_energy(stub):
    """EpisodeStats.energy_in: "J, all motors"; StepResult.energy_in: "input energy this step"."""
    batch_id, _ = ready(stub, n=2, mode=pb.AUTORESET_MODE_DISABLED)
    total = np.zeros(2)
    rng = np.random.default_rng(2)
    for _ in range(30):
        total += array(
            step(stub, batch_id, rng.uniform(-1, 1, (2, 2)).astype(np.float32)).energy_in
        ).sum(axis=1)
    stats = stub.GetEpisodeStats(pb.GetEpisodeStatsRequest(batch_id=batch_id)).stats
    for s, expected in zip(stats, total, strict=True):
        assert s.current.length == 30
        assert math.isclose(s.current.energy_in, expected, rel_tol=1e-9), (
            "stats = sum of per-step energy"
        )
        assert math.isclose(
            sum(m.input for m in s.current.motors), s.current.energy_in, rel_tol=1e-9
        )
        assert [m.motor for m in s.current.motors] == ["hip0", "leg0"], (
            "motors ordered hips then legs"
        )
        assert not s.HasField("last_finished"), "last_finished: absent until an episode has ended"


def test_a_diverged_episode_names_why(stub):
    """EpisodeStats.divergence: "Why the episode ended diverged (StepResult.diverged);
    UNSPECIFIED for an episode that did not, and for the episode in progress"."""
    # A linear ground damped past the explicit step's bound at the default substep returns
    # energy at the first contact.
    ground = pb.Ground(
        models=pb.GroundModels(
            normal=pb.NormalModel(linear=pb.LinearNormal(stiffness=5e4, damping=5e4)),
            friction=pb.FrictionModel(coulomb=pb.CoulombFriction(mu_c=0.5, v_reg=0.05)),
        )
    )
    created = stub.CreateBatch(
        pb.CreateBatchRequest(
            robot=pb.ROBOT_HOPPER,
            num_envs=1,
            config=pb.EnvConfig(ground=ground),
            autoreset_mode=pb.AUTORESET_MODE_DISABLED,
        )
    )
    stub.Reset(pb.ResetRequest(batch_id=created.batch_id))
    for _ in range(100):
        result = step(stub, created.batch_id, np.zeros((1, 2), np.float32))
        if array(result.terminated)[0]:
            break
    assert array(result.diverged)[0], "the unstable ground should have diverged"
    stats = stub.GetEpisodeStats(pb.GetEpisodeStatsRequest(batch_id=created.batch_id)).stats[0]
    assert stats.last_finished.divergence == pb.DIVERGENCE_RETURNED_GROUND_NORMAL
    assert stats.current.divergence == pb.DIVERGENCE_UNSPECIFIED

    healthy, _ = ready(stub, n=1, mode=pb.AUTORESET_MODE_DISABLED, episode_steps=2)
    for _ in range(2):
        assert not array(step(stub, healthy, np.zeros((1, 2), np.float32)).diverged)[0]
    stats = stub.GetEpisodeStats(pb.GetEpisodeStatsRequest(batch_id=healthy)).stats[0]
    assert stats.last_finished.length == 2
    assert stats.last_finished.divergence == pb.DIVERGENCE_UNSPECIFIED


def test_step_stream_answers_as_step_does(stub):
    """StepStream: "one response per request, in order, each exactly what Step answers for
    the same request (batch_id may change from request to request)"."""
    streamed, _ = ready(stub, n=3, seed=11, mode=pb.AUTORESET_MODE_SAME_STEP, episode_steps=4)
    unary, _ = ready(stub, n=3, seed=11, mode=pb.AUTORESET_MODE_SAME_STEP, episode_steps=4)
    other, _ = ready(stub, n=1, seed=12)
    rng = np.random.default_rng(0)
    plan = []
    for t in range(9):
        plan.append((streamed, rng.uniform(-1, 1, (3, 2)).astype(np.float32)))
        if t % 3 == 0:
            plan.append((other, np.zeros((1, 2), np.float32)))
    requests = (
        pb.StepStreamRequest(batch_id=b, actions=tensor(a, pb.DTYPE_FLOAT32)) for b, a in plan
    )
    answers = list(stub.StepStream(requests))
    assert len(answers) == len(plan), "StepStream promise broken: one response per request"
    twin = ready(stub, n=1, seed=12)[0]
    for (batch_id, actions), answer in zip(plan, answers, strict=True):
        expected = step(stub, unary if batch_id == streamed else twin, actions)
        got = answer.result
        assert got.SerializeToString() == expected.SerializeToString(), (
            "StepStream promise broken: a response differs from Step's for the same request"
        )


def test_step_stream_ends_with_steps_status(stub):
    """StepStream: "A request Step would refuse ends the stream with Step's status; it changed
    nothing, the steps answered before it stand"."""
    batch_id, _ = ready(stub, n=2, seed=3)
    twin, _ = ready(stub, n=2, seed=3)
    good = np.full((2, 2), 0.25, np.float32)
    requests = [
        pb.StepStreamRequest(batch_id=batch_id, actions=tensor(good, pb.DTYPE_FLOAT32)),
        pb.StepStreamRequest(
            batch_id=batch_id, actions=tensor(np.zeros((2, 3), np.float32), pb.DTYPE_FLOAT32)
        ),
        pb.StepStreamRequest(batch_id=batch_id, actions=tensor(good, pb.DTYPE_FLOAT32)),
    ]
    answers = []
    with pytest.raises(grpc.RpcError) as error:
        for answer in stub.StepStream(iter(requests)):
            answers.append(answer)
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT, error.value.details()
    assert "actions" in (error.value.details() or ""), "the status names the field"
    assert len(answers) == 1, "the step before the refused one was answered, none after"
    assert answers[0].result.step_index == 1
    # The refused step changed nothing: the batch continues as its twin after one step.
    step(stub, twin, good)
    assert step(stub, batch_id, good).SerializeToString() == (
        step(stub, twin, good).SerializeToString()
    ), "StepStream promise broken: the refused step changed the batch"
    code, _ = code_of(
        lambda: list(
            stub.StepStream(
                iter([pb.StepStreamRequest(batch_id="no-such-batch", actions=requests[0].actions)])
            )
        )
    )
    assert code == grpc.StatusCode.NOT_FOUND


def test_step_stream_closed_by_the_client_ends_cleanly(stub):
    """StepStream: "The client ends the stream by closing its side"."""
    batch_id, _ = ready(stub, n=1)
    assert list(stub.StepStream(iter([]))) == [], "an empty stream has no answers"
    request = pb.StepStreamRequest(
        batch_id=batch_id, actions=tensor(np.zeros((1, 2), np.float32), pb.DTYPE_FLOAT32)
    )
    call = stub.StepStream(iter([request, request]))
    assert len(list(call)) == 2
    assert call.code() == grpc.StatusCode.OK


def test_baseline_step(stub):
    """BaselineStepResponse.actions: "float32 [num_envs, action_len]: the normalised actions
    applied"."""
    batch_id, _ = ready(stub, n=2, mode=pb.AUTORESET_MODE_DISABLED)
    for _ in range(100):
        reply = stub.BaselineStep(pb.BaselineStepRequest(batch_id=batch_id))
        taken = array(reply.actions)
        assert taken.shape == (2, 2) and np.all(np.abs(taken) <= 1.0)
        assert not array(reply.result.terminated).any(), "the baseline keeps hopping"
    code, message = code_of(
        lambda: stub.BaselineStep(
            pb.BaselineStepRequest(
                batch_id=batch_id, mask=tensor(np.array([True, False]), pb.DTYPE_BOOL)
            )
        )
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "actions" in message, (
        "envs outside the mask need actions"
    )


# --- Errors --------------------------------------------------------------------------------


def test_every_documented_error_code_and_nothing_disturbed(stub, address):
    """Errors: INVALID_ARGUMENT names the field, NOT_FOUND for an unknown batch_id,
    FAILED_PRECONDITION before reset; "A failed call changes nothing"."""
    victim, _ = ready(stub, n=2, seed=5, mode=pb.AUTORESET_MODE_SAME_STEP)
    twin, _ = ready(stub, n=2, seed=5, mode=pb.AUTORESET_MODE_SAME_STEP)
    act = np.array([[0.5, -0.5], [0.2, 0.1]], np.float32)
    with channel(address) as other:
        bad = pb_grpc.StanceServiceStub(other)
        target, _ = ready(bad, n=2)
        nan = act.copy()
        nan[1, 0] = np.nan
        cases = [
            (
                lambda: step(bad, target, np.zeros((2, 3), np.float32)),
                grpc.StatusCode.INVALID_ARGUMENT,
                "actions",
            ),
            (lambda: step(bad, target, nan), grpc.StatusCode.INVALID_ARGUMENT, "actions[2]"),
            (lambda: step(bad, "no-such-batch", act), grpc.StatusCode.NOT_FOUND, "batch_id"),
            (
                lambda: bad.Step(pb.StepRequest(batch_id=target)),
                grpc.StatusCode.INVALID_ARGUMENT,
                "actions",
            ),
            (
                lambda: step(bad, create(bad, n=2).batch_id, act),
                grpc.StatusCode.FAILED_PRECONDITION,
                "reset",
            ),
            (lambda: create(bad, robot=0), grpc.StatusCode.INVALID_ARGUMENT, "robot"),
            (lambda: create(bad, n=0), grpc.StatusCode.INVALID_ARGUMENT, "num_envs"),
            (
                lambda: create(bad, energy_weight=-1.0),
                grpc.StatusCode.INVALID_ARGUMENT,
                "config.task.energy_weight",
            ),
            (
                lambda: bad.Snapshot(pb.SnapshotRequest(batch_id=target, env_index=9)),
                grpc.StatusCode.INVALID_ARGUMENT,
                "env_index",
            ),
            (
                lambda: bad.Restore(
                    pb.RestoreRequest(batch_id=target, env_index=0, state=b"{not a snapshot")
                ),
                grpc.StatusCode.INVALID_ARGUMENT,
                "state",
            ),
            (
                lambda: bad.Step(
                    pb.StepRequest(
                        batch_id=target,
                        actions=pb.Tensor(
                            dtype=pb.DTYPE_FLOAT32, shape=[2**62, 2**62], data=b"\0" * 16
                        ),
                    )
                ),
                grpc.StatusCode.INVALID_ARGUMENT,
                "shape",
            ),
            (
                lambda: bad.Step(
                    pb.StepRequest(
                        batch_id=target,
                        actions=pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[2, 2], data=b"\0" * 15),
                    )
                ),
                grpc.StatusCode.INVALID_ARGUMENT,
                "bytes",
            ),
            (
                lambda: bad.Step(
                    pb.StepRequest(
                        batch_id=target,
                        actions=pb.Tensor(dtype=pb.DTYPE_FLOAT32, shape=[1] * 9, data=b""),
                    )
                ),
                grpc.StatusCode.INVALID_ARGUMENT,
                "actions.shape",
            ),
            (
                lambda: bad.GetEpisodeStats(
                    pb.GetEpisodeStatsRequest(batch_id=target, env_indices=[0] * 70_000)
                ),
                grpc.StatusCode.INVALID_ARGUMENT,
                "env_indices",
            ),
        ]
        for call, expected, field in cases:
            code, message = code_of(call)
            assert code == expected, (
                f"{field}: expected {expected.name}, got {code.name} ({message})"
            )
            assert field in message, f"error message {message!r} does not name {field}"
            a = array(step(stub, victim, act).observations)
            b = array(step(stub, twin, act).observations)
            assert np.array_equal(a, b), "another client's batch was disturbed"
        step(bad, target, act)  # the bad client's own batch lost nothing either


def test_unknown_fields_and_enum_values(stub):
    """Enums: "*_UNSPECIFIED means the documented default"; unknown values are INVALID_ARGUMENT."""
    created = create(stub, mode=0)
    assert created.autoreset_mode == pb.AUTORESET_MODE_NEXT_STEP, (
        "UNSPECIFIED autoreset means NEXT_STEP"
    )
    code, message = code_of(lambda: create(stub, mode=42))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "autoreset_mode" in message


# --- Robustness ------------------------------------------------------------------------------


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def test_a_varint_wider_than_its_32_bit_field_is_refused_not_truncated(stub, address):
    """A uint32 or enum field given a wider varint is INVALID_ARGUMENT naming the field,
    where a plain decoder would keep its low 32 bits (num_envs 2^32 + 1 would be 1)."""
    batch_id, _ = ready(stub, n=2)
    create = pb.CreateBatchRequest(robot=pb.ROBOT_HOPPER).SerializeToString()
    cases = [
        ("CreateBatch", create + b"\x10" + _varint(2**32 + 1), "num_envs"),
        ("CreateBatch", b"\x08" + _varint(2**32 + 1) + b"\x10\x01", "robot"),
        (
            "GetEpisodeStats",
            pb.GetEpisodeStatsRequest(batch_id=batch_id).SerializeToString()
            + b"\x12"
            + bytes([len(_varint(2**40))])
            + _varint(2**40),
            "env_indices",
        ),
    ]
    with channel(address) as raw:
        for name, body, field in cases:
            method = raw.unary_unary(
                f"/stance.v1.StanceService/{name}",
                request_serializer=None,
                response_deserializer=None,
            )
            with pytest.raises(grpc.RpcError) as error:
                method(body)
            assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (field, error.value)
            assert error.value.details().startswith(f"{field}: "), error.value.details()
    step(stub, batch_id, np.zeros((2, 2), np.float32))


def test_malformed_bytes_and_vanishing_clients(stub, address):
    """The server survives its clients: garbage bytes, a cancelled call, then normal service."""
    with channel(address) as raw:
        method = raw.unary_unary(
            "/stance.v1.StanceService/Step", request_serializer=None, response_deserializer=None
        )
        for garbage in (b"\xff\xff\xff\xff", b"\x0a\xff\xff\xff\xff\x0f", bytes(range(256))):
            with pytest.raises(grpc.RpcError) as error:
                method(garbage)
            # "INVALID_ARGUMENT: a malformed ... input" (bytes that decode, by chance, to a
            # request for no batch are NOT_FOUND).
            assert error.value.code() in (
                grpc.StatusCode.INVALID_ARGUMENT,
                grpc.StatusCode.NOT_FOUND,
            ), error.value.code()
    batch_id, _ = ready(stub, n=4096, mode=pb.AUTORESET_MODE_SAME_STEP)
    big = pb.StepRequest(
        batch_id=batch_id, actions=tensor(np.zeros((4096, 2), np.float32), pb.DTYPE_FLOAT32)
    )
    future = stub.Step.future(big)
    future.cancel()
    small, _ = ready(stub, n=1)
    step(stub, small, np.zeros((1, 2), np.float32))
    step(stub, batch_id, np.zeros((4096, 2), np.float32))


def test_concurrent_clients(address):
    """Each batch is independent: two clients stepping at once get what they would alone."""
    results: dict[int, bytes] = {}

    def run(seed: int) -> None:
        with channel(address) as ch:
            s = pb_grpc.StanceServiceStub(ch)
            batch_id, _ = ready(s, n=32, seed=seed, mode=pb.AUTORESET_MODE_SAME_STEP)
            for t in range(40):
                out = step(s, batch_id, np.full((32, 2), math.sin(t), np.float32))
            results[seed] = out.observations.data

    threads = [threading.Thread(target=run, args=(seed,)) for seed in (1, 1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 2
    alone: dict[int, bytes] = {}
    with channel(address) as ch:
        s = pb_grpc.StanceServiceStub(ch)
        batch_id, _ = ready(s, n=32, seed=1, mode=pb.AUTORESET_MODE_SAME_STEP)
        for t in range(40):
            alone[1] = step(
                s, batch_id, np.full((32, 2), math.sin(t), np.float32)
            ).observations.data
    assert results[1] == alone[1], "concurrency changed a batch's results"


# --- Services beside the contract ----------------------------------------------------------


def test_health_and_reflection(address):
    """grpc.health.v1 reports SERVING; reflection lists stance.v1.StanceService."""
    with channel(address) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        for service in ("", "stance.v1.StanceService"):
            reply = health.Check(health_pb2.HealthCheckRequest(service=service))
            assert reply.status == health_pb2.HealthCheckResponse.SERVING, service
        reflection = reflection_pb2_grpc.ServerReflectionStub(ch)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        names = []
        for reply in reflection.ServerReflectionInfo(iter([request])):
            names = [s.name for s in reply.list_services_response.service]
            break
        assert "stance.v1.StanceService" in names, names


# --- Server configuration (a local server with flags) ---------------------------------------


def test_limits(own_server):
    """RESOURCE_EXHAUSTED: "a server limit ... would be exceeded; the message names the limit"."""
    server = own_server("--max-envs-per-batch", "8", "--max-batches", "2", "--max-total-envs", "10")
    with channel(server.address) as ch:
        s = pb_grpc.StanceServiceStub(ch)
        code, message = code_of(lambda: create(s, n=9))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "per batch" in message
        create(s, n=8)
        code, message = code_of(lambda: create(s, n=3))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "total" in message
        created = create(s, n=2)
        code, message = code_of(lambda: create(s, n=1))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "batches" in message
        s.CloseBatch(pb.CloseBatchRequest(batch_id=created.batch_id))
        create(s, n=1)
        code, _ = code_of(lambda: s.CloseBatch(pb.CloseBatchRequest(batch_id=created.batch_id)))
        assert code == grpc.StatusCode.NOT_FOUND, "CloseBatch: its id is NOT_FOUND afterwards"


def test_message_size_limit(own_server):
    """RESOURCE_EXHAUSTED: a batch whose answers, or a request that, would be over the
    message-bytes limit; a batch that was created always answers."""
    server = own_server("--max-message-bytes", "4000")
    with channel(server.address) as ch:
        s = pb_grpc.StanceServiceStub(ch)
        code, message = code_of(lambda: create(s, n=1000))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "message-bytes" in message
        small, _ = ready(s, n=2, episode_steps=1, mode=pb.AUTORESET_MODE_SAME_STEP)
        code, message = code_of(lambda: step(s, small, np.zeros((1000, 2), np.float32)))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "message-bytes" in message
        result = step(s, small, np.zeros((2, 2), np.float32))
        assert len(result.final_stats) == 2, "both environments ended and were answered"


def test_idle_expiry(own_server):
    """NOT_FOUND: "unknown (or expired, or closed) batch_id"."""
    server = own_server("--idle-timeout", "0.3")
    with channel(server.address) as ch:
        s = pb_grpc.StanceServiceStub(ch)
        idle, _ = ready(s, n=1)
        busy, _ = ready(s, n=1)
        for _ in range(8):
            time.sleep(0.1)
            step(s, busy, np.zeros((1, 2), np.float32))
        code, _ = code_of(lambda: step(s, idle, np.zeros((1, 2), np.float32)))
        assert code == grpc.StatusCode.NOT_FOUND


def test_not_serving_once_shutdown_begins(own_server):
    """Health: NOT_SERVING after SIGTERM, during the shutdown grace."""
    server = own_server("--shutdown-grace", "2")
    with channel(server.address) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        assert (
            health.Check(health_pb2.HealthCheckRequest()).status
            == health_pb2.HealthCheckResponse.SERVING
        )
        server.process.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        reply = health.Check(health_pb2.HealthCheckRequest(service="stance.v1.StanceService"))
        assert reply.status == health_pb2.HealthCheckResponse.NOT_SERVING
    assert server.process.wait(timeout=10) == 0, "exits cleanly"


# --- Golden file ------------------------------------------------------------------------------


def golden_sequence(stub: Any) -> dict[str, str]:
    """A fixed request sequence with fixed seeds; the SHA-256 of each response's bytes."""
    digests: dict[str, str] = {}

    def record(name: str, message: Any) -> None:
        digests[name] = hashlib.sha256(message.SerializeToString(deterministic=True)).hexdigest()

    record("list_robots", stub.ListRobots(pb.ListRobotsRequest()))
    for robot, name in ((pb.ROBOT_HOPPER, "hopper"), (pb.ROBOT_BIPED, "biped")):
        created = create(
            stub, n=3, seed=2026, mode=pb.AUTORESET_MODE_SAME_STEP, robot=robot, episode_steps=20
        )
        record(f"{name}.create.spec", created.spec)
        reset = stub.Reset(pb.ResetRequest(batch_id=created.batch_id))
        record(f"{name}.reset", reset)
        width = created.spec.action.shape[0]
        for t in range(25):
            actions = np.array(
                [[math.sin(0.1 * t + i + k) for k in range(width)] for i in range(3)], np.float32
            )
            record(f"{name}.step{t:02d}", step(stub, created.batch_id, actions))
        for t in range(5):
            record(
                f"{name}.baseline{t}",
                stub.BaselineStep(pb.BaselineStepRequest(batch_id=created.batch_id)),
            )
        record(
            f"{name}.stats",
            stub.GetEpisodeStats(pb.GetEpisodeStatsRequest(batch_id=created.batch_id)),
        )
    return digests


def test_golden_responses(stub, request):
    """Wire behaviour is stable: a fixed request sequence gives the committed response bytes.
    Regenerate with `pytest tests/contract --update-golden` when a change is intended."""
    digests = golden_sequence(stub)
    if request.config.getoption("--update-golden"):
        GOLDEN.write_text(json.dumps(digests, indent=1, sort_keys=True) + "\n")
    expected = json.loads(GOLDEN.read_text())
    changed = sorted(k for k in expected if digests.get(k) != expected[k])
    assert not changed, (
        f"responses changed on the wire: {changed[:5]} ... ({len(changed)} of {len(expected)})"
    )
    assert set(digests) == set(expected)


def test_golden_sequence_is_deterministic(stub):
    """The golden sequence itself is reproducible within one server."""
    assert golden_sequence(stub) == golden_sequence(stub)
