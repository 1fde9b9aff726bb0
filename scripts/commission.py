#!/usr/bin/env python3
"""The commissioning path of issue 9 on the Saint-Venant plant, as a script (docs/OPERATIONS.md,
"Commissioning on a hydraulic canal"; docs/RESULTS.md, "Gains designed from the model identified on
the Saint-Venant plant").

  identify  step test on the plant (id_steps_hydraulic.toml) -> acequia-identify -> identified/site.toml,
            checked on the +-1 cm small-signal record (id_check_hydraulic.toml); prints the timings
  design    acequia-design from identified/site.toml with identified/controller.toml -> identified/gains.toml
  cases     S1-S4 x flow 0.7/1.0/1.3 x GPC+GPI, GPC, PI on the Saint-Venant plant with a gains file, and
            the same design on its own identified linear model; prints the table, writes JSON (--json)
  check     `cases` with the identified gains, exit 1 if a target is missed (the ctest commission_targets)
  drift     the step test with 600/1200/2400 s holds, each identified: how the parameters move with the
            record length
  timing    wall time of the step-test simulation and of the identification (docs/BENCHMARKS.md)
  disturbance-sweep
            plain GPC's disturbance model ([gpc] disturbance_tau_s, disturbance_filter_tau_s) over a grid:
            S1-S3 x every flow with plain GPC, worst settling ratio and hunting cases per setting
            (docs/RESULTS.md, "The design")

Run from anywhere after a build (build/ of the checkout, or ACEQUIA_BUILD).
"""
import csv
import hashlib
import json
import os
import re
import subprocess
import sys
import time
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUILD = os.path.abspath(os.environ.get("ACEQUIA_BUILD", os.path.join(ROOT, "build")))
SIM = os.path.join(BUILD, "bin", "acequia-sim")
IDENT = os.path.join(BUILD, "bin", "acequia-identify")
DESIGN = os.path.join(BUILD, "bin", "acequia-design")
SITE = os.path.join(ROOT, "deploy", "sites", "pac-upc")
IDDIR = os.path.join(SITE, "identified")
HYD = os.path.join(SITE, "hydraulics.toml")
OUT = os.path.abspath(os.environ.get("ACEQUIA_COMMISSION_OUT", os.path.join(ROOT, "out", "commission")))
SCEN = ["s1_pool1_step", "s2_pool2_step", "s3_pool3_step", "s4_pool2_offtake"]
NAMES = {"s1_pool1_step": "S1", "s2_pool2_step": "S2", "s3_pool3_step": "S3", "s4_pool2_offtake": "S4"}
STEPPED = {"S1": 1, "S2": 2, "S3": 3}
FLOWS = ["0.7", "1.0", "1.3"]
LAWS = ["gpc-gpi", "gpc", "pi"]
GATES = "--gates 1:1,2,2,3 --gates 2:1,2,3 --gates 3:1,2,3".split()  # gate 2 twice on pool 1: G12', its slow recovery
RUN_S = 3600.0  # every case runs an hour: the last 30 min judge sustained oscillation
# Targets (issue 9) and the thresholds that define them here.
TAIL_S = 1800.0          # "sustained": over the last 30 min
MAX_LEVEL_STD_M = 0.0005  # a level still moving by more than 0.5 mm rms is oscillating
MAX_GATE_TRAVEL_M = 0.005  # a gate travelling more than 5 mm in 30 min (10 mm/h) is hunting
MAX_SETTLE_RATIO = 1.2   # 2 % settling on the plant / on the identified linear model, same design
MAX_OFFSET_M = 0.001     # S4: mean |level - setpoint| over the last 10 min, every pool
# Where `check` asserts the settling target (the rest is printed): every law in every case the canal
# can reach — S3 at 130 % flow cannot (the gates end on their travel limits short of +5 cm on pool 3,
# with every law and with the Eq. 10 gains too; gate 3 fully open cannot pass the spill 0.85 m needs,
# test SaintVenantPlant.PoolThreeAtPlusFiveCmIsOutOfReachAtOneThirtyPercentFlow; docs/RESULTS.md). Plain GPC meets it with its
# disturbance model ([gpc] disturbance_tau_s in identified/controller.toml); with the residual held
# constant it missed S1 at 100/130 % and S2 at 130 % flow.
UNREACHABLE = {("S3", "1.3")}
SETTLING_ASSERTED = {(n, f, law) for n in ("S1", "S2", "S3") for f in FLOWS for law in LAWS
                     if (n, f) not in UNREACHABLE}


