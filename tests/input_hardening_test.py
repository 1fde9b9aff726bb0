#!/usr/bin/env python3
"""Bad input never crashes or hangs the tools: paths that are FIFOs or /dev/zero, tiny time steps
that used to overflow the delay conversion (sensors.fine_step_s = 1e-9, pi.sim_step_s = 1e-12, a
gains file with Ts below the sensor period). Every case must end within its timeout with exit 2
and a message naming the file and the key, never with a signal."""
import os
import re
import subprocess
import sys
import tempfile

BUILD = os.environ.get("ACEQUIA_BUILD", "build")
SRC = os.environ.get("ACEQUIA_SRC", os.getcwd())
SITE = os.path.join(SRC, "deploy", "sites", "pac-upc")
ACEQUIA = os.path.join(BUILD, "bin", "acequia-sitl")  # the simulated canal: the SITL build of the firmware
SIM = os.path.join(BUILD, "bin", "acequia-sim")
DESIGN = os.path.join(BUILD, "bin", "acequia-design")

failures = []


def run(what, cmd, expect, timeout=60):
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        failures.append(f"{what}: hung (no answer within {timeout} s)")
        print(f"FAIL  {what}: hung")
        return
    out = r.stdout + r.stderr
    ok = r.returncode == 2 and re.search(expect, out) is not None
    print(f"{'ok  ' if ok else 'FAIL'}  {what}: exit {r.returncode}")
    if not ok:
        failures.append(f"{what}: exit {r.returncode} (want 2 and /{expect}/):\n{out[-1500:]}")


