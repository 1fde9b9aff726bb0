#!/usr/bin/env bash
# One command to build and run every test (unit, closed-loop in virtual time, file and CLI checks), then
# the sanitizer and fuzzing part (scripts/sanitize.sh: ASan+UBSan, libFuzzer, TSan; docs/SAFETY.md).
# ACEQUIA_NO_SANITIZE=1 skips that part.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "$(id -u)" -eq 0 ]; then bash scripts/setup.sh; else sudo bash scripts/setup.sh; fi
bash scripts/build.sh
echo "test: ctest --preset default"
ctest --preset default
if [ "${ACEQUIA_NO_SANITIZE:-0}" != "1" ]; then
  bash scripts/sanitize.sh
fi
