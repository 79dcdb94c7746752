import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import stance  # noqa: F401 - registers the ids
from stance.envs import StanceEnv


@pytest.fixture(autouse=True)
def _shared_server(client, monkeypatch):
    monkeypatch.setenv("STANCE_ADDRESS", client.address)


def test_gymnasium_check_env():
    env = gym.make("stance/Hopper-v0")
    check_env(env.unwrapped)
    env.close()


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = StanceEnv("biped")
    sb3_check(env, warn=True)
    env.close()


def test_types_bounds_and_seeding():
    env = gym.make("stance/Hopper-v0", speed=0.5, height=0.65)
    a, _ = env.reset(seed=4)
    b, _ = env.reset(seed=4)
    assert np.array_equal(a, b)
    assert a.dtype == np.float32 and env.observation_space.contains(a)
    assert (a[-2], a[-1]) == (np.float32(0.5), np.float32(0.65))
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert info["energy_in"] >= 0.0
    env.close()


def test_rgb_array_render_headless():
    env = gym.make("stance/Biped-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (300, 400, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3, "the robot is drawn"
    assert env.metadata["render_fps"] == 100
    env.close()


def test_every_env_refuses_a_render_mode_it_cannot_draw():
    from stance.sb3 import StanceVecEnv

    makers = [
        lambda: gym.make("stance/Hopper-v0", render_mode="bogus"),
        lambda: gym.make_vec(
            "stance/Hopper-v0",
            num_envs=2,
            vectorization_mode="vector_entry_point",
            render_mode="human",  # gym.make's HumanRendering wrapper is not applied here
        ),
        lambda: StanceVecEnv(2, render_mode="bogus"),
    ]
    for make in makers:
        with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array'"):
            make()


def test_env_pickles():
    env = StanceEnv("hopper")
    clone = pickle.loads(pickle.dumps(env))
    a, _ = env.reset(seed=1)
    b, _ = clone.reset(seed=1)
    assert np.array_equal(a, b)


def _compare(mode: AutoresetMode, steps: int = 14):
    kwargs = {"episode_steps": 4}
    native = gym.make_vec(
        "stance/Hopper-v0",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        autoreset_mode=mode,
        **kwargs,
    )
    assert native.metadata["autoreset_mode"] == mode
    sync = SyncVectorEnv(
        [lambda: StanceEnv("hopper", **kwargs) for _ in range(3)], autoreset_mode=mode
    )
    o1, _ = native.reset(seed=11)
    o2, _ = sync.reset(seed=11)
    assert np.array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for t in range(steps):
        actions = rng.uniform(-1, 1, size=(3, 2)).astype(np.float32)
        r1 = native.step(actions)
        r2 = sync.step(actions)
        for k, (x, y) in enumerate(zip(r1[:4], r2[:4], strict=True)):
            assert np.array_equal(x, y), f"step {t}, field {k}"
        i1, i2 = r1[4], r2[4]
        assert set(i1) == set(i2), f"step {t}: {set(i1) ^ set(i2)}"
        for key in i1:
            if key == "final_obs":
                for a, b in zip(i1[key], i2[key], strict=True):
                    assert (a is None and b is None) or np.array_equal(a, b)
            elif isinstance(i1[key], dict):
                assert set(i1[key]) == set(i2[key])
            else:
                assert np.allclose(i1[key], i2[key]), key
        if mode == AutoresetMode.DISABLED and (r1[2] | r1[3]).any():
            mask = r1[2] | r1[3]
            native.reset(options={"reset_mask": mask})
            sync.reset(options={"reset_mask": mask})
    native.close()
    sync.close()


def test_vector_next_step_matches_sync_vector_env():
    _compare(AutoresetMode.NEXT_STEP)


def test_vector_same_step_matches_sync_vector_env():
    _compare(AutoresetMode.SAME_STEP)


def test_vector_disabled_matches_sync_vector_env():
    _compare(AutoresetMode.DISABLED)


def test_vector_render_is_batched():
    env = gym.make_vec(
        "stance/Hopper-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        render_mode="rgb_array",
    )
    env.reset(seed=0)
    frames = env.render()
    assert len(frames) == 2 and frames[0].shape == (300, 400, 3)
    env.close()


def test_async_vector_env_in_subprocesses():
    from gymnasium.vector import AsyncVectorEnv

    env = AsyncVectorEnv([lambda: StanceEnv("hopper") for _ in range(2)])
    sync = SyncVectorEnv([lambda: StanceEnv("hopper") for _ in range(2)])
    a, _ = env.reset(seed=3)
    b, _ = sync.reset(seed=3)
    assert np.array_equal(a, b)
    actions = np.full((2, 2), 0.4, dtype=np.float32)
    assert np.array_equal(env.step(actions)[0], sync.step(actions)[0])
    env.close()
    sync.close()


def _trajectories(venv, steps: int = 5) -> np.ndarray:
    rows = [venv.reset()]
    actions = np.full((venv.num_envs, 2), 0.3, dtype=np.float32)
    for _ in range(steps):
        rows.append(venv.step(actions)[0])
    return np.stack(rows, axis=1)  # [env, time, obs]


def test_unseeded_envs_differ_and_seeded_ones_repeat():
    from stable_baselines3.common.vec_env import DummyVecEnv

    def make():
        return gym.make("stance/Hopper-v0")

    unseeded = DummyVecEnv([make] * 4)
    runs = _trajectories(unseeded)
    for i in range(4):
        for j in range(i):
            assert not np.array_equal(runs[i], runs[j]), f"unseeded envs {i} and {j} are copies"
    unseeded.close()

    seeded = []
    for _ in range(2):
        venv = DummyVecEnv([make] * 4)
        venv.seed(5)
        seeded.append(_trajectories(venv))
        venv.close()
    assert np.array_equal(seeded[0], seeded[1]), "the same seed repeats exactly"
    assert not np.array_equal(seeded[0][0], seeded[0][1]), "env i is seeded seed + i"


def test_unseeded_vector_envs_differ_and_seeded_ones_repeat():
    from stance.sb3 import StanceVecEnv

    first, second = StanceVecEnv(2), StanceVecEnv(2)
    assert not np.array_equal(_trajectories(first), _trajectories(second))
    assert not np.array_equal(first.reset()[0], first.reset()[1])
    first.close()
    second.close()
    a, b = StanceVecEnv(2, seed=3), StanceVecEnv(2, seed=3)
    assert np.array_equal(_trajectories(a), _trajectories(b))
    a.close()
    b.close()
    native = [
        gym.make_vec("stance/Hopper-v0", num_envs=2, vectorization_mode="vector_entry_point")
        for _ in range(2)
    ]
    assert not np.array_equal(native[0].reset()[0], native[1].reset()[0])
    assert np.array_equal(native[0].reset(seed=8)[0], native[1].reset(seed=8)[0])
    for env in native:
        env.close()


def test_record_video_writes_mp4(tmp_path):
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(
        gym.make("stance/Hopper-v0", render_mode="rgb_array", episode_steps=30),
        str(tmp_path),
        episode_trigger=lambda episode: episode == 0,
    )
    env.reset(seed=0)
    truncated = terminated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].read_bytes()[4:8] == b"ftyp", videos


