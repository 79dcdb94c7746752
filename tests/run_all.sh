#!/usr/bin/env bash
# The project's test command (README): formatting, lints, and every test, from a clean
# clone on a fresh machine. Installs what it needs through the ordinary package clients.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "toolchain components"
if command -v rustup >/dev/null 2>&1; then
  rustup component add rustfmt clippy >/dev/null 2>&1 || true
fi

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy (all targets, warnings are errors)"
cargo clippy --workspace --all-targets --release -- -D warnings

step "cargo test (release: the physics tests integrate seconds of simulated time)"
cargo test --workspace --release

step "python client: environment (target/pyenv) and dependencies from PyPI"
source tests/python_env.sh

step "python client: ruff (lint and format), stubs against proto/, mypy --strict"
(cd clients/python && ruff check . && ruff format --check . && python generate_stubs.py --check && mypy)

step "python client: pytest against a real server (target/release/stance)"
(cd clients/python && python -m pytest -q)

step "python wheel (maturin, server inside): fresh venv outside the repo, smoke test"
bash tests/wheel_smoke.sh

step "python client on Ray: a local three-node cluster (target/rayenv, RLlib's gymnasium pin)"
source tests/ray_env.sh
if [ -n "$STANCE_RAY_PYTHON" ]; then
  (cd clients/python && "../../$STANCE_RAY_PYTHON" -m pytest -q -p no:cacheprovider tests_ray)
else
  echo "SKIPPED: the Ray tests (clients/python/tests_ray): 'pip install clients/python[ray]' failed"
fi

step "contract suite (tests/contract) against a local server, through generated stubs only"
ruff check tests/contract tests/bench tests/wheel_smoke.py && ruff format --check tests/contract tests/bench tests/wheel_smoke.py
python -m pytest -q -p no:cacheprovider tests/contract

step "buf lint and buf breaking against the released baseline"
bash tests/contract/buf_check.sh