def main():
    d = tempfile.mkdtemp(prefix="acequia-input-")
    fifo = os.path.join(d, "input.fifo")
    os.mkfifo(fifo)
    site = os.path.join(SITE, "site.toml")
    gains = os.path.join(SITE, "gains.toml")
    ctl = os.path.join(SITE, "controller.toml")
    s1 = os.path.join(SITE, "scenarios", "s1_pool1_step.toml")

    def cfg(extra="", site_path=site, gains_path=gains):
        p = os.path.join(d, "box.toml")
        with open(p, "w") as f:
            f.write(f'[site]\nfile = "{site_path}"\ngains = "{gains_path}"\n'
                    f'[realtime]\npriority = 0\nlock_memory = false\n'
                    f'[logging]\ndirectory = "{d}/log"\n[state]\ndirectory = "{d}/state"\n{extra}')
        return p

    # Paths that are not regular files: refused at once, never read (a FIFO would block forever).
    for name, path in (("a FIFO", fifo), ("/dev/zero", "/dev/zero"), ("a directory", d)):
        run(f"acequia check --config {name}", [ACEQUIA, "check", "--config", path], "not a regular file")
        run(f"acequia check, site.file is {name}", [ACEQUIA, "check", "--config", cfg(site_path=path)],
            r"site\.file names .*not a regular file")
        run(f"acequia check, hal.scenario is {name}",
            [ACEQUIA, "check", "--config", cfg(f'[hal]\nscenario = "{path}"\n')],
            r"hal\.scenario names .*not a regular file")
        run(f"acequia-sim --scenario {name}", [SIM, "--scenario", path, "--out", os.path.join(d, "o")],
            "not a regular file")
        run(f"acequia-design --controller {name}",
            [DESIGN, "--site", site, "--controller", path, "--out", os.path.join(d, "g.toml")],
            "not a regular file")
        run(f"acequia-design --site {name}",
            [DESIGN, "--site", path, "--controller", ctl, "--out", os.path.join(d, "g.toml")],
            "not a regular file")

    # Tiny steps: refused naming the key, before anything is discretised.
    with open(s1) as f:
        text = f.read()
    tiny = os.path.join(d, "tiny_step.toml")
    with open(tiny, "w") as f:
        f.write(text.replace('site = "../site.toml"', f'site = "{site}"') + "\n[sensors]\nfine_step_s = 1e-9\n")
    run("acequia-sim, sensors.fine_step_s = 1e-9", [SIM, "--scenario", tiny, "--out", os.path.join(d, "o")],
        r"sensors\.fine_step_s = 1e-09 s is too short for pool 1")
    run("acequia run --virtual, scenario with sensors.fine_step_s = 1e-9",
        [ACEQUIA, "run", "--virtual", "--duration", "10", "--config", cfg(f'[hal]\nscenario = "{tiny}"\n')],
        r"sensors\.fine_step_s = 1e-09 s is too short")
    with open(ctl) as f:
        ctext = f.read()
    tiny_pi = os.path.join(d, "controller_tiny_pi.toml")
    with open(tiny_pi, "w") as f:
        f.write(ctext.replace("sim_step_s = 0.1", "sim_step_s = 1e-12"))
    run("acequia-design, pi.sim_step_s = 1e-12",
        [DESIGN, "--site", site, "--controller", tiny_pi, "--out", os.path.join(d, "g.toml")],
        r"pi\.sim_step_s.*too short")
    with open(gains) as f:
        gtext = f.read()
    # A gains file claiming Ts below its sensor period (checksum recomputed, so only the values are wrong).
    import hashlib
    body = gtext[: gtext.index("[checksum]")].replace("ts_s = 10", "ts_s = 1e-9", 1)
    bad_gains = os.path.join(d, "gains_tiny_ts.toml")
    with open(bad_gains, "w") as f:
        f.write(body + '[checksum]\nsha256 = "' + hashlib.sha256(body.encode()).hexdigest() + '"\n')
    run("acequia check, gains with Ts = 1e-9 s",
        [ACEQUIA, "check", "--config", cfg("[loop]\ncontrol_period_s = 1e-9\n", gains_path=bad_gains)],
        r"(dimensions\.ts_s|loop\.control_period_s)")
    run("acequia check, gains with Ts below the sensor period (config at 10 s)",
        [ACEQUIA, "check", "--config", cfg(gains_path=bad_gains)], r"dimensions\.ts_s")

    # Numbers from a scenario are parsed strictly: a pool of 2^40 + 1 used to be truncated to pool 1.
    for key, val in (("pool", 2 ** 40 + 1), ("pool", 0), ("pool", -2147483648)):
        big = os.path.join(d, f"big_{key}_{abs(val)}.toml")
        with open(big, "w") as f:
            f.write(f'[scenario]\nname = "x"\nduration_s = 10\nsite = "{site}"\n'
                    f'[[events]]\nt_s = 1\nkind = "setpoint_step"\n{key} = {val}\nvalue = 0.1\n')
        run(f"acequia-sim, setpoint_step {key} = {val}", [SIM, "--scenario", big, "--out", os.path.join(d, "o")],
            r"events\[0\]\.pool must be a pool number 1\.\.8")

    # Issue 20, items 8 and 12: scenario values are bounded by what the canal can do, refused naming the
    # key. A setpoint step of 1e300 used to run (the step silently not applied, metrics inf); a sensor
    # noise of 1e300 was refused as "level sensor gives no usable value", naming no key.
    for what, events, sensors, expect in (
            ("setpoint_step value = 1e300", 'kind = "setpoint_step"\npool = 1\nvalue = 1e300\n', "",
             r"events\[0\]\.value must be in \[-0\.65, 0\.55\] m .*operating band"),
            ("setpoint_step to 0 m", 'kind = "setpoint_step"\npool = 2\nvalue = -0.8\n', "",
             r"events\[0\]\.value must be in \[-0\.65, 0\.55\] m"),
            ("offtake value = 1e300", 'kind = "offtake"\npool = 2\nvalue = 1e300\n', "",
             r"events\[0\]\.value must be within \+-62\.5"),
            ("sensors.noise_std_m = 1e300", 'kind = "setpoint_step"\npool = 1\nvalue = 0.1\n',
             "[sensors]\nnoise_std_m = 1e300\n", r"sensors\.noise_std_m must be in \[0, 0\.075\] m"),
            ("hal_hang value = 1e300", 'kind = "hal_hang"\npool = 1\nvalue = 1e300\n', "",
             r"events\[0\]\.value must be in \[0, 60\] s")):
        sc = os.path.join(d, "bounded_" + re.sub(r"[^a-z0-9]+", "_", what) + ".toml")
        with open(sc, "w") as f:
            f.write(f'[scenario]\nname = "x"\nduration_s = 600\nsite = "{site}"\n{sensors}'
                    f'[[events]]\nt_s = 1\n{events}')
        run(f"acequia-sim, {what}", [SIM, "--scenario", sc, "--out", os.path.join(d, "o")], re.escape(sc) + ": " + expect)
        run(f"acequia check, scenario with {what}", [ACEQUIA, "check", "--config", cfg(f'[hal]\nscenario = "{sc}"\n')],
            re.escape(sc) + ": " + expect)

    if failures:
        print(f"\n{len(failures)} failures:")
        for f in failures:
            print(f)
        return 1
    print("input hardening: all cases refused cleanly")
    return 0


if __name__ == "__main__":
    sys.exit(main())
