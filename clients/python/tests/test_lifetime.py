"""No auto-started server outlives its owner: for each vectorisation mode, and when the
owning Python process is terminated or killed, the `stance serve` processes it caused to
start are counted while it runs and after it is gone.

Servers are told apart from those of other programs by a tag in their environment (each
scenario's interpreter gets a fresh one and the servers inherit it), read from /proc.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc")

SCENARIO = Path(__file__).with_name("lifetime_scenario.py")
TAG = "STANCE_LIFETIME_TEST_TAG"


def tagged_servers(tag: str, servers_only: bool = True) -> list[int]:
    """PIDs of live `stance serve` processes (or, with ``servers_only=False``, of any
    processes: workers too) whose environment carries ``TAG=tag``."""
    found = []
    needle = f"{TAG}={tag}".encode()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
            if servers_only and (len(cmdline) < 2 or cmdline[1] != b"serve"):
                continue
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            found.append(int(entry.name))
    return found


def left_behind(tag: str, timeout: float = 15.0, servers_only: bool = True) -> list[int]:
    """The tagged servers (or processes) still alive ``timeout`` s from now (or none, as soon
    as they are gone); any found are killed so that a failing test leaves no orphans."""
    deadline = time.monotonic() + timeout
    while (left := tagged_servers(tag, servers_only)) and time.monotonic() < deadline:
        time.sleep(0.1)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    return left


def sockets(folder: Path) -> list[Path]:
    """The socket files of auto-started servers under ``folder`` (their ``TMPDIR``)."""
    return sorted(folder.glob("stance-*/serve.sock"))


def start(mode: str, ending: str, folder: Path) -> tuple[subprocess.Popen[str], str]:
    """Runs the scenario with its temporary files (the servers' sockets) in ``folder``."""
    tag = uuid.uuid4().hex
    env = {k: v for k, v in os.environ.items() if not k.startswith("STANCE_")}
    if "STANCE_SERVER_BIN" in os.environ:
        env["STANCE_SERVER_BIN"] = os.environ["STANCE_SERVER_BIN"]
    env[TAG] = tag
    env["TMPDIR"] = str(folder)
    process = subprocess.Popen(
        [sys.executable, str(SCENARIO), mode, ending],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    return process, tag


def wait_ready(process: subprocess.Popen[str]) -> None:
    assert process.stdout is not None
    line = process.stdout.readline()
    assert line.strip() == "ready", f"scenario failed (exit {process.wait()})"


# Servers started per scenario: one shared by the process and its children, except SB3's
# SubprocVecEnv, whose parent never makes an environment, so each worker starts its own.
MODES = {
    "dummy": 1,
    "async": 1,
    "subproc-forkserver": 2,
    "subproc-fork": 2,
    "subproc-spawn": 2,
}


@pytest.mark.parametrize("mode", sorted(MODES))
def test_servers_end_with_a_normal_exit(mode, short_tmp):
    process, tag = start(mode, "wait", short_tmp)
    try:
        wait_ready(process)
        assert len(tagged_servers(tag)) == MODES[mode], "servers while running"
        assert len(sockets(short_tmp)) == MODES[mode], "each on its own Unix socket"
    finally:
        process.send_signal(signal.SIGINT)  # KeyboardInterrupt: a normal, atexit-running end
        process.wait(timeout=60)
    assert left_behind(tag) == [], f"{mode}: servers outlived their owner"
    assert sockets(short_tmp) == [], f"{mode}: socket files outlived their servers"


@pytest.mark.parametrize("mode", ["subproc-fork"])
def test_servers_end_without_close(mode, short_tmp):
    process, tag = start(mode, "exit", short_tmp)
    wait_ready(process)
    process.wait(timeout=60)
    assert left_behind(tag) == [], f"{mode}: servers outlived their owner"
    assert sockets(short_tmp) == [], f"{mode}: socket files outlived their servers"


@pytest.mark.parametrize(
    ("mode", "sig"),
    [
        ("dummy", signal.SIGTERM),
        ("dummy", signal.SIGKILL),
        ("async", signal.SIGTERM),
        ("async", signal.SIGKILL),
        ("subproc-forkserver", signal.SIGTERM),
        ("subproc-forkserver", signal.SIGKILL),
        # SB3's fork workers outlive a killed parent (each holds its siblings' pipe ends);
        # a Stance env in them ends its worker when the parent is gone (stance.subproc).
        ("subproc-fork", signal.SIGTERM),
        ("subproc-fork", signal.SIGKILL),
        ("subproc-spawn", signal.SIGTERM),
    ],
)
def test_servers_end_when_the_owner_is_killed(mode, sig, short_tmp):
    process, tag = start(mode, "wait", short_tmp)
    try:
        wait_ready(process)
        assert tagged_servers(tag), "servers while running"
        process.send_signal(sig)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert left_behind(tag) == [], f"{mode}, {sig.name}: servers outlived their owner"
    # Nor any worker: an orphaned one would hold the owner's stdout/stderr open.
    assert left_behind(tag, servers_only=False) == [], f"{mode}, {sig.name}: workers outlived it"
    # Each server removed its socket as it stopped (an empty folder stays: nobody is left
    # to remove it).
    assert sockets(short_tmp) == [], f"{mode}, {sig.name}: socket files outlived their servers"
