#!/usr/bin/env bash
# The gamma sensitivity table (Sec. 4.4) on the embedded default, after the main job:
#   bash scripts/reproduce_gamma.sh          # D=runs/quickstart/sim OUT=runs/comparison; GAMMA_STEPS=1000 per run
# One training run per value (resumable: finished values are skipped); OUT/gamma/sweep.md and OUT/gamma.md list
# every swept value. Prints each run's steps, CPU time and steps/s, then the CPU time of the whole script.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
D="${D:-runs/quickstart/sim}"
OUT="${OUT:-runs/comparison}"
PY="${PY:-.venv/bin/python}"
GAMMA_VALUES="${GAMMA_VALUES:-0.1 0.2 0.4 0.7 1.0}"
export HF_HUB_OFFLINE=1
source scripts/lib.sh
mkdir -p "$OUT"
# shellcheck disable=SC2086
"$PY" -m training.sweep --config mssg_sim.yaml --dataroot "$D" --key model.loss.gamma \
  --values $GAMMA_VALUES --max-steps "${GAMMA_STEPS:-1000}" --out "$OUT/gamma"
"$PY" -m training.report --sweep "$OUT/gamma" --out "$OUT/gamma.md"
runs=()
for v in $GAMMA_VALUES; do runs+=("$OUT/gamma/model.loss.gamma=$v"); done
print_cost "${runs[@]}"
