"""Stance on a local three-node Ray cluster: placement, spreading, lifetime, faults, RLlib."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
import ray

import stance.ray as stance_ray
from stance.client import StanceError, wait_until_serving
from stance.sb3 import StanceVecEnv


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) is gone for our purposes.
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().split()[2] != "Z"


def _wait_gone(pid: int, timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not _pid_alive(pid):
            return True
        time.sleep(0.1)
    return False


def test_one_server_per_node_each_serving(servers: stance_ray.Servers) -> None:
    nodes = {node["NodeID"] for node in stance_ray.alive_nodes()}
    assert len(servers.infos) == len(nodes) == 3
    assert {info.node_id for info in servers.infos} == nodes
    assert len(set(servers.addresses)) == 3
    for address in servers.addresses:
        wait_until_serving(address, timeout=5)
    assert servers.alive() == [True, True, True]
    # Any process on the cluster finds the same servers by name.
    assert stance_ray.server_addresses() == servers.addresses


def test_spread_vec_env_equals_one_server(servers: stance_ray.Servers) -> None:
    """Environments spread over three nodes give exactly the results of one local server."""
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, size=(40, 9, 2)).astype(np.float32)
    spread = stance_ray.vec_env(9, servers, seed=11, speed=1.0)
    local = StanceVecEnv(9, seed=11, speed=1.0)
    try:
        assert [b.client.address for b in spread.batches] == servers.addresses
        np.testing.assert_array_equal(spread.reset(), local.reset())
        for step in actions:
            a, b = spread.step(step), local.step(step)
            np.testing.assert_array_equal(a[0], b[0])
            np.testing.assert_array_equal(a[1], b[1])
            np.testing.assert_array_equal(a[2], b[2])
    finally:
        spread.close()
        local.close()


def test_placement_group_strict_spread(cluster: object) -> None:
    with stance_ray.start_servers(num_servers=2, group="spread") as two:
        assert len({info.node_id for info in two.infos}) == 2
        assert stance_ray.server_addresses("spread") == two.addresses
    with pytest.raises(ValueError, match="distinct nodes"):
        stance_ray.start_servers(num_servers=4, group="too-many")


def test_fixed_port(cluster: object) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with stance_ray.start_servers(num_servers=1, group="port", port=port) as fixed:
        assert fixed.addresses == [f"127.0.0.1:{port}"]
        wait_until_serving(fixed.addresses[0], timeout=5)


def test_missing_binary_names_the_node(cluster: object) -> None:
    with pytest.raises(stance_ray.ServerStartError, match=r"node 127\.0\.0\.1 \(node id"):
        stance_ray.start_servers(
            num_servers=1,
            group="nobinary",
            runtime_env={"env_vars": {"STANCE_SERVER_BIN": "/nonexistent/stance"}},
        )
    assert not stance_ray._server_names("nobinary")  # the failed group left no actor behind


def test_server_stops_with_its_actor(cluster: object) -> None:
    started = stance_ray.start_servers(num_servers=1, group="lifetime")
    pid = started.infos[0].pid
    assert _pid_alive(pid)
    ray.kill(started.actors[0])  # SIGKILL of the actor's worker: no clean-up code runs
    assert _wait_gone(pid), "the server outlived its actor"
    started.shutdown()


def test_lost_server_raises_or_recovers(cluster: object) -> None:
    with stance_ray.start_servers(group="fault") as fault:
        plain = stance_ray.vec_env(6, fault, seed=0)
        recovering = stance_ray.vec_env(6, fault, recover=True, seed=0)
        plain.reset()
        first = recovering.reset()
        zeros = np.zeros((6, 2), np.float32)
        for _ in range(5):
            plain.step(zeros)
            before, *_ = recovering.step(zeros)
        victim = fault.infos[1]
        ray.kill(fault.actors[1])  # the test: a server actor dies, its server with it
        assert _wait_gone(victim.pid)

        with pytest.raises(StanceError) as raised:
            plain.step(zeros)
        assert raised.value.code == grpc.StatusCode.UNAVAILABLE

        observations, rewards, dones, infos = recovering.step(zeros)
        assert dones.all()
        assert all(info["TimeLimit.truncated"] for info in infos)
        assert all(info["stance_servers_lost"] == [victim.address] for info in infos)
        np.testing.assert_array_equal(
            np.stack([info["terminal_observation"] for info in infos]), before
        )
        assert observations.shape == first.shape
        # The environments now live on the two surviving servers, and keep stepping.
        survivors = [b.client.address for b in recovering.venv.batches]
        assert victim.address not in survivors and len(survivors) == 2
        for _ in range(5):
            observations, rewards, dones, infos = recovering.step(zeros)
        assert np.isfinite(observations).all() and not dones.any()
        recovering.close()


def test_rllib_envs_take_their_ids_keywords_and_refuse_another_robot(
    servers: stance_ray.Servers,
) -> None:
    # As gymnasium.make builds the id: its registered reward weights (the biped's energy
    # weight is its own), and no other robot.
    address = servers.addresses[0]
    biped = stance_ray.rllib_env_creator("biped")({"address": address})
    hoppers = stance_ray.rllib_env_creator("hopper")({"address": address, "num_envs": 2})
    try:
        assert biped.batch.info().default_config.task.energy_weight == 2.0
        assert biped.action_space.shape == (4,)
        assert hoppers.batch.info().default_config.task.energy_weight == 4.0
        assert hoppers.num_envs == 2
    finally:
        biped.close()
        hoppers.close()
    with pytest.raises(ValueError, match="stance/Hopper-v0 is the hopper"):
        stance_ray.rllib_env_creator("hopper")({"address": address, "robot": "biped"})


def test_rllib_ppo_trains_with_env_runners_on_their_nodes(servers: stance_ray.Servers) -> None:
    from ray.rllib.algorithms.ppo import PPOConfig

    stance_ray.register_rllib_envs()
    config = (
        PPOConfig()
        .environment("stance/Hopper-v0", env_config={"speed": 1.0})
        .env_runners(
            num_env_runners=2,
            num_envs_per_env_runner=4,
            gym_env_vectorize_mode="vector_entry_point",
            num_cpus_per_env_runner=0.5,
        )
        .training(train_batch_size_per_learner=400, minibatch_size=100, num_epochs=1)
    )
    algo = config.build_algo()
    try:
        result = algo.train()
        sampled = result["env_runners"]["num_env_steps_sampled_lifetime"]
        assert sampled >= 400

        def where(runner: object) -> tuple[str, str, int]:
            env = runner.env.unwrapped  # type: ignore[attr-defined]
            return (
                env.batch.client.address,
                ray.get_runtime_context().get_node_id(),
                env.num_envs,
            )

        placements = algo.env_runner_group.foreach_env_runner(where, local_env_runner=False)
        by_node = {info.node_id: info.address for info in servers.infos}
        assert len(placements) == 2
        for address, node_id, num_envs in placements:
            assert by_node[node_id] == address  # each runner uses its own node's server
            assert num_envs == 4  # one batch of 4, the native vector env
    finally:
        algo.stop()


EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize(
    ("script", "args", "expect"),
    [
        (
            "rllib_ppo.py",
            ["--runners", "2", "--envs-per-runner", "4", "--iterations", "1"],
            "iteration 1: ",
        ),
        (
            "tune_reward_sweep.py",
            ["--energy-weights", "1", "--tracking-weights", "5", "10", "--iterations", "1"],
            "| energy weight | tracking weight |",
        ),
    ],
)
def test_shipped_examples_run(script: str, args: list[str], expect: str) -> None:
    """The README's Ray examples run as written (each on its own single-node Ray)."""
    # --address local: a Ray of its own; without it ray.init() joins the running test cluster
    # (found through /tmp/ray), whose "default" server group the fixtures already hold.
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args, "--address", "local"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=EXAMPLES,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert expect in done.stdout
    if script == "tune_reward_sweep.py":
        rows = [line for line in done.stdout.splitlines() if line.startswith("| 1.0 |")]
        assert len(rows) == 2  # one per tracking weight, each with a finite episode length
        assert all("nan" not in row.split("|")[4] for row in rows)


