#!/usr/bin/env bash
# clang-tidy (.clang-tidy) over the project's own sources and tests, on the default build's compile
# database (cmake --preset default first). Prints the findings and a count per check. Fails (exit 1)
# on any finding, and also when clang-tidy is missing, crashes or cannot compile a file: a check that
# did not run never reports "0 findings".
# Usage: scripts/tidy.sh [file ...]   (default: every .cpp of control, hal, sim_hal, formats, firmware, tools, rig, tests)
set -euo pipefail
cd "$(dirname "$0")/.."
TIDY=${CLANG_TIDY:-clang-tidy}
if ! command -v "$TIDY" > /dev/null; then
  echo "tidy: $TIDY not found (scripts/setup.sh installs clang-tidy)" >&2
  exit 1
fi
[ -f build/compile_commands.json ] || cmake --preset default > /dev/null
files=("$@")
if [ ${#files[@]} -eq 0 ]; then
  mapfile -t files < <(git ls-files 'control/*.cpp' 'hal/*.cpp' 'sim_hal/*.cpp' 'formats/*.cpp' 'firmware/*.cpp' 'tools/*.cpp' 'rig/*.cpp' 'tests/*.cpp')
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# One clang-tidy per file, two at a time; each leaves its output and its exit status.
export TIDY work
printf '%s\n' "${files[@]}" | xargs -P "${ACEQUIA_JOBS:-2}" -I{} sh -c '
  f="$1"; key=$(printf "%s" "$f" | tr "/" "_")
  "$TIDY" -p build --quiet "$f" > "$work/$key.out" 2> "$work/$key.err"
  echo $? > "$work/$key.rc"' _ {}
failed=0
for f in "${files[@]}"; do
  key=$(printf "%s" "$f" | tr "/" "_")
  rc=$(cat "$work/$key.rc" 2> /dev/null || echo missing)
  if [ "$rc" != "0" ]; then
    # clang-tidy exits non-zero when it could not analyse the file (compile errors, a crash).
    echo "tidy: clang-tidy failed on $f (exit $rc):" >&2
    grep -v "warnings generated" "$work/$key.err" | tail -n 20 >&2 || true
    grep -E "error: " "$work/$key.out" | head -n 5 >&2 || true
    failed=$((failed + 1))
  fi
done
cat "$work"/*.out > "$work/all" 2> /dev/null || true
grep -E "(warning|error): " "$work/all" | sort -u || true
n=$(grep -E "(warning|error): " "$work/all" | sort -u | grep -c . || true)
echo "tidy: ${#files[@]} files, $n findings, $failed files not analysed"
grep -oE "\[[a-z0-9.-]+(,[a-z0-9.-]+)*\]$" "$work/all" | sort | uniq -c | sort -rn || true
[ "$n" -eq 0 ] && [ "$failed" -eq 0 ]
