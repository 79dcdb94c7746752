"""python -m stance sweep: Raibert (and learned policies) over commanded speeds."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from stance.__main__ import main
from stance.sweep import SweepPoint, markdown

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained" / "hopper-ppo" / "model.zip"


def test_sweep_writes_table_csv_and_plot(client, tmp_path: Path) -> None:
    # 3-s episodes: shorter than the steady window, which the sweep says.
    with pytest.warns(UserWarning, match="'task held' counts no episode"):
        main([
            "sweep", "--server", client.address, "--robots", "hopper", "biped",
            "--speeds", "0.5", "1.0", "--episodes", "2", "--episode-steps", "300",
            "--policy", f"hopper={PRETRAINED}", "--out", str(tmp_path),
        ])  # fmt: skip
    rows = list(csv.DictReader((tmp_path / "sweep.csv").open()))
    # hopper: raibert + pretrained at 2 speeds; biped: raibert at 2 speeds
    assert [(r["robot"], r["policy"], float(r["command"])) for r in rows] == [
        ("hopper", "raibert", 0.5), ("hopper", "hopper-ppo", 0.5),
        ("hopper", "raibert", 1.0), ("hopper", "hopper-ppo", 1.0),
        ("biped", "raibert", 0.5), ("biped", "raibert", 1.0),
    ]  # fmt: skip
    for row in rows:
        assert int(row["episodes"]) == 2
        if row["policy"] == "raibert":
            # Raibert hops about twice a second (62 and 59 flights in the README's 30-s
            # sweep): ~6 in 3 s. Counting each touchdown, stance bounces included, gave ~11.
            assert 4 <= float(row["hops"]) <= 8, row
            assert int(row["falls"]) == 0
            cot, eps = float(row["cost_of_transport"]), float(row["specific_resistance"])
            # Output energy never exceeds input (ε ≤ COT), both positive for forward hopping.
            assert 0 < eps < cot
            assert float(row["leg0_j_per_hop"]) > 0
    biped = [r for r in rows if r["robot"] == "biped"]
    assert all(float(r["leg1_j_per_hop"]) > 0 for r in biped)
    # A hop is a flight phase, whichever foot lands: Raibert's biped, landing on alternate
    # feet, hops at about the hopper's rate (the same spring and apex height).
    for speed in (0.5, 1.0):
        hops = {r["robot"]: float(r["hops"]) for r in rows
                if r["policy"] == "raibert" and float(r["command"]) == speed}  # fmt: skip
        assert 0.7 < hops["biped"] / hops["hopper"] < 1.4, hops
    hopper = [r for r in rows if r["robot"] == "hopper"]
    assert all(r["leg1_j_per_hop"] == "" for r in hopper)  # the hopper has one leg
    assert (tmp_path / "sweep.png").stat().st_size > 10_000
    assert (tmp_path / "sweep.md").read_text().count("\n") == len(rows) + 2


def test_sweep_refuses_the_one_batch_flags() -> None:
    # `--robot`, `--speed` and `--envs` belong to the one-batch commands; sweep has its own
    # `--robots`, `--speeds` and `--episodes` and must not read the others as abbreviations.
    for flags in (["--robot", "biped"], ["--speed", "0.5", "1.5"], ["--envs", "4"]):
        with pytest.raises(SystemExit) as refused:
            main(["sweep", *flags])
        assert refused.value.code == 2, flags


def test_markdown_says_na_for_undefined_energy() -> None:
    point = SweepPoint("hopper", "p", 1.0, -0.1, math.nan, math.nan, 1, 1, 0.0, {"leg0": math.nan})
    row = markdown([point]).splitlines()[2]
    assert "| n/a | n/a | 1/1 |" in row
