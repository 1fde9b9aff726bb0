#!/bin/bash
# acequia-rig's CAN gate actuators on a real vcan interface, checked with can-utils (cansend,
# candump). Runs INSIDE tests/vm/vcan-vm (this host kernel has no AF_CAN), e.g.
#   vcan-vm --share BUILD --share SRC --add /usr/bin/socat -- bash SRC/tests/rig_can_vm.sh \
#       BUILD/bin/acequia-rig SRC/deploy/sites/pac-upc/site.toml
# socat (copied in with --add) talks to the rig's control socket. Exit status non-zero on failure.
set -u
RIG=$1
SITE=$2
T=$(mktemp -d /tmp/rigcan.XXXXXX)
CTL=$T/ctl.sock
SCALE=20
fail() {
  echo "FAIL $*"
  echo "---- rig log ----"
  cat "$T/rig.log"
  echo "---- candump (tail) ----"
  tail -n 30 "$T/dump.log"
  exit 1
}
pass() { echo "PASS $*"; }
ctl() { echo "$1" | socat -t 2 - "UNIX-CONNECT:$CTL"; }
# opening in um of the last status frame of node N seen in the dump: "<um> <status word> <seq> <err>"
last_status() {
  local line d
  line=$(grep " vcan0 18$1#" "$T/dump.log" | tail -n 1)
  [ -n "$line" ] || { echo "none"; return; }
  d=${line##*#}
  echo "$((16#${d:6:2}${d:4:2}${d:2:2}${d:0:2})) $((16#${d:10:2}${d:8:2})) $((16#${d:12:2})) $((16#${d:14:2}))"
}
count() { grep -c " vcan0 $1" "$T/dump.log"; }
# poll (candump may lag behind the bus in the emulated VM) until "$@" succeeds, at most ~4 s
until_ok() {
  local i
  for i in $(seq 40); do
    "$@" && return 0
    sleep 0.1
  done
  return 1
}
opening_gt() { set -- "$1" "$2" $(last_status "$1"); [ "$3" != none ] && [ "$3" -gt "$2" ]; }
opening_eq() { set -- "$1" "$2" $(last_status "$1"); [ "$3" = "$2" ]; }
# largest gap [s] between consecutive frames matching an id pattern (kernel timestamps)
max_gap() {
  grep " vcan0 $1" "$T/dump.log" | tr -d '()' | awk 'NR > 1 && $1 - p > g { g = $1 - p } { p = $1 } END { printf "%.3f", g }'
}
le32() { printf '%02X%02X%02X%02X' $(($1 & 255)) $((($1 >> 8) & 255)) $((($1 >> 16) & 255)) $((($1 >> 24) & 255)); }

command -v candump >/dev/null || fail "candump not in the VM"
command -v socat >/dev/null || fail "socat not in the VM (vcan-vm --add /usr/bin/socat)"
# every data frame and every error frame
candump -L vcan0,0:0,#FFFFFFFF >"$T/dump.log" 2>&1 &
DUMP=$!
"$RIG" --site "$SITE" --gates can --can-if vcan0 --time-scale $SCALE --los-timeout 1.0 --control "$CTL" \
  --trace "$T/trace.csv" 2>"$T/rig.log" &
RIGPID=$!
for _ in $(seq 50); do [ -S "$CTL" ] && break; sleep 0.1; done
[ -S "$CTL" ] || fail "rig did not start"
sleep 1
kill -0 $RIGPID 2>/dev/null || fail "rig exited"

# pre-operational: boot-up, heartbeats 0x7F, status frames, commands ignored
for n in 1 2 3; do
  [ "$(count "70$n#00")" -ge 1 ] || fail "boot-up 0x70$n#00"
  [ "$(count "70$n#7F")" -ge 3 ] || fail "heartbeat 0x70$n#7F (pre-operational) every 200 ms"
  [ "$(count "18$n#")" -ge 8 ] || fail "status 0x18$n at least every 100 ms"
done
pass "nodes 1..3: boot-up, heartbeats 0x701..0x703 = 7F (pre-operational), status 0x181..0x183 every 100 ms"
set -- $(last_status 1)
[ "$1" = 300000 ] || fail "node 1 opening $1 um, expected the operating point 300000"
pass "status 0x181: opening 300000 um, status word 0x$(printf %02x "$2")"
TGT=360000
cansend vcan0 "201#$(le32 $TGT)01000700"
sleep 0.3
ctl status | grep -q "can_ignored=1 " || fail "a command before NMT start must be ignored: $(ctl status)"
pass "command before NMT start ignored"

# NMT start all + the controller's heartbeat (node 100 = 0x764) every 100 ms
cansend vcan0 000#0100
(while true; do cansend vcan0 764#05; sleep 0.1; done) &
HB=$!
sleep 0.5
for n in 1 2 3; do
  grep " vcan0 70$n#05" "$T/dump.log" >/dev/null || fail "heartbeat 0x70$n#05 after NMT start"
done
pass "NMT start (000#0100): heartbeats 0x701..0x703 = 05 (operational)"
cansend vcan0 "201#$(le32 $TGT)01000900"
until_ok opening_gt 1 300000 || fail "node 1 does not move"
set -- $(last_status 1)
MID=$1
{ [ "$MID" -gt 300000 ] && [ "$MID" -lt $TGT ]; } || fail "node 1 moving: opening $MID um"
[ $(($2 & 1)) = 1 ] || fail "node 1 status word has moving (0x$(printf %02x "$2"))"
[ "$3" = 9 ] || fail "node 1 echoes sequence 9 (got $3)"
pass "command 0x201 target $TGT um: opening $MID um on the way, moving, echo seq 9"
sleep 1.5
until_ok opening_eq 1 $TGT
set -- $(last_status 1)
[ "$1" = $TGT ] || fail "node 1 reached $TGT um (at $1)"
[ $(($2 & 2)) = 2 ] && [ $(($2 & 1)) = 0 ] || fail "node 1 status: reached, not moving (0x$(printf %02x "$2"))"
# rate: positions strictly between start and target over time
N=$(grep " vcan0 181#" "$T/dump.log" | awk -F'#' '{print $2}' | sort -u | wc -l)
[ "$N" -ge 10 ] || fail "only $N distinct status frames while moving"
pass "node 1 reached $TGT um (status reached), $N distinct status frames on the way"

# malformed frames: short, and a target out of range (0.9 m); counted, ignored
cansend vcan0 202#0102
cansend vcan0 "202#$(le32 900000)01000100"
sleep 0.2
ctl status | grep -q "can_malformed=2 " || fail "malformed count: $(ctl status)"
err_is() { set -- "$1" "$2" $(last_status "$1"); [ "$3" != none ] && [ "$6" = "$2" ]; }
until_ok err_is 2 4
set -- $(last_status 2)
[ "$1" = 300000 ] && [ "$4" = 4 ] || fail "node 2 not moved by malformed frames ($1 um, error $4)"
pass "malformed command frames counted and ignored (error code 4 = refused)"

# loss of signal: node 2 moving toward 0.5 m, then the controller's heartbeat stops
cansend vcan0 "202#$(le32 500000)01000200"
sleep 0.5
kill $HB
wait $HB 2>/dev/null
sleep 1.5
set -- $(last_status 2)
P1=$1
sleep 0.5
set -- $(last_status 2)
{ [ "$1" = "$P1" ] && [ "$P1" -gt 300000 ] && [ "$P1" -lt 500000 ]; } || fail "LOS: node 2 at $P1 then $1 um"
[ "$4" = 1 ] || fail "LOS error code 1 (got $4)"
grep -q "loss of signal" "$T/rig.log" || fail "LOS not logged"
pass "LOS: no controller heartbeat for 1 s: node 2 stopped at $P1 um (error code 1)"
cansend vcan0 "202#$(le32 500000)01000300"
sleep 0.3
set -- $(last_status 2)
[ "$1" = "$P1" ] || fail "a command without heartbeat must not restart node 2"
ctl status | grep -q " los=1,1,1 " || fail "LOS must stay latched without heartbeat: $(ctl status)"
(while true; do cansend vcan0 764#05; sleep 0.1; done) &
HB=$!
sleep 0.3
cansend vcan0 "202#$(le32 500000)01000400"
until_ok opening_gt 2 $((P1 + 1000))
set -- $(last_status 2)
{ [ "$1" -gt "$P1" ] && [ "$3" = 4 ]; } || fail "heartbeat back + new command: node 2 moves again ($1 um, seq $3)"
pass "heartbeat back AND a new command: node 2 moves again ($P1 -> $1 um)"

# a halt without a target (control bit 2; the target field INT32_MIN, void): node 2 stops where it
# stands and holds there (its target becomes its position), not refused; with enable it is malformed
cansend vcan0 "202#0000008006000500"
sleep 0.5
set -- $(last_status 2)
P2=$1
sleep 0.5
set -- $(last_status 2)
{ [ "$1" = "$P2" ] && [ "$3" = 5 ] && [ "$4" != 4 ]; } || fail "no-target halt: node 2 at $P2 then $1 um, seq $3, error $4"
grep -q "gate 2: halt without a target: holds at" "$T/rig.log" || fail "no-target halt not logged"
cansend vcan0 "202#0000008005000600"
sleep 0.3
ctl status | grep -q "can_malformed=3 " || fail "enable with no target must be malformed: $(ctl status)"
set -- $(last_status 2)
[ "$1" = "$P2" ] || fail "enable with no target moved node 2 ($P2 -> $1 um)"
pass "halt without a target (bit 2, target field 0x80000000): node 2 holds at $P2 um; with enable: malformed"

# heartbeat of node 3 lost (control socket): judged on candump's kernel timestamps
ctl "heartbeat 3 lost" | grep -q '^ok' || fail "control heartbeat 3 lost"
sleep 0.8
ctl "heartbeat 3 ok" >/dev/null
sleep 0.6
G3=$(max_gap "703#")
G1=$(max_gap "701#05")
awk -v a="$G3" -v b="$G1" 'BEGIN { exit !(a >= 0.7 && b < 0.5) }' || fail "heartbeat gaps: 0x703 $G3 s, 0x701 $G1 s"
pass "'heartbeat 3 lost' for 0.8 s: a $G3 s gap in 0x703 (0x701's largest gap $G1 s)"

# bus-off: error frame, silence, restarted (kernel timestamps)
ctl "bus-off 0.6" | grep -q '^ok' || fail "control bus-off"
sleep 1.2
grep -q "vcan0 20000040#" "$T/dump.log" || fail "no CAN_ERR_BUSOFF error frame (20000040#...)"
until_ok grep -q "vcan0 20000100#" "$T/dump.log" || fail "no CAN_ERR_RESTARTED error frame (20000100#...)"
sleep 0.3
R=$(tr -d '()' <"$T/dump.log" | awk '
  / vcan0 20000040#/ { b = $1 } / vcan0 20000100#/ { r = $1 }
  / vcan0 18[0-9A-F]#/ { if (b && !r) inside++; if (r) after++ }
  END { printf "%.3f %d %d", r - b, inside, after }')
set -- $R
awk -v d="$1" 'BEGIN { exit !(d > 0.5 && d < 1.0) }' && [ "$2" = 0 ] && [ "$3" -gt 0 ] ||
  fail "bus-off: silent $1 s, $2 status frames inside, $3 after"
pass "bus-off 0.6 s: BUSOFF error frame, $1 s without status frames, RESTARTED error frame, $3 status frames after"

ctl "gate 1 fault" >/dev/null
fault_bit() { set -- $(last_status 1); [ "$1" != none ] && [ $(($2 & 4)) = 4 ]; }
until_ok fault_bit
set -- $(last_status 1)
[ $(($2 & 4)) = 4 ] && [ "$4" = 3 ] || fail "gate 1 fault bit (0x$(printf %02x "$2"), error $4)"
ctl "gate 1 ok" >/dev/null
pass "'gate 1 fault': status fault bit and error code 3"

kill $HB
wait $HB 2>/dev/null
kill -TERM $RIGPID
wait $RIGPID
RC=$?
[ $RC = 0 ] || fail "rig exit status $RC after SIGTERM"
kill $DUMP
pass "SIGTERM: exit 0"
echo "rig_can_vm: all checks passed"
