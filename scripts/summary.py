#!/usr/bin/env python3
"""Print (or, with --markdown, write as a Markdown table) the metrics.csv files of acequia-sim runs."""
import csv
import sys


def rows(paths):
    for p in paths:
        with open(p, newline="") as f:
            yield from csv.DictReader(f)


def main(argv):
    md = "--markdown" in argv
    paths = [a for a in argv if not a.startswith("--")]
    cols = ["scenario", "controller", "pool", "settling_2pct_s", "settling_5pct_s", "overshoot_pct",
            "max_abs_dev_m", "max_abs_du_m", "max_abs_u_m"]
    heads = ["scenario", "controller", "pool", "settle 2% [s]", "settle 5% [s]", "overshoot [%]",
             "max dev [m]", "max du [m]", "max u [m]"]

    def fmt(c, v):
        if v == "":
            return ""
        if c in ("settling_2pct_s", "settling_5pct_s"):
            return v if v == "inf" else f"{float(v):.0f}"
        if c == "overshoot_pct":
            return f"{float(v):.1f}"
        if c.endswith("_m"):
            return f"{float(v):.4f}"
        return v

    table = [[fmt(c, r[c]) for c in cols] for r in rows(paths)]
    if md:
        print("| " + " | ".join(heads) + " |")
        print("|" + "---|" * len(heads))
        for t in table:
            print("| " + " | ".join(t) + " |")
    else:
        w = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(heads)]
        print("  ".join(h.rjust(w[i]) for i, h in enumerate(heads)))
        for t in table:
            print("  ".join(v.rjust(w[i]) for i, v in enumerate(t)))


if __name__ == "__main__":
    main(sys.argv[1:])
