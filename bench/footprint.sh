#!/usr/bin/env bash
# Memory footprint of the firmware as deployed: `acequia run` on the PAC-UPC site against the
# simulated canal with memory locked (mlockall, as the packaged unit runs it), sampled from /proc
# after it has run a while. Prints VmRSS, VmHWM, VmLck, the anonymous/file split, the threads, and
# the resident and locked memory per mapping (the executable, each shared library, heap, stacks).
# Usage: bench/footprint.sh [BUILD_DIR] [SECONDS] (defaults: build, 8)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${1:-build}
DUR=${2:-8}
BIN="$BUILD/bin/acequia-sitl"  # the firmware on the simulated canal (the field binary carries no simulator)
[[ -x "$BIN" ]] || { echo "footprint: $BIN not built" >&2; exit 2; }
D=$(mktemp -d)
trap 'kill "$PID" 2> /dev/null || true; rm -rf "$D"' EXIT
cat > "$D/acequia.toml" << CFG
[site]
file = "$PWD/deploy/sites/pac-upc/site.toml"
gains = "$PWD/deploy/sites/pac-upc/gains.toml"
[hal]
time_scale = 10.0
[realtime]
lock_memory = true
[logging]
directory = "$D/log"
[state]
directory = "$D/state"
CFG
"$BIN" run --config "$D/acequia.toml" > "$D/out.txt" 2>&1 &
PID=$!
# Page faults of the loop's thread (the main thread) in the second half of the run (the steady
# state): with memory locked and pre-touched there should be none.
minflt() { awk '{print $10 + $12}' "/proc/$PID/task/$PID/stat"; }
sleep "$((DUR / 2))"
F1=$(minflt)
sleep "$((DUR - DUR / 2))"
F2=$(minflt)
if ! kill -0 "$PID" 2> /dev/null; then
  echo "footprint: acequia exited early:" >&2
  cat "$D/out.txt" >&2
  exit 1
fi
echo "== acequia run (PAC-UPC, simulated canal, lock_memory = true), after ${DUR} s"
grep -E '^(VmRSS|VmHWM|VmLck|RssAnon|RssFile|RssShmem|VmStk|Threads):' "/proc/$PID/status" | sed 's/^/  /'
if grep -q 'mlockall failed' "$D/out.txt"; then echo "  (mlockall refused: VmLck is 0; run as root or with CAP_IPC_LOCK)"; fi
echo "  loop thread (main) page faults, minor + major, in the last $((DUR - DUR / 2)) s: $((F2 - F1))"
echo "== per mapping (kB): resident, locked"
awk '
  /^[0-9a-f]+-[0-9a-f]+ / { name = (NF >= 6) ? $6 : "[anon]"; sub(".*/", "", name); next }
  /^Rss:/    { rss[name] += $2 }
  /^Locked:/ { lck[name] += $2 }
  END { for (n in rss) if (rss[n] > 0) printf "  %8d %8d  %s\n", rss[n], lck[n], n }
' "/proc/$PID/smaps" | sort -rn
echo "== threads"
for t in /proc/$PID/task/*; do printf '  %s\n' "$(cat "$t/comm")"; done
kill -TERM "$PID"
wait "$PID" || true
