"""``python -m stance``: train, evaluate, compare, sweep and bench on a Stance server.

Every command starts a local server unless ``--server HOST:PORT`` (or ``STANCE_ADDRESS``)
names one. Long runs show progress bars. Errors print one line (``STANCE_TRACEBACK=1`` for the
traceback) and exit with status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from stance import BIPED_TASK_DEFAULTS, DEFAULT_EPISODE_STEPS, TASK_DEFAULTS, config
from stance.client import Client, StanceError


def _venv(args: argparse.Namespace, client: Client, num_envs: int, seed: int) -> Any:
    from stance.sb3 import StanceVecEnv

    return StanceVecEnv(
        num_envs,
        robot=args.robot,
        seed=seed,
        clients=[client],
        speed=_speed(args),
        height=args.height,
        ground=args.ground,
        leg_configuration=args.leg_configuration,
        episode_steps=args.episode_steps,
        **_reward_weights(args),
    )


#: The reward's weights as flags (``--height-weight``): unset, each takes the environment's
#: default, the reward that trains (README "Reward"); ``--help`` shows the defaults from
#: ``TASK_DEFAULTS`` and ``BIPED_TASK_DEFAULTS``.
REWARD_FLAGS = {
    "healthy_bonus": "reward per step alive",
    "energy_weight": "weight of mean input power / (M g), s/m",
    "tracking_weight": "weight of (speed - command)^2; with the speed term the best speed is "
    "command + 1/(2 w)",
    "height_weight": "weight of (last apex - commanded height)^2, 1/m^2",
    "attitude_weight": "weight of body pitch^2, 1/rad^2",
    "fall_penalty": "subtracted on the step that falls; the default is a default "
    "episode's survival bonus",
}


def _reward_flag_help(name: str) -> str:
    """``REWARD_FLAGS[name]`` with the environments' defaults for it."""
    hopper, biped = TASK_DEFAULTS[name], BIPED_TASK_DEFAULTS[name]
    default = f"{hopper:g}" if hopper == biped else f"{hopper:g}; biped {biped:g}"
    return f"{REWARD_FLAGS[name]} (default {default})"


def _reward_weights(args: argparse.Namespace) -> dict[str, Any]:
    return {name: getattr(args, name) for name in REWARD_FLAGS}


def _speed(args: argparse.Namespace) -> float | tuple[float, float]:
    """``--speed V`` or ``--speed LOW HIGH`` (sampled per episode)."""
    speeds: list[float] = args.speed
    if len(speeds) > 2:
        raise ValueError(f"--speed takes one value or LOW HIGH, got {len(speeds)} values")
    return speeds[0] if len(speeds) == 1 else (speeds[0], speeds[1])


def _client(args: argparse.Namespace) -> Client:
    return Client(args.server)


#: ``train``'s optimiser step size for a fresh model (both algorithms).
LEARNING_RATE = 3e-4


