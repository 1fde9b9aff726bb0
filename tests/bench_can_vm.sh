#!/bin/bash
# The HIL bench with the gates on CAN: acequia (level sensors on Modbus TCP, gates on the real
# SocketCAN code) and acequia-rig on a real vcan0. Runs INSIDE tests/vm/vcan-vm (this
# host kernel has no AF_CAN); tests/bench_test.py `can` writes the configuration into DIR,
# starts the VM and checks what this script leaves in DIR.
#   1. S1 for DURATION plant seconds (compared with the virtual-time run on the host)
#   2. faults: gate 2's heartbeat lost, drives that trip (reset over CAN), then bus-off
#      (synthesised error frames), re-arm
set -u
ACEQUIA=$1; CTL=$2; RIG=$3; SITE=$4; D=$5; SCALE=$6; DURATION=$7
S=/tmp/bench-vm  # sockets and state: Unix sockets cannot live on the 9p share
mkdir -p $S
# The rig's control socket is a line protocol kept open for more commands: socat (copied in with
# --add) sends one line and returns with the reply.
ctl_rig() { echo "$*" | timeout 10 socat -t 2 - "UNIX-CONNECT:$S/rig.sock" >> "$D/rig-commands.log" 2>&1; }
status() { timeout 10 "$CTL" --socket "$S/state/acequia.sock" status > "$D/$1.status" 2>&1; }
wait_sock() { for _ in $(seq 100); do [ -S "$1" ] && return 0; sleep 0.1; done; return 1; }
psleep() { sleep "$(echo "$1 $SCALE" | awk '{printf "%.2f", $1 / $2}')"; }  # plant seconds

# ---- 1. S1 ----
"$RIG" --site "$SITE" --time-scale "$SCALE" --modbus-tcp 127.0.0.1:15140 --gates can --can-if vcan0 \
  --control "$S/rig.sock" --trace "$D/rig.csv" > "$D/rig.log" 2>&1 &
RIGPID=$!
wait_sock "$S/rig.sock" || { echo "rig did not start"; cat "$D/rig.log"; exit 1; }
"$ACEQUIA" run --config "$D/s1.toml" --duration "$DURATION" > "$D/s1.log" 2>&1
echo "s1 exit $?" > "$D/s1.rc"
kill -TERM $RIGPID; wait $RIGPID

# ---- 2. faults ----
rm -f "$S/rig.sock"
"$RIG" --site "$SITE" --time-scale "$SCALE" --modbus-tcp 127.0.0.1:15140 --gates can --can-if vcan0 \
  --control "$S/rig.sock" --trace "$D/rig-faults.csv" > "$D/rig-faults.log" 2>&1 &
RIGPID=$!
wait_sock "$S/rig.sock" || { echo "rig did not start"; exit 1; }
"$ACEQUIA" run --config "$D/faults.toml" > "$D/faults.log" 2>&1 &
FWPID=$!
wait_sock "$S/state/acequia.sock" || { echo "acequia did not start"; cat "$D/faults.log"; exit 1; }
psleep 30
status 0-steady
ctl_rig heartbeat 2 lost
psleep 30
status 1-heartbeat-lost
ctl_rig heartbeat 2 ok
psleep 20
timeout 10 "$CTL" --socket "$S/state/acequia.sock" rearm >> "$D/rig-commands.log" 2>&1
psleep 20
status 2-heartbeat-back-rearmed
# a drive trips (its own fault bit): re-arm sends it the reset in the CAN command's control word
# (bit 7, a rising edge) and answers only after the drive does; a persistent trip is refused
rearm() { timeout 10 "$CTL" --socket "$S/state/acequia.sock" rearm > "$D/$1.reply" 2>&1; echo "rc $?" >> "$D/$1.reply"; }
ctl_rig gate 1 fault
psleep 10
status 2a-drive-tripped
rearm 2a-rearm
psleep 10
status 2b-drive-rearmed
ctl_rig gate 2 fault-persistent
psleep 10
rearm 2c-rearm
status 2c-drive-persistent
ctl_rig gate 2 ok
psleep 5
rearm 2d-rearm
psleep 10
status 2d-drive-repaired
# 4 s of bus-off: the status below (1 s into it) must land inside it also on a loaded machine (with
# 1.5 s the VM's status call once came after the restart); the bus is back well before 4-bus-back.
ctl_rig bus-off 4
psleep 10
status 3-bus-off
sleep 4.5
psleep 20
status 4-bus-back
timeout 10 "$CTL" --socket "$S/state/acequia.sock" rearm >> "$D/rig-commands.log" 2>&1
psleep 20
status 5-bus-back-rearmed
# the interface itself goes down and comes back (an adapter unplugged: the socket is reopened)
ip link set vcan0 down
psleep 20
status 6-if-down
ip link set vcan0 up
psleep 40
status 7-if-up
timeout 10 "$CTL" --socket "$S/state/acequia.sock" rearm >> "$D/rig-commands.log" 2>&1
psleep 20
status 8-if-up-rearmed
kill -TERM $FWPID; wait $FWPID; echo "faults exit $?" > "$D/faults.rc"
kill -TERM $RIGPID; wait $RIGPID
echo "bench_can_vm: done"
