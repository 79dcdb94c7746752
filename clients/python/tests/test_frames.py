"""Frames (``stance.frames``): a client of a local server on a Unix socket makes its unary
calls as frames; the answers are gRPC's bit for bit, refusals keep their codes and
messages, tokens are checked, and a server that does not speak frames is spoken to in gRPC."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from collections.abc import Callable

import grpc
import numpy as np
import pytest

from stance import client as stance_client
from stance.batch import Batch, StepResult
from stance.client import Client, LocalServer, StanceError
from stance.envs import StanceEnv
from stance.frames import FramesConnection, NotSpoken
from stance.v1 import stance_pb2 as pb

pytestmark = pytest.mark.skipif(not stance_client.UNIX_SOCKETS, reason="no Unix sockets here")


def _run(batch: Batch, steps: int) -> list[bytes]:
    """The serialised Step answers of ``steps`` varied steps from a reset."""
    batch.reset()
    rng = np.random.default_rng(3)
    out = []
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (batch.num_envs, 2)).astype(np.float32)
        out.append(batch.step_message(actions).SerializeToString())
    return out


def test_frames_answer_what_grpc_answers_on_the_same_server():
    server = LocalServer()
    try:
        with Client(server.address) as fast, Client(server.address, frames=False) as grpc_only:
            by_frames = _run(Batch("hopper", 3, seed=5, client=fast), 150)
            by_grpc = _run(Batch("hopper", 3, seed=5, client=grpc_only), 150)
            assert fast.speaks_frames and not grpc_only.speaks_frames
            assert by_frames == by_grpc
    finally:
        server.stop()


@pytest.mark.parametrize(
    ("robot", "autoreset"),
    [(robot, mode) for robot in ("hopper", "biped") for mode in ("same-step", "next-step")],
)
def test_raw_steps_answer_what_decoded_steps_answer(client: Client, robot: str, autoreset: str):
    # Three bipeds without final observations put the flags off 8-byte alignment.
    raw = Batch(robot, 3, seed=7, autoreset=autoreset, client=client)
    decoded = Batch(robot, 3, seed=7, autoreset=autoreset, client=client)
    raw.reset(), decoded.reset()
    rng = np.random.default_rng(1)
    width = 2 if robot == "hopper" else 4
    ended = 0
    for _ in range(600):
        actions = rng.uniform(-1, 1, (3, width)).astype(np.float32)
        by_raw = raw.step(actions)
        by_message = StepResult.from_proto(decoded.step_message(actions))
        for name in (
            "observations", "rewards", "terminated", "truncated", "diverged", "autoreset",
            "energy_in", "energy_out",
        ):  # fmt: skip
            mine, theirs = getattr(by_raw, name), getattr(by_message, name)
            assert mine.dtype == theirs.dtype and mine.shape == theirs.shape, name
            assert not mine.flags.writeable and not theirs.flags.writeable, name
            assert np.array_equal(mine, theirs), name
        if autoreset == "same-step":
            assert np.array_equal(by_raw.final_observations, by_message.final_observations)
        else:
            assert by_raw.final_observations is None and by_message.final_observations is None
        assert by_raw.terms.keys() == by_message.terms.keys()
        for name, column in by_raw.terms.items():
            assert np.array_equal(column, by_message.terms[name]), name
        assert by_raw.final_stats == by_message.final_stats
        ended += len(by_raw.final_stats)
    assert client._raw_steps is True
    assert ended > 0 or autoreset == "next-step", "no episode ended: statistics untested"


@pytest.mark.parametrize("robot", ["hopper", "biped"])
def test_one_env_steps_the_same_over_raw_frames_and_grpc(robot: str):
    server = LocalServer()
    try:
        with Client(server.address) as fast, Client(server.address, frames=False) as slow:
            envs = [StanceEnv(robot, client=fast), StanceEnv(robot, client=slow)]
            rng = np.random.default_rng(4)
            for env in envs:
                env.reset(seed=9)
            ended = 0
            for _ in range(700):
                action = rng.uniform(-1, 1, envs[0].action_space.shape).astype(np.float32)
                (obs, reward, term, trunc, info), theirs = (env.step(action) for env in envs)
                assert np.array_equal(obs, theirs[0]) and obs.dtype == theirs[0].dtype
                assert (reward, term, trunc) == theirs[1:4]
                assert list(info) == list(theirs[4])  # the same keys in the same order
                stats = info.pop("episode_stats", None), theirs[4].pop("episode_stats", None)
                assert info == theirs[4] and repr(stats[0]) == repr(stats[1])
                if term or trunc:
                    ended += 1
                    for env in envs:
                        env.reset()
            assert fast._raw_steps is True and not slow.speaks_frames
            assert ended > 0, "no episode ended"
    finally:
        server.stop()


def test_servers_without_raw_steps_are_stepped_with_step_frames(monkeypatch):
    # A method byte the server does not know stands for an older server's answer to STEP_RAW.
    monkeypatch.setattr(stance_client, "STEP_RAW", 99)
    with Client() as client:
        batch = Batch("hopper", 2, seed=0, client=client)
        batch.reset()
        first = batch.step(np.zeros((2, 2), np.float32))
        assert client._raw_steps is False and client.speaks_frames
        assert np.isfinite(first.observations).all() and first.terms


def test_refusals_keep_their_codes_and_the_client_serves_on(client: Client):
    batch = Batch("hopper", 2, seed=0, client=client)
    batch.reset()
    assert client.speaks_frames
    bad = np.zeros((2, 2), np.float32)
    bad[1, 0] = np.nan
    with pytest.raises(StanceError) as refused:
        batch.step(bad)
    assert refused.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert refused.value.message.startswith("actions[2]"), refused.value.message
    with pytest.raises(StanceError) as wrong_shape:
        batch.step(np.zeros((3, 2), np.float32))
    assert wrong_shape.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "actions" in wrong_shape.value.message
    result = batch.step(np.zeros((2, 2), np.float32))
    assert np.isfinite(result.observations).all()
    closed = batch.batch_id
    batch.close()
    with pytest.raises(StanceError) as gone:
        client.call("Step", stance_client.pb.StepRequest(batch_id=closed))
    assert gone.value.code == grpc.StatusCode.NOT_FOUND


def test_tokens_are_checked_over_frames():
    server = LocalServer(extra_args=["--auth-token", "s3cret"])
    try:
        with Client(server.address, auth_token="s3cret") as client:
            batch = Batch("biped", 1, seed=1, client=client)
            batch.reset()
            batch.step(np.zeros((1, 4), np.float32))
            assert client.speaks_frames
        with Client(server.address, auth_token="wrong") as stranger:
            with pytest.raises(StanceError) as refused:
                stranger.robots()
            assert refused.value.code == grpc.StatusCode.UNAUTHENTICATED
    finally:
        server.stop()


def test_servers_without_frames_are_spoken_to_in_grpc(monkeypatch):
    server = LocalServer(transport="tcp")
    try:
        with Client(server.address) as client:
            Batch("hopper", 1, seed=0, client=client).reset()
            assert not client.speaks_frames
    finally:
        server.stop()
    monkeypatch.setenv("STANCE_FRAMES", "0")
    with Client() as owned:
        Batch("hopper", 1, seed=0, client=owned).reset()
        assert owned.address.startswith("unix:") and not owned.speaks_frames


def test_a_lost_server_is_named():
    with Client() as client:
        batch = Batch("hopper", 1, seed=0, client=client)
        batch.reset()
        assert client.speaks_frames
        assert client._owned is not None
        os.kill(client._owned.process.pid, signal.SIGKILL)
        client._owned.process.wait()
        with pytest.raises(StanceError) as lost:
            batch.step(np.zeros((1, 2), np.float32))
        assert lost.value.code == grpc.StatusCode.UNAVAILABLE
        assert "lost the Stance server" in lost.value.message
        assert "exited with status" in lost.value.message


def test_an_interrupted_call_is_cancelled_and_its_connection_serves_on(monkeypatch):
    """Ctrl-C during a step: the server cancels it (nothing changes), and the connection,
    which with --close-on-disconnect holds the batch, serves the next call."""
    server = LocalServer(extra_args=["--close-on-disconnect"])
    try:
        with Client(server.address) as client:
            n = 20_000  # a step of ~0.3 s, so that the interrupt comes while it runs
            batch = Batch("hopper", n, seed=0, client=client)
            batch.reset()
            real = FramesConnection._answer

            def interrupted(self: FramesConnection) -> tuple[int, bytes]:
                time.sleep(0.03)
                monkeypatch.setattr(FramesConnection, "_answer", real)
                raise KeyboardInterrupt

            monkeypatch.setattr(FramesConnection, "_answer", interrupted)
            with pytest.raises(KeyboardInterrupt):
                batch.step(np.zeros((n, 2), np.float32))
            stats = client.call(
                "GetEpisodeStats",
                stance_client.pb.GetEpisodeStatsRequest(batch_id=batch.batch_id, env_indices=[0]),
            )
            assert stats.step_index == 0, "the interrupted step changed the batch"
            assert np.isfinite(batch.step(np.zeros((n, 2), np.float32)).observations).all()
    finally:
        server.stop()


def test_threads_beyond_the_frames_connections_go_over_grpc(client: Client):
    threads = stance_client.MAX_FRAME_CONNECTIONS + 4
    batches = [Batch("hopper", 1, seed=k, client=client) for k in range(threads)]
    errors: list[BaseException] = []

    def run(batch: Batch) -> None:
        try:
            batch.reset()
            for _ in range(30):
                batch.step(np.zeros((1, 2), np.float32))
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    workers = [threading.Thread(target=run, args=(b,)) for b in batches]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    assert not errors, errors
    assert len(client._frames_idle) <= stance_client.MAX_FRAME_CONNECTIONS
    assert client._frames_busy == 0
    for batch in batches:
        batch.close()


def _step_past_a_refused_connection_then_over_frames(
    client: Client, batch: Batch, held: FramesConnection, restore: Callable[[], None] = lambda: None
) -> None:
    """Steps ``batch`` while ``client``'s one frames connection ``held`` is busy (the step
    needs another, which is refused: it goes over gRPC), then, ``restore``d and ``held``
    given back, over frames; frames stay on throughout."""
    batch.step(np.zeros((1, 2), np.float32))
    restore()
    assert client.speaks_frames
    client._give_back(held)
    batch.step(np.zeros((1, 2), np.float32))
    assert client.speaks_frames and client._frames_idle
    batch.close()


def test_a_frames_connection_refused_by_the_connection_cap_keeps_frames_on():
    # Two connections for the local user: the gRPC channel and one frames connection.
    server = LocalServer(extra_args=["--max-connections-per-client", "2"])
    try:
        with Client(server.address) as client:
            client.stub.ListRobots(pb.ListRobotsRequest(), wait_for_ready=True)  # gRPC's
            batch = Batch("hopper", 1, seed=0, client=client)
            batch.reset()
            assert client.speaks_frames
            held = client._frames_connection()  # the one frames connection, kept busy
            assert held is not None
            # The next call needs a second frames connection, which the cap closes at once:
            # it goes over gRPC, and frames stay on for the calls after it.
            _step_past_a_refused_connection_then_over_frames(client, batch, held)
    finally:
        server.stop()


def test_a_first_frames_connection_refused_by_the_connection_cap_is_tried_again():
    # Two connections for the local user: another one's, and the client's gRPC channel.
    # The client's first frames connection is closed unanswered, as an older server's is.
    server = LocalServer(extra_args=["--max-connections-per-client", "2"])
    try:
        with Client(server.address) as client:
            other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            other.connect(server.address.removeprefix("unix:"))
            client.stub.ListRobots(pb.ListRobotsRequest(), wait_for_ready=True)
            batch = Batch("hopper", 1, seed=0, client=client)
            batch.reset()  # over gRPC
            assert not client.speaks_frames
            other.close()  # a connection is free again
            batch.step(np.zeros((1, 2), np.float32))  # within the retry time: gRPC
            assert not client.speaks_frames and not client._frames_idle
            assert batch._stream is not None  # the step went over a StepStream
            time.sleep(stance_client.FRAMES_RETRY_SECONDS)
            batch.step(np.zeros((1, 2), np.float32))
            assert client.speaks_frames and client._frames_idle
            assert batch._stream is None  # its slot given back
            batch.close()
    finally:
        server.stop()


def test_a_server_that_spoke_frames_is_not_taken_for_one_that_does_not(monkeypatch):
    # A frames connection closed unanswered (a cap, a restart) once frames have been spoken
    # sends that call over gRPC, and leaves frames on for the next.
    server = LocalServer()
    try:
        with Client(server.address) as client:
            batch = Batch("hopper", 1, seed=0, client=client)
            batch.reset()
            assert client.speaks_frames
            held = client._frames_connection()
            assert held is not None

            def closed_unanswered(*args: object, **kwargs: object) -> None:
                raise NotSpoken("closed before the magic")

            monkeypatch.setattr(stance_client, "FramesConnection", closed_unanswered)
            _step_past_a_refused_connection_then_over_frames(
                client, batch, held, restore=monkeypatch.undo
            )
    finally:
        server.stop()
