"""The shipped policies still do their task on the current simulator (issue 12, point 6).

Short episodes (10 s from rest, steady from 5 s) on two seeds per commanded speed, so that a
physics or reward change that breaks a shipped policy fails here rather than in a user's
comparison. The full evaluation (30 s, ten seeds, against Raibert) is the README's sweep.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from stance.evaluation import load_model
from stance.sb3 import StanceVecEnv
from stance.sweep import APEX_TOLERANCE, PITCH_LIMIT, SPEED_TOLERANCE, evaluate_point

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
SPEEDS = (0.5, 1.0, 1.5)
#: Where each shipped policy did Raibert's whole task in the README's sweep (apex and pitch
#: too); elsewhere it is held to not falling and to the commanded speed.
TASK_HELD = {"hopper": (0.5, 1.0), "biped": SPEEDS}


@pytest.mark.parametrize("robot", ["hopper", "biped"])
@pytest.mark.parametrize("speed", SPEEDS)
def test_shipped_policy_hops_at_its_commanded_speed_and_height(client, robot, speed) -> None:
    venv = StanceVecEnv(2, robot=robot, seed=500, clients=[client], speed=speed,
                        episode_steps=1000)  # fmt: skip
    try:
        model, wrapped = load_model(PRETRAINED / f"{robot}-ppo" / "model.zip", venv)
        point = evaluate_point(model, wrapped, robot, "shipped", speed, 2, 0.6, steady_from=5.0)
    finally:
        venv.close()
    assert point.falls == 0, f"{robot} fell at {speed} m/s"
    assert abs(point.steady_speed - speed) <= SPEED_TOLERANCE, point
    if speed in TASK_HELD[robot]:
        assert abs(point.apex - 0.6) <= APEX_TOLERANCE, point
        assert point.max_pitch <= PITCH_LIMIT, point
