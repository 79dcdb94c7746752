"""Connection to a Stance server, started locally when no address is given.

`Client()` with no address (and no ``STANCE_ADDRESS``) starts ``stance serve`` on a
Unix-domain socket in a private temporary folder (Linux, macOS; a free loopback port
elsewhere, or with ``STANCE_LOCAL_TRANSPORT=tcp``), waits until its health service reports
SERVING, and stops it when the client is closed or the interpreter exits. The server is
started with ``--exit-with-parent`` and a pipe on its stdin, so it also stops when its owner
dies without running ``atexit`` (SIGTERM, SIGKILL, a multiprocessing worker leaving through
``os._exit``): no server outlives the process that started it.

Environments made without a client (``gymnasium.make``) share one server per process
(:func:`shared_client`). That process publishes the address in ``STANCE_INHERITED_ADDRESS``
so that its child processes (``AsyncVectorEnv`` / ``SubprocVecEnv`` workers) connect to the
same server instead of starting one each. The gRPC channel is opened lazily in the process
that uses it, so objects holding a client pickle.
"""

from __future__ import annotations

import atexit
import os
import queue
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from stance.frames import CALLS, STEP_RAW, FrameRefused, FramesConnection
from stance.v1 import stance_pb2 as pb
from stance.v1 import stance_pb2_grpc as pb_grpc

MAX_MESSAGE_BYTES = 256 << 20
MAX_STEP_STREAMS = 8
"""Most :class:`StepStream` calls one client keeps open at once (a quarter of the server's
default ``--max-streams-per-connection``, 32, so that unary calls always find a slot);
batches beyond them step with unary calls."""
MAX_FRAME_CONNECTIONS = 8
"""Most frames connections one client keeps (one per thread calling at once); calls
beyond them go over gRPC."""
FRAMES_RETRY_SECONDS = 1.0
"""How long a client whose server has not yet spoken frames goes over gRPC before it tries
frames again. A first frames connection closed unanswered is an older server, or one at
its ``--max-connections-per-client``; retrying costs an older server one connect a
second."""
_CHANNEL_OPTIONS: list[tuple[str, int | str]] = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
]

_DTYPES: dict[pb.Dtype, np.dtype[Any]] = {
    pb.DTYPE_FLOAT32: np.dtype("<f4"),
    pb.DTYPE_FLOAT64: np.dtype("<f8"),
    pb.DTYPE_BOOL: np.dtype("?"),
    pb.DTYPE_UINT64: np.dtype("<u8"),
}
_PROTO_DTYPES: dict[str, pb.Dtype] = {np.dtype(v).str: k for k, v in _DTYPES.items()}


class StanceError(RuntimeError):
    """The server refused a call; ``code`` is the gRPC status code.

    ``StanceError(error)`` and ``StanceError("CODE: message")`` rebuild one from another or
    from its text, as gymnasium's ``AsyncVectorEnv`` does when it re-raises a worker's
    exception in the parent (``exctype(value)``)."""

    def __init__(
        self, code: grpc.StatusCode | StanceError | str, message: str | None = None
    ) -> None:
        if isinstance(code, StanceError):
            code, message = code.code, code.message
        elif isinstance(code, str):
            name, _, rest = code.partition(": ")
            known = name in grpc.StatusCode.__members__ and rest
            code, message = (
                (grpc.StatusCode[name], rest) if known else (grpc.StatusCode.UNKNOWN, code)
            )
        super().__init__(f"{code.name}: {message}")
        self.code: grpc.StatusCode = code
        self.message: str = message or ""

    def __reduce__(self) -> tuple[type[StanceError], tuple[grpc.StatusCode, str]]:
        # Pickled with its code and message (worker processes forward it to their parent).
        return StanceError, (self.code, self.message)


def to_numpy(tensor: pb.Tensor) -> np.ndarray:
    """A read-only view of a tensor's bytes (no copy)."""
    dtype = _DTYPES.get(tensor.dtype)
    if dtype is None:
        raise ValueError(f"unknown tensor dtype {tensor.dtype}")
    array: np.ndarray = np.frombuffer(tensor.data, dtype=dtype)
    shape = tensor.shape
    if len(shape) == 1 and shape[0] == array.size:
        return array  # already this shape (a reshape costs more than the rest here)
    return array.reshape(tuple(shape))


