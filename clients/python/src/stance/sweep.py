"""``python -m stance sweep``: Raibert and learned policies over commanded speeds, in the
Gabrielli–von Kármán picture (thesis Figures 6.10–6.11).

For every robot and commanded speed it runs the same seeded episodes under Raibert and under
each given learned policy, and reports per (robot, policy, speed): the speed reached, cost of
transport ``E_in / (M g d)``, specific resistance ``ε = E_out / (M g d)``, falls, hops (flight
phases: every foot off the ground for at least ``ApexTracker.MIN_FLIGHT_STEPS`` steps, so a
foot bouncing in stance is not a hop and the biped's strides count as the hopper's hops do)
and per-motor input energy per hop. It writes ``sweep.md`` (markdown table), ``sweep.csv`` and
``sweep.png``: COT against speed and specific resistance against speed (log–log axes, as
Gabrielli and von Kármán drew it), one line per robot and policy, the thesis's hopper point
(COT 0.504, ε 0.420 at 1 m/s, SPEC §9) marked. Points where an episode did not do Raibert's
task (see :class:`SweepPoint`) are hollow and not joined: their energy is not that of the task.
"""

from __future__ import annotations

import csv
import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from stance.baseline import Raibert, warn_beyond_reach
from stance.client import Client
from stance.evaluation import ApexTracker
from stance.sb3 import StanceVecEnv

THESIS_HOPPER = {"speed": 1.0, "cost_of_transport": 0.504, "specific_resistance": 0.420}
"""The thesis's simulated hopper at 1 m/s and 0.6 m (SPEC §9)."""


STEADY_FROM = 10.0
"""Seconds from rest after which speed and apex count as steady (Raibert's 0.5 m/s² ramp
reaches 1.5 m/s in 3 s, and its height loop settles in a few hops)."""

SPEED_TOLERANCE = 0.1
"""m/s: the steady speed of an episode that does Raibert's task is this close to the command."""
APEX_TOLERANCE = 0.03
"""m: its mean steady apex is this close to the commanded height."""
PITCH_LIMIT = 0.2
"""rad: its body pitch stays within ± this throughout."""


@dataclass
class SweepPoint:
    """One robot, policy and commanded speed, over the finished episodes.

    ``speed``: mean over the whole episodes; ``steady_speed``, ``apex``: means of the
    episodes' values from :data:`STEADY_FROM` on (``apex``: the highest body height of each
    flight); ``max_pitch``: the largest ``|pitch|`` of any step; ``task_held``: episodes
    that did Raibert's task — no fall, steady speed within :data:`SPEED_TOLERANCE` of the
    command, mean steady apex within :data:`APEX_TOLERANCE` of the commanded height, pitch
    within :data:`PITCH_LIMIT` throughout. NaN where undefined (no episode lasted
    :data:`STEADY_FROM`).
    """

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
    steady_speed: float = float("nan")
    apex: float = float("nan")
    max_pitch: float = float("nan")
    task_held: int = 0
    height_command: float = float("nan")


