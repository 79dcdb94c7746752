"""Local servers listen on a Unix-domain socket in a private folder by default; TCP stays
available; every way of making environments works over the socket."""

from __future__ import annotations

import stat
from pathlib import Path

import numpy as np
import pytest

from stance import client as stance_client
from stance.client import LocalServer, local_transport
from stance.sb3 import StanceVecEnv

pytestmark = pytest.mark.skipif(not stance_client.UNIX_SOCKETS, reason="no Unix sockets here")


def _socket_of(address: str) -> Path:
    assert address.startswith("unix:"), address
    return Path(address.removeprefix("unix:"))


def test_local_servers_default_to_a_socket_only_their_user_can_reach():
    server = LocalServer()
    socket = _socket_of(server.address)
    try:
        assert server.transport == "unix"
        assert stat.S_ISSOCK(socket.stat().st_mode)
        folder_mode = stat.S_IMODE(socket.parent.stat().st_mode)
        assert folder_mode == 0o700, oct(folder_mode)
        with stance_client.Client(server.address) as client:
            assert "hopper" in client.robots()
    finally:
        server.stop()
    assert server.process.poll() is not None
    assert not socket.parent.exists(), "the socket's folder outlived its server"


def test_tcp_stays_available(monkeypatch):
    for server in (LocalServer(transport="tcp"), LocalServer(port=0)):
        try:
            assert server.transport == "tcp"
            host, port = server.address.rsplit(":", 1)
            assert host == "127.0.0.1" and int(port) > 0
            with stance_client.Client(server.address) as client:
                assert "biped" in client.robots()
        finally:
            server.stop()
    monkeypatch.setenv(stance_client.LOCAL_TRANSPORT, "tcp")
    with stance_client.Client() as owned:
        assert not owned.address.startswith("unix:"), owned.address
        assert "hopper" in owned.robots()


def test_transport_choices_are_checked(monkeypatch):
    assert local_transport(None, tcp_given=False) == "unix"
    assert local_transport(None, tcp_given=True) == "tcp"
    with pytest.raises(ValueError, match="transport: expected one of unix, tcp"):
        local_transport("pipe", tcp_given=False)
    with pytest.raises(ValueError, match="takes no host or port"):
        LocalServer(transport="unix", host="127.0.0.1")
    monkeypatch.setenv(stance_client.LOCAL_TRANSPORT, "udp")
    with pytest.raises(ValueError, match="STANCE_LOCAL_TRANSPORT: expected"):
        LocalServer()


def test_the_shared_server_gym_make_and_vec_envs_run_over_the_socket(client, monkeypatch):
    import gymnasium as gym

    import stance  # noqa: F401 - registers the ids

    assert client.address.startswith("unix:"), "the suite's own server is on a socket"
    monkeypatch.setenv("STANCE_ADDRESS", client.address)
    env = gym.make("stance/Hopper-v0")
    observation, _ = env.reset(seed=3)
    for _ in range(5):
        observation, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert observation.shape == (16,) and np.isfinite(reward)
    env.close()
    venv = StanceVecEnv(8, "hopper", seed=1, clients=[client])
    observations = venv.reset()
    observations, rewards, _, _ = venv.step(np.zeros((8, 2), dtype=np.float32))
    assert observations.shape == (8, 16) and np.isfinite(rewards).all()
    venv.close()


def test_subproc_workers_start_their_own_servers_on_sockets(short_tmp, monkeypatch):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from stance.envs import StanceEnv

    for name in ("STANCE_ADDRESS", stance_client.INHERITED_ADDRESS):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("TMPDIR", str(short_tmp))  # where the workers' sockets go
    venv = SubprocVecEnv([lambda: StanceEnv("hopper") for _ in range(2)], start_method="spawn")
    try:
        venv.reset()
        _, rewards, _, _ = venv.step(np.zeros((2, 2), dtype=np.float32))
        assert np.isfinite(rewards).all()
        sockets = sorted(short_tmp.glob("stance-*/serve.sock"))
        assert len(sockets) == 2, f"one server per worker, each on its socket: {sockets}"
    finally:
        venv.close()
    assert list(short_tmp.iterdir()) == [], "the workers' socket folders outlived them"
