"""``python -m stance sweep``: Raibert and learned policies over commanded speeds, in the
Gabrielli–von Kármán picture (thesis Figures 6.10–6.11).

For every robot and commanded speed it runs the same seeded episodes under Raibert and under
each given learned policy, and reports per (robot, policy, speed): the speed reached, cost of
transport ``E_in / (M g d)``, specific resistance ``ε = E_out / (M g d)``, falls, hops and
per-motor input energy per hop. It writes ``sweep.md`` (markdown table), ``sweep.csv`` and
``sweep.png``: COT against speed and specific resistance against speed (log scale, as
Gabrielli and von Kármán drew it), one line per robot and policy, the thesis's hopper point
(COT 0.504, ε 0.420 at 1 m/s, SPEC §9) marked. Points where an episode fell are hollow and
not joined: their energy is not that of the task.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from stance.baseline import Raibert
from stance.client import Client
from stance.sb3 import StanceVecEnv

THESIS_HOPPER = {"speed": 1.0, "cost_of_transport": 0.504, "specific_resistance": 0.420}
"""The thesis's simulated hopper at 1 m/s and 0.6 m (SPEC §9)."""


@dataclass
class SweepPoint:
    """One robot, policy and commanded speed, over the finished episodes."""

    robot: str
    policy: str
    command: float
    speed: float
    cost_of_transport: float
    specific_resistance: float
    episodes: int
    falls: int
    hops: float
    energy_per_hop: dict[str, float] = field(default_factory=dict)


def _mean_finite(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def evaluate_point(
    policy: Any, venv: Any, robot: str, name: str, command: float, episodes: int
) -> SweepPoint:
    """Runs ``policy`` on ``venv`` (maybe VecNormalize-wrapped) until ``episodes`` episodes end,
    counting each environment's touchdowns (rising edges of its foot-contact signals)."""
    base: StanceVecEnv = venv.unwrapped if hasattr(venv, "unwrapped") else venv
    contacts = [i for i, n in enumerate(base.observation_names) if n.endswith("_contact")]
    touchdowns = np.zeros(base.num_envs)
    previous = np.zeros((base.num_envs, len(contacts)), dtype=bool)
    finished: list[tuple[dict[str, Any], float, bool]] = []
    observation = venv.reset()
    while len(finished) < episodes:
        actions, _ = policy.predict(observation, deterministic=True)
        observation, _, dones, infos = venv.step(actions)
        down = base._observations[:, contacts] > 0.5
        touchdowns += (down & ~previous).sum(axis=1)
        previous = down
        for i in np.flatnonzero(dones):
            info = infos[i]
            if "episode_stats" in info and len(finished) < episodes:
                fell = not info.get("TimeLimit.truncated", False)
                finished.append((info["episode_stats"], float(touchdowns[i]), fell))
            touchdowns[i] = 0
            previous[i] = False
    dt = base.step_dt
    hops = float(np.mean([h for _, h, _ in finished]))
    motors = sorted(finished[0][0]["motors"])
    per_hop = {
        m: float(np.mean([s["motors"][m]["input"] / h for s, h, _ in finished if h > 0]))
        if any(h > 0 for _, h, _ in finished)
        else float("nan")
        for m in motors
    }
    return SweepPoint(
        robot=robot,
        policy=name,
        command=command,
        speed=float(np.mean([s["distance"] / (s["length"] * dt) for s, _, _ in finished])),
        cost_of_transport=_mean_finite([s["cost_of_transport"] for s, _, _ in finished]),
        specific_resistance=_mean_finite([s["specific_resistance"] for s, _, _ in finished]),
        episodes=len(finished),
        falls=sum(fell for _, _, fell in finished),
        hops=hops,
        energy_per_hop=per_hop,
    )


def run_sweep(
    client: Client,
    robots: list[str],
    speeds: list[float],
    policies: dict[str, list[Path]],
    episodes: int,
    episode_steps: int,
    height: float,
    seed: int,
    venv_config: dict[str, Any],
) -> list[SweepPoint]:
    """Raibert and every policy of ``policies[robot]`` at every speed, same seeds."""
    from stance.evaluation import load_model

    jobs = [
        (robot, speed, name)
        for robot in robots
        for speed in speeds
        for name in ["raibert", *map(str, policies.get(robot, []))]
    ]
    points = []
    for robot, speed, name in tqdm(jobs, desc="sweep", unit="run"):
        venv = StanceVecEnv(
            episodes,
            robot=robot,
            seed=seed,
            clients=[client],
            speed=speed,
            height=height,
            episode_steps=episode_steps,
            **venv_config,
        )
        try:
            if name == "raibert":
                policy: Any = Raibert(venv)
                points.append(evaluate_point(policy, venv, robot, "raibert", speed, episodes))
            else:
                model, wrapped = load_model(Path(name), venv)
                label = Path(name).parent.name or Path(name).stem
                points.append(evaluate_point(model, wrapped, robot, label, speed, episodes))
        finally:
            venv.close()
    return points


def _cell(value: float, digits: int = 3) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.{digits}f}"


