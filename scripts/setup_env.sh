#!/usr/bin/env bash
# Create (or reuse) the project venv and install everything the project needs, offline-friendly.
#   VENV=path   venv to create/use (default: .venv in the repo root)
# torch: the CPU build 2.13.0 is installed only when the venv has no torch yet, so a GPU user can
# `pip install torch` (CUDA build) into the venv first and keep it.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating venv $VENV"
  "$PY" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  echo "[setup] no torch in $VENV: installing the CPU build torch==2.13.0"
  "${PIP[@]}" install torch==2.13.0
else
  echo "[setup] keeping the torch already in $VENV: $("$VENV/bin/python" -c 'import torch; print(torch.__version__)')"
fi
echo "[setup] installing pinned requirements (the runtime and the [train], [ros], [onnx], [openvino], [test] extras)"
"${PIP[@]}" install -r "$ROOT/requirements.txt"
echo "[setup] installing lidar_grounding_ros (editable)"
"${PIP[@]}" install --no-deps --no-build-isolation -e "$ROOT"
echo "[setup] done: $VENV"
