#!/usr/bin/env bash
# Configure and build the default preset, quietly: one line for what it does, the compiler's
# output in build/build.log (shown, its end, if the build fails; warnings are counted).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p build
LOG=build/build.log
echo "build: cmake --preset default && cmake --build --preset default (log: $LOG)"
t0=$(date +%s)
if ! { cmake --preset default && cmake --build --preset default; } > "$LOG" 2>&1; then
  echo "build: FAILED; the end of $LOG:" >&2
  tail -n 60 "$LOG" >&2
  exit 1
fi
echo "build: done in $(($(date +%s) - t0)) s, $(grep -c 'warning:' "$LOG" || true) compiler warnings"
