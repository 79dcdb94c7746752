"""compare's verdict needs Raibert's task (no fall, matched steady speed within 5 %, apex and pitch
held) and reports the gait; the apex tracker measures flight phases; Raibert's measured apex
is its commanded height."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stance.__main__ import verdict
from stance.evaluation import ApexTracker, Summary, evaluate_raibert, load_model
from stance.sb3 import StanceVecEnv

PRETRAINED_HOPPER = Path(__file__).resolve().parents[1] / "pretrained" / "hopper-ppo" / "model.zip"


def summary(
    name: str, speed: float, cot: float, falls: int = 0, apex: float = 0.61, pitch: float = 0.1
) -> Summary:
    return Summary(
        policy=name,
        episodes=4,
        mean_return=0.0,
        mean_speed=speed,
        cost_of_transport=cot,
        specific_resistance=0.3,
        efficiency={},
        energy_per_metre={},
        falls=falls,
        mean_apex=apex,
        pitch_rms=0.02,
        max_pitch=pitch,
    )


def test_the_verdict_needs_raiberts_task_and_reports_the_gait():
    raibert = summary("raibert", 1.00, 0.70)
    assert "not comparable" in verdict(summary("ppo", 1.06, 0.50), raibert, 0.6)
    matched = verdict(summary("ppo", 1.04, 0.50), raibert, 0.6)
    assert "beats" in matched and "does not beat" not in matched
    assert "apex 0.610 m" in matched and "pitch RMS 0.020 rad" in matched
    assert "does not beat" in verdict(summary("ppo", 0.97, 0.80), raibert, 0.6)
    assert "fell in 1 of 4" in verdict(summary("ppo", 1.0, 0.5, falls=1), raibert, 0.6)
    assert "undefined" in verdict(summary("ppo", 1.0, float("nan")), raibert, 0.6)
    # A cheaper gait that hops low or pitches its body is another task: no win is declared.
    low = verdict(summary("ppo", 1.0, 0.40, apex=0.565), raibert, 0.6)
    assert "not Raibert's task" in low and "beats" not in low
    pitched = verdict(summary("ppo", 1.0, 0.40, pitch=0.8), raibert, 0.6)
    assert "pitched its body to 0.800 rad" in pitched and "beats" not in pitched
    assert "beats" in verdict(summary("ppo", 1.0, 0.40, apex=0.625, pitch=0.19), raibert, 0.6)


def test_the_verdict_matches_steady_speeds_when_the_episodes_settled():
    # Raibert starts from rest gently: over whole episodes it is 15 % slower than a policy
    # that runs at the same steady speed.
    raibert = summary("raibert", 0.85, 0.70)
    learned = summary("ppo", 1.00, 0.50)
    assert "not comparable" in verdict(learned, raibert, 0.6)
    raibert.steady_speed, learned.steady_speed = 1.00, 1.02
    matched = verdict(learned, raibert, 0.6)
    assert "beats" in matched and "matched steady speed (from 5 s)" in matched, matched
    learned.steady_speed = 1.08
    assert "not comparable" in verdict(learned, raibert, 0.6)


def test_apex_tracker_takes_the_highest_point_of_each_flight():
    names = ["body_height", "foot0_contact"]
    tracker = ApexTracker(names, num_envs=1)
    never_done = np.zeros(1, dtype=bool)
    flight = [(0.6, 0), (0.66, 0), (0.7, 0), (0.68, 0), (0.65, 0), (0.6, 0)]
    bounce = [(0.47, 0), (0.48, 0)]  # the foot lifting for 20 ms in stance
    steps = [(0.5, 1), *flight, (0.55, 1), *bounce, (0.46, 1), (0.6, 0)]
    for height, contact in steps:
        tracker.update(np.array([[height, contact]], dtype=np.float32), never_done)
    assert tracker.apexes == [pytest.approx(0.7)], "one flight; the bounce and the open one no"
    for height, contact in flight:
        tracker.update(np.array([[height + 0.1, contact]], dtype=np.float32), never_done)
    tracker.update(np.array([[0.8, 0]], dtype=np.float32), np.ones(1, dtype=bool))
    tracker.update(np.array([[0.5, 1]], dtype=np.float32), never_done)
    assert len(tracker.apexes) == 1, "a flight cut by the episode's end does not count"


def test_raiberts_apex_is_its_commanded_height(client):
    venv = StanceVecEnv(2, clients=[client], episode_steps=400, seed=0, height=0.6)
    result = evaluate_raibert(venv, episodes=2)
    venv.close()
    assert result.falls == 0
    assert np.isnan(result.steady_speed), "4 s episodes never reach the steady window"
    assert result.mean_apex == pytest.approx(0.6, abs=0.05), result.mean_apex
    assert 0.0 < result.pitch_rms < 0.2


def test_raiberts_steady_speed_is_its_command_and_above_its_mean_from_rest(client):
    venv = StanceVecEnv(2, clients=[client], episode_steps=800, seed=0, speed=1.0)
    result = evaluate_raibert(venv, episodes=2)
    venv.close()
    assert result.falls == 0
    assert result.steady_speed == pytest.approx(1.0, abs=0.1), result.steady_speed
    assert result.steady_speed > result.mean_speed, "the ramp from rest is slower"


def test_a_model_of_another_robot_is_refused_naming_the_shapes(client):
    venv = StanceVecEnv(1, robot="biped", clients=[client])
    with pytest.raises(ValueError, match=r"\(16,\).*\(25,\).*--robot"):
        load_model(PRETRAINED_HOPPER, venv)
    venv.close()


def test_evaluating_raibert_beyond_its_reach_warns_and_leg_config_is_understood(client, tmp_path):
    from stance.__main__ import main

    common = ["evaluate", "raibert", "--server", client.address, "--episodes", "1"]
    with pytest.warns(UserWarning, match=r"within ±2.5 m/s.*\[3.0\] m/s"):
        main([*common, "--speed", "3.0", "--episode-steps", "20"])
    # `stance rollout`'s spelling of the flag, also where abbreviations are refused (sweep).
    sweep = ["sweep", "--server", client.address, "--robots", "hopper", "--speeds", "1.0"]
    with pytest.warns(UserWarning, match="'task held' counts no episode"):
        main([*sweep, "--episodes", "1", "--episode-steps", "20", "--leg-config", "2",
              "--out", str(tmp_path)])  # fmt: skip
    assert (tmp_path / "sweep.csv").exists()
