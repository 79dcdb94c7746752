"""Frames: the unary ``stance.v1`` calls as length-prefixed messages on a Unix-domain socket.

``stance serve`` on a plaintext Unix socket speaks this beside gRPC on the same socket (it
tells them apart by a connection's first byte), and :class:`stance.Client` uses it for every
unary call when it can. A gRPC call through grpcio hands each message between three threads,
each taking the GIL; a frame is one ``sendall`` and one ``recv`` on this thread, answered by
the server's gRPC handler itself (same answers, validation and status codes; a
:data:`STEP_RAW` call's answer is ``Step``'s result laid out otherwise).

The protocol (the server's ``server/src/frames.rs`` is the reference): both sides send
:data:`MAGIC` first; then each call is ``[u32 LE length][u8 method][request message]``,
answered ``[u32 LE length][u8 gRPC status code][response message, or the status message]``.
Method 0 authorizes the connection with the server's token; method :data:`STEP_RAW` is
``Step`` with its answer in a fixed binary layout; method 255 (an empty body)
cancels the call in progress, which is then answered ``CANCELLED`` (ignored, unanswered,
when the call was answered first).
"""

from __future__ import annotations

import os
import socket
import struct

import grpc

MAGIC = b"STANCEF1"
AUTHORIZE = 0
CANCEL = 255
CALLS = {
    name: number
    for number, name in enumerate(
        (
            "ListRobots",
            "CreateBatch",
            "Reset",
            "Step",
            "BaselineStep",
            "GetEpisodeStats",
            "Snapshot",
            "Restore",
            "CloseBatch",
        ),
        start=1,
    )
}
"""The method byte of each call."""

STEP_RAW = 10
"""The method byte of ``Step`` answered in the fixed layout :meth:`stance.batch.StepResult.from_raw`
reads (frames only; the server's ``server/src/raw_step.rs`` is the reference), instead of an
encoded ``StepResponse``."""

_HEADER = struct.Struct("<IB")
_CODES = {code.value[0]: code for code in grpc.StatusCode}
_READ = 1 << 16


class NotSpoken(OSError):
    """The server at the socket does not speak frames (an older ``stance serve``)."""


class FrameRefused(Exception):
    """The server answered a call with a non-OK status."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


class FramesConnection:
    """One frames connection to the server at Unix socket ``path``, used by one thread at a
    time and only in the process that opened it (:attr:`pid`). ``timeout``: seconds to
    connect and exchange :data:`MAGIC`. Raises :class:`NotSpoken` if the server does not
    speak frames, ``OSError`` if nothing listens at ``path``.

    A call interrupted while it waits for its answer (``KeyboardInterrupt``) is cancelled
    on the server (:data:`CANCEL`), and its answer is read past at the next call, so the
    connection, and the batches the server ties to it, live on; one interrupted while its
    request was being sent leaves the connection unusable (:attr:`usable`)."""

    def __init__(self, path: str, timeout: float) -> None:
        self.pid = os.getpid()
        self.usable = True
        self._owed = 0  # answers of interrupted calls, still to be read past
        self._inbox = bytearray()
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._socket.settimeout(timeout)
            self._socket.connect(path)
            self._socket.sendall(MAGIC)
            answer = b""
            while len(answer) < len(MAGIC):
                chunk = self._socket.recv(len(MAGIC) - len(answer))
                if not chunk:
                    break
                answer += chunk
            if answer != MAGIC:
                raise NotSpoken(f"the server at unix:{path} does not speak frames")
            self._socket.settimeout(None)
        except BaseException:
            self._socket.close()
            raise

    def authorize(self, token: str) -> None:
        """Presents the server's token; raises :class:`FrameRefused` (UNAUTHENTICATED)
        if it is not one of the server's."""
        self.request(AUTHORIZE, token.encode())

    def request(self, method: int, message: bytes) -> bytes:
        """Sends one call and answers the response message's bytes; a non-OK status raises
        :class:`FrameRefused`, a lost connection ``ConnectionError``."""
        while self._owed:
            self._answer()
        try:
            self._socket.sendall(_HEADER.pack(len(message), method) + message)
        except BaseException:
            self.usable = False  # part of the frame may have gone: out of step
            raise
        self._owed += 1
        try:
            status, body = self._answer()
        except (KeyboardInterrupt, SystemExit):
            self._cancel()
            raise
        if status != 0:
            code = _CODES.get(status, grpc.StatusCode.UNKNOWN)
            raise FrameRefused(code, body.decode("utf-8", "replace"))
        return body

    def _answer(self) -> tuple[int, bytes]:
        """The next answer, read whole (what an interrupted read had is kept)."""
        inbox = self._inbox
        while len(inbox) < _HEADER.size:
            self._receive()
        length, status = _HEADER.unpack_from(inbox)
        end = _HEADER.size + length
        while len(inbox) < end:
            self._receive(end - len(inbox))
        body = bytes(inbox[_HEADER.size : end])
        del inbox[:end]
        self._owed -= 1
        return status, body

    def _receive(self, at_least: int = 0) -> None:
        chunk = self._socket.recv(min(max(_READ, at_least), 1 << 20))
        if not chunk:
            self.usable = False
            raise ConnectionError("the server closed the connection")
        self._inbox += chunk

    def _cancel(self) -> None:
        """Asks the server to cancel the call whose answer is owed."""
        try:
            self._socket.sendall(_HEADER.pack(0, CANCEL))
        except OSError:
            self.usable = False

    def close(self) -> None:
        """Closes the connection."""
        self.usable = False
        self._socket.close()