def _assert_infos_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in b.items():
        if isinstance(value, dict):
            _assert_infos_equal(a[key], value)
        elif value.dtype == object:  # final observations: arrays or None per env
            for x, y in zip(a[key], value, strict=True):
                assert (x is None and y is None) or np.array_equal(x, y)
        else:
            np.testing.assert_array_equal(a[key], value)


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_spread_gymnasium_vector_env_equals_one_batch(
    servers: stance_ray.Servers, mode: str
) -> None:
    """gymnasium vector users: a vector env spread over three servers steps exactly like one
    StanceVectorEnv batch, autoresets and infos included (episodes end within the run)."""
    from stance.envs import StanceVectorEnv

    spread = stance_ray.make_vec(7, servers, autoreset_mode=mode, episode_steps=15)
    single = StanceVectorEnv(7, autoreset_mode=mode, episode_steps=15)
    rng = np.random.default_rng(5)
    try:
        assert [part.num_envs for part in spread.parts] == [3, 2, 2]
        a, b = spread.reset(seed=4), single.reset(seed=4)
        np.testing.assert_array_equal(a[0], b[0])
        ended = 0
        for _ in range(40):
            actions = rng.uniform(-1, 1, (7, 2)).astype(np.float32)
            a, b = spread.step(actions), single.step(actions)
            for x, y in zip(a[:4], b[:4], strict=True):
                np.testing.assert_array_equal(x, y)
            _assert_infos_equal(a[4], b[4])
            ended += int(np.sum(a[2] | a[3]))
        assert ended >= 7  # every env truncated at 15 steps at least twice
    finally:
        spread.close()
        single.close()


README = Path(__file__).resolve().parents[3] / "README.md"


def test_readme_ray_example_runs(tmp_path: Path) -> None:
    """The README's Ray example runs as written (its own single-node Ray, outside the repo)."""
    blocks = re.findall(r"^```python\n(.*?)^```", README.read_text(), re.S | re.M)
    ray_blocks = [code for code in blocks if "import stance.ray" in code]
    assert ray_blocks
    for code in ray_blocks:
        # RAY_ADDRESS=local: the example's ray.init() starts its own Ray, as on a user's
        # machine, instead of joining the running test cluster (found through /tmp/ray).
        done = subprocess.run(
            [sys.executable, "-c", code],
            cwd=tmp_path,
            env={**os.environ, "RAY_ADDRESS": "local"},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr[-3000:]
        assert "ServerInfo(address=" in done.stdout


def test_token_servers_on_the_cluster(
    cluster: object, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Servers started with a token refuse clients without it; STANCE_AUTH_TOKEN lets them in."""
    token = tmp_path / "token"
    token.write_text("cluster-secret\n")
    extra = ["--auth-token-file", str(token)]
    with stance_ray.start_servers(num_servers=2, group="auth", extra_args=extra) as secured:
        monkeypatch.delenv("STANCE_AUTH_TOKEN", raising=False)
        with pytest.raises(StanceError) as refused:
            stance_ray.vec_env(4, secured, seed=0).reset()
        assert refused.value.code == grpc.StatusCode.UNAUTHENTICATED
        monkeypatch.setenv("STANCE_AUTH_TOKEN", "cluster-secret")
        venv = stance_ray.vec_env(4, secured, seed=0)
        assert venv.reset().shape == (4, 16)
        venv.close()
