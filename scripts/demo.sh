#!/usr/bin/env bash
# One command from a fresh Debian 12 machine to the controller running on the simulated PAC-UPC canal:
# installs the packages, builds, runs the paper's scenarios (GPC+GPI, plain GPC and PI on each) and
# ends with the results table and the plot files.
set -euo pipefail
cd "$(dirname "$0")/.."
SITE=deploy/sites/pac-upc
OUT=${OUT:-out/demo}

echo "== 1/3 packages (scripts/setup.sh)"
if [ "$(id -u)" -eq 0 ]; then bash scripts/setup.sh; else sudo bash scripts/setup.sh; fi

echo "== 2/3 build"
bash scripts/build.sh

echo "== 3/3 scenarios on the simulated canal (virtual time), gains: $SITE/gains.toml"
mkdir -p "$OUT"
for sc in s1_pool1_step s2_pool2_step s3_pool3_step s4_pool2_offtake; do
  ./build/bin/acequia-sim --scenario "$SITE/scenarios/$sc.toml" --controller all --out "$OUT/$sc" | sed 's/^/  /'
done
echo
echo "== results (metrics on the fine-step levels; times in s, deviations in m)"
python3 scripts/summary.py "$OUT"/*/metrics.csv
echo
echo "plots:"
ls -1 "$OUT"/*/plot.png | sed 's/^/  /'
