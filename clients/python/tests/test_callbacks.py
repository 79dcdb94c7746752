"""The energy logger records what the episodes reported, in SB3's logger."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import KVWriter, Logger

from stance.callbacks import EnergyLogger
from stance.sb3 import StanceVecEnv


class Recorder(KVWriter):
    """Keeps every dump of the logger."""

    def __init__(self) -> None:
        self.dumps: list[dict[str, Any]] = []

    def write(self, key_values: dict[str, Any], key_excluded: Any, step: int = 0) -> None:
        self.dumps.append(dict(key_values))


class EpisodeCollector(BaseCallback):
    """An independent record of every episode's last info, in the order they ended."""

    def __init__(self) -> None:
        super().__init__()
        self.ended: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if done:
                self.ended.append(info)
        return True


def check_dumps(dumps: list[dict[str, Any]], ended: list[dict[str, Any]]) -> None:
    """Each dump holds the means over the episodes that ended since the previous dump."""
    assert dumps, "the logger wrote energy metrics"
    previous = 0
    for dump in dumps:
        count = dump["stance/episodes"]
        assert count > previous, "episodes counted since training started"
        infos, previous = ended[previous:count], count
        falls = sum(not info["TimeLimit.truncated"] for info in infos)
        assert math.isclose(dump["stance/fall_rate"], falls / len(infos), rel_tol=1e-12)
        stats = [info["episode_stats"] for info in infos]
        motors = stats[0]["motors"].keys()
        assert set(motors) == {"leg0", "hip0"}
        for motor in motors:
            expected = np.mean([s["motors"][motor]["input"] for s in stats])
            assert math.isclose(dump[f"stance/energy_in/{motor}"], expected, rel_tol=1e-9)
            assert expected > 0.0
        moved = [s["cost_of_transport"] for s in stats if math.isfinite(s["cost_of_transport"])]
        if moved:
            assert math.isclose(dump["stance/cost_of_transport"], np.mean(moved), rel_tol=1e-9)
        else:
            assert "stance/cost_of_transport" not in dump  # undefined, not logged as 0


def test_energy_logger_records_the_episode_means(client) -> None:
    venv = StanceVecEnv(4, seed=0, clients=[client], episode_steps=40)
    recorder = Recorder()
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0)
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    collector = EpisodeCollector()
    # The collector runs first, so its list is complete when the logger dumps.
    model.learn(total_timesteps=2 * 4 * 64, callback=CallbackList([collector, EnergyLogger()]))
    venv.close()
    dumps = [d for d in recorder.dumps if "stance/episodes" in d]
    assert len(dumps) == 2  # one per rollout, every rollout ended episodes (40-step limit)
    check_dumps(dumps, collector.ended)


def test_energy_logger_means_over_each_sac_log_interval(client) -> None:
    # SAC ends a "rollout" after every step but writes its log every `log_interval`
    # episodes: each line must average those episodes, not keep the last step's.
    venv = StanceVecEnv(2, seed=0, clients=[client], episode_steps=30)
    recorder = Recorder()
    model = SAC("MlpPolicy", venv, learning_starts=200, batch_size=32, seed=0)
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    collector = EpisodeCollector()
    model.learn(
        total_timesteps=2 * 120,
        log_interval=2,
        callback=CallbackList([collector, EnergyLogger()]),
    )
    venv.close()
    dumps = [d for d in recorder.dumps if "stance/episodes" in d]
    assert len(dumps) >= 2 and dumps[0]["stance/episodes"] >= 2
    check_dumps(dumps, collector.ended)