def _mean_finite(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


@dataclass
class _Episode:
    """What one environment's current episode has done so far."""

    steps: int = 0
    hops: int = 0
    steady_x: float = float("nan")
    apexes: list[float] = field(default_factory=list)
    flight: float = float("nan")
    flight_steps: int = 0
    max_pitch: float = 0.0


def evaluate_point(
    policy: Any,
    venv: Any,
    robot: str,
    name: str,
    command: float,
    episodes: int,
    height: float = float("nan"),
    steady_from: float = STEADY_FROM,
) -> SweepPoint:
    """Runs ``policy`` on ``venv`` (maybe VecNormalize-wrapped) until ``episodes`` episodes end,
    counting each environment's hops (landings after a flight of at least
    ``ApexTracker.MIN_FLIGHT_STEPS`` steps) and measuring its steady speed, flight apexes and
    pitch (see :class:`SweepPoint`; steady
    from ``steady_from`` seconds on)."""
    base: StanceVecEnv = venv.unwrapped if hasattr(venv, "unwrapped") else venv
    names = base.observation_names
    contacts = [i for i, n in enumerate(names) if n.endswith("_contact")]
    body_height, body_pitch = names.index("body_height"), names.index("body_pitch")
    dt = base.step_dt
    steady_step = round(steady_from / dt)
    current = [_Episode() for _ in range(base.num_envs)]
    finished: list[tuple[dict[str, Any], _Episode, bool, float]] = []
    observation = venv.reset()
    while len(finished) < episodes:
        actions, _ = policy.predict(observation, deterministic=True)
        observation, _, dones, infos = venv.step(actions)
        raw = base._observations  # after autoreset: the next episode's first row if done
        for i, episode in enumerate(current):
            info = infos[i]
            last = info.get("terminal_observation") if dones[i] else None
            row = raw[i] if last is None else _unnormalised(venv, last)
            episode.steps += 1
            episode.max_pitch = max(episode.max_pitch, abs(float(row[body_pitch])))
            if episode.steps == steady_step:
                episode.steady_x = float(info["x_position"])
            # An episode's end closes its flight as a landing does.
            landed = bool(dones[i]) or bool((row[contacts] > 0.5).any())
            if landed:
                # Lift-offs shorter than a hop's flight are the foot bouncing in stance.
                flew = episode.flight_steps >= ApexTracker.MIN_FLIGHT_STEPS
                episode.hops += int(flew and not dones[i])
                if flew and episode.steps > steady_step:
                    episode.apexes.append(episode.flight)
                episode.flight, episode.flight_steps = float("nan"), 0
            else:
                episode.flight = float(np.fmax(episode.flight, row[body_height]))
                episode.flight_steps += 1
            if dones[i]:
                if "episode_stats" in info and len(finished) < episodes:
                    fell = not info.get("TimeLimit.truncated", False)
                    finished.append(
                        (info["episode_stats"], episode, fell, float(info["x_position"]))
                    )
                current[i] = _Episode()
    hops = float(np.mean([e.hops for _, e, _, _ in finished]))
    motors = sorted(finished[0][0]["motors"])
    per_hop = {
        m: float(
            np.mean([s["motors"][m]["input"] / e.hops for s, e, _, _ in finished if e.hops > 0])
        )
        if any(e.hops > 0 for _, e, _, _ in finished)
        else float("nan")
        for m in motors
    }
    steady_speeds, apexes, held = [], [], 0
    for _, episode, fell, x_end in finished:
        steady_time = (episode.steps - steady_step) * dt
        speed = (x_end - episode.steady_x) / steady_time if steady_time > 0 else float("nan")
        apex = float(np.mean(episode.apexes)) if episode.apexes else float("nan")
        steady_speeds.append(speed)
        apexes.append(apex)
        held += int(
            not fell
            and abs(speed - command) <= SPEED_TOLERANCE
            and abs(apex - height) <= APEX_TOLERANCE
            and episode.max_pitch <= PITCH_LIMIT
        )
    return SweepPoint(
        robot=robot,
        policy=name,
        command=command,
        speed=float(np.mean([s["distance"] / (s["length"] * dt) for s, _, _, _ in finished])),
        cost_of_transport=_mean_finite([s["cost_of_transport"] for s, _, _, _ in finished]),
        specific_resistance=_mean_finite([s["specific_resistance"] for s, _, _, _ in finished]),
        episodes=len(finished),
        falls=sum(fell for _, _, fell, _ in finished),
        hops=hops,
        energy_per_hop=per_hop,
        steady_speed=_mean_finite(steady_speeds),
        apex=_mean_finite(apexes),
        max_pitch=max(e.max_pitch for _, e, _, _ in finished),
        task_held=held,
        height_command=height,
    )


def _unnormalised(venv: Any, observation: np.ndarray) -> np.ndarray:
    """A terminal observation as the environment produced it: SB3's ``VecNormalize`` puts
    its normalised form in ``info``, and keeps the raw one only for the live rows."""
    if hasattr(venv, "unnormalize_obs") and getattr(venv, "norm_obs", False):
        return np.asarray(venv.unnormalize_obs(observation))
    return np.asarray(observation)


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
    warn_beyond_reach(speeds)
    points, warned_short = [], False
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
            seconds = episode_steps * venv.step_dt
            if seconds <= STEADY_FROM and not warned_short:
                warned_short = True
                warnings.warn(
                    f"episodes of {episode_steps} steps last {seconds:g} s, and the sweep "
                    f"measures steady speed and apex from {STEADY_FROM:g} s on: they are n/a, "
                    "and 'task held' counts no episode. For them, give --episode-steps "
                    f"above {math.ceil(STEADY_FROM / venv.step_dt)} (default 3000)",
                    stacklevel=2,
                )
            if name == "raibert":
                policy: Any = Raibert(venv)
                points.append(
                    evaluate_point(policy, venv, robot, "raibert", speed, episodes, height)
                )
            else:
                model, wrapped = load_model(Path(name), venv)
                label = Path(name).parent.name or Path(name).stem
                points.append(evaluate_point(model, wrapped, robot, label, speed, episodes, height))
        finally:
            venv.close()
    return points


def _cell(value: float, digits: int = 3) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.{digits}f}"


