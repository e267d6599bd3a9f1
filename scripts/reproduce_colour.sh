#!/usr/bin/env bash
# The colour analysis ("Colour and the camera branch" in the README and docs/EXPERIMENTS.md: the paper's recipe,
# mssg_sim, against mssg_img_sim and its variants), after the main job, on the comparison's schedule:
#   bash scripts/reproduce_colour.sh          # D=runs/quickstart/sim MAIN=runs/quickstart OUT=runs/comparison
# Every run trains STEPS optimizer steps on PROCESSES processes, read from MAIN/schedule.json unless set, as in the
# comparison. Its held-out dataroot (OUT/heldout) and its mssg_sim row (OUT/mssg_sim, the reference row) are the
# comparison's: reused when scripts/reproduce_comparison.sh made them, else made here by the same commands into the
# same folders (so the comparison then reuses them). Its own runs go to OUT/colour. Trains mssg_img_sim,
# detector_img_sim and the variants of mssg_img_sim.yaml (resumable), evaluates each on the held-out dataroot with
# its predictions, and writes OUT/colour/colour.md: the AP table with the paired differences against MSSG and the
# `color` tag (mssg_img_sim and its train.seed=1 run form one row, mean ± std), the split of the colour commands by
# whether their first colour word names the target, and where the predictions land. Prints steps, CPU time and
# steps/s.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
D="${D:-runs/quickstart/sim}"
MAIN="${MAIN:-runs/quickstart}"
OUT="${OUT:-runs/comparison}"
PY="${PY:-.venv/bin/python}"
export HF_HUB_OFFLINE=1
source scripts/lib.sh
main_schedule
echo "[colour] every run: $STEPS steps on $PROCESSES process(es), dataroot $D, into $OUT/colour"
held_out
row mssg_sim mssg_sim.yaml   # the comparison's row of the paper's recipe, trained here when it has not been
MSSG="$OUT/mssg_sim"
OUT="$OUT/colour"
mkdir -p "$OUT"
scheduled mssg_img_sim mssg_img_sim.yaml
scheduled det_img_sim detector_img_sim.yaml

PAPER_BRANCH=(--set model.image_lifting.rgb=false --set model.attributes=null)   # the paper's camera branch alone
scheduled colour_img_seed1 mssg_img_sim.yaml --set train.seed=1                    # a second training seed
scheduled colour_img_no_pixels mssg_img_sim.yaml --set model.image_lifting.rgb=false
scheduled colour_paper_branch mssg_img_sim.yaml "${PAPER_BRANCH[@]}"
scheduled colour_paper_branch_lr3 mssg_img_sim.yaml "${PAPER_BRANCH[@]}" --set train.lr_scale.image_branch=3
scheduled colour_paper_branch_det_image mssg_img_sim.yaml "${PAPER_BRANCH[@]}" \
  --init-from "$OUT/det_img_sim/model" --init-only image_branch
RUNS=(mssg_img_sim colour_img_seed1 colour_img_no_pixels colour_paper_branch colour_paper_branch_lr3
      colour_paper_branch_det_image)
for run in "${RUNS[@]}"; do
  evaluate "$run" heldout "$HELDOUT"
done
RUNS=("$MSSG" "${RUNS[@]/#/$OUT/}")  # the comparison's mssg_sim first: the paired differences are against it
{
  "$PY" -m training.report --runs "${RUNS[@]}" --eval val.json heldout.json --tag color
  echo
  echo "## The colour commands of the held-out dataroot, by what their first colour word names"
  echo
  "$PY" -m training.report colours --dataroot "$HELDOUT" --eval heldout.json \
    --runs "$MSSG" "$OUT/mssg_img_sim" "$OUT/colour_img_seed1"
  echo
  echo "## Where the prediction lands (held-out colour commands)"
  echo
  "$PY" -m training.report landing --dataroot "$HELDOUT" --predictions heldout_predictions.json --tag color \
    --runs "$MSSG" "$OUT/colour_paper_branch" "$OUT/mssg_img_sim"
} > "$OUT/colour.md"
cat "$OUT/colour.md"
print_cost "${RUNS[@]:1}"
