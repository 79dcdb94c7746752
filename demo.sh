#!/usr/bin/env bash
# The README's main job, on local defaults, everything under out/ (or the folder given as $1):
#   1. builds Stance and runs the Raibert baseline on the hopper at 1 m/s and 0.6 m for 60 s,
#      printing its energy table beside the thesis's, with trace, report and plots;
#   2. sets up the Python client and trains PPO on stance/Hopper-v0 for a few minutes
#      (a local `stance serve` is started and stopped by the client);
#   3. compares the learned policy with Raibert at the same command and seeds.
set -euo pipefail
cd "$(dirname "$0")"
out="${1:-out}"
timesteps="${STANCE_DEMO_TIMESTEPS:-300000}"

printf '==> building the stance binary (release)\n'
cargo build --release -p stance-server --bin stance

printf '\n==> Raibert baseline: hopper, 1 m/s, 0.6 m, 60 s\n'
target/release/stance rollout --robot hopper --speed 1.0 --height 0.6 --duration 60 \
  --trace "$out/raibert/trace.csv" --plot "$out/raibert/plots" --json "$out/raibert/report.json"

printf '\n==> Python client (target/pyenv)\n'
source tests/python_env.sh

printf '\n==> PPO on stance/Hopper-v0, %s steps\n' "$timesteps"
python -m stance train --timesteps "$timesteps" --envs 16 --n-steps 256 --out "$out/ppo"

printf '\n==> learned policy vs Raibert, same command and seeds\n'
python -m stance compare "$out/ppo/model.zip" --episodes 4 --episode-steps 3000 --out "$out/compare"
