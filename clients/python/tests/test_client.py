import pickle
import subprocess
import sys
import time

import grpc
import numpy as np
import pytest

from stance import client as stance_client
from stance.batch import Batch, make_config
from stance.client import (
    MAX_STEP_STREAMS,
    OWNED_IDLE,
    Client,
    LocalServer,
    StanceError,
    from_numpy,
    to_numpy,
)
from stance.v1 import stance_pb2 as pb


def test_auto_spawn_and_clean_shutdown():
    client = Client()
    process = client._owned.process
    assert "hopper" in client.robots()
    client.close()
    assert process.poll() is not None, "the server stopped with its client"


def test_tensors_decode_without_copy():
    t = from_numpy(np.arange(6, dtype=np.float32).reshape(2, 3), "<f4")
    a = to_numpy(t)
    assert a.shape == (2, 3) and not a.flags.writeable
    assert a[1, 2] == 5.0


def test_errors_carry_the_status_and_the_field(client, grpc_client):
    batch = Batch("hopper", 2, client=grpc_client)
    batch.reset()
    with pytest.raises(StanceError) as wrong:
        batch.step(np.zeros((2, 3), dtype=np.float32))
    assert wrong.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "actions" in wrong.value.message
    # The refusal ended the batch's StepStream; the next step opens another.
    assert batch.step(np.zeros((2, 2), dtype=np.float32)).observations.shape == (2, 16)
    assert batch._stream is not None and batch._stream.open
    for each in (client, grpc_client):
        with pytest.raises(StanceError) as bad:
            Batch("hopper", 1, make_config(energy_weight=-1.0), client=each).reset()
        assert "config.task.energy_weight" in bad.value.message
    with pytest.raises(TypeError):
        make_config(not_a_knob=1.0)


def test_batches_pickle_and_reconnect(client):
    batch = Batch("hopper", 2, seed=3, client=client)
    first = batch.reset(seeds=[5, 6]).copy()
    clone = pickle.loads(pickle.dumps(batch))
    assert np.array_equal(clone.reset(seeds=[5, 6]), first), "a fresh server batch, same seeds"


def test_streamed_steps_match_unary_ones_and_streams_are_bounded(grpc_client, monkeypatch):
    """Over gRPC, batches step over a StepStream while the client has one to spare, with
    unary calls after that; the results are the same bytes either way."""
    client = grpc_client
    rng = np.random.default_rng(1)
    plan = [rng.uniform(-1, 1, (3, 2)).astype(np.float32) for _ in range(60)]
    streamed = Batch("hopper", 3, seed=9, client=client, autoreset="same-step")
    streamed.reset()
    first = streamed.step(plan[0]).observations.copy()
    assert streamed._stream is not None
    with monkeypatch.context() as m:
        m.setattr(stance_client, "MAX_STEP_STREAMS", 0)
        unary = Batch("hopper", 3, seed=9, client=client, autoreset="same-step")
        unary.reset()
        assert unary.step(plan[0]).observations.tobytes() == first.tobytes()
        for actions in plan[1:]:
            a, b = streamed.step(actions), unary.step(actions)
            for name in ("observations", "rewards", "terminated", "truncated", "energy_in"):
                assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert streamed._stream is not None and unary._stream is None
    streamed.close()
    unary.close()
    with Client(client.address, frames=False) as own:  # all its streams to spare
        many = [Batch("hopper", 1, seed=k, client=own) for k in range(MAX_STEP_STREAMS + 2)]
        for batch in many:
            batch.reset()
            batch.step(np.zeros((1, 2), dtype=np.float32))
        assert sum(b._stream is not None for b in many) == MAX_STEP_STREAMS
        for batch in many[:2]:
            batch.close()
        del batch, many[2]  # dropped without close(): its stream is given back too
        for _ in range(3):
            again = Batch("hopper", 1, client=own)
            again.reset()
            again.step(np.zeros((1, 2), dtype=np.float32))
            assert again._stream is not None, "closed and dropped batches gave streams back"
            many.append(again)


def test_snapshot_restore(client):
    batch = Batch("hopper", 1, client=client)
    batch.reset(seeds=[1])
    state = batch.snapshot(0)
    actions = np.full((1, 2), 0.3, dtype=np.float32)
    ahead = batch.step(actions).observations.copy()
    batch.restore(0, state)
    assert np.array_equal(batch.step(actions).observations, ahead)