def train(args: argparse.Namespace) -> None:
    """Trains PPO or SAC and saves the model, normalisation statistics and learning curve."""
    from stance.callbacks import EnergyLogger

    out = Path(args.out)
    if args.target_kl is not None and args.algo != "ppo":
        raise SystemExit("--target-kl is PPO's: SAC has no KL limit")
    if args.init and out.resolve() == Path(args.init).resolve():
        raise SystemExit(
            "--out must differ from --init: the run would overwrite what it starts from"
        )
    if args.init:
        missing = [
            f for f in ("model.zip", "vecnormalize.pkl") if not (Path(args.init) / f).is_file()
        ]
        if missing:
            raise SystemExit(
                f"--init {args.init}: no {' or '.join(missing)} there; give a folder "
                "`python -m stance train --out` wrote"
            )
    # Folders this run creates: removed again if it fails before training starts.
    created = [folder for folder in (out, *out.parents) if not folder.exists()]
    out.mkdir(parents=True, exist_ok=True)
    started = False
    try:
        with _client(args) as client:
            model, venv = _built(args, client, out)
            started = True
            logger, tensorboard = _training_logger(args, out)
            model.set_logger(logger)
            start = time.perf_counter()
            # Energy metrics (cost of transport, per-motor energy, falls) in SB3's logger,
            # beside the returns and the losses.
            try:
                model.learn(
                    total_timesteps=args.timesteps, progress_bar=True, callback=EnergyLogger()
                )
            except KeyboardInterrupt:
                # Ctrl-C keeps what was trained: the model so far, resumable with --init.
                _save(model, venv, out)
                print(
                    f"\ninterrupted after {model.num_timesteps} steps; the model so far: "
                    f"{out / 'model.zip'} (go on with --init {out})",
                    file=sys.stderr,
                )
                raise
            seconds = time.perf_counter() - start
            _save(model, venv, out)
            venv.close()
            logger.close()
    except BaseException:
        if not started:
            for folder in created:  # deepest first; only if empty
                with contextlib.suppress(OSError):
                    folder.rmdir()
        raise
    curve = plot_learning_curve(out / "monitor.monitor.csv", out / "learning_curve.png")
    print(
        f"trained {args.algo.upper()} for {args.timesteps} steps in {seconds:.0f} s "
        f"({args.timesteps / seconds:.0f} steps/s)"
    )
    print(f"model: {out / 'model.zip'}\nnormalisation: {out / 'vecnormalize.pkl'}")
    where = (
        f"; tensorboard --logdir {tensorboard}"
        if tensorboard
        else " (no TensorBoard: pip install tensorboard)"
    )
    print(f"metrics: {out / 'progress.csv'}{where}")
    if curve:
        print(f"learning curve: {curve}")
    else:
        print("no learning curve: no episode finished (train longer), or no matplotlib")


def _built(args: argparse.Namespace, client: Client, out: Path) -> tuple[Any, Any]:
    """The model to train and its monitored, normalised env. The monitor writes to a
    temporary name until the model is built, so a run that fails here (a ``--init`` it
    cannot load) leaves ``out``'s files, an earlier run's monitor among them, as they were."""
    from stable_baselines3.common.vec_env import VecMonitor

    partial = out / "monitor.partial"
    monitored = VecMonitor(_venv(args, client, args.envs, args.seed), filename=str(partial))
    written = out / "monitor.partial.monitor.csv"
    try:
        model, venv = _model(args, monitored)
    except BaseException:
        with contextlib.suppress(Exception):
            monitored.close()
        written.unlink(missing_ok=True)
        raise
    # The monitor keeps writing to its file under the new name.
    os.replace(written, out / "monitor.monitor.csv")
    return model, venv


