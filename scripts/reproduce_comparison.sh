#!/usr/bin/env bash
# The paper's comparison on the embedded default (Tables 2, 3 and 4, and the gamma sensitivity), after the main job:
#   bash scripts/reproduce_comparison.sh                 # D=runs/quickstart/sim OUT=runs/comparison
#   D=/path/to/dataroot OUT=runs/cmp PY=python bash scripts/reproduce_comparison.sh
# Every step is skipped when its output exists, so a rerun resumes. About 2.5 h on 2 CPU cores, run one by one;
# the runs of one stage are independent, so on a bigger machine they can run side by side.
# Every grounding run keeps what training.report needs: RUN/{val,heldout}.json (evaluate --json),
# RUN/{val,heldout}_per_command.json (--per-command-out) and RUN/{val,heldout}_predictions.json. OUT/results.md is the report
# (AP tables, paired differences against MSSG with their standard errors, tags, the gamma sweep); it ends by
# printing each run's steps, CPU time and steps/s, and the CPU time of the whole script.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
D="${D:-runs/quickstart/sim}"
OUT="${OUT:-runs/comparison}"
PY="${PY:-.venv/bin/python}"
export HF_HUB_OFFLINE=1
source scripts/lib.sh   # train, evaluate_val, evaluate_heldout, print_cost, and the CPU-time print at exit
mkdir -p "$OUT"

detection_eval() {  # the devkit's mAP / NDS of a detector run
  [ -f "$OUT/$1/detection.json" ] || "$PY" -m training.detection_eval --checkpoint "$OUT/$1/model" --dataroot "$D" \
    --split val --json "$OUT/$1/detection.json"
}

# Table 4 (and the detector every GBD and +Pre run starts from): with and without image and augmentation
train det_sim detector_sim.yaml
train det_sim_noaug detector_sim.yaml --set data.augment=null
train det_img_sim detector_img_sim.yaml
train det_img_sim_noaug detector_img_sim.yaml --set data.augment=null
for det in det_sim det_sim_noaug det_img_sim det_img_sim_noaug; do detection_eval $det; done

# Table 3: the proposal upper bound of the detector GBD uses
for split in train val; do
  [ -f "$OUT/ann_$split.json" ] || "$PY" -m training.annotations --dataroot "$D" \
    --commands "$D/talk2car/${split}_commands.json" --out "$OUT/ann_$split.json"
  [ -f "$OUT/det_sim/props_$split.json" ] || "$PY" -m training.proposals --checkpoint "$OUT/det_sim/model" \
    --dataroot "$D" --split $split --out "$OUT/det_sim/props_$split.json"
  "$PY" -m training.upper_bound --proposals "$OUT/det_sim/props_$split.json" --annotations "$OUT/ann_$split.json" \
    --json "$OUT/upper_bound_$split.json" | tee "$OUT/upper_bound_$split.txt"
done

# Table 2: the grounding methods
train gbd_gru_sim gbd_gru_sim.yaml --init-from "$OUT/det_sim/model"
train gbd_bert_sim gbd_bert_sim.yaml --init-from "$OUT/det_sim/model"
train mssg_sim mssg_sim.yaml
train mssg_img_sim mssg_img_sim.yaml
train mssg_pre_sim mssg_pre_sim.yaml --init-from "$OUT/det_sim/model"
train mssg_pre_img_sim mssg_pre_img_sim.yaml --init-from "$OUT/det_img_sim/model"   # image branch pre-trained too
[ -f "$OUT/bench.json" ] || "$PY" -m training.benchmark --configs mssg_sim.yaml gbd_gru_sim.yaml gbd_bert_sim.yaml \
  mssg_img_sim.yaml --json "$OUT/bench.json"
GROUNDING=(gbd_gru_sim gbd_bert_sim mssg_sim mssg_img_sim mssg_pre_sim mssg_pre_img_sim)
"$PY" -m training.compare --benchmark "$OUT/bench.json" --out "$OUT/table.md" --tag color \
  --runs "${GROUNDING[@]/#/$OUT/}" \
  --detectors "$OUT"/det_sim "$OUT"/det_sim_noaug "$OUT"/det_img_sim "$OUT"/det_img_sim_noaug

# Held-out test: a dataroot of another seed that no run trained or selected its checkpoint on, 2,000 commands.
# The 400 val commands give about +-2 AP overall and +-4 AP on the colour tag (one standard error).
[ -f "$OUT/heldout/talk2car/val_commands.json" ] || "$PY" -m training.sim --out "$OUT/heldout" --seed 1 \
  --train 4 --val 2000 -q
for run in "${GROUNDING[@]}"; do
  evaluate_val "$run"
  evaluate_heldout "$run" "$OUT/heldout"
done
"$PY" -m training.compare --eval heldout.json --tag color --out "$OUT/table_heldout.md" \
  --runs "${GROUNDING[@]/#/$OUT/}"

# gamma sensitivity (Sec. 4.4), on a shorter schedule: its own command, run here too
D="$D" OUT="$OUT" PY="$PY" bash scripts/reproduce_gamma.sh

# The README's tables from the JSONs above (pasted into the README from this output)
"$PY" -m training.report --runs "${GROUNDING[@]/#/$OUT/}" --eval val.json heldout.json --tag color \
  --sweep "$OUT/gamma" --out "$OUT/results.md" --json "$OUT/results.json"
print_cost "$OUT"/det_sim "$OUT"/det_sim_noaug "$OUT"/det_img_sim "$OUT"/det_img_sim_noaug "${GROUNDING[@]/#/$OUT/}"