def test_single_env_reads_the_same_values_as_the_batch_decoder(client):
    """StanceEnv reads its scalars straight from the message; the generic decoder
    (StepResult.from_proto and step_info) must give the same values, bit for bit."""
    from stance.batch import Batch
    from stance.envs import step_info

    env = StanceEnv(client=client, episode_steps=40)
    twin = Batch("hopper", 1, env.batch.config, autoreset="disabled", client=client)
    rng = np.random.default_rng(4)
    for episode in range(2):
        observation, _ = env.reset(seed=episode)
        assert observation.tobytes() == twin.reset(seeds=[episode])[0].tobytes()
        done = False
        while not done:
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            observation, reward, terminated, truncated, info = env.step(action)
            expected = twin.step(action.reshape(1, 2))
            assert observation.tobytes() == expected.observations[0].tobytes()
            assert np.float64(reward).tobytes() == expected.rewards[0].tobytes()
            assert (terminated, truncated) == (expected.terminated[0], expected.truncated[0])
            assert type(terminated) is bool and type(reward) is float
            info.pop("episode_stats", None)
            reference = step_info(expected, 0)
            assert info.keys() == reference.keys()
            for name, value in reference.items():
                assert np.float64(info[name]).tobytes() == np.float64(value).tobytes(), name
            done = terminated or truncated
    env.close()
    twin.close()


