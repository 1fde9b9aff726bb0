#!/bin/bash
# End-to-end check of tests/vm/vcan-vm: exit status, stdout/stderr kept apart, a CAN_RAW frame
# round trip on vcan0 (a small C program built here, and can-utils if installed), --share,
# --add, --env/--vcan, the timeout (124), signals, and no process left behind. Prints "N passed, M failed";
# exits non-zero on any failure. About 70 s (each check boots a VM).
set -u
VM=$(realpath "$(dirname "$0")/vcan-vm")
T=$(mktemp -d /tmp/vcan-vm-selftest.XXXXXX)
trap 'rm -rf "$T"' EXIT
export TMPDIR=$T/tmp  # the VM's run files (qemu's -initrd path) live here: see the leftover check
mkdir -p "$TMPDIR"
passed=0 failed=0
ok() { echo "PASS $*"; passed=$((passed + 1)); }
ko() { echo "FAIL $*"; failed=$((failed + 1)); }
result() { if [ $? = 0 ]; then ok "$1"; else ko "$1"; show; fi; }  # after a test: its verdict
# Every run with a timeout well inside ctest's 300 s for the whole script (a later --timeout wins): a VM
# that does not come back is then reported with its exit 124 and console tail, not killed by ctest
# silently (load attempt 7: one run hung after the guest had powered down, docs/SAFETY.md).
vm() { "$VM" --timeout "${VM_RUN_TIMEOUT_S:-90}" "$@" > "$T/out" 2> "$T/err"; rc=$?; }
show() { echo "  exit $rc; stdout: $(head -c 300 "$T/out" | tr -d '\000' | tr '\n' '|')"; echo "  stderr: $(tail -c 600 "$T/err" | tr '\n' '|')"; }

"$VM" --build-only || { echo "FAIL: building the VM image"; exit 1; }

# 1. exit status: the command's own, and 128+N for a signal
vm -- sh -c 'exit 7'
[ $rc = 7 ]
result "exit status 7 propagated"
vm -- sh -c 'kill -SEGV $$'
[ $rc = 139 ]
result "killed by SIGSEGV: exit 139"

# 2. stdout and stderr separate (also through /dev/stdout and /dev/stderr, which are reopened)
vm -- sh -c 'echo out1; echo err1 >&2; echo out2 > /dev/stdout; echo err2 > /dev/stderr; printf "\000\001\377" ; exit 0'
[ $rc = 0 ] && cmp -s "$T/out" <(printf 'out1\nout2\n\000\001\377') && [ "$(cat "$T/err")" = $'err1\nerr2' ]
result "stdout and stderr separate and exact"

# 3. a CAN_RAW round trip on vcan0: the program is copied in (not on a share)
cat > "$T/can_rt.c" <<'EOF'
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <stdio.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>
int main(int argc, char** argv) {
  const char* ifname = argc > 1 ? argv[1] : "vcan0";
  int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
  if (s < 0) { perror("socket(PF_CAN)"); return 1; }
  int one = 1;
  setsockopt(s, SOL_CAN_RAW, CAN_RAW_RECV_OWN_MSGS, &one, sizeof one);
  struct ifreq ifr;
  memset(&ifr, 0, sizeof ifr);
  strncpy(ifr.ifr_name, ifname, IFNAMSIZ - 1);
  if (ioctl(s, SIOCGIFINDEX, &ifr) < 0) { perror(ifname); return 1; }
  struct sockaddr_can addr = {.can_family = AF_CAN, .can_ifindex = ifr.ifr_ifindex};
  if (bind(s, (struct sockaddr*)&addr, sizeof addr) < 0) { perror("bind"); return 1; }
  struct can_frame tx = {.can_id = 0x123, .can_dlc = 4, .data = {0xde, 0xad, 0xbe, 0xef}}, rx;
  if (write(s, &tx, sizeof tx) != sizeof tx) { perror("write"); return 1; }
  if (read(s, &rx, sizeof rx) != sizeof rx) { perror("read"); return 1; }
  if (rx.can_id != tx.can_id || rx.can_dlc != 4 || memcmp(rx.data, tx.data, 4) != 0) {
    fprintf(stderr, "got %03X#%02X%02X%02X%02X\n", rx.can_id, rx.data[0], rx.data[1], rx.data[2], rx.data[3]);
    return 1;
  }
  printf("%s %03X#%02X%02X%02X%02X\n", ifname, rx.can_id, rx.data[0], rx.data[1], rx.data[2], rx.data[3]);
  return 0;
}
EOF
if gcc -O2 -o "$T/can_rt" "$T/can_rt.c"; then
  vm --vcan vcan0,vcan1 -- "$T/can_rt" vcan1
  [ $rc = 0 ] && grep -qx 'vcan1 123#DEADBEEF' "$T/out"
  result "CAN_RAW round trip on vcan1 (--vcan vcan0,vcan1)"
