"""Stance servers on a Ray cluster, and environments spread over them (extra ``stance[ray]``).

One ``stance serve`` runs on each node as a Ray actor (:func:`start_servers`); SB3 users spread
a :class:`~stance.sb3.StanceVecEnv` over them (:func:`vec_env`), gymnasium vector users get
one batch per server (:func:`make_vec`), and RLlib env runners each step a batch on the
server of their own node (:func:`register_rllib_envs`)::

    import ray
    import stance.ray

    ray.init()
    with stance.ray.start_servers(threads=4) as servers:  # one server per alive node
        venv = stance.ray.vec_env(64, servers)          # SB3 VecEnv across the nodes
        ...

**The server binary on the nodes.** Each actor runs the binary its node finds, in this order:
``STANCE_SERVER_BIN``, the checkout's ``target/release/stance`` when the package is a
checkout's source tree, the wheel's own (in the interpreter's scripts folder), then
``stance`` on ``PATH`` (:func:`stance.client.find_server_binary`). Ship it with the wheel,
install it on the nodes' image, or pass it through Ray's ``runtime_env``
(``{"env_vars": {"STANCE_SERVER_BIN": ...}}`` with the file in ``working_dir`` or
``py_modules``). A node without one fails the actor with a :class:`ServerStartError` naming
the node.

**Lifetime.** A server is the actor's child process and is started with
``--exit-with-parent`` on a stdin pipe: it stops when the actor stops, is killed, or its node
dies. Actors are not detached: they end with the driver that started them.

**Addresses.** A server binds its node's Ray IP address (``ray.util.get_node_ip_address()``)
on a free port (or ``port``). Between nodes, the servers' traffic is plain gRPC: on a shared
network pass ``extra_args=["--auth-token-file", PATH]`` and give the clients the same token
(``STANCE_AUTH_TOKEN`` in the job's ``runtime_env``; the README's "Running on a Ray cluster").
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import grpc
import gymnasium as gym
import numpy as np

try:
    import ray
except ModuleNotFoundError as missing:  # say which extra brings Ray
    if missing.name != "ray":  # Ray is there, and one of its own dependencies is not
        raise
    raise ModuleNotFoundError(
        "stance.ray needs Ray: pip install 'stance-rl[ray]' (ray[rllib,tune] and SB3)",
        name=missing.name,
    ) from missing
from ray.util.scheduling_strategies import (
    NodeAffinitySchedulingStrategy,
    PlacementGroupSchedulingStrategy,
)
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from stance.client import Client, LocalServer, StanceError, wait_until_serving

if TYPE_CHECKING:
    from stance.sb3 import StanceVecEnv

NAMESPACE = "stance"
"""The Ray namespace of the server actors."""

ACTOR_PREFIX = "stance-server-"
"""Server actors are named ``stance-server-<group>-<i>`` in :data:`NAMESPACE` (``i`` in
placement order), so that env runners find them by ``group`` (default ``"default"``)."""


class ServerStartError(RuntimeError):
    """A server could not be started on a node (no binary there, or it did not serve)."""


@dataclass(frozen=True)
class ServerInfo:
    """Where one server runs."""

    address: str
    """``host:port`` to connect to."""
    node_id: str
    """Ray node id (hex)."""
    node_ip: str
    """The node's Ray IP address."""
    pid: int
    """Process id of ``stance serve`` on that node."""


class ServerActor:
    """A Ray actor owning one ``stance serve`` on its node (made remote by
    :func:`start_servers`)."""

    def __init__(
        self, threads: int, extra_args: Sequence[str], startup_timeout: float, port: int
    ) -> None:
        self.node_id = ray.get_runtime_context().get_node_id()
        self.node_ip = ray.util.get_node_ip_address()
        try:
            self.server = LocalServer(
                threads=threads, host=self.node_ip, port=port, extra_args=list(extra_args)
            )
            wait_until_serving(self.server.address, timeout=startup_timeout)
        except (FileNotFoundError, RuntimeError, TimeoutError) as error:
            raise ServerStartError(
                f"could not start a Stance server on node {self.node_ip} "
                f"(node id {self.node_id}): {error}"
            ) from None

    def info(self) -> ServerInfo:
        """Where this server runs."""
        return ServerInfo(self.server.address, self.node_id, self.node_ip, self.server.process.pid)

    def alive(self) -> bool:
        """Whether the server process is still running."""
        return self.server.process.poll() is None

    def stop(self) -> None:
        """Stops the server (the actor stays until it is killed)."""
        self.server.stop()


