#!/usr/bin/env python3
"""Regenerate docs/RESULTS.md: every shipped scenario, both shipped designs, every controller, on the
linear Eq. 10 plant; then S1-S4 with the shipped gains on the Saint-Venant plant at 70, 100 and 130 %
of the nominal operating flow, with open-loop step read-offs of that plant at each flow.

Run from the repository root after a build:  python3 scripts/results.py
(acequia-sim does the work; this script only runs it and lays out the tables and plots).
"""
import csv
import os
import re
import tomllib
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIM = os.path.join(ROOT, "build", "bin", "acequia-sim")
SITE = os.path.join(ROOT, "deploy", "sites", "pac-upc")
OUT = os.path.join(ROOT, "out", "results")
IMG = os.path.join(ROOT, "docs", "results")
PROSE = os.path.join(IMG, "prose")


def prose(name):
    """A hand-written reading of the tables (docs/results/prose/NAME.md), inserted as it is between
    markers: the tables come from the runs, the prose from an engineer; tests/results_prose.py checks
    that every number the prose quotes is one the tables beside it hold."""
    with open(os.path.join(PROSE, name + ".md")) as f:
        return f"<!-- BEGIN prose {name} (docs/results/prose/{name}.md) -->\n{f.read()}<!-- END prose {name} -->\n"


def reinsert_prose():
    """--prose-only: put the prose files into docs/RESULTS.md between their markers, tables untouched."""
    path = os.path.join(ROOT, "docs", "RESULTS.md")
    text = open(path).read()
    for f in sorted(os.listdir(PROSE)):
        name = f[:-3]
        begin, end = f"<!-- BEGIN prose {name} ", f"<!-- END prose {name} -->\n"
        if begin not in text or end not in text:
            sys.exit(f"docs/RESULTS.md has no markers for prose '{name}': regenerate the page (python3 scripts/results.py)")
        a, b = text.index(begin), text.index(end) + len(end)
        text = text[:a] + prose(name) + text[b:]
    with open(path, "w") as out:
        out.write(text)
    print("put docs/results/prose/*.md into docs/RESULTS.md")
SCEN = ["s1_pool1_step", "s2_pool2_step", "s3_pool3_step", "s4_pool2_offtake",
        "s5_1_pool1_step_mismatch", "s5_2_pool2_step_mismatch", "s5_3_pool3_step_mismatch",
        "s5_4_pool2_offtake_mismatch"]
DESIGNS = [("tuned", "gains.toml"), ("paper", "gains-paper.toml")]
STEPPED = {"S1": 1, "S2": 2, "S3": 3, "S5-1": 1, "S5-2": 2, "S5-3": 3}


