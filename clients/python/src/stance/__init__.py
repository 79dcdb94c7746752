"""Stance: energy-aware RL environments for planar running robots, served over gRPC.

Importing registers the gymnasium ids ``stance/Hopper-v0`` and ``stance/Biped-v0``
(``gymnasium.make`` keywords: see :func:`stance.config.make_config`), each with a native
vector entry point (``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import gymnasium as gym

from stance.batch import Batch, DivergenceWarning
from stance.client import Client, StanceError
from stance.config import DEFAULT_EPISODE_STEPS, make_config

__all__ = [
    "DEFAULT_EPISODE_STEPS",
    "Batch",
    "Client",
    "DivergenceWarning",
    "StanceError",
    "make_config",
]

try:
    __version__ = version("stance-rl")
except PackageNotFoundError:  # imported from a checkout that is not installed
    __version__ = "unknown"


#: The commands and reward weights every id registers in ``gym.spec(id).kwargs``, so that
#: ``gymnasium.make``'s keywords for them are discoverable with their defaults (the server's,
#: README "Reward"; a test holds them to ``ListRobots``). The biped's energy weight is its
#: own (``BIPED_TASK_DEFAULTS``).
TASK_DEFAULTS = {
    "speed": 1.0,
    "height": 0.6,
    "healthy_bonus": 12.0,
    "energy_weight": 4.0,
    "tracking_weight": 40.0,
    "height_weight": 1000.0,
    "attitude_weight": 50.0,
    "fall_penalty": 12000.0,
}

#: The biped's: the energy weight its shipped policy trained under (README "Reward").
BIPED_TASK_DEFAULTS = {**TASK_DEFAULTS, "energy_weight": 2.0}

_TASKS = {"hopper": TASK_DEFAULTS, "biped": BIPED_TASK_DEFAULTS}

for _name, _robot in (("Hopper", "hopper"), ("Biped", "biped")):
    _id = f"stance/{_name}-v0"
    if _id not in gym.registry:
        gym.register(
            id=_id,
            entry_point=f"stance.envs:{_name}Env",
            vector_entry_point=f"stance.envs:{_name}VectorEnv",
            kwargs={"robot": _robot, **_TASKS[_robot]},
            # No TimeLimit: the server truncates at episode_steps (default 1000), and a
            # registered limit would cut a longer one short. The env's spec reports it as
            # max_episode_steps (stance.envs._EpisodeLimitSpec).
            disable_env_checker=False,
        )
