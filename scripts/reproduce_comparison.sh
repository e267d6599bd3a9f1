#!/usr/bin/env bash
# The paper's comparison on the embedded default (Tables 2, 3 and 4, and the gamma sensitivity) with this project's
# defaults, on the main job's schedule, after the main job:
#   bash scripts/reproduce_comparison.sh     # D=runs/quickstart/sim MAIN=runs/quickstart OUT=runs/comparison
#   D=... MAIN=... OUT=... STEPS=N PROCESSES=P SEEDS="1 2" LONG=0 PY=python bash scripts/reproduce_comparison.sh
# Every run trains STEPS optimizer steps on PROCESSES torchrun processes, both read from MAIN/schedule.json (what the
# main job chose on this machine) unless set. Table 2's rows:
#   GBD-GRU, GBD-BERT        gbd_{gru,bert}_sim from det_sim: the two-stage baselines (detector proposals + matching)
#   MSSG (mssg_sim)          the paper's recipe (its fusion and target, one command per sample): the ablation row
#   MSSG (mssg_late_sim)     this project's MSSG: late fusion, grouped keyframes, aux detection head, word attention,
#                            Gaussian target, spatial prior; the baseline of the paired differences
#   MSSG+Img                 mssg_late_img_sim: + the light camera branch and attribute grounding
#   MSSG+Pre, MSSG+Pre+Img   the same two from det_sim / det_img_light (detection pre-training, the paper's +Pre)
#   MSSG+Paint               mssg_paint_sim, the main job: its own run MAIN/mssg when it trained STEPS on D
# The headline rows (GBD-GRU, MSSG, MSSG+Img, MSSG+Pre+Img) also train on each seed of SEEDS (default "1 2", so 3
# training seeds with the default seed 0). LONG=1 (default) ends with the long schedule (mssg_sim_long.yaml: the main
# job's config for 20,000 steps on its own 32,000-command dataroot, ~100 min on 2 processes of 2 cores).
# Held out: a dataroot of seed 11 (2,000 commands) and the same commands in the held-out grammar's words
# (training.sim.reword): no run trains or selects a checkpoint on either. Every grounding run keeps RUN/SET.json
# (evaluate --json), RUN/SET_per_command.json and RUN/SET_predictions.json for SET = val (written by training),
# heldout and heldout_words. OUT/results.md is training.report's rendering (AP tables with seed means ± standard
# deviations, paired differences against MSSG (mssg_late_sim) with their standard errors, tags, the gamma sweep).
# Every step is skipped when its output exists, so a rerun resumes; the runs of one stage are independent, so on a
# bigger machine they can run side by side. It ends by printing each run's steps, CPU time and steps/s.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
D="${D:-runs/quickstart/sim}"
MAIN="${MAIN:-runs/quickstart}"
OUT="${OUT:-runs/comparison}"
PY="${PY:-.venv/bin/python}"
SEEDS="${SEEDS:-1 2}"
export HF_HUB_OFFLINE=1
source scripts/lib.sh   # held_out, train, scheduled, row, evaluate, print_cost, and the CPU-time print at exit
mkdir -p "$OUT"

main_schedule
echo "[comparison] every run: $STEPS steps on $PROCESSES process(es), dataroot $D, into $OUT"
# ms/frame comes last and needs the real nuScenes sweep: say now, not after hours of training, when it is not found
"$PY" -c 'from training.benchmark import samples_dir; samples_dir()' 2>/dev/null || {
  echo "error: the benchmark's real sweep is not found (../shared/data/nuscenes_samples beside the repository," \
    "or set LIDAR_GROUNDING_SAMPLES)" >&2; exit 2; }

held_out

# The detectors every GBD and +Pre run starts from (Table 4's augmented rows)
scheduled det_sim detector_sim.yaml
scheduled det_img_light detector_img_light_sim.yaml

# Table 2: the grounding methods
row mssg_late_sim mssg_late_sim.yaml
row mssg_late_pre mssg_late_sim.yaml --init-from "$OUT/det_sim/model"
row mssg_late_img_sim mssg_late_img_sim.yaml
row mssg_late_pre_img mssg_late_img_sim.yaml --init-from "$OUT/det_img_light/model"
row gbd_gru_sim gbd_gru_sim.yaml --init-from "$OUT/det_sim/model"
row gbd_bert_sim gbd_bert_sim.yaml --init-from "$OUT/det_sim/model"
row mssg_sim mssg_sim.yaml
if [ ! -e "$OUT/mssg_paint_sim" ] && [ -f "$MAIN/mssg/done" -o -f "$MAIN/mssg/val.json" ] && "$PY" -c '
import json, sys
from training.config import load_config
run = json.load(open(sys.argv[1] + "/config.json"))
want = load_config("mssg_paint_sim.yaml", ["train.steps=" + sys.argv[2]])
sys.exit(not all(run.get(key) == want.get(key) for key in ("name", "model", "train")))' "$MAIN/mssg" "$STEPS"
then  # the same model and schedule as this row (a main job of an older recipe is not)
  ln -s "$(cd "$MAIN/mssg" && pwd)" "$OUT/mssg_paint_sim"   # the main job's run is this row: not trained twice
  touch "$OUT/mssg_paint_sim/done"