def from_numpy(array: np.ndarray, dtype: str) -> pb.Tensor:
    """A tensor of ``array`` converted to ``dtype`` (e.g. ``"<f4"``), row-major."""
    converted = np.ascontiguousarray(array, dtype=np.dtype(dtype))
    return pb.Tensor(
        dtype=_PROTO_DTYPES[converted.dtype.str],
        shape=list(converted.shape),
        data=converted.tobytes(),
    )


def server_binary_candidates() -> list[Path]:
    """Where :func:`find_server_binary` looks after ``STANCE_SERVER_BIN``, in order: when
    this package is the source tree of a Stance checkout (an editable install of
    ``clients/python``), that checkout's build output (``target/release``, ``target/debug``);
    then the scripts folder of this Python installation, where the wheel (``pip install
    stance-rl``) puts the server it ships."""
    # src/stance/client.py in clients/python of the repository's root
    parents = Path(__file__).resolve().parents
    root = parents[min(4, len(parents) - 1)]
    in_checkout = (root / "Cargo.toml").is_file() and (root / "proto" / "stance").is_dir()
    checkout = [root / "target" / profile / "stance" for profile in ("release", "debug")]
    name = "stance.exe" if os.name == "nt" else "stance"
    scripts = {Path(sysconfig.get_path("scripts")), Path(sys.executable).parent}
    return (checkout if in_checkout else []) + sorted(folder / name for folder in scripts)


def find_server_binary() -> Path:
    """The ``stance`` server binary: ``STANCE_SERVER_BIN``, then the checkout's build output
    (in a checkout) or the one shipped with this package (:func:`server_binary_candidates`),
    then ``PATH``."""
    explicit = os.environ.get("STANCE_SERVER_BIN")
    if explicit:
        path = Path(explicit)
        if path.is_file():
            return path
        raise FileNotFoundError(f"STANCE_SERVER_BIN={explicit} is not a file")
    candidates = server_binary_candidates()
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    on_path = shutil.which("stance")
    if on_path:
        return Path(on_path)
    raise FileNotFoundError(
        "no stance server binary found; looked at STANCE_SERVER_BIN (unset), at "
        f"{', '.join(str(c) for c in candidates)} and on PATH ({os.environ.get('PATH', '')}). "
        "Install the wheel (`pip install stance-rl`, which ships the server), or build it "
        "with `cargo build --release -p stance-server` in the repository, or set "
        "STANCE_SERVER_BIN, or pass an address (or set STANCE_ADDRESS) of a running server"
    )


OWNED_IDLE = "315360000"  # s, ten years: the idle timeout of servers the client starts


LOCAL_TRANSPORT = "STANCE_LOCAL_TRANSPORT"
"""Environment variable choosing how :class:`LocalServer` listens by default: ``unix`` or
``tcp``."""
TRANSPORTS = ("unix", "tcp")
UNIX_SOCKETS = os.name == "posix"
"""Whether this platform has Unix-domain sockets (``stance serve --addr unix:PATH``)."""
_SOCKET_PATH_BYTES = 100  # sun_path holds 108 bytes on Linux, 104 on macOS, NUL included


def local_transport(transport: str | None, tcp_given: bool) -> str:
    """How a :class:`LocalServer` listens: ``transport`` if given; ``"tcp"`` when a host or
    port was (``tcp_given``); else ``STANCE_LOCAL_TRANSPORT``; else ``"unix"`` where the
    platform has Unix-domain sockets and ``"tcp"`` elsewhere."""
    chosen = transport or ("tcp" if tcp_given else None) or os.environ.get(LOCAL_TRANSPORT)
    chosen = chosen or ("unix" if UNIX_SOCKETS else "tcp")
    source = "transport" if transport else LOCAL_TRANSPORT
    if chosen not in TRANSPORTS:
        raise ValueError(f"{source}: expected one of {', '.join(TRANSPORTS)}, got {chosen!r}")
    if chosen == "unix" and tcp_given:
        raise ValueError("transport: 'unix' takes no host or port (they are for 'tcp')")
    if chosen == "unix" and not UNIX_SOCKETS:
        raise ValueError(f"{source}: this platform has no Unix-domain sockets; use 'tcp'")
    return chosen


