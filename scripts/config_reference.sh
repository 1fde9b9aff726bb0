#!/usr/bin/env bash
# Writes docs/CONFIG.md from the descriptor tables of the programs that read each file (ctest
# config_reference_up_to_date fails when the checked-in page differs). Needs a built tree.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=build/bin
for p in acequia acequia-design acequia-sim; do
  [ -x "$BIN/$p" ] || { echo "config_reference.sh: $BIN/$p not found; build first (scripts/test.sh --quick)" >&2; exit 1; }
done
{ "$BIN/acequia" config-reference && "$BIN/acequia-design" --config-reference && "$BIN/acequia-sim" --config-reference; } > docs/CONFIG.md.tmp
mv docs/CONFIG.md.tmp docs/CONFIG.md
echo "wrote docs/CONFIG.md"
