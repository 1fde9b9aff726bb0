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


FINDINGS = """## Reading the results

- **Paper weights.** Pools 1 and 2 settle in about 3 min, as the paper says, and the couplings of its
  Fig. 3 appear (pool 2 moves by about 2 cm when pool 1 steps, because the GPC also moves gate 2,
  which reaches level 1 in 4 s instead of 24 s). Pool 3 does not settle in 7 min but in about
  14 min: with λ = 4444 the move weight on gate 3 is too heavy for a first-order pool with a
  375 s time constant (as `CONTROL-NOTES.md` found).
- **Tuned design** (the shipped default): level weight on pool 3 doubled (δ3 = 2222), move weights
  3000, gate 3 planning over 12 moves. It meets the targets: S1 and S2 within about 3 min in the
  2 % band with overshoot under 3 %, S3 within 7 min in the 5 % band. The weights were chosen by
  sweeping S1–S3 and S5-3 (a few dozen designs); the sweep is not automated in this repository.
- **GPC+GPI vs plain GPC.** On the exact model the two are nearly the same; the small differences
  come from the gate motors, whose ramps the internal model (fed the commanded openings) does not
  see. Under the unmeasured offtake (S4) plain GPC keeps a steady offset on pool 2 (and smaller
  ones on pools 1 and 3); GPC+GPI removes it and its rate estimate settles on the offtake's
  −1.6·10⁻⁴ m/s.
- **PI baseline.** ITSE-optimal per pool with the gate limits in force, and robust: only PIs that
  also settle on the S5 plant qualify (the unconstrained ITSE optimum limit-cycles there; see
  `docs/ARCHITECTURE.md`). On pools 1 and 2 it overshoots by about 18 % and settles in about 7 min:
  the overshoot the paper reports, though less than its "> 25 %", and faster than its 12–13.5 min.
  On pool 3 the ITSE optimum with rate limits is a high-gain, rate-saturated law (Kp ≈ 17.5) that
  is faster than the paper's PI (20.5 min) and than the GPC; the paper's pool-3 PI comparison does
  not reproduce on this model with these limits.
- **Model error (S5).** Every controller stays stable and returns to its setpoint. GPC+GPI slows
  down and overshoots more (about 6 %); the PI degrades most (pool 2 takes over 40 min to settle).
"""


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


HYD_FINDINGS = """### What happens

- **GPC+GPI, the shipped law, is unstable on the hydraulic plant at every flow.** Every run ends in a
  limit cycle of about 2 min period: the worst gate swings 95–109 mm peak to peak at its full 1.5 mm/s
  (the rate limit is what bounds the cycle), the worst pool 27–52 mm. A 1 mm step grows into the same cycle
  (second table below), and so does S4's 7 l/s offtake: it is the loop, not the size of the
  disturbance. The cycle's mean stays within 9 mm of the setpoints at the nominal and the high flow
  and drifts up to 20 mm at 70 % (pool 3). The one run that stops cycling, S3 at 130 %, does so with gate 3
  on its 0.55 m limit.
- **Plain GPC is stable and settles, but off its setpoints**: 5–52 mm in the worst pool, the more the
  larger the steady opening change a step needs (worst at 130 %: 50–52 mm on pool 2 in S2 and S3).
- **PI: pools 1 and 2 stable, pool 3 not.** Pool 3's PI (Kp = 17.5) cycles with a 20 s period, gate 3
  reversing every control period (three 1.5 cm moves, 45 mm peak to peak), and the swing reaches pool 2
  (10–18 mm) and pool 1 (2–4 mm) through gate 3. The cycle's mean leaves pool 3 up to 13 mm off its
  setpoint. S1's pool 1 overshoots 13–24 % (21 % at the nominal flow; 18 % on the linear plant).
- **Flow.** The lower the flow, the larger the level cycles (GPC+GPI: worst pool 36–52 mm at 70 %,
  29–42 mm at 130 %; the worst gate 103–109 mm and 95–109 mm).
  At 130 % the gates run out of travel: S3 (+5 cm on pool 3) needs more spill than gate 3 at 0.55 m
  passes from a reservoir at a fixed level, so pool 3 stays 3–25 mm short with gate 3 on its limit;
  in S1 and S2 gates 1 and 2 touch 0.55 m on the way.
- **Gate limits were respected in every case**: no 1 s sample moved faster than 1.5 mm/s or left
  [0.05, 0.55] m. No run was refused by the plant (no pool ran dry, the flow stayed subcritical).
- **Against the linear plant** (the tables above): there the same gains settle S1 in 2.8 min with 1.6 %
  overshoot and reject S4's offtake with no offset; that is the price of commissioning on Eq. 10 without
  identifying the canal.
"""

