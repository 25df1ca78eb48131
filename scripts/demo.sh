#!/usr/bin/env bash
# Set up .venv on a fresh machine and reconstruct the bundled Sacre Coeur photos with MegaLoc pairs.
# Weights: pass --weights PATH, or set MEGALOC_WEIGHTS, or let it download gberton/MegaLoc from
# the Hugging Face hub. Extra arguments go to megaloc-sfm.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh" dev
cd "$ROOT"
OUT="${DEMO_OUTPUTS:-outputs/sacre_coeur}"
megaloc-sfm --images data/sacre_coeur --outputs "$OUT" --num 5 --max-image-size 800 "$@"
echo "model: $OUT/sfm   summary: $OUT/summary.json   plot: $OUT/reconstruction.png"
