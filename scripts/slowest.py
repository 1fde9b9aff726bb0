#!/usr/bin/env python3
"""The ten slowest tests of a run, from ctest's JUnit files (scripts/test.sh writes them to
build/test-results/<tier>.xml), with each tier's total. Exit 1 when no file has a test (a run that
did not happen is not a fast run).

Usage: scripts/slowest.py FILE.xml [FILE.xml ...] [--top N]"""
import os
import sys
import xml.etree.ElementTree as ET


def main(argv):
    top = 10
    files = []
    args = iter(argv)
    for a in args:
        if a == "--top":
            top = int(next(args))
        else:
            files.append(a)
    rows, tiers = [], {}
    for f in files:
        if not os.path.exists(f):
            print(f"slowest: {f}: no such file", file=sys.stderr)
            return 1
        tier = os.path.splitext(os.path.basename(f))[0]
        for case in ET.parse(f).getroot().iter("testcase"):
            t = float(case.get("time", "0"))
            failed = case.find("failure") is not None or case.get("status") == "fail"
            rows.append((t, case.get("name", "?"), tier, failed))
            n, s = tiers.get(tier, (0, 0.0))
            tiers[tier] = (n + 1, s + t)
    if not rows:
        print("slowest: no test results", file=sys.stderr)
        return 1
    print("test: per tier: " + ", ".join(f"{k} {n} tests {s:.0f} s" for k, (n, s) in tiers.items()))
    print(f"test: the {min(top, len(rows))} slowest:")
    for t, name, tier, failed in sorted(rows, reverse=True)[:top]:
        print(f"  {t:8.1f} s  {tier:8s} {name}{'  (FAILED)' if failed else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
