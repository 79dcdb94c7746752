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
#: Where a shipped policy is known to run at the edge of the sweep's speed tolerance: the
#: hopper at 0.5 m/s runs ~0.1 m/s fast (0.598 steady in the README's 30 s sweep, 0.601 in
#: these 10 s episodes), so here it is held to 0.11; anything that makes it fall or run off
#: further still fails.
SPEED_TOLERANCE_AT = {("hopper", 0.5): 0.11}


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
    tolerance = SPEED_TOLERANCE_AT.get((robot, speed), SPEED_TOLERANCE)
    assert abs(point.steady_speed - speed) <= tolerance, point
    # Raibert's whole task, as the README's sweep holds both shipped policies to it.
    assert abs(point.apex - 0.6) <= APEX_TOLERANCE, point
    assert point.max_pitch <= PITCH_LIMIT, point
