#!/usr/bin/env bash
# The suite under load: runs ctest RUNS times in a row (default 5) with HOGS busy-loop processes
# (default 2, one per core of the CI machine) beside it, and stops at the first failing run.
# Usage: scripts/load_test.sh [RUNS] [HOGS] [extra ctest arguments, e.g. -L hil]
# Assumes a configured and built tree (scripts/test.sh does both). Prints one line per run.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-5}
HOGS=${2:-2}
shift $(($# >= 2 ? 2 : $#))
PIDS=()
cleanup() { for p in "${PIDS[@]}"; do kill "$p" 2> /dev/null || true; done; }
trap cleanup EXIT
for _ in $(seq "$HOGS"); do
  (while :; do :; done) &
  PIDS+=($!)
done
echo "load_test: $RUNS runs of ctest $* with $HOGS CPU hogs ($(nproc) cores)"
for i in $(seq "$RUNS"); do
  t0=$(date +%s)
  log=$(mktemp /tmp/acequia_load_XXXX.log)
  # The sanitizer and fuzz tiers build their own trees and are not repeated under load.
  if ctest --preset default --output-on-failure -LE '^(sanitizer|fuzz)$' "$@" > "$log" 2>&1; then
    echo "  run $i: passed in $(($(date +%s) - t0)) s ($(grep -Eo '[0-9]+ tests failed out of [0-9]+' "$log"))"
    rm -f "$log"
  else
    echo "  run $i: FAILED after $(($(date +%s) - t0)) s; log: $log"
    grep -A20 "The following tests FAILED" "$log" || tail -40 "$log"
    exit 1
  fi
done
echo "load_test: all $RUNS runs passed"
