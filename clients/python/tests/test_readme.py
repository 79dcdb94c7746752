"""Every Python example in the READMEs runs as written (in a fresh interpreter, outside the
repository, starting its own server)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
READMES = [ROOT / "README.md", ROOT / "clients" / "python" / "README.md"]


def examples() -> list[tuple[str, str]]:
    found = []
    for readme in READMES:
        blocks = re.findall(r"^```python\n(.*?)^```", readme.read_text(), re.S | re.M)
        found += [(f"{readme.relative_to(ROOT)}#{k}", code) for k, code in enumerate(blocks)]
    return found


def test_the_readmes_have_python_examples():
    assert len(examples()) >= 4


def missing_modules(code: str) -> list[str]:
    """Top-level modules the example imports that this environment lacks (the Ray example
    needs the `ray` extra, which lives in its own environment, target/rayenv)."""
    names = re.findall(r"^(?:import|from) (\w+)", code, re.M)
    return sorted({n for n in names if importlib.util.find_spec(n) is None})


@pytest.mark.parametrize(("where", "code"), examples(), ids=[w for w, _ in examples()])
def test_readme_example_runs(where, code, tmp_path):
    missing = missing_modules(code)
    if missing:
        pytest.skip(f"{where} needs {missing}, not installed here")
    env = {k: v for k, v in os.environ.items() if not k.startswith("STANCE_")}
    if "STANCE_SERVER_BIN" in os.environ:
        env["STANCE_SERVER_BIN"] = os.environ["STANCE_SERVER_BIN"]
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, f"{where}:\n{done.stderr[-3000:]}"


def rollout_examples() -> list[list[str]]:
    """The README's `stance rollout` commands (continuation lines joined), as argv."""
    text = (ROOT / "README.md").read_text().replace("\\\n", " ")
    prefix = "cargo run --release -p stance-server --bin stance -- rollout"
    return [
        line.split(prefix, 1)[1].split()
        for line in text.splitlines()
        if line.startswith(prefix) and "--help" not in line
    ]


def test_readme_rollout_examples_run_to_the_end(tmp_path):
    from stance.client import find_server_binary

    commands = rollout_examples()
    assert len(commands) >= 3
    for args in commands:
        done = subprocess.run(
            [str(find_server_binary()), "rollout", *args],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, f"rollout {' '.join(args)}:\n{done.stdout[-2000:]}"
        assert "without falling" in done.stdout


def test_readme_shows_the_shipped_sweep_table():
    # The README's "Energy against speed" table is the one the sweep wrote, row for row.
    table = (ROOT / "clients" / "python" / "pretrained" / "sweep" / "sweep.md").read_text()
    assert table.strip() in (ROOT / "README.md").read_text()