class Servers:
    """Stance servers placed on a Ray cluster by :func:`start_servers`.

    ``infos[i]`` says where server ``i`` runs; :attr:`addresses` are what clients connect to.
    :meth:`shutdown` (or leaving the ``with`` block) stops them.
    """

    def __init__(self, actors: list[Any], infos: list[ServerInfo], group: Any | None) -> None:
        self.actors = actors
        self.infos = infos
        self._group = group

    @property
    def addresses(self) -> list[str]:
        """``host:port`` of every server, in placement order."""
        return [info.address for info in self.infos]

    def alive(self) -> list[bool]:
        """Whether each server still answers (its actor and its process are up)."""
        answers = []
        for actor in self.actors:
            try:
                answers.append(bool(ray.get(actor.alive.remote(), timeout=10)))
            except (ray.exceptions.RayError, TimeoutError):
                answers.append(False)
        return answers

    def shutdown(self) -> None:
        """Stops every server and its actor (idempotent)."""
        for actor in self.actors:
            try:
                ray.get(actor.stop.remote(), timeout=10)
            except (ray.exceptions.RayError, TimeoutError):
                pass  # already gone: its server went with it
            ray.kill(actor)
        self.actors = []
        if self._group is not None:
            ray.util.remove_placement_group(self._group)
            self._group = None

    def __enter__(self) -> Servers:
        return self

    def __exit__(self, *_: object) -> None:
        self.shutdown()


def alive_nodes() -> list[dict[str, Any]]:
    """The cluster's alive nodes (``ray.nodes()`` entries)."""
    return [node for node in ray.nodes() if node.get("Alive")]


def start_servers(
    num_servers: int | None = None,
    threads: int = 1,
    extra_args: Sequence[str] = (),
    startup_timeout: float = 60.0,
    runtime_env: dict[str, Any] | None = None,
    group: str = "default",
    num_cpus: float | None = None,
    port: int = 0,
) -> Servers:
    """Starts Stance servers on the connected Ray cluster and waits until each is SERVING.

    ``num_servers=None`` puts one server on every alive node (node-affinity scheduling, so the
    placement is exact). A number instead places that many on distinct nodes through a
    placement group with the ``STRICT_SPREAD`` strategy (at most one per node; it waits for
    nodes with the CPUs free). Each server runs ``threads`` simulation threads and reserves
    ``num_cpus`` Ray CPUs (default ``threads``; less lets trainers share the node's cores);
    ``extra_args`` go to ``stance serve``;
    ``runtime_env`` is the actors' Ray runtime environment (for example
    ``{"env_vars": {"STANCE_SERVER_BIN": "/opt/stance/bin/stance"}}``); ``group`` names this
    set of servers for :func:`server_infos` (one set per group at a time); ``port`` is the
    port every server listens on (default 0: a free one per node; a fixed port suits
    firewalled clusters, one server per node).
    """
    if not ray.is_initialized():
        raise RuntimeError("call ray.init() (or ray.init(address=...)) before start_servers()")
    remote_actor = ray.remote(ServerActor)
    cpus = float(threads if num_cpus is None else num_cpus)
    options: list[dict[str, Any]] = []
    placement = None
    if num_servers is None:
        for node in alive_nodes():
            strategy = NodeAffinitySchedulingStrategy(node_id=node["NodeID"], soft=False)
            options.append({"scheduling_strategy": strategy})
    else:
        if num_servers < 1:
            raise ValueError(f"num_servers must be at least 1, got {num_servers}")
        nodes = len(alive_nodes())
        if num_servers > nodes:
            raise ValueError(
                f"num_servers={num_servers} servers cannot go on distinct nodes: the cluster "
                f"has {nodes} alive nodes"
            )
        placement = ray.util.placement_group(
            [{"CPU": float(cpus)}] * num_servers, strategy="STRICT_SPREAD"
        )
        ray.get(placement.ready(), timeout=startup_timeout)
        for index in range(num_servers):
            strategy = PlacementGroupSchedulingStrategy(
                placement_group=placement, placement_group_bundle_index=index
            )
            options.append({"scheduling_strategy": strategy})
    taken = _server_names(group)
    if taken:
        raise RuntimeError(
            f"Stance servers of group {group!r} already run on this cluster ({taken}): shut "
            "them down first (Servers.shutdown), connect to them with server_addresses(), or "
            "start these under another group"
        )
    actors = [
        remote_actor.options(
            name=f"{ACTOR_PREFIX}{group}-{index}",
            namespace=NAMESPACE,
            num_cpus=cpus,
            max_restarts=0,
            runtime_env=runtime_env,
            **option,
        ).remote(threads, list(extra_args), startup_timeout, port)
        for index, option in enumerate(options)
    ]
    try:
        infos = ray.get([actor.info.remote() for actor in actors], timeout=startup_timeout + 30)
    except ray.exceptions.RayActorError as error:
        for actor in actors:
            ray.kill(actor)
        if placement is not None:
            ray.util.remove_placement_group(placement)
        # The actor's constructor error arrives as text inside Ray's; keep its own line.
        text = str(error)
        lines = [line for line in text.splitlines() if "could not start a Stance server" in line]
        message = lines[-1].split("ServerStartError: ")[-1] if lines else text
        raise ServerStartError(message) from None
    return Servers(actors, infos, placement)


