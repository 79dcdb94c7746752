"""The contract suite's fixtures: stubs generated from proto/ into a private package, and the
server under test (``--server HOST:PORT``, or a local ``stance serve`` started here).

The suite talks to the server only through these generated stubs: no Rust crate and no
high-level Python client is involved, so it can certify any implementation of stance.v1.
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import grpc
import pytest

ROOT = Path(__file__).resolve().parents[2]
PROTO = ROOT / "proto" / "stance" / "v1" / "stance.proto"
STUB_PACKAGE = "stancecontract"  # the proto's package stays stance.v1 on the wire


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--server", default=None, help="HOST:PORT of the server under test")
    parser.addoption(
        "--server-bin",
        default=os.environ.get("STANCE_SERVER_BIN", str(ROOT / "target" / "release" / "stance")),
        help="binary started for tests that need a server with particular flags",
    )
    parser.addoption(
        "--update-golden", action="store_true", help="rewrite golden.json from this server"
    )


def _generate_stubs() -> Path:
    from grpc_tools import protoc

    out = Path(tempfile.mkdtemp(prefix="stance-contract-"))
    source = out / "src" / STUB_PACKAGE / "v1"
    source.mkdir(parents=True)
    shutil.copy(PROTO, source / "stance.proto")
    include = Path(protoc.__file__).parent / "_proto"
    code = protoc.main(
        [
            "protoc",
            f"-I{out / 'src'}",
            f"-I{include}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            f"{STUB_PACKAGE}/v1/stance.proto",
        ]
    )
    assert code == 0, "protoc failed on proto/stance/v1/stance.proto"
    for package in (out / STUB_PACKAGE, out / STUB_PACKAGE / "v1"):
        (package / "__init__.py").touch()
    return out


_STUBS = _generate_stubs()
sys.path.insert(0, str(_STUBS))
pb: ModuleType = importlib.import_module(f"{STUB_PACKAGE}.v1.stance_pb2")
pb_grpc: ModuleType = importlib.import_module(f"{STUB_PACKAGE}.v1.stance_pb2_grpc")


class LocalServer:
    """``stance serve`` on a free loopback port with extra flags."""

    def __init__(self, binary: str, *flags: str) -> None:
        if not Path(binary).is_file():
            pytest.fail(
                f"no server binary at {binary}: build it (cargo build --release -p stance-server)"
            )
        env = {**os.environ, "RUST_LOG": "warn"}
        self.process = subprocess.Popen(
            [binary, "serve", "--addr", "127.0.0.1:0", *flags],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert self.process.stdout is not None
        line = self.process.stdout.readline().strip()
        assert line.startswith("stance serve: listening on "), line
        self.address = line.rsplit(" ", 1)[1]

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


@pytest.fixture(scope="session")
def server_bin(request: pytest.FixtureRequest) -> str:
    return request.config.getoption("--server-bin")


@pytest.fixture(scope="session")
def external(request: pytest.FixtureRequest) -> str | None:
    return request.config.getoption("--server")


@pytest.fixture(scope="session")
def address(external: str | None, server_bin: str) -> Iterator[str]:
    if external:
        yield external
        return
    server = LocalServer(server_bin)
    yield server.address
    server.stop()


@pytest.fixture()
def own_server(external: str | None, server_bin: str) -> Iterator[Any]:
    """A fresh local server for a test; the caller passes its flags."""
    started: list[LocalServer] = []

    def start(*flags: str) -> LocalServer:
        server = LocalServer(server_bin, *flags)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


def channel(address: str) -> grpc.Channel:
    return grpc.insecure_channel(
        address,
        options=[
            ("grpc.max_receive_message_length", 256 << 20),
            ("grpc.max_send_message_length", 256 << 20),
        ],
    )


@pytest.fixture()
def stub(address: str) -> Iterator[Any]:
    with channel(address) as ch:
        yield pb_grpc.StanceServiceStub(ch)
