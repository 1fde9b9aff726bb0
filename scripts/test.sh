#!/usr/bin/env bash
# One command to build and run every test (unit, closed-loop in virtual time, file and CLI checks), then
# the sanitizer and fuzzing part (scripts/sanitize.sh: ASan+UBSan, libFuzzer, TSan; docs/SAFETY.md).
# and clang-tidy over the project's sources (scripts/tidy.sh, .clang-tidy; fails on any finding).
# ACEQUIA_NO_SANITIZE=1 skips the sanitizer part, ACEQUIA_NO_TIDY=1 the clang-tidy part.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "$(id -u)" -eq 0 ]; then bash scripts/setup.sh; else sudo bash scripts/setup.sh; fi
bash scripts/build.sh
echo "test: ctest --preset default"
ctest --preset default
if [ "${ACEQUIA_NO_TIDY:-0}" != "1" ]; then
  echo "test: clang-tidy (scripts/tidy.sh)"
  bash scripts/tidy.sh
fi
if [ "${ACEQUIA_NO_SANITIZE:-0}" != "1" ]; then
  bash scripts/sanitize.sh
fi
