"""A local multi-node Ray cluster (three raylets on this machine, loopback only) shared by
the Ray tests, with one Stance server per node."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

# Ray resolves "localhost" to the machine's network address on Linux; these tests keep every
# node, and so every Stance server, on 127.0.0.1.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install 'stance[ray]'")
from ray.cluster_utils import Cluster  # noqa: E402

import stance.ray as stance_ray  # noqa: E402

NODES = 3


@pytest.fixture(scope="session")
def cluster() -> Iterator[Cluster]:
    local = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 2, "include_dashboard": False},
    )
    for _ in range(NODES - 1):
        local.add_node(num_cpus=2)
    ray.init(address=local.address, include_dashboard=False, log_to_driver=False)
    yield local
    ray.shutdown()
    local.shutdown()


@pytest.fixture(scope="session")
def servers(cluster: Cluster) -> Iterator[stance_ray.Servers]:
    with stance_ray.start_servers(threads=1) as started:
        yield started