HYD_WHY = """**Why.** The read-offs above are a plant the gains never saw:

- *Self-regulation, not integration.* Every element settles to a finite gain within minutes, where
  Eq. 10 integrates. On Eq. 10 a pool held at a new level needs its gates back at their operating
  openings; on the canal it needs a new flow and so a new opening for good (S1: gate 1 stays about
  6.5 cm open; the plot's right column). The controller's internal model, fed that opening, predicts
  the level ramping away for as long as it is held, so the residual between model and canal grows like
  a ramp. Plain GPC treats the residual as a constant disturbance and lags the ramp by a steady offset
  (the mechanism of its S4 offset on the linear plant, here after every step), and stays stable.
  GPC+GPI estimates the residual's rate and plans against the ramp: that removes the offset but closes
  a second loop through the observer (an opening change makes a residual ramp, which the observer reads
  as a disturbance to compensate with more opening change). With the observer and weights designed for
  exogenous disturbances on an exact model, that loop is unstable here; the rate limit bounds it.
- *Couplings Eq. 10 does not have.* A gate's flow depends on the levels on both sides, so every move
  travels along the chain: upstream gates act on downstream pools (G21 = +0.72, G31 = +0.20 after
  20 min at the nominal flow) and downstream gates on upstream pools (G13 = −0.42). The design takes
  G21 = G31 = G32 = G13 = 0.
- *Pool 3.* Eq. 10 has 0.45/(375 s + 1) e^−25s, no immediate answer. The canal's pool 3 jumps by about
  0.28 within a minute and falls back to 0.14 (gate 3 and the weir drain it with a time constant of
  about 26 s, docs/HYDRAULICS.md). PI's Kp = 17.5 was tuned on the slow first order; on a pool that
  answers at once with 0.28 it is a loop gain of about 5 and the PI bang-bangs at the rate limit.
- *Flow.* A submerged gate's self-regulation dQ/dZ = Q/(2 Δh) is proportional to the flow: at 70 % the
  pools keep integrating longer (G22's t½ 105 s against 49 s) and their gains are about 1.5 times the
  nominal ones (G11 after 20 min 1.76 against 1.20), so the same gains cycle harder; at 130 % the gains
  are about 0.7 times, the cycles smaller, and the gates near their travel.
"""



ID_INTRO = """The commissioning path of issue 9 on the hydraulic plant (`python3 scripts/commission.py identify`,
`design`, `cases`; the steps for a real canal are in docs/OPERATIONS.md):

1. **Step test** (`deploy/sites/pac-upc/scenarios/id_steps_hydraulic.toml`): open loop at the nominal flow,
   every gate in MANUAL, each stepped in turn +2 cm, back, −2 cm, back, held 1200 s; 1 mm sensor noise;
   4 h 5 min of canal.
2. **Identify** (`acequia-identify --gates 1:1,2,2,3 --gates 2:1,2,3 --gates 3:1,2,3 --min-snr 3`): every
   gate on every pool, and gate 2 twice on pool 1 (a second time scale, G12', below): ten elements (the
   schema allows up to four per pool, a gate at most twice with two poles), structure chosen per element
   by fit quality, written as `deploy/sites/pac-upc/identified/site.toml` (the site schema; gates, levels
   and offtakes are the site's) with the report `identified/identification-report.txt`.
3. **Small-signal test** (`--check` on `id_check_hydraulic.toml`: ±1 cm steps in another order and with
   other holds, noise-free): every pool R² ≥ 0.99 (`--min-r2 0.99`, ctest `identify_sv_small_signal`).
4. **Design** from the identified site with `identified/controller.toml` → `identified/gains.toml` (ctest
   `identified_gains_up_to_date`), then S1–S4 on the plant at 70/100/130 % flow (ctest `commission_targets`).

Why every gate on every pool: with Eq. 10's five elements the identifier refuses the record (pools 1 and 2
answer gates 3 and 1, which Eq. 10 leaves out; the residual stays at 4–6 mm), and with G33 alone pool 3
reaches R² 0.77: the canal's gates couple every pool (G21 +0.77, G31 +0.21, G32 +0.20, G13 −0.50 per metre
in steady state). Why ±2 cm: pool 3 answers gates 1 and 2 with 4 mm for 2 cm, against 1 mm of noise; with
±1 cm those elements peak at 2 mm and the identifier's excitation check (response peak ≥ `--min-snr`
residual RMS) refuses them. `--min-snr 3` rather than the default 5 admits G31 and G32 (4.3 and 4.0 mm
peaks against 1.02 mm): their standard errors (3 % and 5 % of b1) say they are determined. Both signs: the
fit is the plant's tangent at the operating point.
"""

