#!/usr/bin/env bash
# Install every Debian package acequia needs to build, test and run (idempotent; run as root on Debian 12).
set -euo pipefail
PKGS=(
  build-essential cmake ninja-build pkg-config git
  libeigen3-dev libspdlog-dev libfmt-dev libmodbus-dev libtomlplusplus-dev libcli11-dev
  libsystemd-dev libmd-dev libnlopt-cxx-dev libnlopt-dev
  libgtest-dev libgmock-dev libbenchmark-dev
  gnuplot-nox clang-format faketime
  clang libclang-rt-14-dev llvm clang-tidy rt-tests python3 help2man
  mbpoll python3-pymodbus python3-serial python3-serial-asyncio can-utils socat
  qemu-system-x86 busybox-static lintian systemd
)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
# linux-image-amd64 is only needed by the vcan VM (tests/vm/vcan-vm); install it without an initrd.
if ! dpkg-query -W -f='${Status}' linux-image-amd64 2>/dev/null | grep -q 'install ok installed'; then
  missing+=(linux-image-amd64)
fi
if [ ${#missing[@]} -eq 0 ]; then
  echo "setup: all ${#PKGS[@]} packages already installed"
  exit 0
fi
run() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo -E "$@"; fi; }
# apt's own output (pages of it) goes to a log; on failure its end is shown.
LOG=${TMPDIR:-/tmp}/acequia-setup.log
echo "setup: installing ${#missing[@]} packages: ${missing[*]} (apt log: $LOG)"
export DEBIAN_FRONTEND=noninteractive INITRD=No
run apt-get update -qq > "$LOG" 2>&1 || echo "setup: apt-get update failed; trying with the cached lists"
if ! run apt-get install -y -qq --no-install-recommends "${missing[@]}" >> "$LOG" 2>&1; then
  echo "setup: apt-get install failed; the end of $LOG:" >&2
  tail -n 30 "$LOG" >&2
  exit 1
fi
echo "setup: done"