def _model(args: argparse.Namespace, monitored: Any) -> tuple[Any, Any]:
    """The model to train and its normalised env: loaded from ``--init`` (fine-tuning), or
    new."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecNormalize

    algo = PPO if args.algo == "ppo" else SAC
    if args.init:
        # Fine-tuning: the trained folder's network and normalisation statistics, which
        # keep adapting to this run's reward.
        init = Path(args.init)
        try:
            venv = VecNormalize.load(str(init / "vecnormalize.pkl"), monitored)
            venv.training, venv.norm_reward = True, True
            # The flags given replace the saved model's (SB3 rebuilds the schedule from
            # `learning_rate` on load).
            custom = {
                name: value
                for name, value in (
                    ("learning_rate", args.learning_rate),
                    ("target_kl", args.target_kl),
                )
                if value is not None
            }
            model: Any = algo.load(
                init / "model.zip", env=venv, seed=args.seed, custom_objects=custom
            )
        except Exception as e:  # any load failure: say which flags to fix
            raise SystemExit(
                f"--init {init}: cannot load it as {args.algo.upper()} for --robot "
                f"{args.robot} ({e}); pass the --algo and --robot it was trained with"
            ) from e
    else:
        venv = VecNormalize(monitored, norm_obs=True, norm_reward=True, clip_obs=10.0)
        learning_rate = LEARNING_RATE if args.learning_rate is None else args.learning_rate
        if args.algo == "ppo":
            model = PPO(
                "MlpPolicy",
                venv,
                n_steps=args.n_steps,
                batch_size=min(256, args.n_steps * args.envs),
                learning_rate=learning_rate,
                target_kl=args.target_kl,
                gamma=0.99,
                ent_coef=0.0,
                seed=args.seed,
                verbose=0,
            )
        else:
            model = SAC(
                "MlpPolicy",
                venv,
                seed=args.seed,
                verbose=0,
                learning_rate=learning_rate,
            )
    return model, venv


def _save(model: Any, venv: Any, out: Path) -> None:
    """Writes ``out/model.zip`` and ``out/vecnormalize.pkl``, each whole or not at all (a
    second Ctrl-C while saving leaves the previous files, e.g. the ``--init`` model when
    ``--out`` is its folder)."""
    model.save(out / "model.partial.zip")
    venv.save(str(out / "vecnormalize.partial.pkl"))
    os.replace(out / "model.partial.zip", out / "model.zip")
    os.replace(out / "vecnormalize.partial.pkl", out / "vecnormalize.pkl")


def _training_logger(args: argparse.Namespace, out: Path) -> tuple[Any, Path | None]:
    """SB3's logger for ``train`` and its TensorBoard folder: every log line (returns, losses,
    the energy metrics of :class:`~stance.callbacks.EnergyLogger`) to ``out/progress.csv``,
    and to TensorBoard in a new ``<ALGO>_<n>`` folder under ``--tensorboard`` (default
    ``out/tensorboard``), numbered as SB3 numbers its runs, when tensorboard is installed."""
    from stable_baselines3.common.logger import Logger, make_output_format
    from stable_baselines3.common.utils import get_latest_run_id

    formats = [make_output_format("csv", str(out))]
    if importlib.util.find_spec("tensorboard") is None:  # SB3's TensorBoard writer needs it
        return Logger(folder=str(out), output_formats=formats), None
    root = Path(args.tensorboard) if args.tensorboard else out / "tensorboard"
    name = args.algo.upper()
    run = root / f"{name}_{get_latest_run_id(str(root), name) + 1}"
    formats.append(make_output_format("tensorboard", str(run)))
    return Logger(folder=str(out), output_formats=formats), run


def plot_learning_curve(monitor_csv: Path, png: Path) -> Path | None:
    """Episode return against environment steps, from a VecMonitor CSV."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    if not monitor_csv.exists():
        return None
    # Two header lines, then one per finished episode: none finished, no curve.
    episodes = monitor_csv.read_text().splitlines()[2:]
    if not episodes:
        return None
    data = np.genfromtxt(episodes, delimiter=",", ndmin=2)
    returns, lengths = data[:, 0], data[:, 1]
    steps = np.cumsum(lengths)
    window = max(1, len(returns) // 20)
    smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, returns, alpha=0.3, label="episode return")
    ax.plot(steps[window - 1 :], smooth, label=f"mean of {window}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title("Learning curve")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


def _evaluate(
    args: argparse.Namespace,
    client: Client,
    policy: str,
    frames: list[np.ndarray] | None = None,
) -> Any:
    from stance.baseline import warn_beyond_reach
    from stance.evaluation import evaluate_raibert, load_model, run_episodes

    venv = _venv(args, client, args.envs, args.seed)
    try:
        if policy == "raibert":
            warn_beyond_reach(args.speed)
            return evaluate_raibert(venv, args.episodes, frames)
        model, wrapped = load_model(Path(policy), venv)
        return run_episodes(
            model, wrapped, args.episodes, Path(policy).parent.name or "model", frames=frames
        )
    finally:
        venv.close()


def evaluate(args: argparse.Namespace) -> None:
    """N episodes of a model or ``raibert``: return, speed, COT, efficiency, falls."""
    from stance.evaluation import markdown_table

    frames: list[np.ndarray] | None = [] if args.video else None
    with _client(args) as client:
        summary = _evaluate(args, client, args.policy, frames)
    print(markdown_table([summary]))
    if args.video and frames:
        write_video(frames, Path(args.video), fps=100)
        print(f"video: {args.video}")


def write_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """The frames as a video: MP4 (H.264 through moviepy and imageio-ffmpeg, as gymnasium's
    RecordVideo writes it; every 2nd frame at fps / 2) unless ``path`` ends in ``.gif``
    (every 4th frame at fps / 4, matplotlib's Pillow writer)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() != ".gif":
        try:
            from moviepy import ImageSequenceClip
        except ImportError:
            raise OSError(
                f"writing {path} needs moviepy: pip install 'stance-rl[video]' "
                "(or give a .gif path)"
            ) from None
        clip = ImageSequenceClip(frames[::2], fps=max(1, fps // 2))
        clip.write_videofile(str(path), codec="libx264", audio=False, logger=None)
        clip.close()
        return

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    frames = frames[::4]
    fig = plt.figure(figsize=(4, 3), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.axis("off")
    image = ax.imshow(frames[0])

    def show(i: int) -> list[Any]:
        image.set_data(frames[i])
        return [image]

    animation = FuncAnimation(fig, show, frames=len(frames))
    animation.save(str(path), writer=PillowWriter(fps=max(1, fps // 4)))
    plt.close(fig)


def compare(args: argparse.Namespace) -> None:
    """A learned model against Raibert at the same command and seeds: table, PNGs and (with
    ``--video``) the two first episodes side by side, learned on the left."""
    from stance.evaluation import markdown_table, plot_comparison

    out = Path(args.out)
    frames: tuple[list[np.ndarray], list[np.ndarray]] | None = ([], []) if args.video else None
    with _client(args) as client:
        learned = _evaluate(args, client, args.model, frames[0] if frames else None)
        baseline = _evaluate(args, client, "raibert", frames[1] if frames else None)
    if args.video and frames:
        # Side by side, learned on the left, over the shorter of the two first episodes.
        length = min(len(frames[0]), len(frames[1]))
        left, right = frames[0][:length], frames[1][:length]
        pairs = [np.hstack([a, b]) for a, b in zip(left, right, strict=True)]
        if pairs:
            write_video(pairs, Path(args.video), fps=100)
            print(f"video: {args.video}")
    table = markdown_table([learned, baseline])
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.md").write_text(table + "\n")
    (out / "compare.json").write_text(json.dumps([learned.row(), baseline.row()], indent=2))
    print(table)
    verdict_text = verdict(learned, baseline, args.height)
    (out / "verdict.txt").write_text(verdict_text + "\n")
    print(f"\n{verdict_text}")
    for path in plot_comparison([learned, baseline], out, step_dt=0.01):
        print(f"plot: {path}")


SPEED_MATCH = 0.05  # relative: COTs compare only at speeds within 5 % of each other


def _matched_speeds(learned: Any, baseline: Any) -> tuple[float, float, str]:
    """The speeds ``verdict`` matches: the steady ones (from ``STEADY_AFTER`` s on, so that
    Raibert's gentle start from rest does not set them apart) when both ran so long, else
    the whole episodes'; and which they are."""
    from stance.evaluation import STEADY_AFTER

    if np.isfinite(learned.steady_speed) and np.isfinite(baseline.steady_speed):
        return (
            learned.steady_speed,
            baseline.steady_speed,
            f"steady speed (from {STEADY_AFTER:g} s)",
        )
    return learned.mean_speed, baseline.mean_speed, "speed"


def verdict(learned: Any, baseline: Any, height: float) -> str:
    """Whether the learned policy beats Raibert's COT, honestly: only a policy that did
    Raibert's task compares — no fall, its steady speed within 5 % of Raibert's (the whole
    episode's for episodes too short to settle), mean apex within
    ``sweep.APEX_TOLERANCE`` of the commanded ``height`` and body pitch within
    ``sweep.PITCH_LIMIT`` throughout (``python -m stance sweep``'s thresholds; here the apex
    is the mean over every flight and the speed is matched to Raibert's); a gait can buy COT
    with a low or pitched hop."""
    from stance.sweep import APEX_TOLERANCE, PITCH_LIMIT

    cot = f"({learned.cost_of_transport:.3f} vs Raibert's {baseline.cost_of_transport:.3f})"
    gait = (
        f"apex {learned.mean_apex:.3f} m vs {baseline.mean_apex:.3f} m, "
        f"max pitch {learned.max_pitch:.3f} rad vs {baseline.max_pitch:.3f} rad, "
        f"pitch RMS {learned.pitch_rms:.3f} rad vs {baseline.pitch_rms:.3f} rad"
    )
    if learned.falls:
        return (
            f"the learned policy fell in {learned.falls} of {learned.episodes} episodes: "
            f"its cost of transport {cot} is not comparable; {gait}"
        )
    speed, raibert_speed, which = _matched_speeds(learned, baseline)
    if abs(speed - raibert_speed) > SPEED_MATCH * abs(raibert_speed):
        return (
            f"the learned policy ran at a {which} of {speed:.3f} m/s, Raibert at "
            f"{raibert_speed:.3f} m/s (more than {SPEED_MATCH:.0%} apart): cost of "
            f"transport {cot} at different speeds is not comparable; {gait}"
        )
    if not abs(learned.mean_apex - height) <= APEX_TOLERANCE:
        return (
            f"the learned policy's mean apex {learned.mean_apex:.3f} m is more than "
            f"{APEX_TOLERANCE} m from the commanded {height} m: not Raibert's task, its cost "
            f"of transport {cot} is not comparable; {gait}"
        )
    if not learned.max_pitch <= PITCH_LIMIT:
        return (
            f"the learned policy pitched its body to {learned.max_pitch:.3f} rad (limit "
            f"{PITCH_LIMIT} rad): not Raibert's task, its cost of transport {cot} is not "
            f"comparable; {gait}"
        )
    if not (np.isfinite(learned.cost_of_transport) and np.isfinite(baseline.cost_of_transport)):
        return f"cost of transport {cot} is undefined (travelled under 1 cm): not comparable"
    better = "beats" if learned.cost_of_transport < baseline.cost_of_transport else "does not beat"
    return (
        f"at matched {which} ({speed:.3f} vs {raibert_speed:.3f} m/s) and "
        f"on Raibert's task the learned policy {better} Raibert's cost of transport {cot}; "
        f"{gait}"
    )


def sweep(args: argparse.Namespace) -> None:
    """Raibert and learned policies over commanded speeds: COT and specific resistance
    against speed (Gabrielli–von Kármán), energy per hop, table, CSV and PNG."""
    from stance import sweep as sweeping

    policies: dict[str, list[Path]] = {}
    for given in args.policy:
        robot, _, path = given.partition("=")
        if robot not in config.ROBOTS or not path:
            raise ValueError(f"--policy {given!r}: write ROBOT=PATH, e.g. hopper=model.zip")
        policies.setdefault(robot, []).append(Path(path))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with _client(args) as client:
        points = sweeping.run_sweep(
            client,
            robots=args.robots,
            speeds=args.speeds,
            policies=policies,
            episodes=args.episodes,
            episode_steps=args.episode_steps,
            height=args.height,
            seed=args.seed,
            venv_config={
                "ground": args.ground,
                "leg_configuration": args.leg_configuration,
                **_reward_weights(args),
            },
        )
    table = sweeping.markdown(points)
    (out / "sweep.md").write_text(table + "\n")
    sweeping.write_csv(points, out / "sweep.csv")
    print(table)
    print(f"table: {out / 'sweep.md'}\ncsv: {out / 'sweep.csv'}")
    print(f"plot: {sweeping.plot(points, out / 'sweep.png')}")


def bench(args: argparse.Namespace) -> None:
    """Client-side env-steps/s of StanceVecEnv against the raw gRPC step, per batch size;
    ``--suite full``: Stance against Gymnasium/EnvPool Hopper-v5 and more (see bench_suite)."""
    from stance.batch import Batch
    from stance.bench_latency import fixed_actions
    from stance.sb3 import StanceVecEnv

    if args.suite == "single":
        from stance import bench_suite

        print(bench_suite.run_single(args.seconds, args.ppo_steps // 4))
        return
    if args.suite == "latency":
        from stance import bench_latency

        print(bench_latency.run(args.sizes or [1, 16, 256], args.seconds))
        return
    if args.suite == "full":
        from stance import bench_suite

        sizes = args.sizes or [1, 16, 256, 4096]
        bench_suite.run(Path(args.out), sizes, args.seconds, args.ppo_steps)
        return
    args.sizes = args.sizes or [8, 64, 256]

    rows = []
    with _client(args) as client:
        for n in args.sizes:
            raw = Batch("hopper", n, client=client)
            raw.reset()
            actions = fixed_actions(n)
            raw_rate = _rate(lambda a=actions, b=raw: b.step(a), n, args.seconds)
            raw.close()
            venv = StanceVecEnv(n, clients=[client])
            venv.reset()
            vec_rate = _rate(lambda a=actions, v=venv: v.step(a), n, args.seconds)
            venv.close()
            overhead = (1.0 / vec_rate - 1.0 / raw_rate) / (1.0 / raw_rate)
            rows.append((n, raw_rate, vec_rate, overhead))
    print("| envs | raw gRPC env-steps/s | StanceVecEnv env-steps/s | client overhead |")
    print("|---:|---:|---:|---:|")
    for n, raw_rate, vec_rate, overhead in rows:
        print(f"| {n} | {raw_rate:.0f} | {vec_rate:.0f} | {overhead * 100:.1f} % |")


def _rate(step: Any, n: int, seconds: float) -> float:
    step()
    start = time.perf_counter()
    count = 0
    while time.perf_counter() - start < seconds:
        step()
        count += 1
    return count * n / (time.perf_counter() - start)


def _common(parser: argparse.ArgumentParser, one_batch: bool = True) -> None:
    """The flags every command shares; ``one_batch``: also the robot, speed and size of its
    one batch (``sweep`` has its own lists of robots and speeds, one batch per point)."""
    parser.add_argument("--server", help="HOST:PORT of a running server (default: start one)")
    if one_batch:
        parser.add_argument(
            "--robot", choices=list(config.ROBOTS), default="hopper", help="the robot to run"
        )
        parser.add_argument(
            "--speed",
            type=float,
            nargs="+",
            default=[1.0],
            help="commanded forward speed (m/s) of every episode, or LOW HIGH: sampled per episode",
        )
    parser.add_argument(
        "--height", type=float, default=0.6, help="commanded apex height (m) of every episode"
    )
    parser.add_argument(
        "--ground",
        choices=list(config.GROUND_PRESETS),
        default="experiment-1",
        help="ground models (SPEC's experiments 1 and 2)",
    )
    parser.add_argument(
        "--leg-configuration",
        "--leg-config",  # as stance rollout spells it
        type=int,
        choices=sorted(config.LEG_CONFIGURATIONS.values()),
        default=1,
        help=", ".join(f"{v}: {k}" for k, v in config.LEG_CONFIGURATIONS.items()),
    )
    parser.add_argument(
        "--episode-steps",
        type=positive,
        default=DEFAULT_EPISODE_STEPS,
        help="steps (10 ms) per episode",
    )
    for name in REWARD_FLAGS:
        parser.add_argument(
            f"--{name.replace('_', '-')}", type=float, default=None, help=_reward_flag_help(name)
        )
    if one_batch:
        parser.add_argument("--envs", type=positive, default=8, help="environments in the batch")
    parser.add_argument(
        "--seed", type=int, default=0, help="base seed: environment i is seeded SEED + i"
    )


def positive(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_seconds(text: str) -> float:
    """An argparse type: a finite number of seconds above 0."""
    value = float(text)
    if not 0.0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text}")
    return value


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help that ends each flag's text with its default, unless the text already says it
    (argparse's ``ArgumentDefaultsHelpFormatter`` would also print ``(default: None)``)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        shown = not (
            default is None or default is False or default == [] or default == argparse.SUPPRESS
        )
        if shown and action.option_strings and "default" not in text:
            if isinstance(default, list):
                default = " ".join(map(str, default))
            text = f"{text} (default: {default})".lstrip()
        return text


def main(argv: list[str] | None = None) -> None:
    """Runs ``python -m stance`` with ``argv`` (default: the command line)."""
    parser = argparse.ArgumentParser(
        prog="python -m stance", description=__doc__, formatter_class=_DefaultsFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)

    p = commands.add_parser("train", help=train.__doc__, formatter_class=_DefaultsFormatter)
    _common(p)
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo", help="SB3 algorithm")
    p.add_argument(
        "--timesteps", type=positive, default=50_000, help="environment steps to train for"
    )
    p.add_argument("--n-steps", type=positive, default=256, help="PPO rollout length per env")
    p.add_argument("--out", default="out/ppo", help="folder for model, statistics and curve")
    p.add_argument(
        "--tensorboard",
        default=None,
        help="TensorBoard log folder, a PPO_<n> or SAC_<n> run in it (default "
        "OUT/tensorboard; the same lines go to OUT/progress.csv)",
    )
    p.add_argument(
        "--learning-rate",
        type=float,
        default=None,
        help=f"optimiser step size (default {LEARNING_RATE:g}; with --init, the saved model's "
        "unless given)",
    )
    p.add_argument(
        "--target-kl",
        type=float,
        default=None,
        help="PPO: stop an update's epochs once the approximate KL to the rollout's policy "
        "passes this (default: none; with --init, the saved model's unless given)",
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="DIR",
        help="start from a trained folder's model.zip and vecnormalize.pkl (fine-tuning, e.g. "
        "under other reward weights): --algo must match; the saved model's hyperparameters "
        "(--n-steps among them) are kept; SAC starts with an empty replay buffer; the step "
        "count restarts at 0",
    )
    p.set_defaults(run=train)

    p = commands.add_parser("evaluate", help=evaluate.__doc__, formatter_class=_DefaultsFormatter)
    _common(p)
    p.add_argument("policy", help="path of a model .zip, or 'raibert'")
    p.add_argument("--episodes", type=positive, default=8, help="seeded episodes to run")
    p.add_argument(
        "--video", help="write a video of the first episode here: .mp4 (needs moviepy) or .gif"
    )
    p.set_defaults(run=evaluate)

    p = commands.add_parser("compare", help=compare.__doc__, formatter_class=_DefaultsFormatter)
    _common(p)
    p.add_argument("model", help="path of a model .zip")
    p.add_argument("--episodes", type=positive, default=8, help="seeded episodes per policy")
    p.add_argument("--out", default="out/compare", help="folder for the table and plots")
    p.add_argument(
        "--video", help="write the learned (left) and Raibert (right) gaits here: .mp4 or .gif"
    )
    p.set_defaults(run=compare)

    # No abbreviations: `--robot`/`--speed` (other commands' flags) would silently mean
    # `--robots`/`--speeds` here, and `--speed LOW HIGH` two speeds.
    p = commands.add_parser(
        "sweep", help=sweep.__doc__, allow_abbrev=False, formatter_class=_DefaultsFormatter
    )
    _common(p, one_batch=False)
    p.add_argument(
        "--robots", nargs="+", choices=list(config.ROBOTS), default=["hopper"], help="robots"
    )
    p.add_argument(
        "--speeds", type=float, nargs="+", default=[0.5, 0.75, 1.0, 1.25, 1.5], help="m/s"
    )
    p.add_argument(
        "--policy",
        action="append",
        default=[],
        help="ROBOT=PATH of a learned model .zip to sweep beside Raibert (repeatable)",
    )
    p.add_argument("--episodes", type=positive, default=4, help="seeded episodes per point")
    p.add_argument("--out", default="out/sweep", help="folder for the table and plots")
    p.set_defaults(run=sweep, episode_steps=3000)

    p = commands.add_parser("bench", help=bench.__doc__, formatter_class=_DefaultsFormatter)
    p.add_argument("--server", help="HOST:PORT of a running server (default: start one)")
    p.add_argument(
        "--suite",
        choices=["client", "latency", "single", "full"],
        default="client",
        help="client: StanceVecEnv overhead; latency: one small step layer by layer and "
        "p50/p99 under concurrent batches; single: one env, 8/16 envs and SB3 with one env "
        "against Hopper-v5 and in-process; full: against the field (slow)",
    )
    p.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="batch sizes (default: 8 64 256; latency: 1 16 256; full suite: 1 16 256 4096)",
    )
    p.add_argument("--seconds", type=positive_seconds, default=2.0, help="seconds per measurement")
    p.add_argument(
        "--ppo-steps", type=positive, default=8192, help="full suite: PPO steps per fps run"
    )
    p.add_argument("--out", default="out/bench", help="full suite: output folder")
    p.set_defaults(run=bench)

    args = parser.parse_args(argv)
    try:
        args.run(args)
    except (StanceError, OSError, ValueError, TypeError) as error:
        # A one-line reason, not a traceback (STANCE_TRACEBACK=1 shows it).
        if os.environ.get("STANCE_TRACEBACK"):
            raise
        message = " ".join(str(error).split())
        parser.exit(1, f"python -m stance {args.command}: error: {message}\n")
    except ImportError as error:
        if os.environ.get("STANCE_TRACEBACK"):
            raise
        parser.exit(
            1,
            f"python -m stance {args.command}: error: {error}; this command needs the sb3 extra:"
            " pip install 'stance-rl[sb3]'\n",
        )
    except KeyboardInterrupt:
        parser.exit(130, "interrupted\n")


if __name__ == "__main__":
    main()
