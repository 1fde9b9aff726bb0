#!/usr/bin/env python3
"""The firmware's telemetry (telemetry.csv: tick,t_s,...,h{p}_m,...,u{g}_pos_m,...) as a step-test trace
in acequia-sim's format (controller,t_s,h{p}_m,w{p}_m,u{g}_cmd_m,u{g}_pos_m,d{p}_est_m_s,mode{p}), for
acequia-identify: a step test run on the canal by hand (gates in MANUAL through acequiactl).

  telemetry_to_trace.py TELEMETRY.csv [MORE.csv ...] --out TRACE.csv [--from T0] [--to T1]

Rows are taken in file order (give rotated files oldest first: telemetry.csv.2 telemetry.csv.1
telemetry.csv); t_s is re-based to the first row kept; d{p}_est_m_s is not in the telemetry and is 0."""
import argparse
import csv
import re

ap = argparse.ArgumentParser()
ap.add_argument("files", nargs="+")
ap.add_argument("--out", required=True)
ap.add_argument("--from", dest="t0", type=float, default=None)
ap.add_argument("--to", dest="t1", type=float, default=None)
a = ap.parse_args()
rows = []
for path in a.files:
    with open(path, newline="") as f:
        rows += list(csv.DictReader(f))
if not rows:
    raise SystemExit("telemetry_to_trace: no rows")
keys = rows[0].keys()
np_ = max(int(m.group(1)) for k in keys for m in [re.match(r"h(\d+)_m$", k)] if m)
ng = max(int(m.group(1)) for k in keys for m in [re.match(r"u(\d+)_pos_m$", k)] if m)
rows = [r for r in rows if (a.t0 is None or float(r["t_s"]) >= a.t0) and (a.t1 is None or float(r["t_s"]) <= a.t1)]
t_first = float(rows[0]["t_s"])
with open(a.out, "w") as f:
    cols = ["controller", "t_s"]
    for k in range(1, max(np_, ng) + 1):
        if k <= np_:
            cols += [f"h{k}_m", f"w{k}_m"]
        if k <= ng:
            cols += [f"u{k}_cmd_m", f"u{k}_pos_m"]
        if k <= np_:
            cols.append(f"d{k}_est_m_s")
        if k <= ng:
            cols.append(f"mode{k}")
    f.write(",".join(cols) + "\n")
    for r in rows:
        out = {"controller": "field", "t_s": f"{float(r['t_s']) - t_first:.3f}"}
        for k in range(1, max(np_, ng) + 1):
            if k <= np_:
                out.update({f"h{k}_m": r[f"h{k}_m"], f"w{k}_m": r[f"w{k}_m"], f"d{k}_est_m_s": "0"})
            if k <= ng:
                out.update({f"u{k}_cmd_m": r[f"u{k}_cmd_m"], f"u{k}_pos_m": r[f"u{k}_pos_m"], f"mode{k}": r[f"mode{k}"]})
        f.write(",".join(out[c] for c in cols) + "\n")
print(f"telemetry_to_trace: {len(rows)} rows, {np_} pools, {ng} gates -> {a.out}")