def run(cmd, **kw):
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw).stdout


def read_trace(path):
    by = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            by.setdefault(r["controller"], []).append(r)
    return by


def scenario_copy(sc, duration_s=RUN_S):
    """The shipped scenario, run for an hour (its own site path made absolute)."""
    text = open(os.path.join(SITE, "scenarios", sc + ".toml")).read()
    text = text.replace('site = "../site.toml"', f'site = "{os.path.join(SITE, "site.toml")}"')
    text = re.sub(r"duration_s = [0-9.]+", f"duration_s = {duration_s:.0f}", text, count=1)
    os.makedirs(os.path.join(OUT, "scenarios"), exist_ok=True)
    path = os.path.join(OUT, "scenarios", sc + ".toml")
    with open(path, "w") as f:
        f.write(text)
    return path


def gate_limits(site):
    """Each gate's travel and rate, as the site file says (min_opening_m, max_opening_m, max_rate_m_s)."""
    with open(site, "rb") as f:
        s = tomllib.load(f)
    return [(g["min_opening_m"], g["max_opening_m"], g["max_rate_m_s"]) for g in s["gates"]]


def read_metrics(out):
    """acequia-sim's metrics.csv of a run: {(controller, pool): row}. The settling times are its own
    (on the fine-step levels), not derived again here."""
    with open(os.path.join(out, "metrics.csv"), newline="") as f:
        return {(r["controller"], int(r["pool"])): r for r in csv.DictReader(f)}


def judge(rows, name, metrics, law, limits):
    """One law's run: the numbers the targets are judged on (settling from acequia-sim's metrics, the
    gate limits from the site)."""
    t_end = float(rows[-1]["t_s"])
    tail = [r for r in rows if float(r["t_s"]) > t_end - TAIL_S]
    last10 = [r for r in rows if float(r["t_s"]) > t_end - 600.0]
    d = {"level_std_m": [], "gate_travel_m": [], "offset_m": [], "min_u": [], "max_u": [], "max_rate": []}
    for p in (1, 2, 3):
        e = [float(r[f"h{p}_m"]) - float(r[f"w{p}_m"]) for r in tail]
        m = sum(e) / len(e)
        d["level_std_m"].append((sum((x - m) ** 2 for x in e) / len(e)) ** 0.5)
        e10 = [float(r[f"h{p}_m"]) - float(r[f"w{p}_m"]) for r in last10]
        d["offset_m"].append(sum(e10) / len(e10))
    for g in (1, 2, 3):
        tp = [float(r[f"u{g}_pos_m"]) for r in tail]
        d["gate_travel_m"].append(sum(abs(b - a) for a, b in zip(tp, tp[1:])))
        pos = [float(r[f"u{g}_pos_m"]) for r in rows]
        d["min_u"].append(min(pos))
        d["max_u"].append(max(pos))
        d["max_rate"].append(max(abs(b - a) for a, b in zip(pos, pos[1:])))
    if name in STEPPED:
        v = metrics[(law, STEPPED[name])]["settling_2pct_s"]
        d["settle_s"] = float(v)  # "inf": never settled
    dt = float(rows[1]["t_s"]) - float(rows[0]["t_s"])
    d["oscillates"] = max(d["level_std_m"]) > MAX_LEVEL_STD_M or max(d["gate_travel_m"]) > MAX_GATE_TRAVEL_M
    d["limits_ok"] = all(d["min_u"][g] >= lo - 1e-9 and d["max_u"][g] <= hi + 1e-9 and d["max_rate"][g] <= rate * dt + 1e-6
                         for g, (lo, hi, rate) in enumerate(limits))
    d["at_limit"] = [g + 1 for g, (lo, hi, _) in enumerate(limits)
                     if d["max_u"][g] >= hi - 1e-6 or d["min_u"][g] <= lo + 1e-6]
    return d


