#!/usr/bin/env bash
# The README's main job, on local defaults: builds Stance and runs the Raibert baseline on
# the hopper at 1 m/s and 0.6 m for 60 s, printing its energy table beside the thesis's and
# writing the trace, the report and the plots under out/ (or the folder given as $1).
set -euo pipefail
cd "$(dirname "$0")"
out="${1:-out}"

printf '==> building the stance binary (release)\n'
cargo build --release -p stance-server --bin stance

printf '\n==> Raibert baseline: hopper, 1 m/s, 0.6 m, 60 s\n'
target/release/stance rollout --robot hopper --speed 1.0 --height 0.6 --duration 60 \
  --trace "$out/raibert/trace.csv" --plot "$out/raibert/plots" --json "$out/raibert/report.json"