def _server_names(group: str) -> list[str]:
    prefix = f"{ACTOR_PREFIX}{group}-"
    names = [
        entry["name"]
        for entry in ray.util.list_named_actors(all_namespaces=True)
        if entry.get("namespace") == NAMESPACE and entry["name"].startswith(prefix)
    ]
    return sorted(names, key=lambda name: int(name[len(prefix) :]))


def server_infos(group: str = "default", timeout: float = 30.0) -> list[ServerInfo]:
    """Where the cluster's Stance servers of ``group`` run (those :func:`start_servers`
    placed), from any process connected to the cluster; waits up to ``timeout`` seconds for
    the first one."""
    deadline = time.monotonic() + timeout
    while True:
        names = _server_names(group)
        if names:
            actors = [ray.get_actor(name, namespace=NAMESPACE) for name in names]
            return list(ray.get([actor.info.remote() for actor in actors], timeout=timeout))
        if time.monotonic() > deadline:
            raise ServerStartError(
                f"no Stance server of group {group!r} runs on this Ray cluster: call "
                "stance.ray.start_servers() in the driver first"
            )
        time.sleep(0.2)


def server_addresses(group: str = "default", timeout: float = 30.0) -> list[str]:
    """``host:port`` of every Stance server of ``group`` (see :func:`server_infos`)."""
    return [info.address for info in server_infos(group, timeout)]


def local_server_address(group: str = "default", timeout: float = 30.0) -> str:
    """The address of the Stance server of ``group`` on this process's node (what an env
    runner uses); a server of another node, chosen by this process's id, when this node has
    none."""
    infos = server_infos(group, timeout)
    node_id = ray.get_runtime_context().get_node_id()
    for info in infos:
        if info.node_id == node_id:
            return info.address
    return infos[os.getpid() % len(infos)].address


def vec_env(
    num_envs: int, servers: Servers | None = None, recover: bool = False, **kwargs: Any
) -> VecEnv:
    """An SB3 :class:`~stance.sb3.StanceVecEnv` of ``num_envs`` environments split across
    ``servers`` (default: every server on the cluster), stepped concurrently; keywords as
    ``StanceVecEnv`` (``robot``, ``seed``, config keywords).

    A server that dies mid-training makes ``step`` raise :class:`~stance.StanceError`
    (``UNAVAILABLE``, naming the server); with ``recover=True`` the environments move to the
    surviving servers instead and their episodes are truncated (:class:`RecoveringVecEnv`).
    """
    from stance.sb3 import StanceVecEnv

    addresses = servers.addresses if servers is not None else server_addresses()
    if recover:
        return RecoveringVecEnv(num_envs, addresses, **kwargs)
    return StanceVecEnv(num_envs, addresses=addresses[:num_envs], **kwargs)


