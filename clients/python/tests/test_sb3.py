import csv
import pickle
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from stance.baseline import Raibert
from stance.client import Client
from stance.sb3 import StanceVecEnv


def test_terminal_observation_and_truncation(client):
    venv = StanceVecEnv(3, clients=[client], episode_steps=5, render_mode="rgb_array")
    venv.seed(2)
    first = venv.reset()
    for t in range(5):
        obs, rewards, dones, infos = venv.step(np.zeros((3, 2), dtype=np.float32))
        assert rewards.dtype == np.float32
        if t < 4:
            assert not dones.any()
    assert dones.all()
    for info, o in zip(infos, obs, strict=True):
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (16,)
        assert not np.array_equal(info["terminal_observation"], o), "obs is the next episode's"
        assert info["episode_stats"]["length"] == 5
    venv.seed(2)
    assert np.array_equal(venv.reset(), first), "seed() applies at the next reset"
    assert venv.env_is_wrapped(VecMonitor) == [False] * 3
    assert [f.shape for f in venv.get_images()] == [(300, 400, 3)] * 3
    venv.close()


def test_set_options_commands(client):
    venv = StanceVecEnv(2, clients=[client])
    venv.set_options([{"command": (0.5, 0.7)}, {"command": (1.5, 0.6)}])
    obs = venv.reset()
    assert np.allclose(obs[:, -2:], [[0.5, 0.7], [1.5, 0.6]])
    venv.close()


def test_vecnormalize_save_load(client, tmp_path):
    venv = VecNormalize(VecMonitor(StanceVecEnv(2, clients=[client])))
    venv.reset()
    for _ in range(20):
        venv.step(np.random.uniform(-1, 1, size=(2, 2)).astype(np.float32))
    venv.save(str(tmp_path / "norm.pkl"))
    loaded = VecNormalize.load(str(tmp_path / "norm.pkl"), StanceVecEnv(2, clients=[client]))
    assert np.allclose(loaded.obs_rms.mean, venv.obs_rms.mean)
    venv.close()
    loaded.close()


def test_raibert_through_evaluate_policy(client):
    venv = VecMonitor(StanceVecEnv(2, clients=[client], episode_steps=300))
    policy = Raibert(venv.unwrapped)
    rewards, lengths = evaluate_policy(policy, venv, n_eval_episodes=2, return_episode_rewards=True)
    assert lengths == [300, 300], "Raibert hops the whole episode"
    assert venv.unwrapped.last_actions.shape == (2, 2)
    policy.close()  # the venv steps with the actions given again

    class Idle:
        """Zero voltage: the hopper lands and stands on its spring, or falls."""

        def predict(self, observation, **_):
            return np.zeros((len(observation), 2), np.float32), None

    idle, _ = evaluate_policy(Idle(), venv, n_eval_episodes=2, return_episode_rewards=True)
    # Under the default reward standing still or falling never pays: hopping beats it on the
    # same seeds.
    assert min(rewards) > max(idle), (rewards, idle)
    venv.close()


def test_two_servers_match_one(client):
    with Client() as second:
        split = StanceVecEnv(4, seed=9, clients=[client, second])
        single = StanceVecEnv(4, seed=9, clients=[client])
        assert np.array_equal(split.reset(), single.reset())
        rng = np.random.default_rng(1)
        for _ in range(30):
            actions = rng.uniform(-1, 1, size=(4, 2)).astype(np.float32)
            a, b = split.step(actions), single.step(actions)
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        split.close()
        single.close()