def _private_socket_path() -> tuple[str, Path]:
    """A socket path in a new folder only this user may enter (``mkdtemp``: mode 0700),
    so no other local user can connect; and that folder."""
    folder = Path(tempfile.mkdtemp(prefix="stance-"))
    if len(os.fsencode(folder / "serve.sock")) > _SOCKET_PATH_BYTES:
        folder.rmdir()  # a long TMPDIR (macOS): sockets need a short path
        folder = Path(tempfile.mkdtemp(prefix="stance-", dir="/tmp"))
    return f"unix:{folder / 'serve.sock'}", folder


class LocalServer:
    """A ``stance serve`` child process, owned by the process that starts it.

    ``transport="unix"`` (the default where Unix-domain sockets exist, unless ``host`` or
    ``port`` is given, or ``STANCE_LOCAL_TRANSPORT=tcp`` is set): on a socket in a private
    temporary folder (only this user can connect; one call costs less than over loopback
    TCP), removed when the server stops. ``transport="tcp"``: on ``host`` (default
    loopback) at ``port`` (default 0: a free one). :attr:`address` is what clients dial
    (``unix:/path`` or ``host:port``)."""

    def __init__(
        self,
        threads: int | None = None,
        extra_args: list[str] | None = None,
        host: str | None = None,
        port: int | None = None,
        transport: str | None = None,
    ) -> None:
        self.transport = local_transport(transport, host is not None or port is not None)
        binary = find_server_binary()
        self._socket_folder: Path | None = None
        if self.transport == "unix":
            listen, self._socket_folder = _private_socket_path()
        else:
            listen = f"{host or '127.0.0.1'}:{port or 0}"
        # A server of our own never expires our batches (a notebook may idle for hours).
        args = [str(binary), "serve", "--addr", listen]
        if threads is not None:
            args += ["--threads", str(threads)]
        args += extra_args or []
        if "--idle-timeout" not in args:
            args += ["--idle-timeout", OWNED_IDLE]
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "warn")
        args.append("--exit-with-parent")
        # stdin stays an open pipe: the server stops at its end-of-file, which comes when
        # this process closes it (stop) or dies in any way.
        self.binary = binary
        self.process = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, env=env, text=True
        )
        assert self.process.stdout is not None
        line = self.process.stdout.readline().strip()
        prefix = "stance serve: listening on "
        if not line.startswith(prefix):
            self.process.kill()
            self.process.wait()
            self._remove_socket_folder()
            raise StanceError(
                grpc.StatusCode.UNAVAILABLE,
                f"{binary} serve did not start (exit status {self.process.returncode}, "
                f"printed {line!r}); its stderr above says why",
            )
        self.address = line[len(prefix) :]
        self._owner_pid = os.getpid()
        atexit.register(self.stop)

    def stop(self) -> None:
        """Stops the server (SIGTERM, then SIGKILL after 5 s). In a forked child this only
        closes the child's copy of the pipe: the server belongs to the parent."""
        if self.process.stdin is not None and not self.process.stdin.closed:
            self.process.stdin.close()
        if os.getpid() != self._owner_pid:
            return
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._remove_socket_folder()

    def _remove_socket_folder(self) -> None:
        # The server removes its socket file as it stops (not when killed): the folder
        # goes with whatever is left in it.
        if self._socket_folder is not None:
            shutil.rmtree(self._socket_folder, ignore_errors=True)
            self._socket_folder = None


SERVICE = pb.DESCRIPTOR.services_by_name["StanceService"].full_name  # "stance.v1.StanceService"
PROTOCOL_MAJOR = int(pb.DESCRIPTOR.package.rsplit(".v", 1)[1])


