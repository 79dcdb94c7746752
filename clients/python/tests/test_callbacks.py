"""The energy logger records what the episodes reported, in SB3's logger."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from stable_baselines3 import PPO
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
    """An independent record of the episodes that ended in each rollout."""

    def __init__(self) -> None:
        super().__init__()
        self.rollouts: list[list[dict[str, Any]]] = [[]]

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if done:
                self.rollouts[-1].append(info)
        return True

    def _on_rollout_end(self) -> None:
        self.rollouts.append([])


def test_energy_logger_records_the_episode_means(client) -> None:
    venv = StanceVecEnv(4, seed=0, clients=[client], episode_steps=40)
    recorder = Recorder()
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0)
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    collector = EpisodeCollector()
    # The collector runs first, so its rollout list is complete when the logger dumps.
    model.learn(total_timesteps=2 * 4 * 64, callback=CallbackList([collector, EnergyLogger()]))
    venv.close()

    dumps = [d for d in recorder.dumps if "stance/episodes" in d]
    assert len(dumps) == 2  # one per rollout, every rollout ended episodes (40-step limit)
    for dump, infos in zip(dumps, collector.rollouts, strict=False):
        assert dump["stance/episodes"] == len(infos) >= 4
        falls = sum(not info["TimeLimit.truncated"] for info in infos)
        assert dump["stance/fall_rate"] == falls / len(infos)
        stats = [info["episode_stats"] for info in infos]
        motors = stats[0]["motors"].keys()
        assert set(motors) == {"leg0", "hip0"}
        for motor in motors:
            expected = np.mean([s["motors"][motor]["input"] for s in stats])
            assert math.isclose(dump[f"stance/energy_in/{motor}"], expected, rel_tol=1e-12)
            assert expected > 0.0
        moved = [s["cost_of_transport"] for s in stats if math.isfinite(s["cost_of_transport"])]
        if moved:
            assert math.isclose(dump["stance/cost_of_transport"], np.mean(moved), rel_tol=1e-12)
        else:
            assert "stance/cost_of_transport" not in dump  # undefined, not logged as 0
