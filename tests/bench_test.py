#!/usr/bin/env python3
"""Hardware-in-the-loop bench: the firmware (`acequia`, hal.kind = field) and the simulated rig
(`acequia-rig`) as two processes talking real protocols on this machine.

  tcp    sensors and gates on Modbus TCP (loopback), S1 at a time scale, compared with the
         virtual-time run of the same scenario (acequia-sim): 2 % settling time within 10 %,
         levels within 5 mm of each other at all times.
  rtu    the same with the level sensors on Modbus RTU over a socat pseudo-terminal pair.
  sv     the same over Modbus TCP with the rig on the Saint-Venant plant (--plant saint-venant) and the
         firmware on the gains designed from the model identified on it (deploy/sites/pac-upc/identified/).
  faults over Modbus TCP: a sensor that goes silent, a stalled gate, the rig killed (comm loss)
         and restarted; each gives the response in docs/SAFETY.md and nothing bad reaches a gate.

The CAN variant runs inside the vcan VM (tests/bench_can_vm.sh, checked by `bench_test.py can`).
Usage: bench_test.py tcp|rtu|sv|faults|can-check DIR"""
import csv
import math
import re
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

BUILD = os.path.abspath(os.environ.get("ACEQUIA_BUILD", "build"))
SRC = os.path.abspath(os.environ.get("ACEQUIA_SRC", os.getcwd()))
SITE = os.path.join(SRC, "deploy", "sites", "pac-upc")
RIG = os.path.join(BUILD, "bin", "acequia-rig")
ACEQUIA = os.path.join(BUILD, "bin", "acequia")
SIM = os.path.join(BUILD, "bin", "acequia-sim")
CTL = os.path.join(BUILD, "bin", "acequiactl")
SCALE = float(os.environ.get("BENCH_SCALE", "20"))
# Inside the VM (qemu without KVM emulates every instruction) the bench runs at half that speed.
CAN_SCALE = float(os.environ.get("BENCH_CAN_SCALE", "10"))
# The rig and its wires (socat) stand for hardware that does not share the controller's CPU: where
# permitted they run at a real-time priority (chrt), so that other work on the test machine does not
# stall the simulated canal. BENCH_RIG_RT=0 turns it off (to reproduce a starved rig).
RIG_RT = ([shutil.which("chrt"), "-f", "10"] if shutil.which("chrt") and os.geteuid() == 0
          and os.environ.get("BENCH_RIG_RT", "1") != "0" else [])
SETTLE_LEVEL_TOL_M = 0.0005  # settling compared with the band's edge known to 0.5 mm (compare_with_reference)
DURATION = 600.0  # plant seconds of S1: the step at 60 s, settled (2 %) well before 400 s
STEP_T, STEP = 60.0, 0.10
# The firmware applies a schedule entry at the first tick after its time and the controller acts
# on it at the next control period (Ts = 10 s); the virtual-time run steps exactly at the control
# tick of t = 60 s. Scheduling the step at 55 s puts it on that same control tick whatever the
# thread timing (at 60 s it lands on tick 60 or 61 depending on which thread runs first, i.e. on
# the control tick of 60 s or of 70 s).
SCHED_T = 55.0
FAILED = []


def check(cond, what):
    print(("ok    " if cond else "FAIL  ") + what, flush=True)
    if not cond:
        FAILED.append(what)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def settling(rows, tkey, hkey, target, t_step, band):
    """Last time after the step at which |h - target| > band, counted from the step."""
    last = None
    for r in rows:
        t = float(r[tkey])
        if t < t_step:
            continue
        if abs(float(r[hkey]) - target) > band:
            last = t
    return None if last is None else last - t_step


def interp(ts, hs, t):
    if t <= ts[0]:
        return hs[0]
    for i in range(1, len(ts)):
        if ts[i] >= t:
            a = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
            return hs[i - 1] + a * (hs[i] - hs[i - 1])
    return hs[-1]


def reference(d, sim_args=()):
    out = os.path.join(d, "ref")
    subprocess.run([SIM, "--scenario", os.path.join(SITE, "scenarios", "s1_pool1_step.toml"), "--controller",
                    "gpc-gpi", "--out", out] + list(sim_args), check=True, capture_output=True, timeout=120)
    return read_csv(os.path.join(out, "trace.csv"))


def ctl(sock, *words):
    r = subprocess.run([CTL, "--socket", sock] + list(words), capture_output=True, text=True, timeout=20)
    return r.stdout + r.stderr