def cases(site, gains, tag):
    """Every case with one design: the Saint-Venant plant at each flow and the design's own linear model."""
    res = {}
    limits = gate_limits(site)
    for sc in SCEN:
        path = scenario_copy(sc)
        name = NAMES[sc]
        out = os.path.join(OUT, tag, "linear", sc)
        run([SIM, "--scenario", path, "--site", site, "--gains", gains, "--plant", "linear", "--controller", "all",
             "--no-plot", "--out", out])
        tr, mt = read_trace(os.path.join(out, "trace.csv")), read_metrics(out)
        for law in LAWS:
            res[(name, "linear", law)] = judge(tr[law], name, mt, law, limits)
        for fs in FLOWS:
            out = os.path.join(OUT, tag, fs, sc)
            run([SIM, "--scenario", path, "--site", site, "--gains", gains, "--hydraulics", HYD, "--plant",
                 "saint-venant", "--flow-scale", fs, "--controller", "all", "--no-plot", "--out", out])
            tr, mt = read_trace(os.path.join(out, "trace.csv")), read_metrics(out)
            for law in LAWS:
                res[(name, fs, law)] = judge(tr[law], name, mt, law, limits)
    for (name, fs, law), d in res.items():
        if fs != "linear" and "settle_s" in d:
            ref = res[(name, "linear", law)]["settle_s"]
            d["settle_linear_s"] = ref
            d["settle_ratio"] = d["settle_s"] / ref if ref > 0 else float("inf")
    return res


def targets(d, name):
    """Missed targets of one case (empty: every target met)."""
    miss = []
    if d["oscillates"]:
        miss.append("sustained oscillation")
    if "settle_ratio" in d and d["settle_ratio"] > MAX_SETTLE_RATIO:
        miss.append("never settles" if d["settle_ratio"] == float("inf") else f"settling {d['settle_ratio']:.2f}x")
    if name == "S4" and max(abs(x) for x in d["offset_m"]) > MAX_OFFSET_M:
        miss.append("offset")
    if not d["limits_ok"]:
        miss.append("gate limits")
    return miss


def table(res):
    L = ["| scenario | flow | law | settle 2 % plant / linear model [s] | ratio | level std, last 30 min [mm] | "
         "gate travel, last 30 min [mm] | offset, last 10 min [mm] | limits | targets |", "|" + "---|" * 10]
    for sc in SCEN:
        name = NAMES[sc]
        for fs in FLOWS:
            for law in LAWS:
                d = res[(name, fs, law)]
                sec = lambda v: "not settled" if v == float("inf") else f"{v:.0f}"
                st = f"{sec(d['settle_s'])} / {sec(d['settle_linear_s'])}" if "settle_s" in d else ""
                ra = ("-" if d["settle_ratio"] == float("inf") else f"{d['settle_ratio']:.2f}") if "settle_ratio" in d else ""
                sd = " / ".join(f"{1000 * x:.2f}" for x in d["level_std_m"])
                gt = " / ".join(f"{1000 * x:.1f}" for x in d["gate_travel_m"])
                off = " / ".join(f"{1000 * x:+.2f}" for x in d["offset_m"])
                lim = ("yes" if d["limits_ok"] else "NO") + (
                    f" (gate {','.join(map(str, d['at_limit']))} at a limit)" if d["at_limit"] else "")
                miss = targets(d, name)
                L.append(f"| {name} | {fs} | {law} | {st} | {ra} | {sd} | {gt} | {off} | {lim} | "
                         f"{'met' if not miss else 'MISSED: ' + ', '.join(miss)} |")
    return "\n".join(L)


def identify(trace, out, check=None, extra=()):
    cmd = [IDENT, "--site", os.path.join(SITE, "site.toml"), "--trace", trace] + GATES + [
        "--min-snr", "3", "--out", out, "--report", out + ".report.txt"] + list(extra)
    if check:
        cmd += ["--check", check, "--min-r2", "0.99"]
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    return r, time.time() - t0


def step_test(scenario, out):
    t0 = time.time()
    run([SIM, "--scenario", scenario, "--controller", "gpc", "--no-plot", "--out", out])
    return time.time() - t0


def cmd_identify():
    """The shipped identified model: run from the repository root so the file's provenance is relative."""
    os.chdir(ROOT)
    rel = lambda p: os.path.relpath(p, ROOT)
    sim_s = step_test(rel(os.path.join(SITE, "scenarios", "id_steps_hydraulic.toml")), "out/id-sv")
    step_test(rel(os.path.join(SITE, "scenarios", "id_check_hydraulic.toml")), "out/id-check")
    os.makedirs(IDDIR, exist_ok=True)
    cmd = [IDENT, "--site", rel(os.path.join(SITE, "site.toml")), "--trace", "out/id-sv/trace.csv"] + GATES + [
        "--min-snr", "3", "--out", rel(os.path.join(IDDIR, "site.toml")), "--report",
        rel(os.path.join(IDDIR, "identification-report.txt")), "--check", "out/id-check/trace.csv", "--min-r2", "0.99"]
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    print(r.stdout[-3000:] + r.stderr)
    print(f"step test simulated in {sim_s:.2f} s, identified in {time.time() - t0:.2f} s (exit {r.returncode})")
    return r.returncode


