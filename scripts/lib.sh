# Shared by the reproduce scripts (sourced, not run): resumable training and evaluation steps, and the cost print.
# Expects D (dataroot), OUT (output folder) and PY (python) to be set; PROCESSES (default 1) trains on that many
# torchrun processes (gloo over loopback, this job's threads shared among them), as the main job does.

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

print_cost() {  # print_cost RUN...: training steps, wall and CPU seconds, steps/s per run (training.report cost)
  "$PY" -m training.report cost --runs "$@"
}

# At exit: the CPU time of this script and everything it ran (bash `times`: user and system, shell then children)
trap 'echo "[cpu] user/system time of this script, then of the commands it ran:"; times' EXIT
