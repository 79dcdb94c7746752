"""Episodes of a policy (an SB3 model or the Raibert baseline) on a :class:`StanceVecEnv`,
summarised the same way for both, and the learned-vs-Raibert comparison."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from stance.baseline import Raibert
from stance.render import draw
from stance.sb3 import StanceVecEnv

STEADY_AFTER = 5.0
"""Seconds from an episode's start after which its speed counts as steady for ``compare``
(Raibert's 0.5 m/s² ramp reaches 1 m/s in 2 s, 1.5 m/s in 3 s, and its height loop settles in
a few hops): the default 10 s episodes keep half for the steady speed."""

STEADY_FOR = 2.0
"""Seconds of steady window an episode needs for its steady speed to count: several hops, so
that the speed within one hop's stance and flight does not set it."""


@dataclass
class Summary:
    """Means over finished episodes (energies in J, speed in m/s); ``steady_speed``: the mean
    over the episodes that ran :data:`STEADY_FOR` past :data:`STEADY_AFTER` of their speed
    from :data:`STEADY_AFTER` on (NaN when none lasted so long); ``mean_apex``: the mean
    highest body height of the flight phases (m), ``pitch_rms`` and ``max_pitch``: the RMS
    and the largest magnitude of the body pitch (rad), over every environment and step of
    the run."""

    policy: str
    episodes: int
    mean_return: float
    mean_speed: float
    cost_of_transport: float
    specific_resistance: float
    efficiency: dict[str, float]
    energy_per_metre: dict[str, float]
    falls: int
    mean_apex: float = float("nan")
    pitch_rms: float = float("nan")
    max_pitch: float = float("nan")
    speed_trace: list[float] = field(default_factory=list)
    steady_speed: float = float("nan")

    def row(self) -> dict[str, Any]:
        """The table row; undefined quantities (NaN) read ``n/a``."""
        return {
            "policy": self.policy,
            "episodes": self.episodes,
            "return": _rounded(self.mean_return, 2),
            "speed (m/s)": _rounded(self.mean_speed, 3),
            "steady speed (m/s)": _rounded(self.steady_speed, 3),
            "COT": _rounded(self.cost_of_transport, 3),
            "specific resistance": _rounded(self.specific_resistance, 3),
            "apex (m)": _rounded(self.mean_apex, 3),
            "pitch RMS (rad)": _rounded(self.pitch_rms, 3),
            "max pitch (rad)": _rounded(self.max_pitch, 3),
            **{f"{m} efficiency": _rounded(v, 3) for m, v in self.efficiency.items()},
            "falls": self.falls,
        }


def _rounded(value: float, digits: int) -> float | str:
    return "n/a" if not np.isfinite(value) else round(value, digits)


def _mean_defined(values: list[float]) -> float:
    """The mean of the defined (finite) values; NaN when none is."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def run_episodes(
    policy: Any,
    venv: Any,
    episodes: int,
    name: str,
    deterministic: bool = True,
    frames: list[np.ndarray] | None = None,
) -> Summary:
    """Runs until ``episodes`` episodes have finished; ``venv`` may be wrapped (VecNormalize)."""
    base: StanceVecEnv = venv.unwrapped if hasattr(venv, "unwrapped") else venv
    finished: list[dict[str, Any]] = []
    falls = 0
    speeds: list[float] = []
    observation = venv.reset()
    bar = tqdm(total=episodes, desc=f"evaluating {name}", unit="episode", leave=False)
    speed_index = base.observation_names.index("body_vx")
    apexes = ApexTracker(base.observation_names, base.num_envs)
    pitch_index = base.observation_names.index("body_pitch")
    pitch_squares: list[float] = []
    max_pitch = 0.0
    steady_step = round(STEADY_AFTER / base.step_dt)
    settled_step = steady_step + round(STEADY_FOR / base.step_dt)
    steps = np.zeros(base.num_envs, dtype=np.int64)
    steady_x = np.full(base.num_envs, np.nan)
    steady_speeds: list[float] = []
    while len(finished) < episodes:
        actions, _ = policy.predict(observation, deterministic=deterministic)
        observation, _, dones, infos = venv.step(actions)
        steps += 1
        for i in np.flatnonzero(steps == steady_step).tolist():
            steady_x[i] = infos[i]["x_position"]
        raw = base._observations  # unnormalised, whatever wraps the env
        speeds.append(float(raw[0, speed_index]))
        apexes.update(raw, dones)
        pitch = np.abs(raw[:, pitch_index])
        pitch_squares.append(float(np.mean(pitch**2)))
        max_pitch = max(max_pitch, float(np.max(pitch)))
        if frames is not None and len(finished) == 0:
            frames.append(draw(base._observations[0], base.observation_names))
        for i, (done, info) in enumerate(zip(dones, infos, strict=True)):
            if done and "episode_stats" in info and len(finished) < episodes:
                finished.append(info["episode_stats"])
                falls += int(not info.get("TimeLimit.truncated", False))
                if steps[i] >= settled_step:
                    steady_time = (steps[i] - steady_step) * base.step_dt
                    steady_speeds.append((info["x_position"] - steady_x[i]) / steady_time)
                bar.update(1)
            if done:
                steps[i] = 0
                steady_x[i] = np.nan
    bar.close()
    dt = base.step_dt

    def mean(key: str) -> float:
        return _mean_defined([e[key] for e in finished])

    distance = sum(max(e["distance"], 0.0) for e in finished)
    motors = sorted(finished[0]["motors"])
    efficiency = {}
    per_metre = {}
    for m in motors:
        energy_in = sum(e["motors"][m]["input"] for e in finished)
        energy_out = sum(e["motors"][m]["output"] for e in finished)
        # NaN in every episode: not applicable (ideal actuation) or nothing went in.
        applies = any(np.isfinite(e["motors"][m]["efficiency"]) for e in finished)
        efficiency[m] = energy_out / energy_in if applies and energy_in > 0 else float("nan")
        per_metre[m] = energy_in / distance if distance > 0 else float("nan")
    return Summary(
        policy=name,
        episodes=len(finished),
        mean_return=mean("return"),
        mean_speed=float(np.mean([e["distance"] / (e["length"] * dt) for e in finished])),
        cost_of_transport=mean("cost_of_transport"),
        specific_resistance=mean("specific_resistance"),
        efficiency=efficiency,
        energy_per_metre=per_metre,
        falls=falls,
        mean_apex=apexes.mean(),
        pitch_rms=float(np.sqrt(np.mean(pitch_squares))) if pitch_squares else float("nan"),
        max_pitch=max_pitch if pitch_squares else float("nan"),
        speed_trace=speeds,
        steady_speed=float(np.mean(steady_speeds)) if steady_speeds else float("nan"),
    )


class ApexTracker:
    """The apex (highest body height) of every flight phase (no foot on the ground for at
    least ``MIN_FLIGHT_STEPS`` steps: shorter lift-offs are the foot bouncing in stance) of
    every environment; a phase cut by an episode's end does not count."""

    MIN_FLIGHT_STEPS = 5  # 50 ms; a 0.6 m hop flies for ~0.3 s

    def __init__(self, names: list[str], num_envs: int) -> None:
        self.height = names.index("body_height")
        self.contacts = [i for i, n in enumerate(names) if n.endswith("_contact")]
        self.highest = np.full(num_envs, np.nan)
        self.steps = np.zeros(num_envs, dtype=int)
        self.apexes: list[float] = []

    def update(self, observations: np.ndarray, dones: np.ndarray) -> None:
        """Takes one step's (unnormalised) observations and done flags."""
        flying = ~(observations[:, self.contacts] > 0.5).any(axis=1)
        height = observations[:, self.height].astype(np.float64)
        landed = ~flying & (self.steps >= self.MIN_FLIGHT_STEPS) & ~dones
        self.apexes.extend(self.highest[landed].tolist())
        airborne = flying & ~dones
        self.highest = np.where(airborne, np.fmax(self.highest, height), np.nan)
        self.steps = np.where(airborne, self.steps + 1, 0)

    def mean(self) -> float:
        """The mean apex height (m); NaN before the first finished flight."""
        return float(np.mean(self.apexes)) if self.apexes else float("nan")


