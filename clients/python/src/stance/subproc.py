"""Living inside a stable-baselines3 ``SubprocVecEnv`` worker: errors raised in the parent
process instead of a bare pipe error, and no worker (or server) outliving the parent.

SB3's worker loop (``stable_baselines3.common.vec_env.subproc_vec_env._worker``) forwards no
exceptions: when ``env.step`` raises, the worker dies and the parent's next ``recv`` fails
with ``EOFError`` or ``ConnectionResetError``, so a lost server or a refused call surfaces as
a broken pipe that names nothing. :class:`stance.envs.StanceEnv` therefore answers such a
failure, when (and only when) SB3's worker loop is the caller, with an observation that
carries the exception: the worker sends it through the pipe like any observation, and
unpickling it in the parent raises the original exception there (a :class:`StanceError`
naming the lost server, with its gRPC code); the vector env can still be closed. Everywhere
else, including gymnasium's ``AsyncVectorEnv`` (which forwards worker exceptions itself),
the exception is raised as usual.

With the ``fork`` start method SB3's workers do not notice their parent's death (each holds
copies of its siblings' pipe ends, so no pipe reaches end-of-file): killed or terminated,
the training script leaves them, and the servers they own, running, and they hold its
stderr open. :func:`exit_when_orphaned` ends such a worker when its parent is gone; its
server follows (``--exit-with-parent``).
"""

from __future__ import annotations

import inspect
import os
import pickle
import threading
import time
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np

_SB3_WORKER_MODULE = "stable_baselines3.common.vec_env.subproc_vec_env"


def inside_sb3_worker() -> bool:
    """Whether SB3's ``SubprocVecEnv`` worker loop is on the call stack."""
    frame = inspect.currentframe()
    while frame is not None:
        if frame.f_code.co_name == "_worker" and frame.f_globals.get("__name__") == (
            _SB3_WORKER_MODULE
        ):
            return True
        frame = frame.f_back
    return False


def raise_forwarded(error: BaseException) -> NoReturn:
    """Raises ``error``: called by unpickling a :class:`ForwardedError` in the parent.

    The ``SubprocVecEnv`` whose ``step_wait`` is receiving is marked as no longer waiting for
    answers, so that its ``close()`` does not wait for the answer this one replaced; the
    other workers answer ``close`` as usual.
    """
    frame = inspect.currentframe()
    while frame is not None:
        owner: Any = frame.f_locals.get("self")
        if frame.f_globals.get("__name__") == _SB3_WORKER_MODULE and hasattr(owner, "waiting"):
            owner.waiting = False
            break
        frame = frame.f_back
    raise error


class ForwardedError(np.ndarray):
    """An observation-shaped array that re-raises ``error`` wherever it is unpickled.

    It has the observation's shape and dtype (zeros clipped into the space), so the wrappers
    between the env and SB3's worker (``TimeLimit``, ``Monitor``, gymnasium's checker) pass it
    on untouched.
    """

    error: BaseException

    def __reduce__(self) -> tuple[Any, tuple[BaseException]]:
        return raise_forwarded, (self.error,)


def forwarded(error: BaseException, low: np.ndarray, high: np.ndarray) -> ForwardedError:
    """An observation in ``[low, high]`` that raises ``error`` when unpickled (or, if ``error``
    itself cannot be pickled, a ``RuntimeError`` with its text)."""
    observation: ForwardedError = np.clip(np.zeros_like(low), low, high).view(ForwardedError)
    observation.error = _picklable(error)
    return observation


class ForwardedErrorSpace(gym.spaces.Box):
    """A placeholder space (one float) of an env that could not be made, that re-raises
    ``error`` wherever it is unpickled: SB3's parent asks a new worker for its spaces first."""

    error: BaseException

    def __reduce__(self) -> tuple[Any, tuple[BaseException]]:
        return raise_forwarded, (self.error,)


def forwarded_space(error: BaseException) -> ForwardedErrorSpace:
    """A :class:`ForwardedErrorSpace` carrying ``error`` (as :func:`forwarded` does)."""
    space = ForwardedErrorSpace(low=-1.0, high=1.0, shape=(1,), dtype=np.float32)
    space.error = _picklable(error)
    return space


def _picklable(error: BaseException) -> BaseException:
    """``error``, or a ``RuntimeError`` with its text if it cannot be pickled."""
    try:
        pickle.dumps(error)
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


_orphan_watch_started = False


def exit_when_orphaned(period: float = 0.5) -> None:
    """Ends this process (``os._exit``) within ``period`` seconds of its parent's death,
    watched by a daemon thread (once per process) that sees the parent process id change."""
    global _orphan_watch_started
    if _orphan_watch_started:
        return
    _orphan_watch_started = True
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, name="stance-orphan-watch", daemon=True).start()