def markdown(points: list[SweepPoint]) -> str:
    """The sweep as a markdown table (energy per hop: each motor's input energy, J)."""
    motors = sorted({m for p in points for m in p.energy_per_hop})
    head = ["robot", "policy", "command (m/s)", "speed (m/s)", "COT", "ε", "falls", "hops"]
    head += [f"{m} J/hop" for m in motors]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in points:
        row = [p.robot, p.policy, f"{p.command:.2f}", _cell(p.speed), _cell(p.cost_of_transport)]
        row += [_cell(p.specific_resistance), f"{p.falls}/{p.episodes}", f"{p.hops:.1f}"]
        row += [_cell(p.energy_per_hop.get(m, float("nan")), 2) for m in motors]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def write_csv(points: list[SweepPoint], path: Path) -> None:
    """One row per point; per-motor energy per hop as ``<motor>_j_per_hop`` columns."""
    motors = sorted({m for p in points for m in p.energy_per_hop})
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        fields = [k for k in asdict(points[0]) if k != "energy_per_hop"]
        writer.writerow(fields + [f"{m}_j_per_hop" for m in motors])
        for p in points:
            values = asdict(p)
            writer.writerow([values[k] for k in fields] + [p.energy_per_hop.get(m) for m in motors])


def plot(points: list[SweepPoint], path: Path) -> Path:
    """COT and specific resistance against speed, one line per robot and policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (cot_ax, eps_ax) = plt.subplots(1, 2, figsize=(11, 4.2))
    for robot, policy in dict.fromkeys((p.robot, p.policy) for p in points):
        series = sorted((p for p in points if (p.robot, p.policy) == (robot, policy)),
                        key=lambda p: p.command)  # fmt: skip
        label = f"{robot}, {policy}"
        for ax, key in ((cot_ax, "cost_of_transport"), (eps_ax, "specific_resistance")):
            # The line joins the points where no episode fell; a point where one fell is a
            # hollow marker only: its energy is not that of the task.
            held = [p for p in series if p.falls == 0]
            (line,) = ax.plot([p.speed for p in held], [getattr(p, key) for p in held], "o-",
                              label=label)  # fmt: skip
            fell = [p for p in series if p.falls > 0]
            ax.plot([p.speed for p in fell], [getattr(p, key) for p in fell], "o",
                    color=line.get_color(), markerfacecolor="none")  # fmt: skip
    for ax, key, title in (
        (cot_ax, "cost_of_transport", "cost of transport E_in / (M g d)"),
        (eps_ax, "specific_resistance", "specific resistance E_out / (M g d)"),
    ):
        ax.plot(THESIS_HOPPER["speed"], THESIS_HOPPER[key], "k*", markersize=12,
                label="thesis hopper (SPEC §9)")  # fmt: skip
        ax.set_xlabel("speed (m/s)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    for ax in (cot_ax, eps_ax):
        ax.set_yscale("log")  # Gabrielli–von Kármán: energy per weight and distance, log axis
    cot_ax.legend(fontsize=8)
    fig.suptitle("Energy against speed (hollow markers: some episodes fell; not joined)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