ID_READING = """**What the table says.**

- *Every element is self-regulating* (a > 0): a submerged gate's flow falls as the level behind it rises.
  Eq. 10's integrators are the wrong structure for this canal; the identifier chose first order by fit
  quality for all nine (each lowered the pool's residual RMS by 4–32 % and its BIC by 1 000–11 000 against an
  integrator), except G12 — see below.
- *Immediate gains and delays* are Eq. 10's where Eq. 10 has the element: G11 b0 0.47 (0.5), G22 0.30
  (0.6), G23 −0.24 (−0.4), G12 −0.21 (−0.5); delays 17.5 s (24), 31.5 s (45), 0.5 s (4), 0.5 s (4) — short
  by the c = √(g h) bound of docs/HYDRAULICS.md; the 4 s of Eq. 10's G12/G23 is a gate ramp here, in the
  measured openings rather than in the model.
- *Pool 3*: 0.367 (s + 0.0020)/(s + 0.0044) e^−20.5s — it jumps by 0.37 with the wave and falls back to
  0.17 in about 230 s as pool 2 drains through gate 3; Eq. 10's 0.45/(375 s + 1) rises slowly instead.
- *Couplings Eq. 10 lacks*: G21, G31, G32 (upstream gates filling downstream pools, 36–67 s later) and G13
  (gate 3 draining pool 1 through pool 2).
- *G12 and the right-half-plane rule*: the best single element for gate 2 on pool 1 by residual RMS was
  an integrator −0.595 (s − 7e−5)/s — a jump, then a slow ramp the *other* way (pool 1 recovering over
  ~20 min as pool 2 refills). Its zero at s = +7e−5 is in the right half plane and its pole at z = 1 with a
  tiny b1 is all but uncontrollable: the design on it had a closed-loop spectral radius of 1.0002
  (unstable). `acequia-identify` now refits such an integrator as first order with its zero in the left
  half plane (grid starts with a right-half-plane zero excluded): −0.21 (s + 0.137)/(s + 0.048), the fast
  answer the controller needs; its fit is 0.2 % worse on the record (1.305 against 1.302 mm) and better
  on the small-signal test (pool 1 R² 0.9964 against 0.9949, max residual 1.3 against 3.6 mm). With the
  second time scale G12' (next) taking the slow recovery, the joint fit moves G12 to the table's
  −0.26 (s + 0.040)/(s + 0.011).
- *G12', pool 1's second time scale*: with gate 2 listed twice for pool 1, `acequia-identify` fits a
  second element for it after the first pass, first order without b0: +0.41/(136 s + 1) e^−87s, the
  recovery of pool 1 as pool 2 refills behind gate 2. It lowers pool 1's residual RMS from 1.305 to
  1.212 mm (−7 %, BIC −2144) and on the small-signal record the fit did not see R² 0.9964 → 0.9987, the
  largest residual 1.27 → 0.88 mm. Second elements were tried for every gate on every pool (one at a time,
  the schema holds four elements per pool): only G12' stands out; the others lowered their pool's
  residual by under 1 % or peaked under 3× the residual RMS, and the identifier refuses them (the
  message names which and why).
- *What limits the fit now*: the sharp-fronted wave the exact ZOH element smooths (the largest
  residuals sit in the first minute after a gate move) and the canal's nonlinearity (the ±2 cm steps
  are fitted by one tangent; pool 1's rest of 0.8 mm RMS above the 1 mm noise is of that size). The model
  is the tangent at one flow: at 70 % and 130 % the plant's gains are about 1.5× and 0.7× (the open-loop
  table above).
"""

