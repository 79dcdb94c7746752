"""Hyperparameter files for rl-baselines3-zoo (``python -m rl_zoo3.train --conf-file ...``)."""

from pathlib import Path

PPO_YML = Path(__file__).with_name("ppo.yml")
"""PPO hyperparameters for ``stance/Hopper-v0`` and ``stance/Biped-v0``."""
