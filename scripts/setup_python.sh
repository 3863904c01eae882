#!/usr/bin/env bash
# The project's virtual environment: .venv with torch (a CPU build where there is no CUDA),
# then roboseek-ms in editable mode with its dev and ray extras (so that the Ray test runs in CI).
# Idempotent: a stamp keyed by the hash of
# pyproject.toml skips the pip work when nothing changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-python3}"
VENV=.venv
TORCH_CPU_VERSION=2.13.0   # CPU build; `pip install torch` alone pulls a multi-GB CUDA build

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV with $($PYTHON --version)"
  "$PYTHON" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
STAMP="$VENV/.roboseek-setup"
WANT="$(sha256sum pyproject.toml | cut -c1-16)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && "$VENV/bin/python" -c "import roboseek_ms, torch, mani_skill" 2>/dev/null; then
  echo "setup: python environment up to date"
  exit 0
fi

$PIP install -q --upgrade pip
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "setup: CUDA device found: installing torch with CUDA"
    $PIP install -q torch
  else
    echo "setup: no CUDA: installing the CPU build torch==$TORCH_CPU_VERSION"
    $PIP install -q "torch==$TORCH_CPU_VERSION"
  fi
fi
$PIP install -q -e '.[dev,ray]'
# mani-skill's dependencies pull opencv-python beside opencv-python-headless; both own cv2/.
# Keep the headless one only (no GUI libraries on a server).
if $PIP show -q opencv-python >/dev/null 2>&1; then
  $PIP uninstall -q -y opencv-python
  $PIP install -q --force-reinstall --no-deps "$($PIP show opencv-python-headless | awk '/^Version:/{print "opencv-python-headless=="$2}')"
fi
"$VENV/bin/python" -c "import roboseek_ms, torch, mani_skill, cv2, open3d, coacd" >/dev/null
echo "$WANT" > "$STAMP"
echo "setup: python environment ready (torch $("$VENV/bin/python" -c 'import torch; print(torch.__version__)'))"