def check_protocol(health: health_pb2_grpc.HealthStub, address: str) -> None:
    """Raises :class:`StanceError` (``FAILED_PRECONDITION``) unless the server at ``address``
    serves this client's major protocol version (``stance.v1``): a server of another major
    version has no ``stance.v1.StanceService`` for the health service to report on."""
    try:
        health.Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=2.0)
    except grpc.RpcError as error:
        if error.code() != grpc.StatusCode.NOT_FOUND:
            raise
        raise StanceError(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"the server at {address} does not serve {SERVICE}: it speaks another major "
            f"version of the Stance protocol than this client (v{PROTOCOL_MAJOR}). Use a "
            "client and server of the same major version (pip install stance-rl ships a "
            "matching server)",
        ) from None


def read_root_cert(tls_root_cert: str | os.PathLike[str] | bytes | None) -> bytes | None:
    """The PEM root certificate(s) a TLS client trusts: ``tls_root_cert`` as PEM bytes, or
    the file it names; default the file named by ``STANCE_TLS_ROOT_CERT``; ``None``:
    plaintext."""
    source = tls_root_cert if tls_root_cert is not None else os.environ.get("STANCE_TLS_ROOT_CERT")
    if source is None or isinstance(source, bytes):
        return source
    return Path(source).read_bytes()


UNIX_AUTHORITY = ("grpc.default_authority", "localhost")
"""The channel option a grpcio client of ``unix:PATH`` needs: grpcio otherwise sends the
socket's path as the HTTP/2 ``:authority``, which the server's HTTP/2 layer (hyper) refuses
as malformed (the call fails with ``RST_STREAM`` error code 1)."""


def channel_options(
    address: str, options: list[tuple[str, int | str]] | None = None
) -> list[tuple[str, int | str]]:
    """``options`` for a channel to ``address``, with :data:`UNIX_AUTHORITY` for a
    ``unix:`` address."""
    return [*(options or []), *([UNIX_AUTHORITY] if address.startswith("unix:") else [])]


def open_channel(
    address: str,
    root_cert: bytes | None = None,
    options: list[tuple[str, int | str]] | None = None,
) -> grpc.Channel:
    """A channel to ``address`` (``host:port`` or ``unix:/path``): TLS trusting ``root_cert``
    (PEM) when given (for a server started with ``--tls-cert/--tls-key``; over a Unix socket
    the certificate must name ``localhost``), plaintext otherwise."""
    options = channel_options(address, options)
    if root_cert is None:
        return grpc.insecure_channel(address, options=options)
    credentials = grpc.ssl_channel_credentials(root_certificates=root_cert)
    return grpc.secure_channel(address, credentials, options=options)


def wait_until_serving(address: str, timeout: float = 2.0, root_cert: bytes | None = None) -> None:
    """Blocks until the server's health service reports SERVING; raises
    :class:`StanceError` (``UNAVAILABLE``) naming the address after ``timeout`` s.
    ``root_cert``: as for :func:`open_channel`."""
    deadline = time.monotonic() + timeout
    last = "no answer"
    with open_channel(address, root_cert) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        while True:
            left = deadline - time.monotonic()
            try:
                reply = health.Check(
                    health_pb2.HealthCheckRequest(service=""), timeout=max(0.05, min(1.0, left))
                )
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    check_protocol(health, address)
                    return
                status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
                last = f"its health service reports {status}"
            except grpc.RpcError as error:
                last = f"{error.code().name}: {error.details()}"
            if time.monotonic() >= deadline:
                raise StanceError(
                    grpc.StatusCode.UNAVAILABLE,
                    f"no Stance server is serving at {address} after {timeout:g} s ({last}). "
                    f"Start one with `stance serve --addr {address}`, or give no address "
                    "(and unset STANCE_ADDRESS) to have the client start a local one",
                )
            time.sleep(0.05)


class _CallDetails(NamedTuple):
    method: str
    timeout: float | None
    metadata: Any
    credentials: Any
    wait_for_ready: bool | None
    compression: Any


class _Details(_CallDetails, grpc.ClientCallDetails):  # type: ignore[misc]  # grpc is untyped
    """grpc's call details as a replaceable tuple."""


