#!/usr/bin/env python3
"""Nothing acknowledged is lost (issue 20): the firmware is killed (SIGKILL: no shutdown, no last
save) at ACEQUIA_CRASH_KILLS (500) random moments -- right after a command was answered, with a
command in flight, around fault latches (a scenario latches sensor and gate faults every few seconds
of plant time), around the periodic saves (every 50 ms) -- and restarted on the same state
directory each time. After every kill the state file must be whole (checksum, version); after every
restart each acknowledged item must be there:

  - a setpoint, mode or manual opening answered "ok" (or one still in flight at the kill, which may
    or may not have been applied: either value is accepted, nothing else);
  - every fault `status` showed latched (status answers only once what it shows is durable) stays
    latched, unless a re-arm was sent after that status; an acknowledgement shown stays shown while
    the fault is unchanged.

ACEQUIA_CRASH_SEED picks the random sequence (printed); ACEQUIA_CRASH_SAVE_PERIOD the periodic save
(0.05 s; an older firmware needs >= 1). Prints a summary line per 50 rounds and the
totals; fails on the first violation with the round's history."""
import hashlib
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
from testlib import CTL, Box, sim_config  # noqa: E402

KILLS = int(os.environ.get("ACEQUIA_CRASH_KILLS", "500"))
SEED = int(os.environ.get("ACEQUIA_CRASH_SEED", str(int(time.time()) % 100000)))
SCALE = 100.0
SAVE_PERIOD = float(os.environ.get("ACEQUIA_CRASH_SAVE_PERIOD", "0.05"))
N_POOLS, N_GATES = 3, 3
MODES = ["auto", "pi", "hold", "manual"]

SCENARIO = """[scenario]
name = "crash"
duration_s = 100000
[[events]]
t_s = 3.0
kind = "sensor_nan"
pool = 1
[[events]]
t_s = 12.0
kind = "sensor_ok"
pool = 1
[[events]]
t_s = 6.0
kind = "sensor_nan"
pool = 3
[[events]]
t_s = 18.0
kind = "sensor_ok"
pool = 3
[[events]]
t_s = 9.0
kind = "gate_fault"
gate = 2
[[events]]
t_s = 14.0
kind = "gate_ok"
gate = 2
[[events]]
t_s = 20.0
kind = "sensor_stale"
pool = 2
[[events]]
t_s = 32.0
kind = "sensor_ok"
pool = 2
"""

POOL_RE = re.compile(r"^pool (\d+) \([^)]*\): level \S+ m setpoint \S+ m \(target ([-0-9.]+)\) .* faults (\S+)(.*)$")
GATE_RE = re.compile(r"^gate (\d+) \([^)]*\): mode (\S+) driven-by .* faults (\S+)(.*)$")


def parse_status(text):
    pools, gates = {}, {}
    for line in text.splitlines():
        m = POOL_RE.match(line)
        if m:
            faults = set() if m.group(3) == "-" else set(m.group(3).split(","))
            pools[int(m.group(1))] = {"target": float(m.group(2)), "faults": faults,
                                      "acked": "(acknowledged)" in m.group(4)}
        m = GATE_RE.match(line)
        if m:
            faults = set() if m.group(3) == "-" else set(m.group(3).split(","))
            gates[int(m.group(1))] = {"mode": m.group(2), "faults": faults, "acked": "(acknowledged)" in m.group(4)}
    if len(pools) != N_POOLS or len(gates) != N_GATES:
        raise AssertionError("status not understood:\n" + text)
    return pools, gates


def file_is_whole(path):
    with open(path, "rb") as f:
        text = f.read().decode()
    pos = text.rfind("\n[checksum]\n")
    if pos < 0:
        return False, "no checksum"
    body = text[: pos + 1]
    m = re.search(r'sha256 = "([0-9a-f]+)"', text[pos:])
    if not m or hashlib.sha256(body.encode()).hexdigest() != m.group(1):
        return False, "checksum does not match"
    if "version = 2\n" not in body:
        return False, "not version 2"
    return True, ""


