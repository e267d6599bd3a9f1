# Shared by the reproduce scripts (sourced, not run): resumable training and evaluation steps, and the cost print.
# Expects D (dataroot), OUT (output folder) and PY (python) to be set, and MAIN (the main job's folder) for
# main_schedule; PROCESSES (default 1) trains on that many torchrun processes (gloo over loopback, this job's threads
# shared among them), as the main job does.

main_schedule() {  # sets STEPS and PROCESSES from MAIN/schedule.json (what the main job chose here) unless set
  if [ -z "${STEPS:-}" ] || [ -z "${PROCESSES:-}" ]; then
    [ -f "$MAIN/schedule.json" ] || { echo "error: $MAIN/schedule.json is missing: run bash scripts/quickstart.sh" \
      "first, or set STEPS and PROCESSES" >&2; exit 2; }
  fi
  STEPS="${STEPS:-$(_schedule_key steps '')}"
  PROCESSES="${PROCESSES:-$(_schedule_key processes 1)}"
}

_schedule_key() {  # _schedule_key KEY DEFAULT: a key of the main job's schedule.json
  "$PY" -c 'import json, sys; print(json.load(open(sys.argv[1])).get(sys.argv[2], sys.argv[3]))' \
    "$MAIN/schedule.json" "$1" "$2"
}

train() {  # train NAME CONFIG [args...]: one run into $OUT/NAME, skipped when it finished (resumes a killed one)
  local name=$1 config=$2; shift 2
  if [ -f "$OUT/$name/done" ]; then echo "[$name] done"; return; fi
  local resume=() launch=("$PY" -m training.train) processes="${PROCESSES:-1}"
  [ -f "$OUT/$name/last/model.safetensors" ] && resume=(--resume)
  if [ "$processes" -gt 1 ]; then
    local threads="${OMP_NUM_THREADS:-$(nproc)}"
    launch=(env OMP_NUM_THREADS=$(( threads / processes > 0 ? threads / processes : 1 ))
            "$PY" -m torch.distributed.run --standalone --nproc_per_node="$processes" -m training.train)
  fi
  echo "[$name] training: ${launch[*]} --config $config --dataroot $D ${resume[*]} $*"
  "${launch[@]}" --config "$config" --dataroot "$D" --out "$OUT/$name" "${resume[@]}" "$@"
  touch "$OUT/$name/done"
}

evaluate() {  # evaluate NAME SET DATAROOT [COMMANDS]: RUN/SET.json, SET_per_command.json and SET_predictions.json
  local run="$OUT/$1" set=$2 dataroot=$3 commands=()  # of RUN/model on the val split of DATAROOT (or COMMANDS)
  [ $# -ge 4 ] && commands=(--commands "$4")
  [ -f "$run/$set.json" ] && [ -f "$run/${set}_per_command.json" ] && [ -f "$run/${set}_predictions.json" ] && return
  "$PY" -m training.evaluate --checkpoint "$run/model" --dataroot "$dataroot" --split val "${commands[@]}" \
    --json "$run/$set.json" --per-command-out "$run/${set}_per_command.json" \
    --predictions-out "$run/${set}_predictions.json"
}

held_out() {  # held_out: HELDOUT=$OUT/heldout, the seed-11 held-out dataroot, and $OUT/heldout_words.json (its
  HELDOUT="$OUT/heldout"  # commands in the held-out grammar's words), simulated unless they exist
  [ -f "$HELDOUT/talk2car/val_commands.json" ] || "$PY" -m training.sim --out "$HELDOUT" --seed 11 --train 4 \
    --val 2000 -q
  [ -f "$OUT/heldout_words.json" ] || "$PY" -m training.sim.reword --dataroot "$HELDOUT" --split val \
    --out "$OUT/heldout_words.json"
}

evaluate_held_out() {  # evaluate_held_out NAME: the held-out dataroot in the training words and in the held-out ones
  evaluate "$1" heldout "$HELDOUT"
  evaluate "$1" heldout_words "$HELDOUT" "$OUT/heldout_words.json"
}

scheduled() { train "$@" --set train.steps="$STEPS"; }  # scheduled NAME CONFIG [args...]: on the main job's steps

row() {  # row NAME CONFIG [args...]: train on the main job's schedule (STEPS), then the two held-out evaluations
  scheduled "$@"
  evaluate_held_out "$1"
}

print_cost() {  # print_cost RUN...: training steps, wall and CPU seconds, steps/s per run (training.report cost)
  "$PY" -m training.report cost --runs "$@"
}

# At exit: the CPU time of this script and everything it ran (bash `times`: user and system, shell then children)
trap 'echo "[cpu] user/system time of this script, then of the commands it ran:"; times' EXIT
