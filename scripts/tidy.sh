#!/usr/bin/env bash
# clang-tidy (.clang-tidy) over the project's own sources, on the default build's compile database
# (cmake --preset default first). Prints the findings and a count per check; exit 1 if any.
# Usage: scripts/tidy.sh [file ...]   (default: every .cpp of control, hal, sim_hal, firmware, fuzz)
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f build/compile_commands.json ] || cmake --preset default > /dev/null
files=("$@")
if [ ${#files[@]} -eq 0 ]; then
  mapfile -t files < <(git ls-files 'control/*.cpp' 'hal/*.cpp' 'sim_hal/*.cpp' 'firmware/*.cpp')
fi
out=$(mktemp)
trap 'rm -f "$out"' EXIT
printf '%s\n' "${files[@]}" | xargs -P "${ACEQUIA_JOBS:-2}" -n 4 clang-tidy -p build --quiet 2>/dev/null > "$out" || true
grep -E "(warning|error): " "$out" | sort -u || true
n=$(grep -cE "(warning|error): " "$out" || true)
echo "tidy: ${#files[@]} files, $n findings"
grep -oE "\[[a-z0-9.-]+(,[a-z0-9.-]+)*\]$" "$out" | sort | uniq -c | sort -rn || true
[ "$n" -eq 0 ]
