#!/bin/bash
# Field-bus timing against acequia-rig (docs/BENCHMARKS.md):
#   1. one full HAL cycle over Modbus TCP loopback (read 3 sensors, read 3 gates, write 3 gates),
#      p50/p99/max, with a single-register read as the baseline in the same process;
#   2. the CAN command -> status echo round trip on vcan0 inside the VM (tests/vm/vcan-vm).
# Usage: bench/hal_cycle.sh [BUILD_DIR] [CYCLES]
set -eu
B=$(realpath "${1:-build}")
N=${2:-2000}
SRC=$(realpath "$(dirname "$0")/..")
SITE=$SRC/deploy/sites/pac-upc/site.toml
T=$(mktemp -d)
trap 'kill $RIG 2>/dev/null || true; rm -rf "$T"' EXIT
"$B/bin/acequia-rig" --site "$SITE" --modbus-tcp 127.0.0.1:15160 --gates modbus > "$T/rig.log" 2>&1 &
RIG=$!
sleep 0.5
echo "== Modbus TCP loopback (acequia-rig in another process) =="
"$B/bench/acequia-bench-hal" modbus --port 15160 --cycles "$N"
kill $RIG; wait $RIG 2>/dev/null || true
echo
echo "== CAN on vcan0 inside the VM (qemu TCG: every instruction emulated, so slower than hardware) =="
"$SRC/tests/vm/vcan-vm" --share "$B" --share "$SRC" --add "$B/bin/acequia-rig" \
  --add "$B/bench/acequia-bench-hal" --timeout 200 -- sh -c \
  "$B/bin/acequia-rig --site $SITE --gates can --can-if vcan0 > /tmp/rig.log 2>&1 & RP=\$!; sleep 1; \
   $B/bench/acequia-bench-hal can --if vcan0 --node 1 --count 500; kill \$RP"