def markdown(points: list[SweepPoint]) -> str:
    """The sweep as a markdown table (energy per hop: each motor's input energy, J;
    ``COT / Raibert``: a learned policy's cost of transport over Raibert's at the same robot
    and command, only where both did the task in every episode)."""
    motors = sorted({m for p in points for m in p.energy_per_hop})
    raibert = {(p.robot, p.command): p for p in points if p.policy == "raibert"}
    head = ["robot", "policy", "command (m/s)", "speed (m/s)", "steady speed (m/s)", "apex (m)"]
    head += ["max pitch (rad)", "task held", "COT", "COT / Raibert", "ε", "falls", "hops"]
    head += [f"{m} J/hop" for m in motors]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in points:
        reference = raibert.get((p.robot, p.command))
        ratio = float("nan")
        if p.policy != "raibert" and reference is not None and _held_everywhere(p, reference):
            ratio = p.cost_of_transport / reference.cost_of_transport
        row = [p.robot, p.policy, f"{p.command:.2f}", _cell(p.speed), _cell(p.steady_speed)]
        row += [_cell(p.apex), _cell(p.max_pitch), f"{p.task_held}/{p.episodes}"]
        row += [_cell(p.cost_of_transport), _cell(ratio, 2), _cell(p.specific_resistance)]
        row += [f"{p.falls}/{p.episodes}", f"{p.hops:.1f}"]
        row += [_cell(p.energy_per_hop.get(m, float("nan")), 2) for m in motors]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _held_everywhere(*points: SweepPoint) -> bool:
    return all(p.task_held == p.episodes for p in points)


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
            # The line joins the points where every episode did the task; a point where one
            # fell or missed speed, apex or pitch is a hollow marker only: its energy is not
            # that of the task.
            held = [p for p in series if _held_everywhere(p)]
            (line,) = ax.plot([p.speed for p in held], [getattr(p, key) for p in held], "o-",
                              label=label)  # fmt: skip
            fell = [p for p in series if not _held_everywhere(p)]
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
    from matplotlib.ticker import FuncFormatter, NullFormatter

    plain = FuncFormatter(lambda value, _: f"{value:g}")
    speeds = sorted({p.command for p in points})
    for ax in (cot_ax, eps_ax):
        # Gabrielli–von Kármán: energy per weight and distance against speed, log–log, the
        # ticks as plain numbers at the commanded speeds.
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(speeds)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(plain)
            axis.set_minor_formatter(plain)
        ax.xaxis.set_minor_formatter(NullFormatter())
    cot_ax.legend(fontsize=8)
    fig.suptitle(
        "Energy against speed (hollow, not joined: not every episode did the task —"
        " fell, or missed speed, apex or pitch)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
