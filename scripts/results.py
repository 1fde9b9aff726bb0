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
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIM = os.path.join(ROOT, "build", "firmware", "acequia-sim")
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
GATE_MIN, GATE_MAX, GATE_RATE = 0.05, 0.55, 0.0015  # site.toml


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
        for g in (1, 2, 3):
            pos = [float(r[f"u{g}_pos_m"]) for r in rows]
            speed = max(abs(b - a) for a, b in zip(pos, pos[1:]))  # per 1 s sensor period
            at_limit = any(x >= GATE_MAX - 1e-9 or x <= GATE_MIN + 1e-9 for x in pos)
            ok = ok and speed <= GATE_RATE + 1e-9 and min(pos) >= GATE_MIN - 1e-12 and max(pos) <= GATE_MAX + 1e-12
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
    L.append(IDENT_PLACEHOLDER)
    return L


HYD_FINDINGS = """### What happens

- **GPC+GPI, the shipped law, is unstable on the hydraulic plant at every flow.** Every run ends in a
  limit cycle of about 2 min period: the gates swing 67–94 mm peak to peak at their full 1.5 mm/s (the
  rate limit is what bounds the cycle), the worst pool 18–36 mm. A 1 mm step grows into the same cycle
  (second table below), and so does S4's 7 l/s offtake: it is the loop, not the size of the
  disturbance. The cycle stays centred on the setpoints (mean offsets within 2 mm: the GPI's rate
  estimate still removes the offset). The one run that stops cycling, S3 at 130 %, does so with gate 3
  on its 0.55 m limit.
- **Plain GPC is stable and settles, but off its setpoints**: 6–56 mm in the worst pool, the more the
  larger the steady opening change a step needs (worst at 130 %: 56 mm on pool 2 in S2 and S3).
- **PI: pools 1 and 2 stable, pool 3 not.** Pool 3's PI (Kp = 17.5) cycles with a 20 s period, gate 3
  reversing every control period (three 1.5 cm moves, 45 mm peak to peak), and the swing reaches pool 2
  (10–18 mm) and pool 1 (2–4 mm) through gate 3. The cycle's mean leaves pool 3 up to 13 mm off its
  setpoint. S1's pool 1 overshoots 13–24 % (21 % at the nominal flow; 18 % on the linear plant).
- **Flow.** The lower the flow, the larger the cycles (GPC+GPI gates 82–94 mm at 70 %, 67–71 mm at 130 %).
  At 130 % the gates run out of travel: S3 (+5 cm on pool 3) needs more spill than gate 3 at 0.55 m
  passes from a reservoir at a fixed level, so pool 3 stays 1.4–26 mm short with gate 3 on its limit;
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

IDENT_PLACEHOLDER = """## Gains designed from the model identified on the Saint-Venant plant

**Not done yet: the next step of issue 9; its tables go here.** The path: the step test on this plant
(`acequia-sim --scenario deploy/sites/pac-upc/scenarios/id_steps.toml --plant saint-venant`, moved to
each flow's operating openings as above), `acequia-identify` on its trace, `acequia-design` from the
identified site, then S1–S4 here with those gains, judged against the same design on its own identified
model (no limit cycle, settling within 1.2×, no offset under offtakes, gate limits). What a first,
unreviewed try showed: with Eq. 10's element structure `acequia-identify` refuses the trace (pools 1
and 2 answer gates Eq. 10 leaves out, G13 and G21, so the residual stays at 4–6 mm); with
`--gates 1:1,2,3 --gates 2:1,2,3` pools 1 and 2 fit with R² 0.993 and 0.997 as first orders with zeros,
while pool 3 (G33 alone) reaches only R² 0.77: its rise-and-fall answer and the G31, G32 couplings
are not in the structure.
"""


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
    with open(os.path.join(ROOT, "docs", "RESULTS.md"), "w") as f:
        f.write("\n".join(L) + "\n")
    print("wrote docs/RESULTS.md and docs/results/*/*.png")


if __name__ == "__main__":
    main()