def load_model(path: Path, venv: Any) -> tuple[Any, Any]:
    """A PPO or SAC model and ``venv`` wrapped in the ``vecnormalize.pkl`` saved beside it
    (frozen: evaluation does not update the statistics), if there is one."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecNormalize

    if not (path.is_file() or path.with_name(path.name + ".zip").is_file()):
        raise FileNotFoundError(f"no model at {path} (a .zip saved by `python -m stance train`)")
    model = None
    for algo in (PPO, SAC):
        try:
            model = algo.load(path, device="cpu")
            break
        except Exception:  # noqa: BLE001 - try the next algorithm's format
            continue
    if model is None:
        raise ValueError(f"{path} is not a PPO or SAC model")
    for what, trained, here in (
        ("observations", model.observation_space, venv.observation_space),
        ("actions", model.action_space, venv.action_space),
    ):
        if trained.shape != here.shape:
            raise ValueError(
                f"{path} was trained on {what} of shape {trained.shape}, but this "
                f"environment's are {here.shape}: evaluate it on the robot (--robot) and "
                "configuration it was trained on"
            )
    stats = path.parent / "vecnormalize.pkl"
    if stats.exists():
        venv = VecNormalize.load(str(stats), venv)
        venv.training = False
        venv.norm_reward = False
    return model, venv


def evaluate_raibert(
    venv: StanceVecEnv, episodes: int, frames: list[np.ndarray] | None = None
) -> Summary:
    """The Raibert baseline through the same loop as a model."""
    policy = Raibert(venv)
    try:
        return run_episodes(policy, venv, episodes, "raibert", frames=frames)
    finally:
        policy.close()


def markdown_table(summaries: list[Summary]) -> str:
    """The summaries as a markdown table."""
    rows = [s.row() for s in summaries]
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def plot_comparison(summaries: list[Summary], out: Path, step_dt: float) -> list[Path]:
    """COT bars, energy per metre per motor, speed traces: PNGs in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    names = [s.policy for s in summaries]
    paths = []

    fig, ax = plt.subplots(figsize=(5, 4))
    ax.bar(
        names,
        [s.cost_of_transport for s in summaries],
        color=["tab:blue", "tab:orange"][: len(names)],
    )
    ax.set_ylabel("cost of transport  E_in / (M g d)")
    ax.set_title("Cost of transport")
    paths.append(out / "cot.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    motors = list(summaries[0].energy_per_metre)
    width = 0.8 / len(summaries)
    for k, s in enumerate(summaries):
        xs = np.arange(len(motors)) + k * width
        ax.bar(xs, [s.energy_per_metre[m] for m in motors], width=width, label=s.policy)
    ax.set_xticks(np.arange(len(motors)) + width * (len(summaries) - 1) / 2, motors)
    ax.set_ylabel("input energy per metre (J/m)")
    ax.set_title("Energy per metre, per motor")
    ax.legend()
    paths.append(out / "energy_per_metre.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for s in summaries:
        t = np.arange(len(s.speed_trace)) * step_dt
        ax.plot(t, s.speed_trace, label=s.policy, linewidth=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("forward speed of env 0 (m/s)")
    ax.set_title("Speed traces")
    ax.legend()
    paths.append(out / "speed.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
