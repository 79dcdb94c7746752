"""The server's Raibert controller as a policy that SB3's evaluation code can call.

``Raibert(venv)`` switches ``venv`` (a :class:`stance.sb3.StanceVecEnv`) to baseline
stepping: each ``step`` then lets the server's controller act, so a learned model and the
baseline are evaluated by the same code (``evaluate_policy``, ``python -m stance evaluate``).
``predict`` returns the actions Raibert applied in the last step (zeros before the first).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from typing import Any

import numpy as np

from stance.sb3 import StanceVecEnv

REACH = 2.5
"""m/s: the fastest forward speed, either way, Raibert's controller is commanded by
``stance rollout`` (``stance_env::rollout::COMMAND_SPEED_RANGE``): beyond it the 0.2 s
stance needs touchdown angles past the hip's reach. The task itself takes up to ±100."""


def warn_beyond_reach(speeds: Iterable[float]) -> None:
    """Warns when a speed Raibert is to be commanded lies beyond :data:`REACH`."""
    beyond = [speed for speed in speeds if abs(speed) > REACH]
    if beyond:
        warnings.warn(
            f"Raibert's controller reaches speeds within ±{REACH} m/s (stance rollout "
            f"refuses others); commanded {beyond} m/s, it will likely fall",
            stacklevel=2,
        )


class Raibert:
    """The baseline policy of ``venv``; ``close()`` hands the env back to its actions."""

    def __init__(self, venv: StanceVecEnv) -> None:
        self.venv = venv
        venv.use_baseline = True

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """The actions the server's Raibert controller applied in the last step."""
        last = self.venv.last_actions
        if last is None:
            shape = self.venv.action_space.shape or ()
            last = np.zeros((self.venv.num_envs, *shape), dtype=np.float32)
        return last.copy(), None

    def close(self) -> None:
        """Hands the env back to the caller's actions."""
        self.venv.use_baseline = False