ID_DESIGN = """### The design

`identified/controller.toml` is the shipped tuned settings (`controller.toml`: Ts 10 s, N = 15/15/40,
δ = 1111/1111/2222, λ = 3000, observers (s+0.8)³, (s+0.8)³, (s+1)³) with six changes for this model:

- **A reference trajectory of 60/120/90 s on pools 1/2/3** (`[gpc] reference_tau_s`): the GPC approaches
  a new setpoint along w_f(k+1) = a w_f(k) + (1 − a) w, a = e^(−Ts/τ), and plans for that path (row j's
  target w − a^j (w − w_f)) instead of for a step. It is a setpoint prefilter — w_f never sees the
  levels — so the feedback, the closed-loop poles and the designer's checks are unchanged, and with no
  setpoint change a run is the same to the last bit (test
  `ClosedLoop.ReferenceTrajectoryShapesTheStepAndNothingElse`). What it buys: the fast approach drove
  the canal hard where the linear model is wrong (the wave's front; the orifice law over a 10 cm step,
  for which the plant needs 7.4 cm of gate 1 where the model says 5.3), and the error came back as a
  2–5 mm tail. What it costs: on the model S1/S2/S3 settle in 220/458/342 s instead of 103/165/208 s
  (the paper's 3/5/7 min: S1 and S2 slower), on the plant at the nominal flow in 215/452/309 s instead
  of 169/295/186 s — still faster than PI (576/537/530 s), and now what the model says is what the
  canal does, within 1.2×, at every flow. The coupled pools' excursions halve (S1 on Eq. 10: pool 2
  8 mm instead of 16). Tried (settling ratio of GPC+GPI): 30 s on every pool 1.21–2.80× in S1; 45 s
  1.17–2.39× in S1; 60 s faster (214–248 s on the model) and within 1.2× in S1 at every flow and
  S1–S3 at the nominal flow, but 1.33–2.13× in S2 and S3 off it; 90 s within 1.2× except S2 at 70 %
  (1.31×); 60/100/90 s 1.20× there, on the edge. Before the fix in the law's limit planning (below,
  and docs/HYDRAULICS.md) 90 s on pool 2 made GPC+GPI limit-cycle in S2 at 130 % flow.
- **Plain GPC with a disturbance model of 180 s and a T filter of 20 s** (`[gpc] disturbance_tau_s`,
  `disturbance_filter_tau_s`; GPC+GPI, with its observer, does not use it). Held constant over the
  horizon — the default, CARIMA noise 1/Δ with T = A — the residual after a step lags the model's
  error, which grows at the canal's pace (the plant needs more gate than the model says), and plain GPC
  settled 1.48–2.25× slower than on the model in S1 at 100/130 % and S2 at 130 % flow, with a tail of
  1–4 mm over minutes. With the model the residual's change over the last period (of the period-mean
  residual) continues over the horizon, decaying with τ: CARIMA noise T/((1 − p z⁻¹)Δ), p = e^(−Ts/τ),
  T = 1 − t z⁻¹, t = e^(−Ts/τ_f), predicted r + v (1 − p^j)/(1 − p) with v = t v + (p − t) Δr̄ (test
  `Gpc.RuntimeLawEqualsDirectUnconstrainedOptimum` checks the move against a direct solve with it).
  180 s is about the identified pools' time constants (94–230 s). The grid (`python3
  scripts/commission.py disturbance-sweep`, a minute; worst settling ratio of plain GPC over the eight
  reachable cases): 180–300 s with 15–30 s filters 1.10–1.15× (240–300 s also with 40 s, 1.15–1.17×);
  600 s 1.18–1.23×, within 1.2× with 20–30 s; faster models need faster filters and still miss S1 at
  130 % flow (90 s 1.21–1.57×; 120 s within only with 0–15 s); no filter (T = 1) hunts from 180 s on
  (S2 at 130 %, S3 at 100 % flow: 9–85 mm of gate travel in 30 min). The price is noise: with 1 mm sensor noise and a
  1 mm quantum (S1 at the nominal flow on the plant, an hour) its gates travel 0.34/0.33/0.26 m against
  0.25/0.23/0.20 m with the residual held. And where plain GPC was faster on the plant than on the
  model (S2 and S3 at 70 % flow, 0.61× and 0.85×) it now goes at the model's pace (0.98×, 1.10×): the
  model's error is followed whichever way it goes. On Eq. 10 it also removes most of S4's ramp offset (pool 2
  0.5 mm instead of 6.7 with 600 s; test `ClosedLoop.PlainGpcDisturbanceModelFollowsARampingResidual`).
- **PI tuning step on pool 3 2 cm instead of 5 cm**: gate 3 alone moves pool 3 by only 0.17 per metre in
  steady state, so 5 cm needs 29 cm of gate 3 — beyond its ±25 cm — and the ITSE optimum degenerates
  (Kp 0.05, Ti 1 s, ITSE 1.5·10⁶).
- **PI robust to +60 % gain** (`robust_gain_scale` 1.6, was 1.3): at 70 % flow the canal's gains are
  about 1.5× the nominal ones.
- **PI tuned sequentially** (`[pi] tuning = "sequential"`): pool 1's PI on its own loop, pool 2's on the
  whole canal with pool 1's PI closed, pool 3's with both — the ITSE, the robust settling and the
  small-signal radius are those of all the loops closed so far. Every gate acts on every pool here;
  tuned each on its own loop (the paper's decentralised baseline) the three PIs are stable one by one
  and unstable together: on the robustness plant (gains +60 %, delays +20 %, the gate ramp as Ts/2 of
  dead time) their joint small-signal radius is 1.038, and on the hydraulic plant at 70 % flow they
  limit-cycled (gates travelling 0.2–0.9 m in 30 min); sequentially 0.981 (test
  `Pi.SequentialTuningHoldsTheCoupledCanal`). Raising the robustness instead did not do it: 1.8 kept the
  limit cycle (15 mm of gate 2 travel in 30 min); 2.0 and 2.2 removed it but left slow oscillations of
  5–17 mm of gate travel in 30 min in S2 and S3.
- **Estimate low-pass 20 s instead of 60 s**: the model's errors are slow, and a faster estimate
  removes them sooner: S1 on the plant settles in 270 s against 317 s with 60 s, S3 in 172 s against
  353 s (figures of the nine-element model); 10 s makes GPC+GPI oscillate at every flow.

Not settled: sensor noise. The cases below are noise-free, like the paper's. With 1 mm sensor noise and
a 1 mm quantum (S1 and S4 at the nominal flow on the plant, an hour) this design's GPC+GPI — observers
placed at the paper's poles, designed for no noise — moves its gates 0.84–1.00 m per hour each, plain
GPC 0.26–0.34 m. The noise-designed observer of the shipped tuned design (`[observer] design =
"noise"`, the same offtake model) brings GPC+GPI to 0.13–0.22 m/h, but S1 then settles 2.28× and 1.97×
slower than on the model at 70 % and 130 % flow (S3 at 70 % 1.25×); a faster offtake model (rate
steps every 10–60 s, or 1 mm/s steps) 1.40–1.48× and 1.71–1.80×. Slower placed poles trade the
same way: (s+0.3)³ on every pool 0.43–0.54 m/h with settling at most 1.20× (S3 at 70 % flow, on the
edge of the target), (s+0.15)³ 0.27–0.38 m/h and 1.33× in S1 at 70 %. Not adopted: a design that is
both quiet and clearly within 1.2× off the nominal flow is open.

Nominal closed-loop spectral radius 0.964; PI Kp/Ti 0.80/15 s, 0.99/47 s, 0.58/7.0 s. The design takes
about a minute, most of it the sequential PI search on the whole canal. Heavier move weights (λ 10⁴,
3·10⁴) slowed the plant as much as the linear model and did not bring the ratio below 2.
"""