class _BearerToken(grpc.UnaryUnaryClientInterceptor):  # type: ignore[misc]  # grpc is untyped
    """Sends ``authorization: Bearer <token>`` with every call (``stance serve
    --auth-token``/``--auth-token-file``)."""

    def __init__(self, token: str) -> None:
        self._metadata = (("authorization", f"Bearer {token}"),)

    def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
        metadata = tuple(details.metadata or ()) + self._metadata
        return continuation(
            _Details(
                details.method,
                details.timeout,
                metadata,
                details.credentials,
                details.wait_for_ready,
                details.compression,
            ),
            request,
        )


_streams_used = False
"""Whether this process (or the one it was forked from) has opened a :class:`StepStream`."""


def _may_open_streams() -> bool:
    """False in a process forked from one that had opened streams: grpcio's stream threads
    do not survive ``fork`` (a child opening a stream then aborts), so such children, like
    ``AsyncVectorEnv``'s and ``SubprocVecEnv``'s fork workers, step with unary calls."""
    return not _forked_after_streams


_forked_after_streams = False


def _after_fork_in_child() -> None:
    global _forked_after_streams
    _forked_after_streams = _forked_after_streams or _streams_used


os.register_at_fork(after_in_child=_after_fork_in_child)


class StepStream:
    """One ``StepStream`` call: steps sent one message at a time on a long-lived stream,
    cheaper per step than a unary ``Step`` (no call setup). Made by
    :meth:`Client.open_step_stream`; :meth:`step` raises :class:`StanceError` as
    :meth:`Client.call` does, after which the stream is over (:attr:`open` is false)."""

    def __init__(self, client: Client) -> None:
        global _streams_used
        _streams_used = True
        self._client = client
        self._requests: queue.SimpleQueue[pb.StepStreamRequest | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.pid = os.getpid()
        self.open = True
        metadata = (
            (("authorization", f"Bearer {client.auth_token}"),) if client.auth_token else None
        )
        self._responses = client.stub.StepStream(self._outgoing(), metadata=metadata)

    def _outgoing(self) -> Iterator[pb.StepStreamRequest]:
        while (request := self._requests.get()) is not None:
            yield request

    def step(self, request: pb.StepStreamRequest) -> pb.StepStreamResponse:
        """Sends one step and waits for its answer."""
        with self._lock:
            if not self.open:
                raise StanceError(grpc.StatusCode.CANCELLED, "this StepStream is closed")
            self._requests.put(request)
            try:
                response: pb.StepStreamResponse = next(self._responses)
            except grpc.RpcError as error:
                self._over()
                raise self._client.error(error) from None
            except StopIteration:
                self._over()
                raise StanceError(
                    grpc.StatusCode.INTERNAL, "the server ended the StepStream unasked"
                ) from None
            return response

    def close(self) -> None:
        """Ends the stream (the server sees the client close its side); in a forked child
        it does nothing (the stream is the parent's)."""
        if self.open and self.pid == os.getpid():
            self._requests.put(None)
            self._over()

    def _over(self) -> None:
        self.open = False
        self._client.release_stream()


class Client:
    """A connection to one Stance server.

    ``address``: ``host:port`` or ``unix:/path``; default ``STANCE_ADDRESS``, else a local
    server is started (``threads`` simulation threads; on a Unix-domain socket where the
    platform has them: :class:`LocalServer`) and owned by this client. ``connect_timeout``: seconds
    to wait for a server at ``address`` to answer before raising :class:`StanceError`.
    ``auth_token``: the token of a server started with ``--auth-token``/``--auth-token-file``
    (default ``STANCE_AUTH_TOKEN``), sent as ``authorization: Bearer <token>`` metadata.
    ``tls_root_cert``: for a server started with ``--tls-cert/--tls-key``, the PEM root
    certificate to trust (bytes, or the path of a file; default the file named by
    ``STANCE_TLS_ROOT_CERT``): the client then speaks TLS and checks the server's name
    (the host of ``address``) against the certificate.
    ``frames``: on a Unix socket without TLS, make the unary calls as frames
    (:mod:`stance.frames`: no grpcio threads; one hopper's step takes about a third of a
    unary ``Step``'s time and less than half a ``StepStream`` message's)
    when the server speaks them, gRPC otherwise; default ``STANCE_FRAMES`` (``0``: never),
    else true. Steps then go as unary ``Step`` frames instead of over a ``StepStream``.
    """

    def __init__(
        self,
        address: str | None = None,
        threads: int | None = None,
        connect_timeout: float = 2.0,
        auth_token: str | None = None,
        tls_root_cert: str | os.PathLike[str] | bytes | None = None,
        frames: bool | None = None,
    ) -> None:
        self.auth_token = auth_token or os.environ.get("STANCE_AUTH_TOKEN")
        self.tls_root_cert = read_root_cert(tls_root_cert)
        self.frames = os.environ.get("STANCE_FRAMES", "1") != "0" if frames is None else frames
        self.connect_timeout = connect_timeout
        self._owned: LocalServer | None = None
        address = address or os.environ.get("STANCE_ADDRESS")
        if address is None:
            self._owned = LocalServer(threads=threads)
            address = self._owned.address
        self.address = address
        self._pid = os.getpid()
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.StanceServiceStub | None = None
        self._lock = threading.Lock()
        self._streams, self._streams_pid = 0, os.getpid()
        self._forget_frames()
        # A server we started has already printed its address: it is up, give it time.
        wait_until_serving(
            address, timeout=30.0 if self._owned else connect_timeout, root_cert=self.tls_root_cert
        )

    # The channel belongs to the process that opened it: after a fork or unpickling, a new
    # one is opened on first use.
    def __getstate__(self) -> dict[str, Any]:
        return {
            "address": self.address,
            "auth_token": self.auth_token,
            "tls_root_cert": self.tls_root_cert,
            "frames": self.frames,
            "connect_timeout": self.connect_timeout,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.address = state["address"]
        self.auth_token = state.get("auth_token")
        self.tls_root_cert = state.get("tls_root_cert")
        self.frames = state.get("frames", True)
        self.connect_timeout = state.get("connect_timeout", 2.0)
        self._forget_frames()
        self._owned = None
        self._pid = -1
        self._channel = None
        self._stub = None
        self._lock = threading.Lock()
        self._streams, self._streams_pid = 0, os.getpid()

    @property
    def stub(self) -> pb_grpc.StanceServiceStub:
        """The generated stub, on a channel opened lazily in this process."""
        with self._lock:
            if self._stub is None or self._pid != os.getpid():
                self._channel = open_channel(self.address, self.tls_root_cert, _CHANNEL_OPTIONS)
                if self.auth_token:
                    self._channel = grpc.intercept_channel(
                        self._channel, _BearerToken(self.auth_token)
                    )
                self._stub = pb_grpc.StanceServiceStub(self._channel)  # type: ignore[no-untyped-call]
                self._pid = os.getpid()
            return self._stub

    def call(self, method: str, request: Any) -> Any:
        """Calls RPC ``method``; a refused call raises :class:`StanceError`."""
        connection = self._frames_connection() if method in CALLS else None
        if connection is not None:
            return self._frame_call(connection, method, request)
        try:
            return getattr(self.stub, method)(request)
        except grpc.RpcError as error:
            raise self.error(error) from None

    @property
    def speaks_frames(self) -> bool:
        """Whether this client's unary calls go as frames (known after its first call; a
        server that closed the first frames connection unanswered is tried again after
        :data:`FRAMES_RETRY_SECONDS`)."""
        return self._frames_spoken is True

    @property
    def frames_due(self) -> bool:
        """Whether this client's next call tries frames: it speaks them, or it has yet to
        learn whether the server does, or the retry of a server whose first frames
        connection closed unanswered is due."""
        if self._frames_path is None:
            return False
        if self._frames_spoken is not False:
            return True
        return time.monotonic() - self._frames_unanswered_at >= FRAMES_RETRY_SECONDS

    def _forget_frames(self) -> None:
        """No frames connections yet (in a new process, or a new client)."""
        unix = self.address.startswith("unix:")
        self._frames_path = self.address[len("unix:") :].removeprefix("//") if unix else None
        self._frames_idle: list[FramesConnection] = []
        self._frames_busy, self._frames_pid = 0, os.getpid()
        self._frames_spoken: bool | None = None
        self._frames_unanswered_at = 0.0  # when a first frames connection last failed
        self._raw_steps: bool | None = None  # whether the server answers STEP_RAW frames
        self._closed = False
        if not self.frames or self.tls_root_cert is not None:
            self._frames_path = None

    def _frames_connection(self) -> FramesConnection | None:
        """An idle frames connection of this process, or a new one; None if this client
        does not use frames, the server does not speak them, or :data:`MAX_FRAME_CONNECTIONS`
        are busy (the call then goes over gRPC, whose one channel carries any number). A
        server whose first frames connection closed unanswered is tried again after
        :data:`FRAMES_RETRY_SECONDS`."""
        path = self._frames_path
        if path is None or not self.frames_due:
            return None
        with self._lock:
            if self._frames_pid != os.getpid():
                self._frames_pid, self._frames_idle, self._frames_busy = os.getpid(), [], 0
            if self._frames_idle:
                self._frames_busy += 1
                return self._frames_idle.pop()
            if self._frames_busy >= MAX_FRAME_CONNECTIONS:
                return None
            self._frames_busy += 1
        try:
            connection = FramesConnection(path, timeout=self.connect_timeout)
            if self.auth_token:
                connection.authorize(self.auth_token)
        except FrameRefused as refused:
            connection.close()
            self._give_back(None)
            raise StanceError(refused.code, refused.message) from None
        except OSError:
            # Closed unanswered (NotSpoken, or reset): a server that has spoken frames to
            # this client still does, and closed this one for another reason (its
            # --max-connections-per-client reached, or a restart), so only this call goes
            # over gRPC. One that has not may be older, or at that cap: gRPC until the
            # retry. gRPC then says what is wrong, if anything is.
            with self._lock:  # a thread whose connection succeeded meanwhile wins
                if self._frames_spoken is not True:
                    self._frames_spoken = False
                    self._frames_unanswered_at = time.monotonic()
            self._give_back(None)
            return None
        with self._lock:
            self._frames_spoken = True
        return connection

    def _give_back(self, connection: FramesConnection | None) -> None:
        """Ends the use of a busy frames connection: idle again if it is still usable (and
        the client open), else closed."""
        with self._lock:
            if self._frames_pid != os.getpid():
                return
            self._frames_busy = max(0, self._frames_busy - 1)
            if connection is None:
                return
            if connection.usable and not self._closed:
                self._frames_idle.append(connection)
                return
        connection.close()

    def _frame_call(self, connection: FramesConnection, method: str, request: Any) -> Any:
        """``method`` as a frame on ``connection``, given back to the idle ones after."""
        body = self._frame_bytes(connection, CALLS[method], request.SerializeToString())
        return getattr(pb, f"{method}Response").FromString(body)

    def step_raw(self, request: bytes) -> bytes | None:
        """``Step`` as a :data:`stance.frames.STEP_RAW` frame, ``request`` an encoded
        ``StepRequest``: the answer's bytes, in the
        layout :meth:`stance.batch.StepResult.from_raw` reads; ``None`` when this client
        has no frames connection for it, or the server is older than the call (then
        :meth:`call` ``("Step", ...)`` does the same)."""
        if self._raw_steps is False:
            return None
        connection = self._frames_connection()
        if connection is None:
            return None
        try:
            body = self._frame_bytes(connection, STEP_RAW, request)
        except StanceError as error:
            if error.code == grpc.StatusCode.UNIMPLEMENTED and "frame method" in error.message:
                self._raw_steps = False
                return None
            raise
        self._raw_steps = True
        return body

    def _frame_bytes(self, connection: FramesConnection, method: int, message: bytes) -> bytes:
        """The answer to call ``method`` (a method byte) with ``message`` on
        ``connection``, given back to the idle ones after."""
        try:
            body = connection.request(method, message)
        except FrameRefused as refused:
            # The server reads past a refused request, so the connection serves on (and
            # with --close-on-disconnect holds the batches it created); after a request
            # that did not arrive in time it has closed it.
            if refused.code == grpc.StatusCode.DEADLINE_EXCEEDED:
                connection.usable = False
            self._give_back(connection)
            raise self._lost(refused.code, refused.message) from None
        except OSError as error:
            connection.close()
            self._give_back(connection)
            details = str(error) or type(error).__name__
            raise self._lost(grpc.StatusCode.UNAVAILABLE, details) from None
        except BaseException:
            self._give_back(connection)  # interrupted: cancelled, or closed if unusable
            raise
        self._give_back(connection)
        return body

    def error(self, error: grpc.RpcError) -> StanceError:
        """The :class:`StanceError` of a failed call, naming a lost server as such."""
        return self._lost(error.code(), error.details() or "")

    def _lost(self, code: grpc.StatusCode, details: str) -> StanceError:
        """The :class:`StanceError` of a call refused with ``code``, naming a lost server
        as such. ``CANCELLED`` is what tonic answers a unary call that ran past the
        server's ``--request-timeout`` (or a step whose batch CloseBatch closed), so it names
        a lost server only when the local server has exited; otherwise it says why a call
        is cancelled."""
        owned, exited = self._owned, ""
        if owned is not None and owned.process.poll() is not None:
            exited = (
                f" (the local server {owned.binary}, pid {owned.process.pid},"
                f" exited with status {owned.process.returncode})"
            )
        if code == grpc.StatusCode.UNAVAILABLE or exited:
            details = f"lost the Stance server at {self.address}: {details}{exited}"
        elif code == grpc.StatusCode.CANCELLED:
            details = (
                f"the Stance server at {self.address} cancelled the call: {details} (a call"
                " that runs past the server's --request-timeout is cancelled, and so is a"
                " step whose batch is closed while it runs)"
            )
        return StanceError(code, details)

    def open_step_stream(self) -> StepStream | None:
        """A new :class:`StepStream`, or ``None`` if this client already has
        :data:`MAX_STEP_STREAMS` open (each holds one of the connection's concurrent
        HTTP/2 streams, which the server bounds: ``--max-streams-per-connection``), or in
        a process forked after streams were opened (:func:`_may_open_streams`)."""
        with self._lock:
            if self._streams_pid != os.getpid():
                self._streams_pid, self._streams = os.getpid(), 0
            if self._streams >= MAX_STEP_STREAMS or not _may_open_streams():
                return None
            self._streams += 1
        return StepStream(self)

    def release_stream(self) -> None:
        """Frees the slot of a closed :class:`StepStream`."""
        with self._lock:
            if self._streams_pid == os.getpid():
                self._streams = max(0, self._streams - 1)

    def robots(self) -> dict[str, pb.RobotInfo]:
        """The robots on offer, by name."""
        reply = self.call("ListRobots", pb.ListRobotsRequest())
        return {r.name: r for r in reply.robots}

    def close(self) -> None:
        """Closes the channel, and stops the server if this client started it."""
        with self._lock:
            self._closed = True
            idle, self._frames_idle = self._frames_idle, []
        for connection in idle:
            if connection.pid == os.getpid():
                connection.close()
        if self._channel is not None and self._pid == os.getpid():
            self._channel.close()
        self._channel = None
        self._stub = None
        if self._owned is not None:
            self._owned.stop()
            self._owned = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


_shared: dict[int, Client] = {}

INHERITED_ADDRESS = "STANCE_INHERITED_ADDRESS"


def shared_client() -> Client:
    """One client per process for environments created without one (``gymnasium.make``).

    ``STANCE_ADDRESS`` if set; else the server a parent process published in
    ``STANCE_INHERITED_ADDRESS`` (if it answers); else a local server this process starts
    and publishes for its children.
    """
    pid = os.getpid()
    if pid not in _shared:
        inherited = os.environ.get(INHERITED_ADDRESS)
        client: Client | None = None
        if inherited and not os.environ.get("STANCE_ADDRESS"):
            try:
                client = Client(inherited, connect_timeout=2.0)
            except StanceError:
                client = None  # the parent's server has gone: start our own
        if client is None:
            client = Client()
            if client._owned is not None:
                os.environ[INHERITED_ADDRESS] = client.address
        _shared[pid] = client
    return _shared[pid]