def rllib_env_creator(robot: str) -> Any:
    """An RLlib env creator for ``robot``: given ``num_envs`` (RLlib's vector entry point,
    ``gym_env_vectorize_mode="vector_entry_point"``) a :class:`~stance.envs.StanceVectorEnv`
    of that many environments in one batch, else one :class:`~stance.envs.StanceEnv`; on the
    server of the env runner's node (of ``server_group``, default ``"default"``) unless the
    env config names an ``address``. Other env config keys are ``gymnasium.make`` keywords,
    over the id's registered ones (its robot and reward weights), as ``gymnasium.make``
    takes them."""
    from stance.envs import BipedEnv, BipedVectorEnv, HopperEnv, HopperVectorEnv

    single, vector = {
        "hopper": (HopperEnv, HopperVectorEnv),
        "biped": (BipedEnv, BipedVectorEnv),
    }[robot]
    registered = gym.spec(f"stance/{robot.title()}-v0").kwargs

    def create(env_config: dict[str, Any]) -> Any:
        config = {**registered, **env_config}
        num_envs = config.pop("num_envs", None)
        group = config.pop("server_group", "default")
        client = Client(config.pop("address", None) or local_server_address(group))
        if num_envs is None:
            return single(client=client, **config)
        return vector(int(num_envs), client=client, **config)

    return create


def register_rllib_envs() -> None:
    """Registers ``stance/Hopper-v0`` and ``stance/Biped-v0`` with Ray's env registry, so
    ``AlgorithmConfig.environment("stance/Hopper-v0", env_config={...})`` builds them on every
    env runner (see :func:`rllib_env_creator`)."""
    from ray.tune.registry import register_env

    for env_id, robot in (("stance/Hopper-v0", "hopper"), ("stance/Biped-v0", "biped")):
        register_env(env_id, rllib_env_creator(robot))


class RecoveringVecEnv(VecEnvWrapper):
    """A :func:`vec_env` that survives the loss of servers (``vec_env(..., recover=True)``).

    When a step fails because a server has gone (gRPC ``UNAVAILABLE``), the environments are
    re-created over the servers that still answer and every episode is truncated: that step
    returns the new first observations, ``dones`` all true, ``infos[i]["terminal_observation"]``
    the last observation the caller saw, ``infos[i]["TimeLimit.truncated"]`` true and
    ``infos[i]["stance_servers_lost"]`` the lost addresses. All episodes end, not only those of
    the lost server, because a failed step has already advanced the batches on the servers
    that answered: what the caller saw and what they hold no longer agree. With no server
    left the error is raised.
    """

    def __init__(self, num_envs: int, addresses: Sequence[str], **kwargs: Any) -> None:
        self._num_envs = num_envs
        self._addresses = list(addresses)
        self._kwargs = kwargs
        self._generation = 0
        super().__init__(self._build(self._addresses))
        self._last_observations: np.ndarray | None = None

    def _build(self, addresses: Sequence[str]) -> StanceVecEnv:
        from stance.sb3 import StanceVecEnv

        kwargs = dict(self._kwargs)
        # A fresh generation draws fresh episodes: seed + generation * num_envs keeps every
        # environment's seed distinct from all earlier ones.
        kwargs["seed"] = int(kwargs.get("seed", 0)) + self._generation * self._num_envs
        return StanceVecEnv(self._num_envs, addresses=list(addresses)[: self._num_envs], **kwargs)

    def reset(self) -> np.ndarray:
        """Resets the wrapped VecEnv."""
        observations = np.asarray(self.venv.reset())
        self._last_observations = observations.copy()
        return observations

    def step_wait(self) -> Any:
        """Steps the wrapped VecEnv, recovering from a lost server as the class says."""
        try:
            observations, rewards, dones, infos = self.venv.step_wait()
        except StanceError as error:
            if error.code != grpc.StatusCode.UNAVAILABLE:
                raise
            return self._recover(error)
        self._last_observations = np.asarray(observations).copy()
        return observations, rewards, dones, infos

    def _recover(self, error: StanceError) -> Any:
        surviving, lost = [], []
        for address in self._addresses:
            try:
                wait_until_serving(address, timeout=2.0)
                surviving.append(address)
            except StanceError:  # UNAVAILABLE: nothing serves there any more
                lost.append(address)
        if not surviving:
            raise error
        try:
            self.venv.close()
        except StanceError:
            pass  # the lost server cannot free its batch
        self._generation += 1
        self._addresses = surviving
        self.venv = self._build(surviving)
        observations = np.asarray(self.venv.reset())
        last = self._last_observations if self._last_observations is not None else observations
        infos = [
            {
                "terminal_observation": last[i].copy(),
                "TimeLimit.truncated": True,
                "stance_servers_lost": list(lost),
            }
            for i in range(self._num_envs)
        ]
        self._last_observations = observations.copy()
        rewards = np.zeros(self._num_envs, dtype=np.float32)
        return observations, rewards, np.ones(self._num_envs, dtype=bool), infos