def test_no_server_at_the_address_fails_fast_naming_it():
    started = time.monotonic()
    with pytest.raises(StanceError) as refused:
        Client("127.0.0.1:1")
    # Not a speed goal: the old behaviour was a 30 s wait, then a bare TimeoutError.
    assert time.monotonic() - started < 10
    assert refused.value.code == grpc.StatusCode.UNAVAILABLE
    assert "127.0.0.1:1" in refused.value.message
    assert "stance serve --addr 127.0.0.1:1" in refused.value.message


def test_a_missing_binary_says_where_it_looked(monkeypatch, tmp_path):
    import stance.client as client_module

    monkeypatch.delenv("STANCE_SERVER_BIN", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    nowhere = tmp_path / "target" / "release" / "stance"
    monkeypatch.setattr(client_module, "server_binary_candidates", lambda: [nowhere])
    with pytest.raises(FileNotFoundError) as missing:
        client_module.find_server_binary()
    assert str(nowhere) in str(missing.value) and str(tmp_path) in str(missing.value)
    assert "cargo build --release -p stance-server" in str(missing.value)


def test_a_server_lost_mid_run_is_named():
    client = Client()
    batch = Batch("hopper", 2, client=client)
    batch.reset()
    client._owned.process.kill()
    client._owned.process.wait()
    with pytest.raises(StanceError) as lost:
        batch.step(np.zeros((2, 2), dtype=np.float32))
    assert f"lost the Stance server at {client.address}" in lost.value.message
    assert "exited with status" in lost.value.message
    client.close()


def test_a_call_cut_off_by_the_request_timeout_is_not_called_a_lost_server():
    # tonic answers CANCELLED to a unary call that runs past --request-timeout. The step
    # is 32 hoppers x 1e6 substeps, over a second of both cores even in lanes (8 of them
    # took ~0.3 s on the CI machine, too close to the timeout to be sure to outlast it).
    server = LocalServer(
        extra_args=["--request-timeout", "0.3", "--max-substeps-per-call", "40000000"]
    )
    client = Client(server.address, frames=False)
    slow = make_config(timing={"substep": 1e-6, "control_tick": 1e-3, "env_step": 1.0})
    batch = Batch("hopper", 32, config=slow, client=client)
    batch.reset()
    request = pb.StepRequest(
        batch_id=batch.batch_id, actions=from_numpy(np.zeros((32, 2), np.float32), "<f4")
    )
    with pytest.raises(StanceError) as cut:
        client.call("Step", request)
    assert cut.value.code == grpc.StatusCode.CANCELLED, cut.value.message
    assert "lost the Stance server" not in cut.value.message
    assert "--request-timeout" in cut.value.message
    assert client.call("ListRobots", pb.ListRobotsRequest()).robots, "the server lives on"
    client.close()
    server.stop()


def test_an_expired_batch_is_named_and_reset_recreates_it():
    server = LocalServer(extra_args=["--idle-timeout", "0.2"])
    client = Client(server.address)
    batch = Batch("hopper", 2, seed=4, client=client)
    first = batch.reset().copy()
    time.sleep(1.0)
    with pytest.raises(StanceError) as expired:
        batch.step(np.zeros((2, 2), dtype=np.float32))
    assert expired.value.code == grpc.StatusCode.NOT_FOUND
    assert "reset() starts a new one" in expired.value.message
    assert np.array_equal(batch.reset(), first), "a new batch with the same seed"
    assert batch.step(np.zeros((2, 2), dtype=np.float32)).observations.shape == (2, 16)
    client.close()
    server.stop()


def test_auto_started_servers_do_not_expire_their_owners_batches():
    client = Client()
    args = client._owned.process.args
    assert args[args.index("--idle-timeout") + 1] == OWNED_IDLE
    client.close()


def test_out_of_range_settings_name_the_field():
    with pytest.raises(ValueError, match="num_envs"):
        Batch("hopper", 0)
    with pytest.raises(ValueError, match="num_envs"):
        Batch("hopper", -3)
    with pytest.raises(ValueError, match="episode_steps.*-1"):
        make_config(episode_steps=-1)
    with pytest.raises(ValueError, match="episode_steps.*2.5"):
        make_config(episode_steps=2.5)
    with pytest.raises(ValueError, match="energy_weight"):
        make_config(energy_weight="lots")


def test_malformed_keywords_are_value_errors_named_as_the_server_names_them():
    """Strings are not numbers (float("4") would pass one through), a section is a dict,
    and every label is the field's path in the request (the server's INVALID_ARGUMENT
    names the same path)."""
    cases = {
        "config.task.energy_weight": {"energy_weight": "4"},
        "config.task.episode_steps": {"episode_steps": "5"},
        r"speed \(config.task.speed_command\)": {"speed": "12"},
        r"height \(config.task.height_command\)": {"height": ("0.5", "0.7")},
        "randomization must be a dict": {"randomization": [1]},
        "timing must be a dict": {"timing": 5},
        "config.mechanics.body_mass": {"mechanics": {"body_mass": "heavy"}},
    }
    for label, keywords in cases.items():
        with pytest.raises(ValueError, match=label):
            make_config(**keywords)


def test_a_client_that_is_not_a_client_is_refused_with_what_to_pass():
    with pytest.raises(TypeError, match=r"client=stance.Client\('unix:/tmp/s.sock'\)"):
        Batch("hopper", 1, client="unix:/tmp/s.sock")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="client must be a stance.Client"):
        Batch("hopper", 1, client=5)  # type: ignore[arg-type]


