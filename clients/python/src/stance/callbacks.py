"""Energy metrics in SB3's logger (TensorBoard, CSV, stdout) while a policy trains.

:class:`EnergyLogger` reads the ``episode_stats`` that Stance environments put in the info of
an episode's last step (:class:`~stance.sb3.StanceVecEnv`, or :class:`~stance.envs.StanceEnv`
under ``DummyVecEnv``/``SubprocVecEnv``) and records, for every log line the algorithm writes,
the means over the episodes that ended since the previous one (``Logger.record_mean``: a
rollout for PPO, ``log_interval`` episodes for SAC, or more when several end in one step)::

    stance/cost_of_transport       E_in / (M g d), episodes that moved forward
    stance/specific_resistance     E_out / (M g d), likewise
    stance/efficiency              E_out / E_in, episodes with input energy
    stance/energy_in/<motor>       J per episode, per motor (leg0, hip0, leg1, hip1)
    stance/energy_out/<motor>      J per episode, per motor
    stance/distance                m per episode
    stance/fall_rate               share of episodes that ended by termination (a fall)
    stance/episodes                episodes ended since training started

Undefined values (cost of transport of an episode that moved less than a centimetre forward:
NaN) are left out of their means rather than counted as zero. ``python -m stance train``
uses it by default and writes the log to ``OUT/progress.csv`` and ``OUT/tensorboard``.
"""

from __future__ import annotations

import math
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback


class EnergyLogger(BaseCallback):
    """Logs per-episode energy metrics of Stance environments (see the module docs)."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self._episodes = 0

    def _on_step(self) -> bool:
        infos: list[dict[str, Any]] = self.locals.get("infos", [])
        dones = self.locals.get("dones")
        for i, info in enumerate(infos):
            stats = info.get("episode_stats")
            if stats is None or (dones is not None and not dones[i]):
                continue
            self._episodes += 1
            fell = not info.get("TimeLimit.truncated", False)
            self.logger.record_mean("stance/fall_rate", float(fell))
            for key in ("cost_of_transport", "specific_resistance", "efficiency", "distance"):
                self._add(key, stats.get(key))
            for motor, energy in stats.get("motors", {}).items():
                self._add(f"energy_in/{motor}", energy.get("input"))
                self._add(f"energy_out/{motor}", energy.get("output"))
            self.logger.record("stance/episodes", self._episodes)
        return True

    def _add(self, key: str, value: float | None) -> None:
        if value is not None and math.isfinite(value):
            self.logger.record_mean(f"stance/{key}", float(value))
