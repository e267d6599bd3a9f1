# Shared by the reproduce scripts (sourced, not run): resumable training and evaluation steps, and the cost print.
# Expects D (dataroot), OUT (output folder) and PY (python) to be set.

train() {  # train NAME CONFIG [args...]: one training run into $OUT/NAME, skipped when it finished (resumes a killed one)
  local name=$1 config=$2; shift 2
  if [ -f "$OUT/$name/done" ]; then echo "[$name] done"; return; fi
  local resume=()
  [ -f "$OUT/$name/last/model.safetensors" ] && resume=(--resume)
  "$PY" -m training.train --config "$config" --dataroot "$D" --out "$OUT/$name" "${resume[@]}" "$@"
  touch "$OUT/$name/done"
}

evaluate_val() {  # evaluate_val NAME: RUN/val.json, val_per_command.json, val_predictions.json (training writes
  local run="$OUT/$1"  # them at its end; runs trained before that get them here)
  [ -f "$run/val.json" ] && [ -f "$run/val_per_command.json" ] && [ -f "$run/val_predictions.json" ] && return
  "$PY" -m training.evaluate --checkpoint "$run/model" --dataroot "$D" --split val --json "$run/val.json" \
    --per-command-out "$run/val_per_command.json" --predictions-out "$run/val_predictions.json"
}

evaluate_heldout() {  # evaluate_heldout NAME HELDOUT_DATAROOT: RUN/heldout.json, heldout_per_command.json and
  local run="$OUT/$1"  # heldout_predictions.json
  [ -f "$run/heldout.json" ] && [ -f "$run/heldout_per_command.json" ] && [ -f "$run/heldout_predictions.json" ] \
    && return
  "$PY" -m training.evaluate --checkpoint "$run/model" --dataroot "$2" --split val --json "$run/heldout.json" \
    --per-command-out "$run/heldout_per_command.json" --predictions-out "$run/heldout_predictions.json"
}

print_cost() {  # print_cost RUN...: training steps, wall and CPU seconds, steps/s per run (training.report cost)
  "$PY" -m training.report cost --runs "$@"
}

# At exit: the CPU time of this script and everything it ran (bash `times`: user and system, shell then children)
trap 'echo "[cpu] user/system time of this script, then of the commands it ran:"; times' EXIT