@pytest.fixture(scope="module")
def trained(tmp_path_factory, client):
    out = tmp_path_factory.mktemp("ppo")
    command = [
        sys.executable,
        "-m",
        "stance",
        "train",
        "--server",
        client.address,
        "--timesteps",
        "2048",
        "--envs",
        "4",
        "--n-steps",
        "128",
        "--episode-steps",
        "200",
        "--out",
        str(out),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert (out / "model.zip").exists() and (out / "vecnormalize.pkl").exists()
    return out


def test_train_logs_energy_metrics_by_default(trained):
    # Without flags, `train` writes SB3's log lines with EnergyLogger's metrics to
    # OUT/progress.csv and to TensorBoard in a numbered run under OUT/tensorboard.
    with open(trained / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and "stance/cost_of_transport" in rows[0] and "stance/fall_rate" in rows[0]
    logged = [r for r in rows if r["stance/episodes"]]
    assert logged, "episodes of 200 steps end within 2048 steps of 4 envs"
    assert float(logged[-1]["stance/episodes"]) >= 4
    assert all(0.0 <= float(r["stance/fall_rate"]) <= 1.0 for r in logged)
    assert any(float(r["stance/energy_in/leg0"]) > 0.0 for r in logged)
    assert list((trained / "tensorboard" / "PPO_1").glob("events.out.tfevents.*"))


def test_train_interrupted_keeps_the_model_so_far(client, tmp_path):
    command = [sys.executable, "-m", "stance", "train", "--server", client.address,
               "--timesteps", "10000000", "--envs", "2", "--n-steps", "64",
               "--episode-steps", "200", "--out", str(tmp_path)]  # fmt: skip
    training = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        # progress.csv gets its first row after the first rollout and update.
        while (
            not (tmp_path / "progress.csv").exists()
            or not (tmp_path / "progress.csv").stat().st_size
        ):
            assert training.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        training.send_signal(signal.SIGINT)
        _, stderr = training.communicate(timeout=60)
    finally:
        training.kill()
    assert training.returncode == 130, stderr
    assert "interrupted after" in stderr and f"--init {tmp_path}" in stderr, stderr
    model = PPO.load(tmp_path / "model.zip")
    assert model.num_timesteps >= 128  # at least the first rollout of 2 envs x 64 steps
    assert (tmp_path / "vecnormalize.pkl").exists()


def test_train_init_fine_tunes_from_a_trained_folder(trained, client, tmp_path):
    out = tmp_path / "tuned"
    command = [sys.executable, "-m", "stance", "train", "--server", client.address,
               "--timesteps", "512", "--envs", "4", "--episode-steps", "200",
               "--tracking-weight", "100", "--learning-rate", "1e-4", "--target-kl", "0.02",
               "--init", str(trained), "--out", str(out)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    with open(trained / "vecnormalize.pkl", "rb") as f:
        before = pickle.load(f)
    with open(out / "vecnormalize.pkl", "rb") as f:
        after = pickle.load(f)
    # The statistics carried over and kept counting: the start's observations plus this run's.
    assert after.obs_rms.count >= before.obs_rms.count + 512
    start = PPO.load(trained / "model.zip")
    tuned = PPO.load(out / "model.zip")
    assert tuned.n_steps == start.n_steps == 128
    # The flags given replace the saved optimiser settings; the others are kept.
    assert (start.learning_rate, start.target_kl) == (3e-4, None)
    assert (tuned.learning_rate, tuned.target_kl) == (1e-4, 0.02)
    assert tuned.lr_schedule(1.0) == 1e-4
    # The network started from the trained one: 512 steps move it a little, where a fresh
    # initialisation would be as far from it as the weights are large.
    before_w = torch.nn.utils.parameters_to_vector(start.policy.parameters())
    after_w = torch.nn.utils.parameters_to_vector(tuned.policy.parameters())
    assert 0 < float((after_w - before_w).norm()) < 0.1 * float(before_w.norm())


def test_train_with_an_init_it_cannot_load_says_why_and_leaves_out_as_it_was(
    trained, client, tmp_path
):
    empty = tmp_path / "empty"
    empty.mkdir()
    earlier = tmp_path / "earlier"  # an --out holding an earlier run's monitor
    earlier.mkdir()
    (earlier / "monitor.monitor.csv").write_text("an earlier run's episodes\n")
    for init, flags, out, said in (
        (trained, ["--algo", "sac"], tmp_path / "new" / "sac", "--algo and --robot"),
        (trained, ["--robot", "biped"], earlier, "--robot biped"),
        (empty, [], tmp_path / "new" / "empty", "no model.zip or vecnormalize.pkl there"),
    ):
        command = [sys.executable, "-m", "stance", "train", "--server", client.address,
                   "--timesteps", "256", "--envs", "2", *flags,
                   "--init", str(init), "--out", str(out)]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, timeout=600)
        assert done.returncode != 0 and said in done.stderr, done.stderr
        assert "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "new").exists(), "the folders the failed runs made are gone"
    assert sorted(p.name for p in earlier.iterdir()) == ["monitor.monitor.csv"]
    assert (earlier / "monitor.monitor.csv").read_text() == "an earlier run's episodes\n"


def test_ppo_smoke_then_evaluate(trained, client):
    model = PPO.load(trained / "model.zip")
    assert model.num_timesteps >= 2048
    command = [
        sys.executable,
        "-m",
        "stance",
        "evaluate",
        str(trained / "model.zip"),
        "--server",
        client.address,
        "--episodes",
        "2",
        "--envs",
        "2",
        "--episode-steps",
        "100",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "| policy |" in done.stdout and "COT" in done.stdout


def test_compare_writes_table_and_plots(trained, client, tmp_path):
    command = [
        sys.executable,
        "-m",
        "stance",
        "compare",
        str(trained / "model.zip"),
        "--server",
        client.address,
        "--episodes",
        "2",
        "--envs",
        "2",
        "--episode-steps",
        "100",
        "--out",
        str(tmp_path),
        "--video",
        str(tmp_path / "gaits.mp4"),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "gaits.mp4").read_bytes()[4:8] == b"ftyp", "a side-by-side MP4"
    table = (tmp_path / "compare.md").read_text()
    assert "raibert" in table and table.count("\n") == 4
    for name in ("cot.png", "energy_per_metre.png", "speed.png"):
        assert (tmp_path / name).stat().st_size > 5000


def test_subproc_vec_env_pickles_the_env(client, monkeypatch):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from stance.envs import StanceEnv

    monkeypatch.setenv("STANCE_ADDRESS", client.address)
    venv = SubprocVecEnv([lambda: StanceEnv("hopper") for _ in range(2)], start_method="spawn")
    venv.seed(1)
    obs = venv.reset()
    assert obs.shape == (2, 16)
    obs, rewards, dones, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
    assert np.isfinite(rewards).all() and "energy_in" in infos[0]
    venv.close()


def test_evaluate_raibert_writes_a_video(client, tmp_path):
    video = tmp_path / "raibert.gif"
    command = [
        sys.executable,
        "-m",
        "stance",
        "evaluate",
        "raibert",
        "--server",
        client.address,
        "--episodes",
        "1",
        "--envs",
        "1",
        "--episode-steps",
        "60",
        "--video",
        str(video),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert video.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert "| raibert |" in done.stdout
    mp4 = tmp_path / "raibert.mp4"
    command[command.index(str(video))] = str(mp4)
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert mp4.read_bytes()[4:8] == b"ftyp", "an MP4 (ISO base media) file"


def test_the_shipped_policy_still_hops(client):
    from pathlib import Path

    from stance.evaluation import run_episodes

    pretrained = Path(__file__).resolve().parents[1] / "pretrained" / "hopper-ppo"
    venv = VecNormalize.load(
        str(pretrained / "vecnormalize.pkl"), StanceVecEnv(2, clients=[client], episode_steps=500)
    )
    venv.training = False
    venv.norm_reward = False
    model = PPO.load(pretrained / "model.zip", device="cpu")
    summary = run_episodes(model, venv, 2, "pretrained")
    assert summary.falls == 0, "the shipped policy falls with this server"
    assert 0.8 < summary.mean_speed < 1.5, summary.mean_speed
    venv.close()


def _subproc_on(address: str, monkeypatch):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from stance.envs import StanceEnv

    monkeypatch.setenv("STANCE_ADDRESS", address)
    return SubprocVecEnv([lambda: StanceEnv("hopper") for _ in range(2)], start_method="spawn")


def test_subproc_vec_env_raises_the_lost_server_in_the_parent(monkeypatch):
    from stance.client import LocalServer, StanceError

    server = LocalServer()
    venv = _subproc_on(server.address, monkeypatch)
    venv.reset()
    venv.step(np.zeros((2, 2), dtype=np.float32))
    server.process.kill()
    server.process.wait()
    with pytest.raises(StanceError) as lost:
        venv.step(np.zeros((2, 2), dtype=np.float32))
    assert f"lost the Stance server at {server.address}" in lost.value.message
    venv.close()  # returns: the workers answer close although one answer was replaced
    assert all(not process.is_alive() for process in venv.processes)


def test_subproc_vec_env_raises_a_refused_step_in_the_parent(client, monkeypatch):
    import grpc

    from stance.client import StanceError

    venv = _subproc_on(client.address, monkeypatch)
    venv.reset()
    with pytest.raises(StanceError) as refused:
        venv.step(np.full((2, 2), np.nan, dtype=np.float32))
    assert refused.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "actions" in refused.value.message
    venv.close()
    assert all(not process.is_alive() for process in venv.processes)


def test_async_vector_env_reraises_a_workers_stance_error_as_itself(monkeypatch):
    import grpc
    import gymnasium as gym

    import stance  # noqa: F401 - registers the ids
    from stance.client import LocalServer, StanceError

    server = LocalServer()
    monkeypatch.setenv("STANCE_ADDRESS", server.address)
    venv = gym.make_vec("stance/Hopper-v0", num_envs=2, vectorization_mode="async")
    venv.reset(seed=1)
    with pytest.raises(StanceError) as refused:  # gymnasium rebuilds it as exctype(value)
        venv.step(np.full((2, 2), np.nan, dtype=np.float32))
    assert refused.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "actions" in refused.value.message
    venv.close()
    venv = gym.make_vec("stance/Hopper-v0", num_envs=2, vectorization_mode="async")
    venv.reset(seed=1)
    server.process.kill()
    server.process.wait()
    with pytest.raises(StanceError) as lost:
        venv.step(np.zeros((2, 2), dtype=np.float32))
    assert lost.value.code == grpc.StatusCode.UNAVAILABLE
    assert f"lost the Stance server at {server.address}" in lost.value.message
    venv.close()


def test_subproc_vec_env_raises_a_refused_config_in_the_parent(client, monkeypatch):
    import grpc
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from stance.client import StanceError
    from stance.envs import StanceEnv

    monkeypatch.setenv("STANCE_ADDRESS", client.address)
    with pytest.raises(StanceError) as refused:
        SubprocVecEnv(
            [lambda: StanceEnv("hopper", max_pitch=100.0) for _ in range(2)], start_method="spawn"
        )
    assert refused.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "max_pitch" in refused.value.message