def test_single_env_reset_takes_a_command_dict_and_names_a_bad_one():
    env = gym.make("stance/Hopper-v0")
    observation, _ = env.reset(seed=4, options={"command": {"speed": 0.75, "height": 0.65}})
    assert np.allclose(observation[-2:], [0.75, 0.65])
    with pytest.raises(ValueError, match=r"options\['command'\]"):
        env.reset(options={"command": {"speed": 0.75}})
    env.close()


def test_a_misspelled_reset_option_is_named_not_ignored():
    env = gym.make("stance/Hopper-v0")
    with pytest.raises(ValueError, match=r"unknown reset options \['comand'\]"):
        env.reset(seed=0, options={"comand": (1.4, 0.7)})
    env.close()
    venv = gym.make_vec("stance/Hopper-v0", num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match=r"known: \['command', 'reset_mask'\]"):
        venv.reset(seed=0, options={"reset_mak": [True, False]})
    venv.close()


def test_vector_reset_sets_the_command_of_every_env_it_resets_as_sync_vector_env_does():
    options = {"command": (1.3, 0.7)}
    native = gym.make_vec("stance/Hopper-v0", num_envs=3, vectorization_mode="vector_entry_point")
    sync = gym.make_vec("stance/Hopper-v0", num_envs=3, vectorization_mode="sync")
    observations, _ = native.reset(seed=2, options=options)
    assert np.array_equal(observations, sync.reset(seed=2, options=options)[0])
    assert np.allclose(observations[:, -2:], [1.3, 0.7])
    # A masked reset sets the command of the envs it resets only.
    sampled, _ = native.reset(seed=3)
    masked, _ = native.reset(options={"command": (0.5, 0.65), "reset_mask": [True, False, True]})
    assert np.allclose(masked[[0, 2], -2:], [0.5, 0.65])
    assert np.array_equal(masked[1], sampled[1])
    native.close()
    sync.close()


def test_an_id_sets_its_robot_and_refuses_another():
    with pytest.raises(ValueError, match="stance/Hopper-v0 is the hopper"):
        gym.make("stance/Hopper-v0", robot="biped")
    with pytest.raises(ValueError, match="stance/Biped-v0 is the biped"):
        gym.make_vec(
            "stance/Biped-v0", num_envs=2, vectorization_mode="vector_entry_point", robot="hopper"
        )
    env = gym.make("stance/Biped-v0", robot="biped")
    assert isinstance(env.unwrapped, StanceEnv) and env.action_space.shape == (4,)
    env.close()


def test_make_runs_episodes_longer_than_the_default_thousand_steps():
    # The ids register no TimeLimit (a registered 1000 used to cut a longer episode_steps
    # short): the server truncates at episode_steps, which the spec reports.
    assert gym.spec("stance/Hopper-v0").max_episode_steps is None
    assert gym.make("stance/Hopper-v0").spec.max_episode_steps == 1000
    # 1 ms steps: the unactuated hopper is still standing after 1010 of them.
    env = gym.make("stance/Hopper-v0", episode_steps=1010, timing={"env_step": 1e-3})
    assert env.spec.max_episode_steps == 1010
    env.reset(seed=0)
    zero = np.zeros(2, np.float32)
    for t in range(1, 1011):
        _, _, terminated, truncated, _ = env.step(zero)
        assert not terminated, t
        assert truncated == (t == 1010), t
    env.close()
    limited = gym.make("stance/Hopper-v0", max_episode_steps=3, episode_steps=10)
    limited.reset(seed=0)
    assert [limited.step(zero)[3] for _ in range(3)] == [False, False, True], "TimeLimit(3)"
    limited.close()


