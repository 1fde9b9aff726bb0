#!/usr/bin/env bash
# One command to build and run every test, in tiers (ctest labels; docs/ARCHITECTURE.md, "Tests"):
#   unit     pure functions and single parts (parsers, codecs, the law, the supervisor, fake buses)
#   sim      closed loop in virtual time (linear and Saint-Venant canal, identification, soak)
#   process  the programs as processes: firmware end to end, operator socket, SCADA, crash and
#            restart, the package, the bench (firmware and rig over Modbus)
#   vm       SocketCAN inside the project's qemu VM (vcan)
# then clang-tidy over the sources and tests (scripts/tidy.sh: fails on any finding or on a
# clang-tidy that did not run), then
#   sanitizer  ASan+UBSan and TSan builds of the tests (scripts/sanitize.sh asan, tsan)
#   fuzz       every libFuzzer harness over its corpus and for ACEQUIA_FUZZ_SECONDS (sanitize.sh fuzz)
#
#   scripts/test.sh           everything (what CI runs: .ci/run)
#   scripts/test.sh --quick   build, then the unit and sim tiers only: a few minutes, for a change
#
# Every run writes each test's duration to build/test-results/<tier>.xml (JUnit, from ctest) and
# prints the ten slowest at the end. ACEQUIA_NO_SANITIZE=1 skips the sanitizer part, ACEQUIA_NO_TIDY=1
# the clang-tidy part.
set -euo pipefail
cd "$(dirname "$0")/.."
quick=0
for a in "$@"; do
  case "$a" in
    --quick) quick=1 ;;
    -h | --help)
      sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
      exit 0
      ;;
    *)
      echo "test.sh: unknown argument '$a' (--quick, --help)" >&2
      exit 2
      ;;
  esac
done
if [ "$(id -u)" -eq 0 ]; then bash scripts/setup.sh; else sudo bash scripts/setup.sh; fi
bash scripts/build.sh
RESULTS=build/test-results
rm -rf "$RESULTS"
mkdir -p "$RESULTS"
t0=$(date +%s)
status=0
run_tier() {  # tier label, ctest options...
  local tier=$1
  shift
  echo "test: ctest --preset default -L '^$tier\$' (JUnit: $RESULTS/$tier.xml)"
  ctest --preset default -L "^$tier\$" --output-junit "$PWD/$RESULTS/$tier.xml" "$@" || status=1
}
if [ "$quick" -eq 1 ]; then
  run_tier unit
  run_tier sim
else
  run_tier unit
  run_tier sim
  run_tier process
  run_tier vm
  # Every test belongs to exactly one tier: a test without one would never run.
  tiers='^(unit|sim|process|vm|sanitizer|fuzz)$'
  untiered=$(ctest --preset default -N -LE "$tiers" | grep -cE "^ +Test +#" || true)
  if [ "$untiered" -ne 0 ]; then
    echo "test: $untiered tests carry no tier label:" >&2
    ctest --preset default -N -LE "$tiers" | grep -E "^ +Test +#" >&2
    status=1
  fi
fi
echo "test: ctest took $(($(date +%s) - t0)) s"
if [ "$quick" -eq 1 ] || [ "$status" -ne 0 ]; then
  python3 scripts/slowest.py "$RESULTS"/*.xml || status=1
  [ "$status" -eq 0 ] || { echo "test: FAILED" >&2; exit 1; }
  exit 0
fi
if [ "${ACEQUIA_NO_TIDY:-0}" != "1" ]; then
  echo "test: clang-tidy (scripts/tidy.sh)"
  bash scripts/tidy.sh || status=1
fi
if [ "${ACEQUIA_NO_SANITIZE:-0}" != "1" ]; then
  t1=$(date +%s)
  run_tier sanitizer --output-on-failure
  run_tier fuzz --output-on-failure
  echo "test: sanitizer and fuzz tiers took $(($(date +%s) - t1)) s"
fi
python3 scripts/slowest.py "$RESULTS"/*.xml || status=1
[ "$status" -eq 0 ] || { echo "test: FAILED" >&2; exit 1; }
