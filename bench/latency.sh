#!/usr/bin/env bash
# Wake-up latency of the firmware's real loop (SCHED_FIFO where permitted) beside cyclictest, same
# machine, same period, same priority, same duration. Usage: bench/latency.sh [SECONDS] (default 20)
set -euo pipefail
cd "$(dirname "$0")/.."
DUR=${1:-20}
PRIO=80
D=$(mktemp -d)
trap 'rm -rf "$D"' EXIT
cat > "$D/acequia.toml" <<CFG
[site]
file = "$PWD/deploy/sites/pac-upc/site.toml"
gains = "$PWD/deploy/sites/pac-upc/gains.toml"
[hal]
time_scale = 10.0          # a 100 ms sensor period
[realtime]
priority = $PRIO
lock_memory = true
[logging]
directory = "$D/log"
telemetry = ""
[state]
directory = "$D/state"
CFG
echo "== acequia: ${DUR} s at a 100 ms period, SCHED_FIFO $PRIO (where permitted)"
./build/bin/acequia-sitl run --config "$D/acequia.toml" --duration $((DUR * 10)) 2>&1 | grep -E "real time|timing:" | sed 's/^/  /'
echo "== cyclictest: same period, priority, duration"
if command -v cyclictest > /dev/null; then
  cyclictest --mlockall --priority=$PRIO --interval=100000 --loops=$((DUR * 10)) --quiet 2>&1 | sed 's/^/  /'
else
  echo "  cyclictest not installed (apt-get install rt-tests)"
fi
