#!/usr/bin/env bash
# Rerun the reconstruction tests with several pycolmap thread counts, several times each.
# COLMAP's incremental mapping is not reproducible run to run with more than one thread, and its
# result changes with the thread count, so a test that passes once may still sit on a knife edge.
#   bash benchmarks/stress_sfm_tests.sh [repeats, default 2] [thread counts, default "1 2 4 8"]
set -uo pipefail
cd "$(dirname "$0")/.."
REPEATS="${1:-2}"
THREADS="${2:-1 2 4 8}"
MODULES="tests/test_sfm_sacre_coeur.py tests/test_sfm_resume.py tests/test_sfm_synthetic.py"
fails=0
runs=0
for t in $THREADS; do
  for r in $(seq "$REPEATS"); do
    runs=$((runs + 1))
    if MEGALOC_TEST_THREADS="$t" python -m pytest -q -rP -p no:cacheprovider $MODULES >"/tmp/stress_sfm_$t-$r.log" 2>&1; then
      echo "threads=$t run=$r: passed ($(tail -1 "/tmp/stress_sfm_$t-$r.log"))"
    else
      fails=$((fails + 1))
      echo "threads=$t run=$r: FAILED, see /tmp/stress_sfm_$t-$r.log"
      grep -E "^(FAILED|ERROR)" "/tmp/stress_sfm_$t-$r.log"
    fi
  done
done
echo "$fails of $runs runs failed"
[ "$fails" -eq 0 ]
