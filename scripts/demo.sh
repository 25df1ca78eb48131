#!/usr/bin/env bash
# Set up .venv on a fresh machine and reconstruct the bundled Sacre Coeur photos with MegaLoc pairs.
# Weights: pass --weights PATH, or set MEGALOC_WEIGHTS, or let it download gberton/MegaLoc from
# the Hugging Face hub. Extra arguments go to pipelines/sacre_coeur.py (e.g. --localize).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh" dev
cd "$ROOT"
python pipelines/sacre_coeur.py "$@"
