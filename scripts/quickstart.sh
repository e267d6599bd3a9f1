#!/usr/bin/env bash
# Quick start, command 1: install into .venv, then run the main job on the embedded default
# (simulate the dataroot, train MSSG, evaluate, draw the gallery, print the table).
# Extra arguments go to `python -m training.quickstart` (see its --help).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup_env.sh
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS="${OMP_NUM_THREADS:-$(nproc)}"
exec .venv/bin/python -m training.quickstart --out runs/quickstart "$@"
