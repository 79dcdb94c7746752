"""Configuration keywords come from the proto's descriptors; the defaults the README and the
registration state are the server's (ListRobots); explicit ground models work from
gym.make; every keyword is in env.spec.kwargs."""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import stance
from stance.config import (
    COMMAND_FIELDS,
    KEYWORDS,
    SECTIONS,
    TASK_FIELDS,
    default_keywords,
    make_config,
    server_defaults,
)
from stance.v1 import stance_pb2 as pb

README = Path(__file__).resolve().parents[3] / "README.md"
EXPLICIT_GROUND = {
    "normal": {"linear": {"stiffness": 30000.0, "damping": 400.0}},
    "friction": {"coulomb": {"mu_c": 0.9, "sigma": 20.0, "v_reg": 0.05}},
}


@pytest.fixture(autouse=True)
def _shared_server(client, monkeypatch):
    monkeypatch.setenv("STANCE_ADDRESS", client.address)


def test_every_config_field_is_reachable_by_a_keyword():
    for field in pb.EnvConfig.DESCRIPTOR.fields:
        if field.name == "task":
            scalars = {f.name for f in field.message_type.fields if f.message_type is None}
            assert scalars == set(TASK_FIELDS)
        else:
            assert field.name in KEYWORDS, field.name
    assert set(SECTIONS) <= set(KEYWORDS)


def test_readme_and_registration_defaults_are_the_servers(client):
    defaults = server_defaults("hopper", client)["task"]
    assert defaults["episode_steps"] == stance.DEFAULT_EPISODE_STEPS
    env = gym.make("stance/Hopper-v0")
    assert env.spec.max_episode_steps == defaults["episode_steps"]
    env.close()
    rows = dict(re.findall(r"^\| `(\w+)` \| `([^`]+)` \|", README.read_text(), re.M))
    for name in TASK_FIELDS:
        assert float(rows[name]) == pytest.approx(float(defaults[name])), name
    assert float(rows["speed"]) == defaults["speed_command"]["low"]
    assert float(rows["height"]) == defaults["height_command"]["low"]
    for robot in ("Hopper", "Biped"):
        registered = gym.spec(f"stance/{robot}-v0").kwargs
        task = server_defaults(robot.lower(), client)["task"]
        for name in stance.TASK_DEFAULTS:
            field = COMMAND_FIELDS.get(name, name)
            served = task[field]["low"] if isinstance(task[field], dict) else task[field]
            assert registered[name] == pytest.approx(float(served)), (robot, name)


def test_explicit_ground_models_from_gym_make():
    env = gym.make("stance/Hopper-v0", ground=EXPLICIT_GROUND)
    ground = env.unwrapped.batch.info().default_config.ground
    assert ground.WhichOneof("ground") == "models"
    assert ground.models.normal.linear.stiffness == 30000.0
    assert ground.models.friction.coulomb.mu_c == pytest.approx(0.9)
    env.reset(seed=0)
    obs, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert np.isfinite(obs).all()
    assert env.spec.kwargs["ground"] == EXPLICIT_GROUND
    env.close()
    # Unknown names are refused with the names the docs use (not protobuf's JSON ones).
    with pytest.raises(ValueError, match=r"ground.normal: no field 'no_such_model'.*'hunt_cross"):
        make_config(ground={"normal": {"no_such_model": {}}})
    with pytest.raises(ValueError, match=r"ground.friction.lugre: no field 'sigma'; known: \['"):
        make_config(ground={"friction": {"lugre": {"sigma": 1.0}}})
    with pytest.raises(ValueError, match=r"ground must be one of 1 \('experiment-1'\)"):
        make_config(ground="mud")
    with pytest.raises(ValueError, match=r"leg_configuration must be one of 1 \('series'\), 2"):
        make_config(leg_configuration=3)


def test_every_keyword_is_in_spec_kwargs(client):
    from stance.sb3 import StanceVecEnv

    keywords = {
        "speed": (0.5, 1.0),
        "energy_weight": 1.5,
        "leg_configuration": 2,
        "randomization": {"mass": (0.9, 1.1)},
        "timing": {"env_step": 0.01},
        "mechanics": {"body_mass": 10.0},
    }
    env = gym.make("stance/Hopper-v0", **keywords)
    assert {k: env.spec.kwargs[k] for k in keywords} == keywords
    env.close()
    venv = StanceVecEnv(2, clients=[client], **keywords)
    spec = venv.get_attr("spec", 0)[0]
    assert {k: spec.kwargs[k] for k in keywords} == keywords and spec.id == "stance/Hopper-v0"
    venv.close()
    with pytest.raises(TypeError, match="unknown mechanics field"):
        make_config(mechanics={"wings": 2})


def test_default_keywords_round_trip_into_the_default_configuration(client):
    for robot in ("hopper", "biped"):
        keywords = default_keywords(robot, client)
        assert set(keywords) <= set(KEYWORDS)
        written_out = stance.Batch(robot, 1, make_config(**keywords), client=client)
        default = stance.Batch(robot, 1, client=client)
        assert written_out.info().default_config == default.info().default_config, robot
        written_out.close()
        default.close()


def test_a_non_finite_ground_value_is_refused_by_the_server_naming_the_field(client):
    for bad in (float("nan"), float("inf"), -np.inf):
        ground = {
            "normal": {"linear": {"stiffness": bad, "damping": 400.0}},
            "friction": EXPLICIT_GROUND["friction"],
        }
        config = make_config(ground=ground)
        with pytest.raises(stance.StanceError, match="ground.models.normal.linear.stiffness"):
            stance.Batch("hopper", 1, config, client=client).info()


def test_incomplete_ground_models_are_refused_naming_the_missing_one(client):
    for models, missing in (({}, "normal"), ({"normal": EXPLICIT_GROUND["normal"]}, "friction")):
        with pytest.raises(stance.StanceError, match=f"config.ground.models.{missing}"):
            stance.Batch("hopper", 1, make_config(ground=models), client=client).info()


def test_a_bool_is_not_taken_for_a_number():
    # True would otherwise be read as 1.0 (energy_weight) or 1 (episode_steps).
    with pytest.raises(ValueError, match=r"config.task.energy_weight must be a number, got True"):
        make_config(energy_weight=True)
    with pytest.raises(ValueError, match=r"config.task.episode_steps must be an integer"):
        make_config(episode_steps=np.bool_(True))
    assert make_config(energy_weight=np.float32(2.5)).task.energy_weight == 2.5
