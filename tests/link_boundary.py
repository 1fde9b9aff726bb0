#!/usr/bin/env python3
"""The deployed firmware links only what it runs: no offline designer, no optimiser library, no
identification, no virtual-time scenario runner, no simulator (no simulated canal, no plant, no
scenario or hydraulics reader: those are acequia-sitl's), no libcrypto (docs/ARCHITECTURE.md, "Parts
and dependencies"). Checks one binary; used on the build tree's acequia (symbols) and, from
package_test.py, on the installed (stripped) one (libraries and strings).

usage: link_boundary.py BINARY"""
import re
import subprocess
import sys

# Shared libraries the deployed controller must not load.
FORBIDDEN_LIBS = ["libnlopt", "libcrypto", "libssl", "libgtest", "libbenchmark"]
# Functions of the offline side (demangled names), checked when the binary has a symbol table.
FORBIDDEN_SYMBOLS = [
    r"acequia::control::design\(",
    r"acequia::control::build_gpc_problem",
    r"acequia::control::tune_pi_itse",
    r"acequia::control::build_ts_model",
    r"acequia::formats::load_design_settings",
    r"acequia::control::identify",
    r"acequia::sim::run_scenario",
    # the simulator: acequia-sitl carries it, the field binary must not
    r"acequia::sim_hal::SimCanal",
    r"acequia::sim_hal::SaintVenant",
    r"acequia::sim_hal::LinearPlant",
    r"acequia::formats::load_scenario",
    r"acequia::formats::load_hydraulics",
    r"acequia::formats::make_sim_canal",
    r"acequia::sitl::",
    r"nlopt",
]
# Text only the offline code contains; survives stripping.
FORBIDDEN_STRINGS = [
    b"GPC Hessian is not positive definite",
    b"design too large: {} rows",
    b"does not respond to any gate within",
    b"the pool runs dry",  # the Saint-Venant plant
    b"unknown event kind",  # the scenario reader
]


def main():
    if len(sys.argv) != 2:
        print(__doc__)
        return 2
    binary = sys.argv[1]
    failures = []
    libs = subprocess.run(["ldd", binary], capture_output=True, text=True, check=True).stdout
    for lib in FORBIDDEN_LIBS:
        if lib in libs:
            failures.append(f"links {lib}: " + next(l.strip() for l in libs.splitlines() if lib in l))
    syms = subprocess.run(["nm", "-C", binary], capture_output=True, text=True).stdout
    if syms.strip():
        for pat in FORBIDDEN_SYMBOLS:
            hits = [l for l in syms.splitlines() if re.search(pat, l)]
            if hits:
                failures.append(f"contains {pat!r}: {hits[0].strip()}")
        checked = "symbols, "
    else:
        checked = "(stripped: no symbols) "
    data = open(binary, "rb").read()
    for s in FORBIDDEN_STRINGS:
        if s in data:
            failures.append(f"contains the offline tools' text {s.decode()!r}")
    if failures:
        print(f"link_boundary: {binary} links what it does not run:")
        for f in failures:
            print("  " + f)
        return 1
    print(f"link_boundary: {binary}: libraries, {checked}strings clean "
          f"({len(libs.splitlines())} libraries: {' '.join(l.split()[0] for l in libs.splitlines())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
