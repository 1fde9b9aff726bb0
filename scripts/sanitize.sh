#!/usr/bin/env bash
# Sanitizers and fuzzing (docs/SAFETY.md "Sanitizers and fuzzing"); scripts/test.sh runs it after the
# default build's tests. Three parts, each built only as far as its tests need:
#   1. ASan + UBSan (the fuzz preset: clang, every report fatal, libFuzzer coverage): the unit and
#      closed-loop test programs (every gtest binary but test_design, whose NLopt optimisations take
#      minutes at -O2 and would take half an hour here; and test_no_alloc, which replaces malloc).
#   2. The libFuzzer harnesses of fuzz/ in the same tree: each over its seed corpus, then each for
#      ACEQUIA_FUZZ_SECONDS (default 20) from it, in a scratch copy of the corpus.
#   3. ThreadSanitizer (the tsan preset): the concurrency tests -- the field HAL's I/O threads, the
#      supervision, and the firmware end to end and its SCADA server (python tests running the TSan
#      build of acequia).
# Usage: scripts/sanitize.sh [asan|fuzz|tsan ...]   (default: all three)
set -euo pipefail
cd "$(dirname "$0")/.."
parts=("$@")
[ ${#parts[@]} -eq 0 ] && parts=(asan fuzz tsan)
FUZZ_SECONDS=${ACEQUIA_FUZZ_SECONDS:-20}
JOBS=${ACEQUIA_JOBS:-2}

# Every report fails the run. halt_on_error: stop at the first report (UBSan's -fno-sanitize-recover=all
# makes its checks fatal too); detect_leaks: leaks count (LSan, on by default with ASan on Linux);
# no ASan/UBSan suppressions; TSan's file (tests/tsan.supp) has one entry, libfaketime, explained there.
export ASAN_OPTIONS="halt_on_error=1:abort_on_error=1:detect_leaks=1:detect_stack_use_after_return=1:strict_init_order=1:check_initialization_order=1"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1"
export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:suppressions=$PWD/tests/tsan.supp"
# libFuzzer's own child processes inherit the ASan options above (abort_on_error gives a core-less abort).

FUZZERS=(site box gains gains_body state schedule operator modbus modbus_reply modbus_respond can scada)
# test_identify (about 12 min under ASan at -O1: dense Eigen least squares) is left to a full run
# (ACEQUIA_ASAN_ALL=1) to keep CI inside its time; its parsers and I/O are covered by the others.
ASAN_TESTS=(test_reference test_lifecycle test_files test_closed_loop test_sim_hal test_chain test_supervision test_codec
            test_runtime test_profiles test_plant test_saint_venant test_field_hal test_modbus_reply)
[ "${ACEQUIA_ASAN_ALL:-0}" = "1" ] && ASAN_TESTS+=(test_identify test_real_conditions)
stamp() { date +%s; }
t_all=$(stamp)
took() { echo "sanitize: $1 took $(( $(stamp) - $2 )) s"; }

want() { local p; for p in "${parts[@]}"; do [ "$p" = "$1" ] && return 0; done; return 1; }

if want asan || want fuzz; then
  t=$(stamp)
  cmake --preset fuzz > /dev/null
  targets=()
  want asan && targets+=("${ASAN_TESTS[@]}")
  want fuzz && for f in "${FUZZERS[@]}"; do targets+=("fuzz_$f"); done
  cmake --build build-fuzz -j"$JOBS" --target "${targets[@]}"
  took "ASan+UBSan build (${#targets[@]} targets)" "$t"
fi

if want asan; then
  t=$(stamp)
  fail=0
  # Each test program whole, two at a time (one process each: ctest's one-process-per-test would spend
  # the time starting ASan processes). Output kept per program, shown on failure.
  mkdir -p build-fuzz/sanitize-logs
  printf '%s\n' "${ASAN_TESTS[@]}" | xargs -P "$JOBS" -I{} sh -c \
    's=$(date +%s); if build-fuzz/tests/{} > build-fuzz/sanitize-logs/{}.log 2>&1; then
       echo "asan: {} $(grep -o "\[  PASSED  \] [0-9]* tests" build-fuzz/sanitize-logs/{}.log) in $(( $(date +%s) - s )) s";
     else echo "asan: {} FAILED"; tail -60 build-fuzz/sanitize-logs/{}.log; exit 1; fi' || fail=1
  took "ASan+UBSan tests" "$t"
  [ $fail -eq 0 ] || { echo "sanitize: ASan+UBSan tests FAILED"; exit 1; }
fi

if want fuzz; then
  t=$(stamp)
  work=build-fuzz/fuzz-work
  rm -rf "$work" && mkdir -p "$work"
  for f in "${FUZZERS[@]}"; do
    bin=build-fuzz/fuzz/fuzz_$f
    # The seeds (and every reproducer kept there) must pass as they are ...
    "$bin" -runs=0 fuzz/corpus/"$f" > "$work/$f.seeds.log" 2>&1 ||
      { echo "fuzz: $f FAILED on its corpus"; tail -40 "$work/$f.seeds.log"; exit 1; }
    # ... and a short run from them must find nothing. New inputs go to a scratch copy, not the repository.
    cp -r fuzz/corpus/"$f" "$work/$f.corpus"
    if ! "$bin" -max_total_time="$FUZZ_SECONDS" -timeout=10 -rss_limit_mb=2048 -artifact_prefix="$work/$f-" \
        -print_final_stats=1 "$work/$f.corpus" > "$work/$f.log" 2>&1; then
      echo "fuzz: $f FAILED"; grep -A30 "ERROR\|==ERROR\|runtime error\|deadly signal" "$work/$f.log" | head -60
      ls "$work/$f-"* 2>/dev/null; exit 1
    fi
    echo "fuzz: $f $(grep -o 'stat::number_of_executed_units: *[0-9]*' "$work/$f.log" | grep -o '[0-9]*$') runs," \
         "$(grep -E '^#[0-9]+.*cov:' "$work/$f.log" | tail -1 | grep -oE 'cov: [0-9]+ ft: [0-9]+')"
  done
  took "fuzzing (${#FUZZERS[@]} harnesses x ${FUZZ_SECONDS} s)" "$t"
fi

if want tsan; then
  t=$(stamp)
  cmake --preset tsan > /dev/null
  cmake --build build-tsan -j"$JOBS" --target test_field_hal test_modbus_reply test_supervision acequia acequia-sitl acequiactl
  took "TSan build" "$t"
  t=$(stamp)
  for b in test_field_hal test_modbus_reply test_supervision; do
    build-tsan/tests/$b > build-tsan/$b.log 2>&1 || { echo "tsan: $b FAILED"; tail -80 build-tsan/$b.log; exit 1; }
    echo "tsan: $b $(grep -o '\[  PASSED  \] [0-9]* tests' build-tsan/$b.log)"
  done
  # The firmware end to end, its SCADA server and its operator socket (concurrent clients), on the TSan
  # build of acequia and acequiactl (the python tests take the binaries from ACEQUIA_BIN).
  for py in firmware_test scada_test operator_socket_test; do
    ACEQUIA_BIN="$PWD/build-tsan/bin" ACEQUIA_SRC="$PWD" ACEQUIA_SANITIZER=tsan \
      /usr/bin/python3 tests/$py.py > build-tsan/$py.log 2>&1 ||
      { echo "tsan: $py FAILED"; tail -80 build-tsan/$py.log; exit 1; }
    echo "tsan: $py passed ($(tail -1 build-tsan/$py.log))"
  done
  took "TSan tests" "$t"
fi
took "sanitize (${parts[*]})" "$t_all"
