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
LOGS="$(mktemp -d -t megaloc-stress.XXXXXX)"  # a failed run's log is kept there
fails=0
runs=0
for t in $THREADS; do
  for r in $(seq "$REPEATS"); do
    runs=$((runs + 1))
    log="$LOGS/threads$t-run$r.log"
    # shellcheck disable=SC2086  # the module list is meant to split
    if MEGALOC_TEST_THREADS="$t" python -m pytest -q -rP -p no:cacheprovider $MODULES >"$log" 2>&1; then
      echo "threads=$t run=$r: passed ($(tail -1 "$log"))"
      rm -f "$log"
    else
      fails=$((fails + 1))
      echo "threads=$t run=$r: FAILED, see $log"
      grep -E "^(FAILED|ERROR)" "$log"
    fi
  done
done
echo "$fails of $runs runs failed"
rmdir "$LOGS" 2> /dev/null || true  # empty when every run passed
[ "$fails" -eq 0 ]
