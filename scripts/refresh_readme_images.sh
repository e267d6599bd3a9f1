#!/usr/bin/env bash
# Refresh the README's two pictures (docs/images/embedded_{success,failure}.png) from the main job's output.
# The main job (scripts/quickstart.sh) writes only under runs/; this is the one command that writes docs/images.
#   bash scripts/refresh_readme_images.sh                    # OUT=runs/quickstart
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT="${OUT:-runs/quickstart}"
PY="${PY:-.venv/bin/python}"
for f in "$OUT/sim" "$OUT/val_annotations.json" "$OUT/val_predictions.json"; do
  [ -e "$f" ] || { echo "error: $f is missing: run bash scripts/quickstart.sh first" >&2; exit 2; }
done
export HF_HUB_OFFLINE=1
exec "$PY" -m training.gallery --dataroot "$OUT/sim" --annotations "$OUT/val_annotations.json" \
  --predictions "$OUT/val_predictions.json" --out "$OUT/gallery" --per-side "${PER_SIDE:-6}" --refresh-docs docs/images