def test_make_vec_takes_episode_steps_and_an_explicit_time_limit():
    def make_vec(**kwargs):
        return gym.make_vec(
            "stance/Hopper-v0", num_envs=2, vectorization_mode="vector_entry_point", **kwargs
        )

    for kwargs, steps in (
        ({"episode_steps": None}, 1000),
        ({"episode_steps": 2e3}, 2000),
        ({"episode_steps": 2000, "max_episode_steps": 500}, 500),
        ({"max_episode_steps": 700}, 700),
        # A time limit only shortens: as a TimeLimit around a server that stops at 1000.
        ({"max_episode_steps": 1200}, 1000),
    ):
        venv = make_vec(**kwargs)
        assert venv.unwrapped.episode_steps == steps, kwargs
        assert venv.spec.max_episode_steps == steps, kwargs
        venv.close()


UNSTABLE_GROUND = {
    # Past the explicit step's damping bound at the default substep: the ground returns
    # energy it never absorbed at the first contact, which the server flags as divergence.
    "normal": {"linear": {"stiffness": 50000.0, "damping": 50000.0}},
    "friction": {"coulomb": {"mu_c": 0.5, "sigma": 0.0, "v_reg": 0.05}},
}


def _first_ended_info(step) -> dict:
    for _ in range(200):
        terminated, truncated, info = step()
        if terminated or truncated:
            return info
    raise AssertionError("no episode ended in 200 steps")


def test_a_diverged_episode_names_the_sink_and_warns():
    from stance.sb3 import StanceVecEnv

    env = gym.make("stance/Hopper-v0", ground=UNSTABLE_GROUND)
    env.reset(seed=0)
    idle = np.zeros(env.action_space.shape, np.float32)

    def single():
        _, _, terminated, truncated, info = env.step(idle)
        return terminated, truncated, info

    with pytest.warns(stance.DivergenceWarning, match="returned_ground_normal.*timing.substep"):
        info = _first_ended_info(single)
    assert info["diverged"] and info["episode_stats"]["divergence"] == "returned_ground_normal"
    env.close()

    venv = StanceVecEnv(2, seed=0, ground=UNSTABLE_GROUND)
    venv.reset()

    def vector():
        _, _, dones, infos = venv.step(np.zeros((2, 2), np.float32))
        return bool(dones[0]), False, infos[0]

    info = _first_ended_info(vector)
    assert info["diverged"] and info["episode_stats"]["divergence"] == "returned_ground_normal"
    venv.close()

    # An ideal leg at 1e5 N drives the leg through its stop.
    strong = gym.make("stance/Hopper-v0", actuation="ideal", mechanics={"ideal_leg_force": 1e5})
    strong.reset(seed=0)
    rng = np.random.default_rng(0)

    def bang_bang():
        action = rng.choice([-1.0, 0.0, 1.0], strong.action_space.shape).astype(np.float32)
        _, _, terminated, truncated, info = strong.step(action)
        return terminated, truncated, info

    with pytest.warns(stance.DivergenceWarning, match="stop_overrun.*ideal_leg_force"):
        for _ in range(20):
            info = _first_ended_info(bang_bang)
            if info["diverged"]:
                break
            strong.reset()
    assert info["episode_stats"]["divergence"] == "stop_overrun"
    strong.close()

    healthy = gym.make("stance/Hopper-v0", episode_steps=3)
    healthy.reset(seed=0)
    for _ in range(3):
        *_, info = healthy.step(np.zeros(healthy.action_space.shape, np.float32))
    assert not info["diverged"] and info["episode_stats"]["divergence"] is None
    healthy.close()