def run(design, gains, sc):
    out = os.path.join(OUT, design, sc)
    subprocess.run([SIM, "--scenario", os.path.join(SITE, "scenarios", sc + ".toml"), "--gains",
                    os.path.join(SITE, gains), "--controller", "all", "--out", out],
                   check=True, stdout=subprocess.DEVNULL)
    with open(os.path.join(out, "metrics.csv"), newline="") as f:
        metrics = list(csv.DictReader(f))
    # End offset: mean |level - setpoint| over the last 5 min, per controller and pool.
    end = {}
    with open(os.path.join(out, "trace.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    t_end = max(float(r["t_s"]) for r in rows)
    for r in rows:
        if float(r["t_s"]) < t_end - 300:
            continue
        for p in (1, 2, 3):
            k = (r["controller"], p)
            s, n = end.get(k, (0.0, 0))
            end[k] = (s + abs(float(r[f"h{p}_m"]) - float(r[f"w{p}_m"])), n + 1)
    end = {k: s / n for k, (s, n) in end.items()}
    os.makedirs(os.path.join(IMG, design), exist_ok=True)
    shutil.copy(os.path.join(out, "plot.png"), os.path.join(IMG, design, sc + ".png"))
    return metrics, end


FINDINGS = prose("linear")


# ---- The Saint-Venant plant -------------------------------------------------------------------
HYD_SCEN = SCEN[:4]
FLOWS = ["0.7", "1.0", "1.3"]
LAWS = ["gpc-gpi", "gpc", "pi"]
HYD_IMG = os.path.join(IMG, "hydraulic")


def site_gate_limits():
    """Each gate's (min_opening_m, max_opening_m, max_rate_m_s) as the shipped site file says."""
    with open(os.path.join(SITE, "site.toml"), "rb") as f:
        return [(g["min_opening_m"], g["max_opening_m"], g["max_rate_m_s"]) for g in tomllib.load(f)["gates"]]


def sim(args, out):
    r = subprocess.run([SIM] + args + ["--out", out, "--no-plot"], check=True, capture_output=True, text=True)
    return r.stdout


def read_trace(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    by = {}
    for r in rows:
        by.setdefault(r["controller"], []).append(r)
    return by


def run_hyd(sc, fs):
    """S1-S4 on the Saint-Venant plant at one flow: per controller the step metrics, the state of the
    last 10 min (mean offset, level and gate swings) and whether the gates kept to their limits."""
    out = os.path.join(OUT, "hydraulic", fs, sc)
    log = sim(["--scenario", os.path.join(SITE, "scenarios", sc + ".toml"), "--plant", "saint-venant",
               "--flow-scale", fs, "--controller", "all"], out)
    plant = re.search(r"plant: (.*)", log).group(1)
    with open(os.path.join(out, "metrics.csv"), newline="") as f:
        metrics = list(csv.DictReader(f))
    trace = read_trace(os.path.join(out, "trace.csv"))
    res = {}
    for law in LAWS:
        rows = trace[law]
        t_end = float(rows[-1]["t_s"])
        tail = [r for r in rows if float(r["t_s"]) >= t_end - 600]
        d = {"plant": plant, "pools": {}, "gates": {}}
        for p in (1, 2, 3):
            e = [float(r[f"h{p}_m"]) - float(r[f"w{p}_m"]) for r in tail]
            m = [x for x in metrics if x["controller"] == law and x["pool"] == str(p)][0]
            d["pools"][p] = {"offset": sum(e) / len(e), "swing": max(e) - min(e), "m": m}
        ok = True
        for g, (gate_min, gate_max, gate_rate) in enumerate(site_gate_limits(), start=1):
            pos = [float(r[f"u{g}_pos_m"]) for r in rows]
            speed = max(abs(b - a) for a, b in zip(pos, pos[1:]))  # per 1 s sensor period
            at_limit = any(x >= gate_max - 1e-9 or x <= gate_min + 1e-9 for x in pos)
            ok = ok and speed <= gate_rate + 1e-9 and min(pos) >= gate_min - 1e-12 and max(pos) <= gate_max + 1e-12
            tp = [float(r[f"u{g}_pos_m"]) for r in tail]
            d["gates"][g] = {"swing": max(tp) - min(tp), "at_limit": at_limit, "min": min(pos), "max": max(pos)}
        d["limits_ok"] = ok
        swing = max(v["swing"] for v in d["pools"].values())
        off = max(abs(v["offset"]) for v in d["pools"].values())
        d["outcome"] = ("limit cycle" if swing > 0.002 else "steady offset" if off > 0.002 else "settles")
        res[law] = d
    return res


def openings_at(fs):
    """The plant's operating openings at a flow (from acequia-sim's plant line)."""
    log = sim(["--scenario", os.path.join(SITE, "scenarios", "s1_pool1_step.toml"), "--plant", "saint-venant",
               "--flow-scale", fs, "--controller", "gpc"], os.path.join(OUT, "hydraulic", "probe"))
    m = re.search(r"openings ([0-9.]+)/([0-9.]+)/([0-9.]+) m", log)
    return [float(m.group(i)) for i in (1, 2, 3)]


def open_loop(fs):
    """id_steps.toml moved to the plant's own operating openings at this flow, noise-free: level change
    per metre of opening of every pool for every gate step, 60 s and 1200 s after the step, and the time
    to half the final change."""
    op = openings_at(fs)
    text = open(os.path.join(SITE, "scenarios", "id_steps.toml")).read()
    text = text.replace('site = "../site.toml"', f'site = "{os.path.join(SITE, "site.toml")}"')
    text = text.replace("noise_std_m = 0.001", "noise_std_m = 0.0")
    text = re.sub(r"gate = (\d)\nvalue = ([0-9.]+)",
                  lambda m: f"gate = {m.group(1)}\nvalue = {op[int(m.group(1)) - 1] + float(m.group(2)) - 0.30:.6f}",
                  text)
    os.makedirs(os.path.join(OUT, "hydraulic"), exist_ok=True)
    path = os.path.join(OUT, "hydraulic", f"id_steps_{fs}.toml")
    with open(path, "w") as f:
        f.write(text)
    out = os.path.join(OUT, "hydraulic", f"id_{fs}")
    sim(["--scenario", path, "--plant", "saint-venant", "--flow-scale", fs, "--controller", "gpc"], out)
    rows = read_trace(os.path.join(out, "trace.csv"))["gpc"]
    h = lambda t, p: float(rows[t][f"h{p}_m"])
    res = {}
    for g, t0, du in ((1, 300, 0.02), (2, 2700, 0.02), (3, 5100, 0.05)):
        for p in (1, 2, 3):
            r = [(h(t0 + k, p) - h(t0 - 1, p)) / du for k in range(1200)]
            half = next(k for k, x in enumerate(r) if abs(x) >= 0.5 * abs(r[-1])) if r[-1] != 0 else None
            res[(g, p)] = (r[60], r[-1], half)
    return op, res


def hyd_plot(sc, title, name):
    """Linear vs Saint-Venant plant at the nominal flow: levels and gate openings per pool."""
    lin = os.path.join(OUT, "tuned", sc, "trace.csv")
    hyd = os.path.join(OUT, "hydraulic", "1.0", sc, "trace.csv")
    with open(lin) as f:
        cols = f.readline().strip().split(",")
    col = lambda n: cols.index(n) + 1
    os.makedirs(HYD_IMG, exist_ok=True)
    L = ["set terminal pngcairo size 1400,900 font 'sans,10'", f"set output '{os.path.join(HYD_IMG, name)}'",
         "set datafile separator ','", "set key top right", "set grid",
         f"set multiplot layout 3,2 title '{title}'"]
    curves = [(lin, "gpc-gpi", "black", "linear gpc-gpi", "dt 2"), (hyd, "gpc-gpi", "#1f4fd8", "saint-venant gpc-gpi", ""),
              (hyd, "gpc", "#2ca02c", "saint-venant gpc", ""), (hyd, "pi", "#d62728", "saint-venant pi", "")]
    for p in (1, 2, 3):
        for what, c, lab in ((f"h{p}_m", col(f"h{p}_m"), f"level {p} [m]"), (f"u{p}_pos_m", col(f"u{p}_pos_m"), f"gate {p} opening [m]")):
            L.append(f"set xlabel 't [min]'\nset ylabel '{lab}'")
            parts = [f"'{f}' using ($2/60):(strcol(1) eq '{law}' ? ${c} : 1/0) with lines lw 1.3 {dt} lc rgb '{colr}' "
                     f"title '{t}'" for f, law, colr, t, dt in curves]
            if what.startswith("h"):
                parts.append(f"'{lin}' using ($2/60):(strcol(1) eq 'gpc-gpi' ? ${col(f'w{p}_m')} : 1/0) with lines dt 3 "
                             f"lc rgb 'gray' title 'setpoint'")
            L.append("plot " + ", ".join(parts))
    L.append("unset multiplot")
    gp = os.path.join(OUT, "hydraulic", name + ".gp")
    with open(gp, "w") as f:
        f.write("\n".join(L) + "\n")
    subprocess.run(["gnuplot", gp], check=True)


def flow_plot(sc, title, name):
    """GPC+GPI on the Saint-Venant plant at the three flows."""
    os.makedirs(HYD_IMG, exist_ok=True)
    L = ["set terminal pngcairo size 1400,900 font 'sans,10'", f"set output '{os.path.join(HYD_IMG, name)}'",
         "set datafile separator ','", "set key top right", "set grid", f"set multiplot layout 3,2 title '{title}'"]
    colours = {"0.7": "#9467bd", "1.0": "#1f4fd8", "1.3": "#ff7f0e"}
    path = lambda fs: os.path.join(OUT, "hydraulic", fs, sc, "trace.csv")
    with open(path("1.0")) as f:
        cols = f.readline().strip().split(",")
    for p in (1, 2, 3):
        for n, lab in ((f"h{p}_m", f"level {p} [m]"), (f"u{p}_pos_m", f"gate {p} opening [m]")):
            c = cols.index(n) + 1
            L.append(f"set xlabel 't [min]'\nset ylabel '{lab}'")
            L.append("plot " + ", ".join(
                f"'{path(fs)}' using ($2/60):(strcol(1) eq 'gpc-gpi' ? ${c} : 1/0) with lines lw 1.3 lc rgb "
                f"'{colours[fs]}' title 'gpc-gpi, flow x{fs}'" for fs in FLOWS))
    L.append("unset multiplot")
    gp = os.path.join(OUT, "hydraulic", name + ".gp")
    with open(gp, "w") as f:
        f.write("\n".join(L) + "\n")
    subprocess.run(["gnuplot", gp], check=True)


def tiny_step():
    """S1 with a 1 mm step for an hour at the nominal flow: does the loop stay small?"""
    text = open(os.path.join(SITE, "scenarios", "s1_pool1_step.toml")).read()
    text = text.replace('site = "../site.toml"', f'site = "{os.path.join(SITE, "site.toml")}"')
    text = text.replace("value = 0.10", "value = 0.001").replace("duration_s = 1800", "duration_s = 3600")
    path = os.path.join(OUT, "hydraulic", "s1_1mm.toml")
    with open(path, "w") as f:
        f.write(text)
    out = os.path.join(OUT, "hydraulic", "s1_1mm")
    sim(["--scenario", path, "--plant", "saint-venant", "--controller", "all"], out)
    trace = read_trace(os.path.join(out, "trace.csv"))
    res = {}
    for law in LAWS:
        rows = trace[law]
        first = [r for r in rows if float(r["t_s"]) < 600]
        last = [r for r in rows if float(r["t_s"]) >= 3000]
        sw = lambda rs, k: max(float(r[k]) for r in rs) - min(float(r[k]) for r in rs)
        res[law] = ([sw(first, f"h{p}_m") for p in (1, 2, 3)], [sw(last, f"h{p}_m") for p in (1, 2, 3)],
                    [sw(last, f"u{g}_pos_m") for g in (1, 2, 3)])
    return res


def hydraulic_section(hyd, ol, tiny):
    L = []
    L.append("## The shipped gains on the Saint-Venant plant\n")
    L.append("The same loop, gains and scenarios on the hydraulic plant (`acequia-sim --plant saint-venant "
             "--flow-scale F`, `deploy/sites/pac-upc/hydraulics.toml`, docs/HYDRAULICS.md) at 70, 100 and 130 % "
             "of its nominal operating flow. At each flow the spillway crest is reset so that pool 3 sits at its "
             "setpoint and the gate openings are solved so that every pool starts at rest at 0.80 m (reservoir "
             "level fixed); the gains are the shipped ones, designed on Eq. 10. Offtakes (S4) are the "
             "prescribed flow q = v |b1| A (7.4 l/s). Outcome over the last 10 min of each run: *limit cycle* "
             "when a level still swings by more than 2 mm, *steady offset* when it is still and a pool's mean "
             "is more than 2 mm off its setpoint, else *settles*.\n")
    L.append(HYD_FINDINGS)
    L.append("### Every case\n")
    L.append("| scenario | flow | controller | outcome | stepped pool: settle 2 % / overshoot | mean offset, last 10 min, "
             "per pool [mm] | level swing, last 10 min, per pool [mm] | gate swing, last 10 min, per gate [mm] | "
             "gates within rate and travel | a gate at its travel limit |")
    L.append("|" + "---|" * 10)
    for sc in HYD_SCEN:
        for fs in FLOWS:
            for law in LAWS:
                d = hyd[(sc, fs)][law]
                name = d["pools"][1]["m"]["scenario"]
                st = ""
                if name in STEPPED:
                    m = d["pools"][STEPPED[name]]["m"]
                    settle = "cycles" if d["outcome"] == "limit cycle" else f0(m["settling_2pct_s"])
                    st = f"{settle} / {float(m['overshoot_pct']):.1f} %"
                off = " / ".join(f"{1000 * d['pools'][p]['offset']:+.1f}" for p in (1, 2, 3))
                sw = " / ".join(f"{1000 * d['pools'][p]['swing']:.1f}" for p in (1, 2, 3))
                gs = " / ".join(f"{1000 * d['gates'][g]['swing']:.0f}" for g in (1, 2, 3))
                lim = ", ".join(f"gate {g} ({d['gates'][g]['max']:.2f} m)" for g in (1, 2, 3) if d["gates"][g]["at_limit"])
                L.append(f"| {name} | {fs} | {law} | {d['outcome']} | {st} | {off} | {sw} | {gs} | "
                         f"{'yes' if d['limits_ok'] else 'NO'} | {lim or 'no'} |")
    L.append("\nSettling is into the 2 % band of the step for good (\"not settled\": it never stays; \"cycles\": "
             "a limit cycle, where a settling time means nothing). Overshoot is the largest excursion beyond "
             "the step. Swings are peak to peak; gate travel is checked on every 1 s sample against 1.5 mm/s "
             "and [0.05, 0.55] m.\n")
    L.append("### Why: the plant the gains were not designed for\n")
    L.append("Open-loop read-offs of the Saint-Venant plant at each flow (`id_steps.toml` moved to that flow's "
             "operating openings, no noise; level change per metre of opening 60 s and 1200 s after each gate "
             "step, and the time to half the final change). Eq. 10's elements are integrators (pool 3: a "
             "375 s first order); the plant's are not.\n")
    L.append("| gate → pool | Eq. 10 | " + " | ".join(f"flow x{fs}: 60 s / 1200 s / t½" for fs in FLOWS) + " |")
    L.append("|" + "---|" * (2 + len(FLOWS)))
    eq10 = {(1, 1): "0.5 (s+0.007)/s e^−24s", (2, 1): "−0.5 (s+0.011)/s e^−4s", (2, 2): "0.6 (s+0.02)/s e^−45s",
            (3, 2): "−0.4 (s+0.004)/s e^−4s", (3, 3): "0.45/(375s+1) e^−25s"}
    for g in (1, 2, 3):
        for p in (1, 2, 3):
            cells = []
            for fs in FLOWS:
                a, b, th = ol[fs][1][(g, p)]
                cells.append(f"{a:+.2f} / {b:+.2f} / " + (f"{th} s" if th is not None else "—"))
            L.append(f"| G{p}{g}: gate {g} → pool {p} | {eq10.get((g, p), 'none')} | " + " | ".join(cells) + " |")
    L.append("\nOperating openings: " + "; ".join(
        f"flow x{fs}: " + "/".join(f"{x:.3f}" for x in ol[fs][0]) + " m" for fs in FLOWS) + ".\n")
    L.append("A 1 mm setpoint step on pool 1 at the nominal flow (S1 with 0.001 m, one hour) tells a stable loop "
             "from an unstable one whose swing the gates' rate limit bounds. Swing of levels and gates over "
             "the first and the last 10 min:\n")
    L.append("| controller | levels, first 10 min [mm] | levels, last 10 min [mm] | gates, last 10 min [mm] |")
    L.append("|---|---|---|---|")
    for law, (a, b, g) in tiny.items():
        L.append(f"| {law} | " + " / ".join(f"{1000 * x:.1f}" for x in a) + " | " +
                 " / ".join(f"{1000 * x:.1f}" for x in b) + " | " + " / ".join(f"{1000 * x:.0f}" for x in g) + " |")
    L.append("")
    L.append(HYD_WHY)
    L.append("### Plots\n")
    L.append("Linear (Eq. 10) against Saint-Venant plant at the nominal flow, levels (left) and gate openings "
             "(right); the linear run is GPC+GPI, dashed.\n")
    L.append("- S1: ![S1 linear vs hydraulic](results/hydraulic/s1_pool1_step.png)")
    L.append("- S4: ![S4 linear vs hydraulic](results/hydraulic/s4_pool2_offtake.png)")
    L.append("- S1, GPC+GPI at the three flows: ![S1 flows](results/hydraulic/s1_flow_scales.png)\n")
    return L


HYD_FINDINGS = prose("hydraulic")

HYD_WHY = prose("hydraulic-why")



ID_INTRO = prose("identified-intro")

ID_READING = prose("identified-reading")

ID_DESIGN = prose("identified-design")

ID_RESULTS = prose("identified-results")

# ---- Gains designed from the model identified on the Saint-Venant plant (scripts/commission.py) ----
import commission  # noqa: E402  (same folder)

BEGIN_ID = "<!-- BEGIN identified-design section: generated by scripts/results.py (identified_section) -->"
END_ID = "<!-- END identified-design section -->"
BEGIN_RC = "<!-- BEGIN real-conditions section: from ./build/tests/test_real_conditions (kept by scripts/results.py) -->"
END_RC = "<!-- END real-conditions section -->"
EQ10 = {(1, 1): "0.5 (s+0.007)/s e^−24s", (1, 2): "−0.5 (s+0.011)/s e^−4s", (2, 2): "0.6 (s+0.02)/s e^−45s",
        (2, 3): "−0.4 (s+0.004)/s e^−4s", (3, 3): "0.45/(375s+1) e^−25s"}
EQ10_K = {(1, 1): "∞ (integrator)", (1, 2): "∞", (2, 2): "∞", (2, 3): "∞", (3, 3): "0.45"}
EQ10_T = {(3, 3): "375 s"}


def parse_report(text):
    """Per element (pool, gate): b0, b1, a, tau with standard errors; per pool fit R^2/RMS; the check."""
    el, pools, check = {}, {}, {}
    pool = None
    num = r"([-0-9.e+]+)"
    for line in text.splitlines():
        m = re.match(r"pool (\d) '.*': residual RMS ([0-9.e+-]+) mm, R\^2 = ([0-9.]+)", line)
        if m:
            pool = int(m.group(1))
            pools[pool] = (float(m.group(2)), float(m.group(3)))
            continue
        m = re.match(r"\s+pool (\d) '.*': R\^2 = ([0-9.]+), residual RMS ([0-9.e+-]+) mm, max \|residual\| ([0-9.e+-]+) mm", line)
        if m:
            check[int(m.group(1))] = (float(m.group(2)), float(m.group(3)), float(m.group(4)))
            continue
        m = re.match(r"\s+G(\d)(\d)('?)\s+(\d)\s+(.*)$", line)
        if m and pool is not None:
            cells = re.findall(num + r" (?:\+- " + num + r"|\((fixed|cell)\))", m.group(5))
            vals = [(float(v), (float(se) if se else (0.0 if tag == "fixed" else None))) for v, se, tag in cells]
            # (pool, gate) for a gate's element, (pool, gate, "'") for its second time scale
            el[(int(m.group(1)), int(m.group(4))) + ((m.group(3),) if m.group(3) else ())] = vals
    return el, pools, check


def pm(v, se, digits=3):
    if se is None:
        return f"{v:.{digits}g} (cell)"
    if se == 0.0:
        return "—" if v == 0.0 else f"{v:.{digits}g}"
    return f"{v:.{digits}g} ± {se:.1g}"


def identified_section():
    rep = open(os.path.join(commission.IDDIR, "identification-report.txt")).read()
    el, pools, check = parse_report(rep)
    drift = {}
    for hold in (600, 1200, 2400):
        d = os.path.join(commission.OUT, f"drift-{hold}")
        os.makedirs(d, exist_ok=True)
        text = open(os.path.join(SITE, "scenarios", "id_steps_hydraulic.toml")).read()
        text = text.replace('site = "../site.toml"', f'site = "{os.path.join(SITE, "site.toml")}"')
        text = re.sub(r"t_s = ([0-9.]+)\n", lambda m: "t_s = " + ("0.0" if float(m.group(1)) == 0 else
                      f"{300 + (float(m.group(1)) - 300) / 1200 * hold:.1f}") + "\n", text)
        text = re.sub(r"duration_s = [0-9.]+", f"duration_s = {300 + 12 * hold}", text, count=1)
        path = os.path.join(d, "id.toml")
        open(path, "w").write(text)
        commission.step_test(path, d)
        chk = os.path.join(commission.OUT, "id-check")
        commission.step_test(os.path.join(SITE, "scenarios", "id_check_hydraulic.toml"), chk)
        r, secs = commission.identify(os.path.join(d, "trace.csv"), os.path.join(d, "model.toml"),
                                      check=os.path.join(chk, "trace.csv"))
        drift[hold] = parse_report(r.stdout) + (secs,)
    res = commission.cases(os.path.join(commission.IDDIR, "site.toml"), os.path.join(commission.IDDIR, "gains.toml"),
                           "identified")
    hyd_id_plot(res)
    L = [BEGIN_ID, "## Gains designed from the model identified on the Saint-Venant plant\n"]
    L.append(ID_INTRO)
    L.append("### The identified model\n")
    L.append("Per pool: the fit on the step-test record (1 mm sensor noise, ±2 cm steps, window 0–14700 s) and the "
             "small-signal test on the ±1 cm record the fit did not see (`id_check_hydraulic.toml`, noise-free):\n")
    L.append("| pool | fit: residual RMS [mm] | fit: R² | small-signal test: R² | residual RMS [mm] | max residual [mm] |")
    L.append("|---|---|---|---|---|---|")
    for p in (1, 2, 3):
        L.append(f"| {p} | {pools[p][0]:.3f} | {pools[p][1]:.4f} | **{check[p][0]:.4f}** | {check[p][1]:.3f} | {check[p][2]:.2f} |")
    L.append("\nThe fit's R² is low on pool 3 only because its responses (2–7 mm) are of the order of the 1 mm "
             "noise; its residual RMS (1.02 mm) is the noise. The test that counts is the noise-free one.\n")
    L.append("Identified against Eq. 10, element by element (b0 [m/m], b1 [m/(m s)], a [1/s], τ [s] with standard "
             "errors; *cell*: a feed-through element's delay is known to its 1 s sample; K = b1/a the steady gain, "
             "T = 1/a the time constant):\n")
    L.append("| element | Eq. 10 | identified | b0 | b1 | a | τ [s] | K, identified / Eq. 10 | T [s], identified / Eq. 10 |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    import importlib  # noqa: F401
    tf = {}
    for line in rep.splitlines():
        m = re.match(r"\s+G(\d)(\d)('?) = (.*)$", line)
        if m:
            tf[(int(m.group(1)), int(m.group(2))) + ((m.group(3),) if m.group(3) else ())] = m.group(4).split("  [")[0]
    for p in (1, 2, 3):
        for g in (1, 2, 3):
            for key in ((p, g), (p, g, "'")):
                if key not in el:
                    continue
                (b0, sb0), (b1, sb1), (a, sa), (tau, st) = el[key]
                K = b1 / a if a > 0 else float("inf")
                eq = EQ10.get((p, g), "none") if len(key) == 2 else "(its second time scale)"
                eqk = EQ10_K.get((p, g), "0") if len(key) == 2 else "—"
                eqt = EQ10_T.get((p, g), "—" if (p, g) not in EQ10 else "integrator") if len(key) == 2 else "—"
                name = f"G{p}{g}" + ("'" if len(key) == 3 else "")
                L.append(f"| {name} | {eq} | {tf[key].replace('e^-', 'e^−')} | {pm(b0, sb0)} | "
                         f"{pm(b1, sb1)} | {pm(a, sa)} | {pm(tau, st)} | {K:+.3f} / {eqk} | {1 / a:.0f} / {eqt} |")
    L.append("")
    L.append(ID_READING)
    L.append("**Drift with the record length** (HYDRAULICS-NOTES: the integrator fits of an earlier model moved "
             "their immediate gain 0.72 → 0.91 → 1.12 for windows of 300, 600, 1200 s). The same step test with "
             "every hold 600, 1200 and 2400 s, each identified the same way; b0 and K = b1/a:\n")
    L.append("| element | b0: 600 / 1200 / 2400 s | K: 600 / 1200 / 2400 s | T [s]: 600 / 1200 / 2400 s |")
    L.append("|---|---|---|---|")
    keys = [k for p in (1, 2, 3) for g in (1, 2, 3) for k in ((p, g), (p, g, "'")) if k in el]
    for key in keys:
        vs = [drift[h][0][key] for h in (600, 1200, 2400)]
        L.append(f"| G{key[0]}{key[1]}{key[2] if len(key) == 3 else ''} | " + " / ".join(f"{v[0][0]:.3f}" for v in vs) +
                 " | " + " / ".join(f"{v[1][0] / v[2][0]:+.3f}" for v in vs) + " | " +
                 " / ".join(f"{1 / v[2][0]:.0f}" for v in vs) + " |")
    L.append("\nSmall-signal R² of the three models (pools 1 / 2 / 3): " + "; ".join(
        f"{h} s: " + " / ".join(f"{drift[h][2][p][0]:.4f}" for p in (1, 2, 3)) for h in (600, 1200, 2400)) +
        ". Identification time per record: " + ", ".join(f"{drift[h][3]:.0f} s" for h in (600, 1200, 2400)) + ".\n")
    L.append(ID_DESIGN)
    L.append("### S1–S4 on the Saint-Venant plant with the identified gains\n")
    L.append(f"Every case runs one hour (the shipped scenarios' events, `duration_s` 3600). Targets and how they "
             f"are measured: *no sustained oscillation*: over the last 30 min every level's standard deviation "
             f"≤ {1000 * commission.MAX_LEVEL_STD_M:.1f} mm and every gate's travel ≤ "
             f"{1000 * commission.MAX_GATE_TRAVEL_M:.0f} mm (10 mm/h; the shipped GPC+GPI's limit cycle travels "
             f"about 2 m/h); *settling*: 2 % band of the step, plant / the same gains on the identified linear "
             f"model (`acequia-sim --site identified/site.toml --plant linear`) ≤ {commission.MAX_SETTLE_RATIO}; "
             f"*offset*: S4, mean level − setpoint over the last 10 min ≤ {1000 * commission.MAX_OFFSET_M:.0f} mm "
             f"in every pool; *limits*: every 1 s sample within 1.5 mm/s and [0.05, 0.55] m.\n")
    L.append(commission.table(res))
    L.append("")
    L.append(ID_RESULTS)
    L.append("### Plots\n")
    L.append("Identified gains: the identified linear model (dashed) against the Saint-Venant plant at the nominal flow.\n")
    L.append("- S1: ![S1 identified gains, linear vs hydraulic](results/hydraulic/s1_identified.png)")
    L.append("- S4: ![S4 identified gains, linear vs hydraulic](results/hydraulic/s4_identified.png)\n")
    L.append(END_ID)
    return L


def hyd_id_plot(res):
    for sc, name in (("s1_pool1_step", "s1_identified.png"), ("s4_pool2_offtake", "s4_identified.png")):
        lin = os.path.join(commission.OUT, "identified", "linear", sc, "trace.csv")
        hyd = os.path.join(commission.OUT, "identified", "1.0", sc, "trace.csv")
        with open(lin) as f:
            cols = f.readline().strip().split(",")
        col = lambda n: cols.index(n) + 1
        L = ["set terminal pngcairo size 1400,900 font 'sans,10'", f"set output '{os.path.join(HYD_IMG, name)}'",
             "set datafile separator ','", "set key top right", "set grid",
             f"set multiplot layout 3,2 title '{sc}: identified gains, identified linear model vs Saint-Venant plant'"]
        curves = [(lin, "gpc-gpi", "black", "linear gpc-gpi", "dt 2"), (hyd, "gpc-gpi", "#1f4fd8", "saint-venant gpc-gpi", ""),
                  (hyd, "gpc", "#2ca02c", "saint-venant gpc", ""), (hyd, "pi", "#d62728", "saint-venant pi", "")]
        for p in (1, 2, 3):
            for what, lab in ((f"h{p}_m", f"level {p} [m]"), (f"u{p}_pos_m", f"gate {p} opening [m]")):
                c = col(what)
                L.append(f"set xlabel 't [min]'\nset ylabel '{lab}'")
                L.append("plot " + ", ".join(
                    f"'{f}' using ($2/60):(strcol(1) eq '{law}' ? ${c} : 1/0) with lines lw 1.3 {dt} lc rgb '{colr}' "
                    f"title '{t}'" for f, law, colr, t, dt in curves))
        L.append("unset multiplot")
        gp = os.path.join(commission.OUT, name + ".gp")
        with open(gp, "w") as f:
            f.write("\n".join(L) + "\n")
        subprocess.run(["gnuplot", gp], check=True)


def f0(v):
    return "" if v == "" else ("not settled" if v == "inf" else f"{float(v) / 60:.1f} min")


def main():
    if "--prose-only" in sys.argv:
        return reinsert_prose()
    if not os.path.exists(SIM):
        sys.exit("build first: cmake --preset default && cmake --build --preset default")
    res = {}
    for design, gains in DESIGNS:
        for sc in SCEN:
            res[(design, sc)] = run(design, gains, sc)
    L = []
    L.append("# Results: GPC + GPI on the simulated PAC-UPC canal\n")
    L.append("Generated by `python3 scripts/results.py` (after a build) from the shipped site, scenarios and "
             "gains files; every figure below is a fresh run of `acequia-sim` in virtual time through the "
             "firmware's control loop, with the gate limits in force (1.5 cm per 10 s, ±0.25 m). Metrics are "
             "on the fine-step (0.1 s) true levels. Two designs are shipped: **tuned** (`controller.toml`, "
             "the default `gains.toml`) and **paper** (`controller-paper.toml`: δ = 1111, λ = 4444 "
             "everywhere). The PI baseline is the same in both.\n")
    L.append(FINDINGS)
    L.append("## Against the paper\n")
    L.append("| step | paper GPC+GPI | paper PI | tuned GPC+GPI | paper-weights GPC+GPI | PI (ours) |")
    L.append("|---|---|---|---|---|---|")
    paper = {"S1": ("≈ 3 min", "≈ 12 min, > 25 %"), "S2": ("≈ 5 min", "≈ 13.5 min, large"),
             "S3": ("≈ 7 min", "≈ 20.5 min")}
    for sc, name in (("s1_pool1_step", "S1"), ("s2_pool2_step", "S2"), ("s3_pool3_step", "S3")):
        pool = STEPPED[name]

        def cell(design, ctrl):
            m = [r for r in res[(design, sc)][0] if r["controller"] == ctrl and int(r["pool"]) == pool][0]
            return (f"{f0(m['settling_2pct_s'])} (2 %), {f0(m['settling_5pct_s'])} (5 %), "
                    f"{float(m['overshoot_pct']):.1f} %")
        L.append(f"| {name} +{10 if pool < 3 else 5} cm pool {pool} | {paper[name][0]} | {paper[name][1]} | "
                 f"{cell('tuned', 'gpc-gpi')} | {cell('paper', 'gpc-gpi')} | {cell('tuned', 'pi')} |")
    L.append("\nCells: settling time into the 2 % and 5 % bands, then overshoot. The paper does not say which "
             "band its settling times use.\n")
    L.append("## S4: unmeasured offtake on pool 2\n")
    L.append("Offset left at the end (mean |level − setpoint| over the last 5 min) and the largest deviation:\n")
    L.append("| design | controller | pool 1 end [mm] | pool 2 end [mm] | pool 3 end [mm] | pool 2 max dev [mm] |")
    L.append("|---|---|---|---|---|---|")
    for design, _ in DESIGNS:
        metrics, end = res[(design, "s4_pool2_offtake")]
        for c in ("gpc-gpi", "gpc", "pi"):
            m2 = [r for r in metrics if r["controller"] == c and r["pool"] == "2"][0]
            L.append(f"| {design} | {c} | {1000 * end[(c, 1)]:.2f} | {1000 * end[(c, 2)]:.2f} | "
                     f"{1000 * end[(c, 3)]:.2f} | {1000 * float(m2['max_abs_dev_m']):.1f} |")
    L.append("\n## S5: plant gains +30 %, delays +20 % against the design model\n")
    L.append("| scenario | design | controller | stepped-pool settling 2 % / overshoot | worst end offset [mm] |")
    L.append("|---|---|---|---|---|")
    for sc in SCEN[4:]:
        for design, _ in DESIGNS:
            metrics, end = res[(design, sc)]
            name = metrics[0]["scenario"]
            for c in ("gpc-gpi", "gpc", "pi"):
                s = ""
                if name in STEPPED:
                    m = [r for r in metrics if r["controller"] == c and int(r["pool"]) == STEPPED[name]][0]
                    s = f"{f0(m['settling_2pct_s'])} / {float(m['overshoot_pct']):.1f} %"
                worst = max(end[(c, p)] for p in (1, 2, 3))
                L.append(f"| {name} | {design} | {c} | {s} | {1000 * worst:.2f} |")
    L.append("\n## Every run\n")
    for design, _ in DESIGNS:
        L.append(f"### {design}\n")
        L.append("| scenario | controller | pool | settle 2 % [s] | settle 5 % [s] | overshoot [%] | max dev [m] "
                 "| IAE [m s] | ITSE [m² s²] | max Δu [m] | max u [m] |")
        L.append("|" + "---|" * 11)
        for sc in SCEN:
            for r in res[(design, sc)][0]:
                def g(k, fmt="{:.4g}"):
                    v = r[k]
                    return v if v in ("", "inf") else fmt.format(float(v))
                L.append(f"| {r['scenario']} | {r['controller']} | {r['pool']} | {g('settling_2pct_s', '{:.0f}')} | "
                         f"{g('settling_5pct_s', '{:.0f}')} | {g('overshoot_pct', '{:.1f}')} | {g('max_abs_dev_m')} | "
                         f"{g('iae')} | {g('itse')} | {g('max_abs_du_m')} | {g('max_abs_u_m')} |")
        L.append("")
    L.append("## Plots\n")
    L.append("Levels with the reference dashed (left) and gate openings (right), GPC+GPI, plain GPC and PI on the "
             "same axes, as in the paper's Figures 3–5.\n")
    for design, _ in DESIGNS:
        for sc in SCEN:
            L.append(f"- {design} {sc}: ![{design} {sc}](results/{design}/{sc}.png)")
    L.append("")
    hyd = {(sc, fs): run_hyd(sc, fs) for sc in HYD_SCEN for fs in FLOWS}
    ol = {fs: open_loop(fs) for fs in FLOWS}
    tiny = tiny_step()
    hyd_plot("s1_pool1_step", "S1: linear vs Saint-Venant plant, shipped gains", "s1_pool1_step.png")
    hyd_plot("s4_pool2_offtake", "S4: linear vs Saint-Venant plant, shipped gains", "s4_pool2_offtake.png")
    flow_plot("s1_pool1_step", "S1 on the Saint-Venant plant, GPC+GPI, three operating flows", "s1_flow_scales.png")
    L.extend(hydraulic_section(hyd, ol, tiny))
    L.extend(identified_section())
    # The real-conditions section comes from tests/test_real_conditions.cpp's printout (its tables
    # are rewritten from a run of that test, see the section); this script carries it over as it is.
    path = os.path.join(ROOT, "docs", "RESULTS.md")
    if os.path.exists(path):
        old_text = open(path).read()
        if BEGIN_RC in old_text and END_RC in old_text:
            L.append(old_text[old_text.index(BEGIN_RC):old_text.index(END_RC) + len(END_RC)])
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")
    print("wrote docs/RESULTS.md and docs/results/*/*.png")


if __name__ == "__main__":
    main()