def make_vec(
    num_envs: int,
    servers: Servers | None = None,
    robot: str = "hopper",
    autoreset_mode: Any = "NextStep",
    **config: Any,
) -> SpreadVectorEnv:
    """A gymnasium vector env of ``num_envs`` environments split across ``servers`` (default:
    every server on the cluster): one native :class:`~stance.envs.StanceVectorEnv` batch per
    server, stepped concurrently, with the results of one batch on one server (environment
    ``i`` seeded ``seed + i``); keywords as ``gymnasium.make_vec("stance/Hopper-v0", ...)``.
    """
    addresses = servers.addresses if servers is not None else server_addresses()
    return SpreadVectorEnv(num_envs, addresses, robot, autoreset_mode, **config)


def _concat_infos(infos: list[dict[str, Any]], sizes: list[int]) -> dict[str, Any]:
    """Vector-env infos of consecutive sub-batches as one batch's: each key's per-env array
    concatenated, a sub-batch without the key contributing its empty value (zero, false,
    None) as gymnasium's own vector envs do."""
    keys = [key for info in infos for key in info]
    merged: dict[str, Any] = {}
    for key in dict.fromkeys(keys):
        present = [info.get(key) for info in infos]
        if any(isinstance(value, dict) for value in present):
            merged[key] = _concat_infos([value or {} for value in present], sizes)
            continue
        example = next(np.asarray(value) for value in present if value is not None)
        parts = [
            np.asarray(value)
            if value is not None
            else np.full(size, None if example.dtype == object else 0, dtype=example.dtype)
            for value, size in zip(present, sizes, strict=True)
        ]
        merged[key] = np.concatenate(parts)
    return merged


class SpreadVectorEnv(gym.vector.VectorEnv):
    """Several :class:`~stance.envs.StanceVectorEnv` batches on several servers as one
    gymnasium vector env (see :func:`make_vec`)."""

    def __init__(
        self,
        num_envs: int,
        addresses: Sequence[str],
        robot: str,
        autoreset_mode: Any,
        **config: Any,
    ) -> None:
        from stance.envs import StanceVectorEnv
        from stance.sb3 import _split

        # StanceVecEnv's contiguous split, without the empty parts of more servers than envs.
        self.sizes = [size for size in _split(num_envs, len(addresses)) if size > 0]
        self.parts = [
            StanceVectorEnv(size, robot, autoreset_mode, client=Client(address), **config)
            for size, address in zip(self.sizes, addresses, strict=False)
        ]
        self._offsets = np.cumsum([0, *self.sizes])
        first = self.parts[0]
        self.num_envs = num_envs
        self.single_observation_space = first.single_observation_space
        self.single_action_space = first.single_action_space
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.metadata = dict(first.metadata)
        self._pool = ThreadPoolExecutor(max_workers=len(self.parts))

    def _each(self, work: Any) -> list[Any]:
        return list(self._pool.map(work, range(len(self.parts))))

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets every environment on every server."""

        def reset_part(k: int) -> tuple[np.ndarray, dict[str, Any]]:
            start, stop = int(self._offsets[k]), int(self._offsets[k + 1])
            if isinstance(seed, int):
                part_seed: Any = [seed + i for i in range(start, stop)]
            else:
                part_seed = None if seed is None else list(seed[start:stop])
            part_options = dict(options or {})
            if "reset_mask" in part_options:
                part_options["reset_mask"] = np.asarray(part_options["reset_mask"])[start:stop]
            return self.parts[k].reset(seed=part_seed, options=part_options or None)

        results = self._each(reset_part)
        observations = np.concatenate([r[0] for r in results])
        return observations, _concat_infos([r[1] for r in results], self.sizes)

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Steps every server's batch and gathers the results."""
        actions = np.asarray(actions, dtype=np.float32)

        def step_part(k: int) -> Any:
            return self.parts[k].step(actions[int(self._offsets[k]) : int(self._offsets[k + 1])])

        results = self._each(step_part)
        observations, rewards, terminated, truncated = (
            np.concatenate([r[i] for r in results]) for i in range(4)
        )
        infos = _concat_infos([r[4] for r in results], self.sizes)
        return observations, rewards, terminated, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        """Frees the batches on every server."""
        for part in self.parts:
            part.close()
        self._pool.shutdown()