class Rig:
    def __init__(self, d, args, name="rig"):
        self.sock = os.path.join(d, name + ".sock")
        self.trace = os.path.join(d, name + ".csv")
        self.logf = open(os.path.join(d, name + ".log"), "a")
        self.p = subprocess.Popen(RIG_RT + [RIG, "--site", os.path.join(SITE, "site.toml"), "--time-scale", str(SCALE),
                                   "--control", self.sock, "--trace", self.trace] + args,
                                  stdout=self.logf, stderr=subprocess.STDOUT)
        t0 = time.time()
        while not os.path.exists(self.sock):
            if time.time() - t0 > 10 or self.p.poll() is not None:
                raise AssertionError("acequia-rig did not come up: " + open(self.logf.name).read())
            time.sleep(0.05)

    def cmd(self, line):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(5)
        s.connect(self.sock)
        s.sendall((line + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            c = s.recv(4096)
            if not c:
                break
            buf += c
        s.close()
        return buf.decode().strip()

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        self.logf.close()

    def stop(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            self.p.wait(timeout=10)
        self.logf.close()


def box_config(d, sensors, gates, schedule=None, extra="", state=None, scale=None, site=None, gains=None):
    sch = f'schedule = "{schedule}"\n' if schedule else ""
    return f"""[site]
file = "{site or SITE + '/site.toml'}"
gains = "{gains or SITE + '/gains.toml'}"
[hal]
kind = "field"
time_scale = {scale or SCALE}
[hal.sensors]
{sensors}
[hal.gates]
{gates}
[loop]
{sch}[realtime]
priority = 0
lock_memory = false
[logging]
directory = "{d}/log"
[state]
directory = "{state or d + '/state'}"
{extra}"""


def modbus_tcp(port, units, poll=0.01, timeout=0.1):
    return f"""transport = "tcp"
host = "127.0.0.1"
port = {port}
unit_ids = {units}
poll_period_s = {poll}
response_timeout_s = {timeout}
uncertain_after_s = 0.2
bad_after_s = 0.5"""


class Box:
    def __init__(self, d, text, args=()):
        os.makedirs(os.path.join(d, "state"), exist_ok=True)
        self.d = d
        self.cfg = os.path.join(d, "acequia.toml")
        with open(self.cfg, "w") as f:
            f.write(text)
        self.sock = os.path.join(d, "state", "acequia.sock")
        self.logf = open(os.path.join(d, "acequia.log"), "w")
        self.p = subprocess.Popen([ACEQUIA, "run", "--config", self.cfg] + list(args), stdout=self.logf,
                                  stderr=subprocess.STDOUT)

    def wait_up(self):
        t0 = time.time()
        while not os.path.exists(self.sock):
            if time.time() - t0 > 15 or self.p.poll() is not None:
                raise AssertionError("acequia did not come up:\n" + self.log())
            time.sleep(0.05)

    def log(self):
        self.logf.flush()
        return open(self.logf.name).read()

    def telemetry(self):
        return read_csv(os.path.join(self.d, "log", "telemetry.csv"))

    def status(self):
        return ctl(self.sock, "status")

    def stop(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            rc = self.p.wait(timeout=15)
        else:
            rc = self.p.returncode
        self.logf.close()
        return rc


def compare_with_reference(ref, tele, label):
    """The bench closed loop against the virtual-time run of S1."""
    band = 0.02 * STEP
    t_ref = settling(ref, "t_s", "h1_m", 0.80 + STEP, STEP_T, band)
    t_bench = settling(tele, "t_s", "h1_m", 0.80 + STEP, STEP_T, band)
    print(f"      {label}: 2 % settling of pool 1: bench {t_bench} s, virtual time {t_ref} s")
    # A settling time is discontinuous where the level grazes the band's edge: a trajectory that comes
    # back to 1.9 mm of a 2 mm band settles minutes earlier than one that comes back to 2.1 mm. Within
    # 10 % of the virtual-time run's, or, where the run grazes the band, between the run's settling
    # times into the band widened and narrowed by SETTLE_LEVEL_TOL_M (the levels themselves must agree
    # within 5 mm throughout, below).
    ok = t_ref is not None and t_bench is not None and abs(t_bench - t_ref) <= 0.10 * t_ref
    why = ""
    if not ok and t_ref is not None and t_bench is not None:
        t_wide = settling(ref, "t_s", "h1_m", 0.80 + STEP, STEP_T, band + SETTLE_LEVEL_TOL_M)
        t_narrow = settling(ref, "t_s", "h1_m", 0.80 + STEP, STEP_T, band - SETTLE_LEVEL_TOL_M)
        ok = t_wide is not None and t_narrow is not None and 0.9 * t_wide <= t_bench <= 1.1 * t_narrow
        why = (f"; the virtual-time run grazes the band: it settles into ±{1000 * (band + SETTLE_LEVEL_TOL_M):.1f} mm "
               f"at {t_wide} s and ±{1000 * (band - SETTLE_LEVEL_TOL_M):.1f} mm at {t_narrow} s")
    check(ok, f"{label}: settling time within 10 % of the virtual-time run ({t_bench} vs {t_ref} s{why})")
    ts = [float(r["t_s"]) for r in ref]
    hs = [[float(r[f"h{p + 1}_m"]) for r in ref] for p in range(3)]
    worst = [0.0, 0.0, 0.0]
    n = 0
    for r in tele:
        t = float(r["t_s"])
        if t > DURATION:
            break
        n += 1
        for p in range(3):
            worst[p] = max(worst[p], abs(float(r[f"h{p + 1}_m"]) - interp(ts, hs[p], t)))
    print(f"      {label}: max |level difference| over {n} samples [mm]: "
          + " ".join(f"{1000 * w:.2f}" for w in worst))
    check(n > 0.9 * DURATION and max(worst) < 0.005,
          f"{label}: levels within 5 mm of the virtual-time run at all times")


def run_s1(d, label, rig_args, sensors, gates, sim_args=(), site=None, gains=None):
    """S1 with the firmware against the rig, compared with acequia-sim (sim_args: the same plant and
    design for the virtual-time run; site, gains: the firmware's [site])."""
    ref = reference(d, sim_args)
    sched = os.path.join(d, "s1.csv")
    with open(sched, "w") as f:
        f.write(f"t_s,pool,level_m\n{SCHED_T},1,{0.80 + STEP:.2f}\n")
    rig = Rig(d, rig_args)
    box = Box(d, box_config(d, sensors, gates, schedule=sched, site=site, gains=gains),
              ["--duration", str(DURATION + 20)])
    try:
        rc = box.p.wait(timeout=(DURATION + 20) / SCALE + 60)
    finally:
        if box.p.poll() is None:
            box.p.kill()
        rig.stop()
    log = box.log()
    check(rc == 0, f"{label}: the firmware ran S1 and stopped cleanly (exit {rc})")
    check("hal: sensors Modbus" in log, f"{label}: the firmware ran on the field HAL")
    # Stopping the links at shutdown is not an outage (a normal stop once logged "is DOWN" for a link
    # that was up: the logger's link watch looked while the HAL was deactivating).
    check(" is DOWN" not in log, f"{label}: a normal stop logs no link as DOWN")
    tele = box.telemetry()
    faults = [r for r in tele if any(r[k] != "0" for k in ("f1", "f2", "f3", "gf1", "gf2", "gf3"))]
    check(not faults, f"{label}: no fault during the run ({len(faults)} rows with faults)")
    compare_with_reference(ref, tele, label)
    cmds = [float(r[f"u{g}_cmd_m"]) for r in tele for g in (1, 2, 3)]
    check(all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in cmds), f"{label}: every command finite and within travel")
    return box, tele


def test_tcp(d):
    run_s1(d, "modbus-tcp", ["--modbus-tcp", "127.0.0.1:15130", "--gates", "modbus"],
           modbus_tcp(15130, "[11, 12, 13]"), "bus = \"modbus\"\n" + modbus_tcp(15130, "[21, 22, 23]"))


def test_profiles(d):
    """S1 with another vendor's register maps at both ends (tests/data/devices/othervendor-*.toml:
    level int32 mm low word first in holding registers, no counter; gate targets and openings uint16
    in 0.1 mm, control word apart from the target, other bits): the firmware reads and writes through
    the profiles, the rig lays out its registers from the same files."""
    sp = os.path.join(SRC, "tests", "data", "devices", "othervendor-level-sensor.toml")
    gp = os.path.join(SRC, "tests", "data", "devices", "othervendor-gate-actuator.toml")
    run_s1(d, "modbus-tcp, other profiles",
           ["--modbus-tcp", "127.0.0.1:15132", "--gates", "modbus", "--sensor-profile", sp, "--gate-profile", gp],
           modbus_tcp(15132, "[11, 12, 13]") + f'\nprofile = "{sp}"',
           "bus = \"modbus\"\n" + modbus_tcp(15132, "[21, 22, 23]") + f'\nprofile = "{gp}"')


def test_sv(d):
    """The commissioned canal: the rig's Saint-Venant plant over Modbus TCP, the firmware with the gains
    designed from the model identified on that plant (deploy/sites/pac-upc/identified/)."""
    ident = os.path.join(SITE, "identified")
    run_s1(d, "saint-venant", ["--modbus-tcp", "127.0.0.1:15133", "--gates", "modbus", "--plant", "saint-venant"],
           modbus_tcp(15133, "[11, 12, 13]"), "bus = \"modbus\"\n" + modbus_tcp(15133, "[21, 22, 23]"),
           sim_args=["--plant", "saint-venant", "--site", os.path.join(ident, "site.toml"), "--gains",
                     os.path.join(ident, "gains.toml"), "--hydraulics", os.path.join(SITE, "hydraulics.toml")],
           site=os.path.join(ident, "site.toml"), gains=os.path.join(ident, "gains.toml"))


def test_rtu(d):
    a, b = os.path.join(d, "rtu-rig"), os.path.join(d, "rtu-box")
    so = subprocess.Popen(RIG_RT + ["socat", "-d", "-d", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                          stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while not (os.path.exists(a) and os.path.exists(b)) and time.time() - t0 < 5:
            time.sleep(0.05)
        check(os.path.exists(a) and os.path.exists(b), "socat made a pseudo-terminal pair")
        sensors = f"""transport = "rtu"
device = "{b}"
baud = 115200
parity = "none"
unit_ids = [11, 12, 13]
poll_period_s = 0.01
response_timeout_s = 0.1
byte_timeout_s = 0.02
uncertain_after_s = 0.2
bad_after_s = 0.5"""
        run_s1(d, "modbus-rtu", ["--modbus-rtu", a, "--baud", "115200", "--modbus-tcp", "127.0.0.1:15131",
                                 "--gates", "modbus"], sensors,
               "bus = \"modbus\"\n" + modbus_tcp(15131, "[21, 22, 23]"))
    finally:
        so.terminate()
        so.wait()


def wait_for(pred, timeout, step=0.1):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()


def last_row(box):
    t = box.telemetry()
    return t[-1] if t else None


def gate_still(rig_trace, g, t_from, t_to, tol=0.001):
    rows = [r for r in read_csv(rig_trace) if t_from <= float(r["t_s"]) <= t_to]
    pos = [float(r[f"gate_{g}_m"]) for r in rows]
    return len(pos) > 3 and max(pos) - min(pos) <= tol, (min(pos), max(pos)) if pos else None


def test_faults(d):
    port = 15132
    rig = Rig(d, ["--modbus-tcp", f"127.0.0.1:{port}", "--gates", "modbus"])
    # A silent sensor holds up the other reads on its link by (retries+1) x response_timeout_s of
    # wall time, 20x that in plant time: with 0.1 s that was 4 s against level_stale_s = 5 s, and
    # a loaded machine made pools 1 and 3 go stale too (the firmware now warns about such a link).
    # 0.05 s is still 50 times a loopback reply, and holds up 2 s of plant time.
    box = Box(d, box_config(d, modbus_tcp(port, "[11, 12, 13]", timeout=0.05),
                            "bus = \"modbus\"\n" + modbus_tcp(port, "[21, 22, 23]", timeout=0.05)))
    try:
        box.wait_up()
        time.sleep(30 / SCALE)
        # 1. a level sensor goes silent: its pool's fault latches (stale), its gate holds, the other
        # gates keep their control.
        check(rig.cmd("sensor 2 silent").startswith("ok"), "rig: sensor 2 silent")
        ok = wait_for(lambda: (last_row(box) or {}).get("f2", "0") != "0", 30 / SCALE + 5)
        check(bool(ok), "silent sensor 2: pool 2 fault latched")
        st = box.status()
        check("gate 2" in st and "fault-action" in st.replace(" ", "-") or "hold" in st,
              "silent sensor 2: gate 2 driven by its fault action")
        ctl(box.sock, "setpoint", "1", "0.85")  # the other pools keep control: gate 1 moves
        time.sleep(60 / SCALE)
        r = last_row(box)
        check(r["f1"] == "0" and r["f3"] == "0", "silent sensor 2: pools 1 and 3 unaffected")
        tnow = float(rig.cmd("time").split("plant_s=")[1].split()[0])
        still, rng = gate_still(rig.trace, 2, tnow - 40, tnow)
        check(still, f"silent sensor 2: gate 2 held still at the rig (range {rng})")
        rows = [x for x in read_csv(rig.trace) if float(x["t_s"]) >= tnow - 40]
        check(max(float(x["gate_1_m"]) for x in rows) - min(float(x["gate_1_m"]) for x in rows) > 0.001,
              "silent sensor 2: gate 1 still controlled (it moved for the pool 1 setpoint)")
        rig.cmd("sensor 2 ok")
        time.sleep(10 / SCALE + 0.3)
        ctl(box.sock, "rearm")
        ok = wait_for(lambda: (last_row(box) or {}).get("f2") == "0", 5)
        check(bool(ok), "sensor 2 back: re-arm clears the fault")

        # 2. a stalled gate: commanded away, not moving -> stall latched, the gate holds
        check(rig.cmd("gate 3 stall").startswith("ok"), "rig: gate 3 stall")
        ctl(box.sock, "setpoint", "3", "0.86")
        ok = wait_for(lambda: (last_row(box) or {}).get("gf3", "0") != "0", 200 / SCALE + 5)
        check(bool(ok), "stalled gate 3: gate fault latched (stall)")
        st = box.status()
        check("stall" in st, "stalled gate 3: the status names the stall")
        rig.cmd("gate 3 ok")

        # 2b. a drive that trips (its own fault bit): re-arm sends the drive its reset (control word
        # bit 7, a rising edge, over Modbus), waits for its answer, and says "ok" only when the drive
        # has cleared. A transient trip clears; a persistent one is refused with the reason and stays
        # latched until its cause is gone.
        check(rig.cmd("gate 1 fault").startswith("ok"), "rig: drive 1 trips")
        ok = wait_for(lambda: int((last_row(box) or {}).get("gf1", "0")) & 4, 10 / SCALE + 5)
        check(bool(ok), "tripped drive 1: actuator fault latched")
        reply = ctl(box.sock, "rearm")
        check(reply.strip() == "ok", f"tripped drive 1: re-arm answers ok ({reply.strip()[:200]})")
        check("gate 1: fault reset received: fault cleared" in open(rig.logf.name).read(),
              "tripped drive 1: the drive received the reset over Modbus and cleared")
        ok = wait_for(lambda: (last_row(box) or {}).get("gf1") == "0", 5)
        check(bool(ok), "tripped drive 1: the gate's fault cleared")
        check(rig.cmd("gate 2 fault-persistent").startswith("ok"), "rig: drive 2 trips for good")
        ok = wait_for(lambda: int((last_row(box) or {}).get("gf2", "0")) & 4, 10 / SCALE + 5)
        check(bool(ok), "persistent trip of drive 2: actuator fault latched")
        reply = ctl(box.sock, "rearm")
        check("gate 2: the drive still reports its fault after the reset" in reply and "ok" != reply.strip(),
              f"persistent trip of drive 2: re-arm refused with the reason ({reply.strip()[:200]})")
        check("gate 2: fault reset received; the fault persists" in open(rig.logf.name).read(),
              "persistent trip of drive 2: the drive received the reset")
        check(int((last_row(box) or {}).get("gf2", "0")) & 4, "persistent trip of drive 2: still latched")
        rig.cmd("gate 2 ok")
        time.sleep(2 / SCALE + 0.2)
        reply = ctl(box.sock, "rearm")
        check(reply.strip() == "ok", f"drive 2 repaired: re-arm answers ok ({reply.strip()[:200]})")
        ok = wait_for(lambda: all((last_row(box) or {}).get(f"gf{g}") == "0" for g in (1, 2, 3)), 5)
        check(bool(ok), "drive 2 repaired: every gate's fault cleared (gate 3's stall too, its cause gone)")

        # 3. the rig killed: every sensor and gate lost; the firmware keeps running, every pool's
        # fault latches, nothing is commanded; the rig restarted: reconnected, faults stay latched
        # until re-armed.
        rig.kill()
        ok = wait_for(lambda: all((last_row(box) or {}).get(k, "0") != "0" for k in ("f1", "f2", "f3")),
                      30 / SCALE + 5)
        check(bool(ok), "rig killed: every pool's level fault latched")
        check(box.p.poll() is None, "rig killed: the firmware keeps running")
        ok = wait_for(lambda: all((last_row(box) or {}).get(f"gf{g}", "0") != "0" for g in (1, 2, 3)),
                      30 / SCALE + 5)
        check(bool(ok), "rig killed: every gate's fault latched (stale)")
        st = box.status()
        check("DOWN" in st, "rig killed: the status shows the link down")
        rig = Rig(d, ["--modbus-tcp", f"127.0.0.1:{port}", "--gates", "modbus"], name="rig2")
        time.sleep(3.0)  # reconnect with backoff
        st = box.status()
        check("127.0.0.1:%d: connected" % port in st, "rig back: the firmware reconnected")
        log = box.log()
        check(re.search(r"error +field link tcp:127\.0\.0\.1:%d is DOWN" % port, log) is not None,
              "rig killed: the log says the link went down (at error priority)")
        check(re.search(r"field link tcp:127\.0\.0\.1:%d is back after [0-9.]+ s" % port, log) is not None,
              "rig back: the log says the link came back")
        r = last_row(box)
        check(r["f1"] != "0", "rig back: faults stay latched until an operator re-arms")
        ctl(box.sock, "rearm")
        ok = wait_for(lambda: all((last_row(box) or {}).get(k, "1") == "0"
                                  for k in ("f1", "f2", "f3", "gf1", "gf2", "gf3")), 5)
        check(bool(ok), "rig back: re-arm clears every fault")
        # nothing bad reached a gate: every command the rig took was finite and within travel
        rows = read_csv(rig.trace) + read_csv(os.path.join(d, "rig.csv"))
        pos = [float(x[f"gate_{g}_m"]) for x in rows for g in (1, 2, 3)]
        check(all(math.isfinite(p) and 0.0 <= p <= 1.0 for p in pos), "every gate position within travel")
        st = rig.cmd("status")
        check("rejected=0" in st.replace(" ", "") or "rejected" not in st,
              f"the rig refused no command write ({st[:160]})")
        # 4. the controller crashes (SIGKILL): the gates keep their last command until their own
        # loss-of-signal stop; `acequia safe-stop` (the unit's ExecStopPost) halts them at once.
        ctl(box.sock, "setpoint", "1", "0.82")
        time.sleep(20 / SCALE)
        check("enabled=1,1,1" in rig.cmd("status").replace(" ", ""), "before the crash: every gate enabled")
        box.p.kill()
        box.p.wait()
        r = subprocess.run([ACEQUIA, "safe-stop", "--config", box.cfg], capture_output=True, text=True, timeout=30)
        check(r.returncode == 0 and "halt" in r.stdout, f"safe-stop after a crash: exit {r.returncode}: "
              + (r.stdout + r.stderr).strip()[-200:])
        st = rig.cmd("status")
        check("enabled=0,0,0" in st.replace(" ", ""), f"safe-stop: every gate halted at the rig ({st[:120]})")
        # 5. safe-stop again with gate 2's position unreadable (its encoder failed: reads get an
        # exception, writes are taken). Its opening is unknown, so it gets the halt with enable off
        # and no new target: the control word only. It used to get the closed end of travel
        # (0.05 m) as its target -- a drive acting on a target write would close its gate.
        targets = lambda line: [float(x) for x in re.search(r"targets=([0-9.,]+)", line).group(1).split(",")]
        before = targets(rig.cmd("status"))
        rig.cmd("gate 2 unreadable")
        r = subprocess.run([ACEQUIA, "safe-stop", "--config", box.cfg], capture_output=True, text=True, timeout=30)
        check(r.returncode == 3 and "gate 2" in r.stderr, f"safe-stop, gate 2 unreadable: exit 3 naming gate 2 "
              f"(exit {r.returncode}: {(r.stdout + r.stderr).strip()[-200:]})")
        st = rig.cmd("status")
        after = targets(st)
        check(after[1] == before[1], f"safe-stop, gate 2 unreadable: its target kept ({before[1]:.4f} m), no "
              f"new target written (now {after[1]:.4f} m)")
        check(abs(after[1] - 0.05) > 1e-6 or abs(before[1] - 0.05) < 1e-6,
              "safe-stop, gate 2 unreadable: not the closed end of travel")
        check("enabled=0,0,0" in st.replace(" ", ""), f"safe-stop, gate 2 unreadable: every gate halted ({st[:120]})")
        rig.cmd("gate 2 ok")
    finally:
        rc = box.stop()
        rig.stop()
    check(rc in (0, -9), f"faults: the firmware stopped cleanly on SIGTERM or was the one killed (exit {rc})")


def can_gates():
    return """bus = "can"
node_ids = [1, 2, 3]
controller_node = 100"""


def test_can(d):
    """Gates on CAN inside the vcan VM; sensors on Modbus TCP (the VM's loopback)."""
    d = tempfile.mkdtemp(prefix="bench-can-", dir=BUILD)  # shared with the VM
    vm = os.path.join(SRC, "tests", "vm", "vcan-vm")
    sched = os.path.join(d, "s1.csv")
    with open(sched, "w") as f:
        f.write(f"t_s,pool,level_m\n{SCHED_T},1,{0.80 + STEP:.2f}\n")
    can = "[can]\ninterface = \"vcan0\"\n"
    with open(os.path.join(d, "s1.toml"), "w") as f:
        f.write(box_config(d + "/s1", modbus_tcp(15140, "[11, 12, 13]"), can_gates(), schedule=sched, extra=can,
                           state="/tmp/bench-vm/s1", scale=CAN_SCALE))  # Unix sockets cannot live on the 9p share
    with open(os.path.join(d, "faults.toml"), "w") as f:
        f.write(box_config(d, modbus_tcp(15140, "[11, 12, 13]"), can_gates(), extra=can, state="/tmp/bench-vm/state",
                           scale=CAN_SCALE))
    ref = reference(d)
    cmd = [vm, "--share", BUILD, "--share", SRC, "--timeout", "300", "--add", "/usr/bin/socat", "--add", ACEQUIA, "--add", CTL, "--add", RIG,
           "--", "bash", os.path.join(SRC, "tests", "bench_can_vm.sh"), ACEQUIA, CTL, RIG,
           os.path.join(SITE, "site.toml"), d, str(CAN_SCALE), str(DURATION + 20)]
    env = dict(os.environ, ACEQUIA_VM_RT="10") if RIG_RT else None  # the VM is the rig's machine
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    print(r.stdout[-2000:])
    check(r.returncode == 0 and "bench_can_vm: done" in r.stdout, f"the VM ran the CAN bench (exit {r.returncode})")
    if r.returncode != 0:
        print(r.stderr[-3000:])
    rd = lambda n: open(os.path.join(d, n)).read() if os.path.exists(os.path.join(d, n)) else ""
    check("s1 exit 0" in rd("s1.rc"), "can: the firmware ran S1 on CAN gates and stopped cleanly")
    check("gates CAN vcan0" in rd("s1.log"), "can: the firmware ran on the SocketCAN gate backend")
    tele = read_csv(os.path.join(d, "s1", "log", "telemetry.csv"))
    faults = [x for x in tele if any(x[k] != "0" for k in ("f1", "f2", "f3", "gf1", "gf2", "gf3"))]
    check(not faults, f"can: no fault during S1 ({len(faults)} rows with faults)")
    compare_with_reference(ref, tele, "can")
    st = {n: rd(n + ".status") for n in ("0-steady", "1-heartbeat-lost", "2-heartbeat-back-rearmed",
                                          "2a-drive-tripped", "2b-drive-rearmed", "2c-drive-persistent",
                                          "2d-drive-repaired", "3-bus-off",
                                          "4-bus-back", "5-bus-back-rearmed", "6-if-down", "7-if-up",
                                          "8-if-up-rearmed")}
    gate_line = lambda s, g: next((l for l in s.splitlines() if l.startswith(f"gate {g} ")), "")
    check(all("faults -" in gate_line(st["0-steady"], g) for g in (1, 2, 3)),
          "can faults: steady state without gate faults")
    g2 = gate_line(st["1-heartbeat-lost"], 2)
    check("unreadable" in g2, f"heartbeat of gate 2 lost: its fault latched ({g2.strip()})")
    check("unreadable" not in gate_line(st["1-heartbeat-lost"], 1) and "unreadable" not in gate_line(st["1-heartbeat-lost"], 3),
          "heartbeat of gate 2 lost: gates 1 and 3 unaffected")
    check("unreadable" not in gate_line(st["2-heartbeat-back-rearmed"], 2), "heartbeat back: re-arm clears gate 2")
    rl = rd("rig-faults.log")
    check("actuator-fault" in gate_line(st["2a-drive-tripped"], 1), "can: drive 1 trips: its fault latched")
    check(rd("2a-rearm.reply").startswith("ok") and "rc 0" in rd("2a-rearm.reply"),
          f"can: tripped drive 1: re-arm answers ok ({rd('2a-rearm.reply').strip()[:200]})")
    check("gate 1: fault reset received: fault cleared" in rl, "can: drive 1 received the reset over CAN and cleared")
    check("faults -" in gate_line(st["2b-drive-rearmed"], 1), "can: tripped drive 1: the gate's fault cleared")
    r2c = rd("2c-rearm.reply")
    check("gate 2: the drive still reports its fault after the reset" in r2c and "rc 1" in r2c,
          f"can: persistent trip of drive 2: re-arm refused with the reason ({r2c.strip()[:200]})")
    check("gate 2: fault reset received; the fault persists" in rl, "can: drive 2 received the reset")
    check("actuator-fault" in gate_line(st["2c-drive-persistent"], 2), "can: persistent trip: still latched")
    check(rd("2d-rearm.reply").startswith("ok") and all("faults -" in gate_line(st["2d-drive-repaired"], g)
                                                         for g in (1, 2, 3)),
          f"can: drive 2 repaired: re-arm ok, every gate clear ({rd('2d-rearm.reply').strip()[:200]})")
    s3 = st["3-bus-off"]
    check("DOWN" in s3 and "bus-off 1" in s3, "bus-off: the CAN bus is reported down, bus-off counted")
    check(all("unreadable" in gate_line(s3, g) for g in (1, 2, 3)), "bus-off: every gate's fault latched")
    s4 = st["4-bus-back"]
    check("vcan0: up" in s4 and "restarted 1" in s4, "bus back: restarted, up again after the gates were re-read")
    check(all("unreadable" in gate_line(s4, g) for g in (1, 2, 3)), "bus back: faults stay latched until re-armed")
    check(all("unreadable" not in gate_line(st["5-bus-back-rearmed"], g) for g in (1, 2, 3)), "bus back: re-arm clears them")
    s6, s7, s8 = rd("6-if-down.status"), rd("7-if-up.status"), rd("8-if-up-rearmed.status")
    check("vcan0: DOWN" in s6 and "interface lost 0" not in s6 and
          all("unreadable" in gate_line(s6, g) for g in (1, 2, 3)),
          "interface down: the bus is reported down, every gate's fault latched")
    check("vcan0: up" in s7, "interface up again: the socket works again, the bus is up")
    check(all("unreadable" not in gate_line(s8, g) for g in (1, 2, 3)), "interface back: re-arm clears the gates")
    check("faults exit 0" in rd("faults.rc"), "can faults: the firmware stopped cleanly")
    rows = read_csv(os.path.join(d, "rig-faults.csv"))
    pos = [float(x[f"gate_{g}_m"]) for x in rows for g in (1, 2, 3)]
    check(all(math.isfinite(p) and 0.0 <= p <= 1.0 for p in pos), "can faults: every gate position within travel")
    if not FAILED:
        shutil.rmtree(d, ignore_errors=True)
    else:
        for n in ("s1.log", "faults.log", "rig.log", "rig-faults.log") + tuple(k + ".status" for k in st):
            print(f"---- {n}\n" + rd(n)[-2500:])


def main():
    which = sys.argv[1] if len(sys.argv) > 1 else "tcp"
    d = tempfile.mkdtemp(prefix=f"acequia-bench-{which}-")
    try:
        {"tcp": test_tcp, "rtu": test_rtu, "faults": test_faults, "can": test_can, "profiles": test_profiles,
         "sv": test_sv}[which](d)
    except Exception as e:  # a crash of the harness is a failure too, with its cause
        import traceback
        traceback.print_exc()
        FAILED.append(repr(e))
    if FAILED:
        print(f"{len(FAILED)} check(s) failed; files kept in {d}")
        for f in (os.path.join(d, "acequia.log"), os.path.join(d, "rig.log")):
            if os.path.exists(f):
                print(f"---- {f} (tail)")
                print("".join(open(f).readlines()[-30:]))
        sys.exit(1)
    shutil.rmtree(d, ignore_errors=True)
    print("all checks passed")


if __name__ == "__main__":
    main()