fi
row mssg_paint_sim mssg_paint_sim.yaml
TABLE2=(gbd_gru_sim gbd_bert_sim mssg_sim mssg_late_sim mssg_late_img_sim mssg_late_pre mssg_late_pre_img
        mssg_paint_sim)
GROUNDING=("${TABLE2[@]}")

# Training seeds of the headline rows
for s in $SEEDS; do
  row gbd_gru_sim_s$s gbd_gru_sim.yaml --init-from "$OUT/det_sim/model" --set train.seed=$s
  row mssg_late_sim_s$s mssg_late_sim.yaml --set train.seed=$s
  row mssg_late_img_sim_s$s mssg_late_img_sim.yaml --set train.seed=$s
  row mssg_late_pre_img_s$s mssg_late_img_sim.yaml --init-from "$OUT/det_img_light/model" --set train.seed=$s
  GROUNDING+=(gbd_gru_sim_s$s mssg_late_sim_s$s mssg_late_img_sim_s$s mssg_late_pre_img_s$s)
done

# Table 4: the detector with and without image features and augmentation (nuScenes mAP / NDS, the devkit's matching)
scheduled det_sim_noaug detector_sim.yaml --set data.augment=null
scheduled det_img_light_noaug detector_img_light_sim.yaml --set data.augment=null
DETECTORS=(det_sim det_sim_noaug det_img_light det_img_light_noaug)
for det in "${DETECTORS[@]}"; do
  [ -f "$OUT/$det/detection.json" ] || "$PY" -m training.detection_eval --checkpoint "$OUT/$det/model" \
    --dataroot "$D" --split val --json "$OUT/$det/detection.json"
done

# Table 3: the proposal upper bound of the detector GBD uses
for split in train val; do
  [ -f "$OUT/ann_$split.json" ] || "$PY" -m training.annotations --dataroot "$D" \
    --commands "$D/talk2car/${split}_commands.json" --out "$OUT/ann_$split.json"
  [ -f "$OUT/det_sim/props_$split.json" ] || "$PY" -m training.proposals --checkpoint "$OUT/det_sim/model" \
    --dataroot "$D" --split $split --out "$OUT/det_sim/props_$split.json"
  "$PY" -m training.upper_bound --proposals "$OUT/det_sim/props_$split.json" --annotations "$OUT/ann_$split.json" \
    --json "$OUT/upper_bound_$split.json" | tee "$OUT/upper_bound_$split.txt"
done

# ms/frame beside Table 2 (training.compare), and Table 4
[ -f "$OUT/bench.json" ] || "$PY" -m training.benchmark --configs gbd_gru_sim.yaml gbd_bert_sim.yaml mssg_sim.yaml \
  mssg_late_sim.yaml mssg_late_img_sim.yaml mssg_paint_sim.yaml --json "$OUT/bench.json"
"$PY" -m training.compare --benchmark "$OUT/bench.json" --out "$OUT/table.md" --tag color \
  --runs "${TABLE2[@]/#/$OUT/}" --detectors "${DETECTORS[@]/#/$OUT/}"

# gamma sensitivity (Sec. 4.4), on a shorter schedule: its own command, run here too
D="$D" OUT="$OUT" PY="$PY" bash scripts/reproduce_gamma.sh

# The long schedule, for the best row of the main job's schedule (MSSG+Paint): its own dataroot, like the README's
RUNS=("${GROUNDING[@]/#/$OUT/}")
if [ "${LONG:-1}" = 1 ]; then
  LSIM="$OUT/long_sim"
  [ -f "$LSIM/talk2car/val_commands.json" ] || "$PY" -m training.sim --out "$LSIM" --seed 0 --train 32000 \
    --commands-per-keyframe 6 12 -q
  D="$LSIM" train mssg_sim_long mssg_sim_long.yaml
  evaluate_held_out mssg_sim_long
  RUNS+=("$OUT/mssg_sim_long")
fi

# The README's tables from the JSONs above (pasted into the README from this output)
"$PY" -m training.report --runs "${RUNS[@]}" --eval val.json heldout.json heldout_words.json \
  --tag color relation side --baseline "MSSG (mssg_late_sim)" --sweep "$OUT/gamma" --out "$OUT/results.md" \
  --json "$OUT/results.json"
print_cost "${DETECTORS[@]/#/$OUT/}" "${RUNS[@]}"
