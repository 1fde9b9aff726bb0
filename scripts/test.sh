#!/usr/bin/env bash
# One command to build and run every test (unit, closed-loop in virtual time, file and CLI checks).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "$(id -u)" -eq 0 ]; then bash scripts/setup.sh; else sudo bash scripts/setup.sh; fi
bash scripts/build.sh
echo "test: ctest --preset default"
ctest --preset default