class Expect:
    """What the next restart must show: per item the set of acceptable values (None: no constraint)."""

    def __init__(self):
        self.target = {p: {0.8} for p in range(1, N_POOLS + 1)}
        self.mode = {g: {"auto"} for g in range(1, N_GATES + 1)}
        self.manual = {g: None for g in range(1, N_GATES + 1)}
        # From the last status: faults that must stay latched, and acknowledgements shown.
        self.pool_faults = {p: set() for p in range(1, N_POOLS + 1)}
        self.gate_faults = {g: set() for g in range(1, N_GATES + 1)}
        self.pool_acked = {p: False for p in range(1, N_POOLS + 1)}
        self.gate_acked = {g: False for g in range(1, N_GATES + 1)}

    def command(self, words, acked):
        """A command answered ok (acked) or in flight (not acked: either the old or the new value)."""
        k = words[0]
        if k == "setpoint":
            p, v = int(words[1]), float(words[2])
            self.target[p] = {v} if acked else self.target[p] | {v}
        elif k == "mode":
            gates = range(1, N_GATES + 1) if words[1] == "all" else [int(words[1])]
            for g in gates:
                self.mode[g] = {words[2]} if acked else self.mode[g] | {words[2]}
                if words[2] == "manual":
                    self.manual[g] = None  # the opening it stood at
        elif k == "manual":
            g, v = int(words[1]), float(words[2])
            self.mode[g] = {"manual"} if acked else self.mode[g] | {"manual"}
            self.manual[g] = {v} if acked else None
        elif k == "rearm":
            # Faults whose cause is gone clear; what stays latched is whatever the next status shows.
            for p in self.pool_faults:
                self.pool_faults[p] = set()
                self.pool_acked[p] = False
            for g in self.gate_faults:
                self.gate_faults[g] = set()
                self.gate_acked[g] = False
        elif k == "ack":
            pass  # shown by the next status

    def status(self, pools, gates):
        for p, v in pools.items():
            self.pool_faults[p] = set(v["faults"])
            self.pool_acked[p] = v["acked"]
        for g, v in gates.items():
            self.gate_faults[g] = set(v["faults"])
            self.gate_acked[g] = v["acked"]

    def check(self, pools, gates, manual_m, history):
        errors = []
        for p in range(1, N_POOLS + 1):
            if not any(abs(pools[p]["target"] - v) < 5e-5 for v in self.target[p]):
                errors.append(f"pool {p} target {pools[p]['target']} not in {sorted(self.target[p])}")
            if not self.pool_faults[p] <= pools[p]["faults"]:
                errors.append(f"pool {p} faults {pools[p]['faults']} lost some of {self.pool_faults[p]}")
            if self.pool_acked[p] and pools[p]["faults"] == self.pool_faults[p] and not pools[p]["acked"]:
                errors.append(f"pool {p}: its acknowledgement was lost")
        for g in range(1, N_GATES + 1):
            if gates[g]["mode"] not in self.mode[g]:
                errors.append(f"gate {g} mode {gates[g]['mode']} not in {sorted(self.mode[g])}")
            if not self.gate_faults[g] <= gates[g]["faults"]:
                errors.append(f"gate {g} faults {gates[g]['faults']} lost some of {self.gate_faults[g]}")
            if self.gate_acked[g] and gates[g]["faults"] == self.gate_faults[g] and not gates[g]["acked"]:
                errors.append(f"gate {g}: its acknowledgement was lost")
            if self.manual[g] is not None and gates[g]["mode"] == "manual" and self.mode[g] == {"manual"}:
                if not any(abs(manual_m[g - 1] - v) < 5e-5 for v in self.manual[g]):
                    errors.append(f"gate {g} manual opening {manual_m[g - 1]} not in {sorted(self.manual[g])}")
        if errors:
            raise AssertionError("after the restart:\n  " + "\n  ".join(errors) + "\nhistory of the round:\n  " +
                                 "\n  ".join(history))


def random_command(rng):
    k = rng.random()
    if k < 0.35:
        w = ["setpoint", str(rng.randint(1, N_POOLS)), f"{rng.uniform(0.76, 0.84):.4f}"]
        if rng.random() < 0.3:
            w.append("0.001")
        return w
    if k < 0.55:
        return ["mode", rng.choice(["1", "2", "3", "all"]), rng.choice(MODES)]
    if k < 0.7:
        return ["manual", str(rng.randint(1, N_GATES)), f"{rng.uniform(0.1, 0.5):.4f}"]
    if k < 0.85:
        return ["rearm"]
    return ["ack"]


def ctl(sock, words):
    r = subprocess.run([CTL, "--socket", sock, "--timeout", "10"] + words, capture_output=True, text=True,
                       timeout=20)
    return r.returncode, r.stdout + r.stderr