def test_reset_commands_take_pairs_or_dicts_and_name_a_bad_one(client):
    batch = Batch("hopper", 2, client=client)
    as_pairs = batch.reset(seeds=[1, 2], commands=[(0.5, 0.7), (1.5, 0.6)])
    as_dicts = batch.reset(
        seeds=[1, 2], commands=[{"speed": 0.5, "height": 0.7}, {"height": 0.6, "speed": 1.5}]
    )
    assert np.array_equal(as_pairs, as_dicts)
    assert np.allclose(as_dicts[:, -2:], [[0.5, 0.7], [1.5, 0.6]])
    for bad in ({"speed": 1.0}, {"speed": 1.0, "height": 0.6, "yaw": 0}, "ab", (1.0,), ("1", 2)):
        with pytest.raises(ValueError, match=r"commands\[1\]"):
            batch.reset(commands=[(1.0, 0.6), bad])  # type: ignore[list-item]
    batch.close()


def test_numpy_scalars_are_numbers_for_every_keyword():
    plain = make_config(speed=1.25, height=0.6, energy_weight=4.0)
    assert (
        make_config(speed=np.float32(1.25), height=np.float64(0.6), energy_weight=np.int64(4))
        == plain
    )


def test_a_closed_batch_is_refused_not_silently_reopened(client):
    from stance.envs import StanceEnv

    batch = Batch("hopper", 2, client=client)
    batch.reset()
    batch.close()
    with pytest.raises(StanceError, match="closed") as closed:
        batch.step(np.zeros((2, 2), dtype=np.float32))
    assert closed.value.code == grpc.StatusCode.FAILED_PRECONDITION
    with pytest.raises(StanceError, match="closed"):
        batch.reset()
    assert batch._id is None, "no server-side batch was made again"
    env = StanceEnv("hopper", client=client)
    env.reset(seed=0)
    env.close()
    with pytest.raises(StanceError, match="closed"):
        env.step(np.zeros(2, dtype=np.float32))


def test_seeds_and_sizes_of_the_wrong_kind_are_refused_by_name(client):
    import gymnasium as gym

    from stance.sb3 import StanceVecEnv

    for bad in (1.5, "4", None, True):
        with pytest.raises(ValueError, match="num_envs must be an integer"):
            StanceVecEnv(bad, clients=[client])  # type: ignore[arg-type]
    for bad in ("a", -1, 2**64, 1.5):
        with pytest.raises(ValueError, match="seed"):
            StanceVecEnv(2, clients=[client], seed=bad)  # type: ignore[arg-type]
    # SB3's seed() gives env i seed + i: past 2**64 - 1 it is the ValueError a DummyVecEnv
    # of the same envs raises, not numpy's OverflowError, and the batch keeps serving.
    last = StanceVecEnv(2, clients=[client])
    last.seed(2**64 - 1)
    too_large = r"seeds must lie in \[0, 2\*\*64\), got 18446744073709551616"
    with pytest.raises(ValueError, match=too_large):
        last.reset()
    last.seed(2**64 - 2)
    assert last.reset().shape == (2, *(last.observation_space.shape or ()))
    last.close()
    venv = gym.make_vec(
        "stance/Hopper-v0", num_envs=2, vectorization_mode="vector_entry_point", client=client
    )
    first, _ = venv.reset(seed=np.int64(3))
    again, _ = venv.reset(seed=3)
    assert np.array_equal(first, again), "a numpy integer seeds as the int it is"
    with pytest.raises(ValueError, match=r"seeds must lie in \[0, 2\*\*64\), got -1"):
        venv.reset(seed=[-1, 2])
    venv.close()