else
  ko "cannot compile the CAN test program"
fi
if command -v candump > /dev/null && command -v cansend > /dev/null; then
  vm -- sh -c 'candump -n1 -L vcan0 > /tmp/dump & sleep 0.5; cansend vcan0 1AB#0102; wait; cat /tmp/dump'
  [ $rc = 0 ] && grep -q 'vcan0 1AB#0102$' "$T/out"
  result "cansend -> candump on vcan0"
else
  echo "SKIP cansend/candump (can-utils not installed)"
fi

# 4. --share: the guest reads a host file and writes one the host sees; $PWD inside a share is kept
mkdir -p "$T/share/sub"
echo "from the host" > "$T/share/in.txt"
cd "$T/share/sub" && vm --share "$T/share" -- sh -c 'cat ../in.txt > ../out.txt; pwd >> ../out.txt; head -c 1000000 /dev/urandom > big; md5sum big'
cd - > /dev/null
[ $rc = 0 ] && [ "$(cat "$T/share/out.txt" 2>/dev/null)" = "from the host"$'\n'"$T/share/sub" ] && [ "$(cut -d' ' -f1 "$T/out")" = "$(md5sum < "$T/share/sub/big" | cut -d' ' -f1)" ]
result "--share: guest wrote into the host directory"

# 5. --add: a C++ program not on a share and not named in the command line (found through PATH)
mkdir -p "$T/bin"
printf '#include <iostream>\nint main() { std::cout << "hello from C++" << std::endl; }\n' > "$T/hello.cpp"
if g++ -O2 -o "$T/bin/hello" "$T/hello.cpp"; then
  vm --add "$T/bin/hello" --env "EXTRA=$T/bin" -- sh -c 'PATH=$PATH:$EXTRA hello'
  [ $rc = 0 ] && [ "$(cat "$T/out")" = "hello from C++" ]
  result "--add of a binary (and --env)"
  vm --env "EXTRA=$T/bin" -- sh -c 'PATH=$PATH:$EXTRA hello'
  [ $rc = 127 ]
  result "without --add the binary is absent (127)"
else
  ko "cannot compile the C++ test program"
fi

# 6. the timeout: 124, promptly, the output so far streamed, and no qemu left running
start=$(date +%s)
vm --timeout 25 -- sh -c 'echo started; sleep 100'
took=$(($(date +%s) - start))
[ $rc = 124 ] && [ $took -lt 45 ] && [ "$(cat "$T/out")" = started ]
result "--timeout 25 on 'sleep 100': exit 124 after ${took} s, output so far streamed"
sleep 0.5
[ -z "$(pgrep -f "$TMPDIR/" || true)" ]
result "no qemu left behind"
[ -z "$(ls -A "$TMPDIR")" ]
result "run files removed"

# 7. interrupted: SIGTERM gives 143; after a SIGKILL qemu and the timer die too (PR_SET_PDEATHSIG)
"$VM" --timeout 333 -- sleep 100 > /dev/null 2>&1 &
p=$!
sleep 6
kill -TERM $p
wait $p
rc=$?
sleep 0.5
[ $rc = 143 ] && [ -z "$(pgrep -f "$TMPDIR/")" ] && [ -z "$(pgrep -fx 'sleep 333')" ]
result "SIGTERM: exit 143, nothing left running"
"$VM" --timeout 333 -- sleep 100 > /dev/null 2>&1 &
p=$!
sleep 6
{ kill -KILL $p; wait $p; } 2> /dev/null
sleep 1
[ -z "$(pgrep -f "$TMPDIR/")" ] && [ -z "$(pgrep -fx 'sleep 333')" ]
result "SIGKILL: qemu and the timer gone too"
vm -- true
[ $rc = 0 ] && [ -z "$(ls -A "$TMPDIR")" ]
result "the next run removes the files a killed run left"

echo "$passed passed, $failed failed"
[ $failed = 0 ]
