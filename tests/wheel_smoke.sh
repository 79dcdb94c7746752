#!/usr/bin/env bash
# Builds the Python wheel (the client with the `stance` server binary inside, through
# maturin), installs it into a fresh virtual environment outside the repository and runs
# a smoke test there with no Rust toolchain or checkout on the search paths. Expects the
# environment of tests/python_env.sh (maturin comes with the client's dev extra); the
# release build of the server is reused.
set -euo pipefail
cd "$(dirname "$0")/.."

wheels="target/wheels"
rm -rf "$wheels"
(cd clients/python && maturin build --release --quiet --out "../../$wheels")
wheel="$(ls "$wheels"/stance_rl-*.whl)"

scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
python -m venv "$scratch/venv"
"$scratch/venv/bin/python" -m pip install --quiet "$wheel"

cp tests/wheel_smoke.py "$scratch/"
cd "$scratch"
# A clean environment: no STANCE_* variables, no cargo, no checkout on PATH.
env -i HOME="$HOME" PATH="/usr/bin:/bin" "$scratch/venv/bin/python" wheel_smoke.py
