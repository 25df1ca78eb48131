#!/usr/bin/env bash
# Create (or reuse) the virtual environment .venv and install megaloc_sfm into it.
# Sourced by scripts/demo.sh and scripts/test.sh; safe to run again (it only adds what is missing).
# Usage: bash scripts/setup_env.sh [EXTRAS]   (pyproject's extras: dev, the default, train or faiss)
set -euo pipefail
EXTRAS="${1:-dev}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MEGALOC_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
fi
# A CPU build of torch unless one is there already (install a CUDA build yourself first on a GPU
# machine: https://pytorch.org/get-started/locally/). An unpinned torch would pull a multi-GB CUDA build.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  echo "[setup] installing torch (CPU build)"
  "$VENV/bin/python" -m pip install --quiet "torch==2.13.0" \
    || "$VENV/bin/python" -m pip install --quiet "torch>=2.1" --index-url https://download.pytorch.org/whl/cpu
fi
echo "[setup] installing megaloc_sfm and its dependencies ($EXTRAS)"
"$VENV/bin/python" -m pip install --quiet -e "$ROOT[$EXTRAS]"
export PATH="$VENV/bin:$PATH"