def main():
    rng = random.Random(SEED)
    print(f"crash_test: {KILLS} kills, seed {SEED}", flush=True)
    d = tempfile.mkdtemp(prefix="acequia_crash_")
    sc = os.path.join(d, "crash.toml")
    with open(sc, "w") as f:
        f.write(SCENARIO)
    cfg = sim_config(d, scale=SCALE, scenario=sc).replace(
        f'[state]\ndirectory = "{d}/state"\n', f'[state]\ndirectory = "{d}/state"\nsave_period_s = {SAVE_PERIOD}\n')
    assert "save_period_s" in cfg
    state = os.path.join(d, "state", "state.toml")
    exp = Expect()
    counts = {"kills": 0, "acked": 0, "in_flight": 0, "in_flight_applied": 0, "faults_seen": 0, "restarts_checked": 0,
              "after_ack": 0, "mid_command": 0, "random_moment": 0}
    t0 = time.monotonic()
    try:
        prev = []
        for rnd in range(KILLS):
            history = []
            b = Box(d, cfg)
            rc, out = ctl(b.sock, ["status"])
            if rc != 0:
                raise AssertionError(f"round {rnd}: status after the restart failed: {out}\n{b.log()}")
            pools, gates = parse_status(out)
            manual_m = [0.0] * N_GATES
            if os.path.exists(state):
                with open(state) as f:
                    m = re.search(r"manual_m = \[([^\]]*)\]", f.read())
                    manual_m = [float(x) for x in m.group(1).split(",")]
            if rnd > 0:
                exp.check(pools, gates, manual_m, prev + [f"restart status:\n{out}", "restart log:\n" + b.log()])
                counts["restarts_checked"] += 1
            exp.status(pools, gates)
            # A few commands and looks, then the kill.
            for _ in range(rng.randint(0, 5)):
                if rng.random() < 0.3:
                    rc, out = ctl(b.sock, ["status"])
                    if rc == 0:
                        pools, gates = parse_status(out)
                        exp.status(pools, gates)
                        counts["faults_seen"] += sum(len(v["faults"]) > 0 for v in pools.values())
                        history.append("status: " + "; ".join(
                            f"p{p} {sorted(v['faults'])}{' acked' if v['acked'] else ''}" for p, v in pools.items()))
                    continue
                w = random_command(rng)
                rc, out = ctl(b.sock, w)
                history.append(f"{' '.join(w)} -> {rc} {out.strip()}")
                if rc == 0:
                    exp.command(w, acked=True)
                    counts["acked"] += 1
                elif w[0] == "rearm":
                    exp.command(w, acked=True)  # refused ("still latched"), it still cleared what it could
                elif rc == 2:
                    raise AssertionError(f"round {rnd}: {' '.join(w)} failed: {out}\n{b.log()}")
                if rng.random() < 0.3:
                    time.sleep(rng.uniform(0.0, 0.05))
            how = rng.random()
            if how < 0.25:
                counts["after_ack"] += 1  # at once after the last answer
            elif how < 0.6:
                # A command in flight: it may or may not be applied; if it was answered ok, it must be there.
                w = random_command(rng)
                p = subprocess.Popen([CTL, "--socket", b.sock, "--timeout", "5"] + w, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
                time.sleep(rng.uniform(0.0, 0.03))
                b.p.send_signal(signal.SIGKILL)
                out = p.communicate(timeout=10)[0]
                acked = p.returncode == 0 and out == "ok\n"
                history.append(f"{' '.join(w)} in flight -> {p.returncode} {out.strip()}")
                if not acked and w[0] == "rearm":
                    exp.command(w, acked=True)  # a re-arm in flight: no fault constraint
                else:
                    exp.command(w, acked=acked)
                counts["in_flight_applied" if acked else "in_flight"] += 1
                counts["mid_command"] += 1
            else:
                time.sleep(rng.uniform(0.0, 0.4))  # around the scenario's latches and the periodic saves
                counts["random_moment"] += 1
            b.p.send_signal(signal.SIGKILL)
            b.p.wait()
            b.logf.close()
            counts["kills"] += 1
            if os.path.exists(state):
                ok, why = file_is_whole(state)
                if not ok:
                    raise AssertionError(f"round {rnd}: the state file is torn ({why})")
                with open(state) as f:
                    history.append("state file after the kill:\n" + f.read())
            history.append("log of the killed run:\n" + b.log())
            prev = history
            if (rnd + 1) % 50 == 0:
                print(f"crash_test: {rnd + 1} kills, {time.monotonic() - t0:.0f} s: {counts}", flush=True)
        # The last restart, checked too.
        b = Box(d, cfg)
        rc, out = ctl(b.sock, ["status"])
        with open(state) as f:
            m = re.search(r"manual_m = \[([^\]]*)\]", f.read())
        exp.check(*parse_status(out), [float(x) for x in m.group(1).split(",")], [out])
        counts["restarts_checked"] += 1
        b.stop()
    finally:
        shutil.rmtree(d, ignore_errors=True)
    print(f"crash_test: passed: {counts['kills']} kills, {counts['restarts_checked']} restarts checked, "
          f"{counts['acked']} commands answered ok, {counts['mid_command']} kills with a command in flight "
          f"({counts['in_flight_applied']} of them answered ok before the kill), {counts['after_ack']} right after "
          f"an answer, {counts['random_moment']} at a random moment, {counts['faults_seen']} latched faults seen; "
          f"every state file whole; {time.monotonic() - t0:.0f} s")


if __name__ == "__main__":
    main()