def test_bench_refuses_a_measurement_of_no_time():
    for seconds in ("0", "-1", "nan", "inf"):
        done = subprocess.run(
            [sys.executable, "-m", "stance", "bench", "--seconds", seconds],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 2, (seconds, done.stderr)
        assert "--seconds" in done.stderr and "Traceback" not in done.stderr


def test_shape_errors_report_the_shape_passed(client):
    from stance.envs import StanceEnv
    from stance.sb3 import StanceVecEnv

    env = StanceEnv("hopper", client=client)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(2,\).*\(3,\)"):
        env.step(np.zeros(3, dtype=np.float32))
    env.close()
    venv = StanceVecEnv(2, clients=[client])
    venv.reset()
    with pytest.raises(ValueError, match=r"\(2, 2\).*\(4,\)"):
        venv.step(np.zeros(4, dtype=np.float32))
    venv.close()


def test_cli_errors_are_one_line():
    done = subprocess.run(
        [sys.executable, "-m", "stance", "evaluate", "raibert", "--server", "127.0.0.1:1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "127.0.0.1:1" in lines[0], done.stderr


def test_undefined_episode_statistics_are_nan_not_zero():
    import math

    from stance.batch import stats_dict

    backwards = pb.EpisodeStats(
        distance=-0.10, energy_in=5.0, energy_out=2.0, efficiency=0.4, efficiency_defined=True
    )
    stats = stats_dict(backwards)
    assert math.isnan(stats["cost_of_transport"]) and math.isnan(stats["specific_resistance"])
    assert stats["efficiency"] == pytest.approx(0.4)
    # Running backward is transport too: per metre travelled either way.
    ran_backward = stats_dict(
        pb.EpisodeStats(distance=-8.5, cost_of_transport=0.7, per_distance_defined=True)
    )
    assert ran_backward["cost_of_transport"] == pytest.approx(0.7)
    idle = stats_dict(
        pb.EpisodeStats(
            distance=0.5, cost_of_transport=0.0, energy_in=0.0, per_distance_defined=True
        )
    )
    assert math.isnan(idle["efficiency"]) and idle["cost_of_transport"] == 0.0
    # The server flags ideal-mode efficiency as not applicable: NaN even with input.
    ideal = stats_dict(pb.EpisodeStats(distance=0.5, energy_in=5.0, efficiency=1.9))
    assert math.isnan(ideal["efficiency"])


def test_a_server_of_another_major_version_is_refused_at_connect():
    from concurrent.futures import ThreadPoolExecutor

    from grpc_health.v1 import health, health_pb2, health_pb2_grpc

    # A stand-in for a stance.v2 server: healthy, but without stance.v1.StanceService.
    server = grpc.server(ThreadPoolExecutor(max_workers=2))
    servicer = health.HealthServicer()
    servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    servicer.set("stance.v2.StanceService", health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with pytest.raises(StanceError) as mismatch:
            Client(f"127.0.0.1:{port}")
        assert mismatch.value.code == grpc.StatusCode.FAILED_PRECONDITION
        assert "stance.v1.StanceService" in mismatch.value.message
        assert f"127.0.0.1:{port}" in mismatch.value.message
    finally:
        server.stop(0)


def test_the_real_server_speaks_this_clients_major_version(client):
    from stance.client import PROTOCOL_MAJOR, SERVICE

    assert (SERVICE, PROTOCOL_MAJOR) == ("stance.v1.StanceService", 1)
    assert Client(client.address).robots(), "the connect-time check passes"


def test_a_token_server_needs_the_token(tmp_path):
    token = tmp_path / "token"
    token.write_text("sesame\n")
    server = LocalServer(extra_args=["--auth-token-file", str(token)])
    try:
        with pytest.raises(StanceError) as refused:
            Client(server.address).robots()
        assert refused.value.code == grpc.StatusCode.UNAUTHENTICATED
        client = Client(server.address, auth_token="sesame", frames=False)
        assert set(client.robots()) == {"hopper", "biped"}
        batch = Batch("hopper", 1, client=client)
        batch.reset()
        batch.step(np.zeros((1, 2), dtype=np.float32))
        assert batch._stream is not None, "StepStream carries the token too"
        again = pickle.loads(pickle.dumps(client))
        assert set(again.robots()) == {"hopper", "biped"}
    finally:
        server.stop()


def test_a_step_stream_outlives_the_request_timeout():
    """--request-timeout bounds each call; a StepStream lives as long as training does."""
    server = LocalServer(extra_args=["--request-timeout", "0.5"])
    try:
        client = Client(server.address, frames=False)
        batch = Batch("hopper", 1, client=client, autoreset="next-step")
        batch.reset()
        batch.step(np.zeros((1, 2), dtype=np.float32))
        stream = batch._stream
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            batch.step(np.zeros((1, 2), dtype=np.float32))
        assert stream is not None and batch._stream is stream and stream.open
        client.close()
    finally:
        server.stop()