def cmd_design():
    os.chdir(ROOT)
    rel = lambda p: os.path.relpath(p, ROOT)
    r = subprocess.run([DESIGN, "--site", rel(os.path.join(IDDIR, "site.toml")), "--controller",
                        rel(os.path.join(IDDIR, "controller.toml")), "--out", rel(os.path.join(IDDIR, "gains.toml"))],
                       capture_output=True, text=True)
    print(r.stdout + r.stderr)
    return r.returncode


def cmd_cases(gains=None, site=None, tag="identified", json_out=None):
    site = site or os.path.join(IDDIR, "site.toml")
    gains = gains or os.path.join(IDDIR, "gains.toml")
    res = cases(site, gains, tag)
    print(table(res))
    if json_out:
        with open(json_out, "w") as f:
            json.dump({"|".join(k): v for k, v in res.items()}, f, indent=1)
    return res


def cmd_check():
    """What the ctest commission_targets asserts with the shipped identified gains: no law oscillates
    (GPC+GPI, GPC and PI), every law holds the gate limits and S4 leaves no offset, in every case. The
    settling target (1.2x the identified linear model) is asserted for every law wherever the canal can
    reach the setpoint (SETTLING_ASSERTED); the unreachable case is printed (docs/RESULTS.md says by how
    much and why)."""
    res = cmd_cases()
    failed, noted = [], []
    for k, d in res.items():
        name, fs, law = k
        if fs == "linear":
            continue
        hard = []
        if d["oscillates"]:
            hard.append("sustained oscillation")
        if not d["limits_ok"]:
            hard.append("gate limits")
        if name == "S4" and max(abs(x) for x in d["offset_m"]) > MAX_OFFSET_M:
            hard.append("S4 offset")
        soft = [m for m in targets(d, name) if m not in ("sustained oscillation", "gate limits", "offset")]
        if (name, fs, law) in SETTLING_ASSERTED and soft:
            hard += soft
            soft = []
        if hard:
            failed.append((k, hard))
        if soft:
            noted.append((k, soft))
    for k, m in noted:
        print(f"missed, not asserted: {' '.join(k)}: {', '.join(m)}")
    for k, m in failed:
        print(f"FAILED {' '.join(k)}: {', '.join(m)}")
    n = sum(1 for k in res if k[1] != "linear")
    print(f"{n - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


def cmd_drift():
    """Identify from the step test with holds of 600, 1200 and 2400 s (same steps, same noise)."""
    text = open(os.path.join(SITE, "scenarios", "id_steps_hydraulic.toml")).read()
    text = text.replace('site = "../site.toml"', f'site = "{os.path.join(SITE, "site.toml")}"')
    rows = {}
    for hold in (600, 1200, 2400):
        t, ev = 300.0, []
        body = re.sub(r"t_s = ([0-9.]+)\n", lambda m: f"t_s = @{m.group(1)}@\n", text)
        # every event after t = 0 is at 300 + k * 1200 in the shipped file: rescale the holds
        body = re.sub(r"@([0-9.]+)@", lambda m: "0.0" if float(m.group(1)) == 0 else
                      f"{300 + (float(m.group(1)) - 300) / 1200 * hold:.1f}", body)
        body = re.sub(r"duration_s = [0-9.]+", f"duration_s = {300 + 12 * hold}", body, count=1)
        d = os.path.join(OUT, f"drift-{hold}")
        os.makedirs(d, exist_ok=True)
        path = os.path.join(d, "id.toml")
        open(path, "w").write(body)
        step_test(path, d)
        r, _ = identify(os.path.join(d, "trace.csv"), os.path.join(d, "model.toml"),
                        check=os.path.join(ROOT, "out", "id-check", "trace.csv"))
        rows[hold] = (r.returncode, r.stdout + r.stderr)
        print(f"== hold {hold} s (exit {r.returncode})")
        print("\n".join(l for l in (r.stdout + r.stderr).splitlines()
                        if re.match(r"\s+(G\d\d\s+\d|pool \d|- )", l) or "R^2" in l))
    return 0


def cmd_timing():
    d = os.path.join(OUT, "timing")
    sim_s = step_test(os.path.join(SITE, "scenarios", "id_steps_hydraulic.toml"), d)
    r, fit_s = identify(os.path.join(d, "trace.csv"), os.path.join(d, "model.toml"))
    m = re.search(r"fit time ([0-9.]+) s", r.stdout)
    print(f"step test (14700 s of canal, Saint-Venant plant, through the loop): {sim_s:.2f} s wall")
    print(f"acequia-identify (10 elements, 14701 samples): {fit_s:.2f} s wall, fit {m.group(1) if m else '?'} s")
    return r.returncode


def gains_with_disturbance(base, out, tau, tf):
    """`base` with plain GPC's disturbance model set to tau/tf on every pool, resealed. The two keys
    enter no gain matrix (the controller turns them into its predictor at start-up), so this is the
    file acequia-design writes for those settings, without the minute of PI search per setting."""
    text = open(base).read()
    body = text[:text.index("\n[checksum]\n") + 1]
    lines = [ln for ln in body.split("\n") if not ln.startswith(("disturbance_tau_s =", "disturbance_filter_tau_s ="))]
    at = next(i for i, ln in enumerate(lines) if ln.startswith("row_pool ="))
    if tau > 0:
        lines[at:at] = [f"disturbance_tau_s = [{tau:g}, {tau:g}, {tau:g}]",
                        f"disturbance_filter_tau_s = [{tf:g}, {tf:g}, {tf:g}]"]
    body = "\n".join(lines)
    with open(out, "w") as f:
        f.write(body + f'[checksum]\nsha256 = "{hashlib.sha256(body.encode()).hexdigest()}"\n')
    return out


def cmd_disturbance_sweep():
    from concurrent.futures import ThreadPoolExecutor
    site = os.path.join(IDDIR, "site.toml")
    d = os.path.join(OUT, "disturbance-sweep")
    os.makedirs(d, exist_ok=True)
    grid = [(0, 0)] + [(t, f) for t in (90, 120, 180, 240, 300, 600) for f in (0, 15, 20, 30, 40) if f < t]
    print("| disturbance_tau_s | filter | worst settling ratio (reachable S1-S3) | over 1.2x | hunting |")
    print("|---|---|---|---|---|")
    for tau, tf in grid:
        gains = gains_with_disturbance(os.path.join(IDDIR, "gains.toml"), os.path.join(d, f"g_{tau}_{tf}.toml"), tau, tf)
        jobs = []
        for sc in ("s1_pool1_step", "s2_pool2_step", "s3_pool3_step"):
            path = scenario_copy(sc)
            for fs in ["linear"] + FLOWS:
                out = os.path.join(d, f"{tau}_{tf}", fs, sc)
                cmd = [SIM, "--scenario", path, "--site", site, "--gains", gains, "--controller", "gpc", "--no-plot",
                       "--out", out]
                cmd += ["--plant", "linear"] if fs == "linear" else ["--hydraulics", HYD, "--plant", "saint-venant",
                                                                     "--flow-scale", fs]
                jobs.append((NAMES[sc], fs, out, cmd))
        with ThreadPoolExecutor(2) as ex:
            list(ex.map(lambda j: run(j[3]), jobs))
        limits = gate_limits(site)
        res = {(n, fs): judge(read_trace(os.path.join(out, "trace.csv"))["gpc"], n, read_metrics(out), "gpc", limits)
               for n, fs, out, _ in jobs}
        ratios, over, hunt = [], [], []
        for (n, fs), r in res.items():
            if fs == "linear":
                continue
            if r["oscillates"]:
                hunt.append(f"{n}@{fs}")
            if (n, fs) not in UNREACHABLE:
                q = r["settle_s"] / res[(n, "linear")]["settle_s"]
                ratios.append(q)
                if q > MAX_SETTLE_RATIO:
                    over.append(f"{n}@{fs} {q:.2f}")
        print(f"| {tau} | {tf} | {max(ratios):.2f} | {', '.join(over) or '-'} | {', '.join(hunt) or '-'} |")
    return 0


def main():
    what = sys.argv[1] if len(sys.argv) > 1 else "check"
    if what == "cases":
        args = dict(a.split("=", 1) for a in sys.argv[2:])
        cmd_cases(args.get("gains"), args.get("site"), args.get("tag", "identified"), args.get("json"))
        return 0
    return {"identify": cmd_identify, "design": cmd_design, "check": cmd_check, "drift": cmd_drift,
            "timing": cmd_timing, "disturbance-sweep": cmd_disturbance_sweep}[what]()


if __name__ == "__main__":
    sys.exit(main())
