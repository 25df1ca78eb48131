#!/usr/bin/env bash
# Set up .venv on a fresh machine and run the whole test suite (about 16 minutes on 2 cores).
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow` for the slow checks.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh" dev
cd "$ROOT"
python -m pytest "$@"