ID_RESULTS = """**Targets, met and missed.**

- **No instability, no limit cycle: met by every law in every case** (S1–S4 × 70/100/130 %, GPC+GPI,
  GPC and PI): after 30 min the levels are still to 0.01 mm and no gate travels more than 2 mm in 30 min
  (GPC+GPI in S1 at 70 % flow, the most: 0.8/1.9/0.8 mm). Against the shipped Eq. 10 gains (above:
  GPC+GPI limit-cycles in all but one case with the worst gate swinging 95–109 mm) this is what identifying the canal
  buys. PI meets it since its tuning is sequential (the design, above); decentralised, it limit-cycled in
  S1 at 70 % flow and was at the limit in S3 at the nominal flow.
- **Zero steady offset under the offtake (S4): met by every law at every flow** (|offset| < 0.01 mm).
  Plain GPC too: on a self-regulating model the offtake's effect settles to a constant, which plain
  GPC removes, its residual's predicted change dying out with it (on Eq. 10's integrators it is a ramp,
  hence the 8 mm offset of the shipped gains, with the residual held, on the linear plant above).
- **Gate limits: met in every case** (no 1 s sample faster than 1.5 mm/s or outside [0.05, 0.55] m).
- **Settling within 1.2× of the identified linear model: met by every law in every case the canal can
  reach** — GPC+GPI 0.78–1.17×, plain GPC 0.98–1.10×, PI 0.65–1.15×; asserted by `commission_targets`.
  Before the reference trajectory GPC+GPI met it only in S3 at the nominal flow (1.49–3.67× elsewhere);
  before its disturbance model plain GPC missed it in three cases (S1 at 100 % and 130 % flow, 1.54× and
  2.25×; S2 at 130 %, 1.48×). Why: (1) holding the residual constant over the horizon, plain GPC
  followed the model's error after a step — a slowly growing one, the plant needing more gate than the
  model says — only at the canal's own pace (a time constant of 130–180 s), hence a tail of 1–4 mm over
  minutes; the GPI observer's rate estimate follows it, and so does the disturbance model (the design,
  above). Slower references did not cure it (120 s on pool 1: still 1.17× and 1.38× in S1 at
  100/130 %). (2) *Off the nominal flow* the canal's gains are 1.5× (70 %) and 0.7× (130 %) the model's; the reference
  trajectory is what copes with it, not a model per flow, which does not fix it: identified at 70 % and 130 % flow and designed each on its own (the same settings,
  before the reference trajectory), GPC+GPI came to 1.28–3.15× at 70 % (S1 3.15×: that model settles
  S1 in 96 s), no better than the nominal model there (1.49–2.21×), and 1.40–1.78× at 130 % (S1, S2;
  against 2.64–3.67×): better, still above 1.2×. (3) What is left at small
  steps is the wave: at 70 % flow a +2 cm step on pool 1 overshoots by 2 mm on the plant, a resonance
  the first-order elements do not have. Tried as an experiment and not kept: ideal discharge-controlled
  gates (each gate passing exactly the flow its opening gives at the operating heads, whatever the
  heads: a perfect inversion of the orifice law, put into the plant for the test). The identified
  model then has Eq. 10's structure (integrators, G13/G21/G31/G32 too small to identify), but GPC+GPI
  designed on it settled at 0.81–1.76× and PI limit-cycled: the head dependence of the orifice law is
  also what damps the pools' waves.
- **S3 at 130 % flow: the +5 cm is not reachable** — the gates end on their travel limits (gates 2 and 3
  at 0.55 m) with pool 2 3 mm above and pool 3 2–3 mm below their setpoints: at that flow the spill needed
  for 0.85 m on pool 3 needs more than gate 3 can pass with pool 2 held at 0.80 m from a reservoir at a
  fixed level (the same run with the Eq. 10 gains ends the same way). A bound shows it, independent of
  any controller (test `SaintVenantPlant.PoolThreeAtPlusFiveCmIsOutOfReachAtOneThirtyPercentFlow`): in
  that steady state every gate passes the spill, and gate 3 fully open, with pool 2 at 0.802 m and
  pool 3 as low as its band and the friction profile allow, passes at most 0.2313 m³/s where the spill
  at 0.849 m is 0.2335 m³/s; at the nominal flow the same bound gives 0.2439 against 0.1854 (gates 1
  and 2: 0.2562 and 0.2423 at 130 %). Counted as a settling miss; it is a limit of the canal, not of
  the design.

**Why the shipped Eq. 10 gains fail, one law at a time** (the section above): *GPC+GPI* — its observer
reads the canal's self-regulation (an opening held makes the model ramp away) as a disturbance and
compensates it with more opening: a second loop, unstable here, bounded by the gate rate; *plain GPC* —
stable, but it treats that ramping residual as a constant and lags it by a steady offset after every step
(6–56 mm); *PI* — pool 3's Kp = 17.5 was tuned on a slow 375 s first order, the canal's pool 3 answers at
once with 0.28–0.37, a loop gain of about 5: gate 3 bang-bangs at its rate limit.
"""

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
