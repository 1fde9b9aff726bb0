#!/usr/bin/env python3
"""The field HAL's configuration: every bad [hal.sensors] / [hal.gates] is refused by `acequia
check` with exit 2, naming the file and the key; a good one passes; `acequia run` with devices
that do not answer refuses to start (exit 3, nothing commanded) and names them."""
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from testlib import ACEQUIA_FIELD as ACEQUIA, BIN, SITE, SRC  # noqa: E402,F401

SENSORS = """transport = "tcp"
host = "127.0.0.1"
port = 15190
unit_ids = [11, 12, 13]
poll_period_s = 0.05"""
CAN = """bus = "can"
node_ids = [1, 2, 3]"""


def config(d, sensors=SENSORS, gates=CAN, hal_extra="", scale=1.0):
    return f"""[site]
file = "{SITE}/site.toml"
gains = "{SITE}/gains.toml"
[hal]
kind = "field"
time_scale = {scale}
{hal_extra}
[hal.sensors]
{sensors}
[hal.gates]
{gates}
[realtime]
priority = 0
lock_memory = false
[logging]
directory = "{d}/log"
[state]
directory = "{d}/state"
"""


BADPROFILE = os.path.join(tempfile.gettempdir(), "acequia-bad-profile.toml")


def main():
    with open(os.path.join(SRC, "deploy", "devices", "acequia-level-sensor.toml")) as f, open(BADPROFILE, "w") as g:
        g.write(f.read().replace("[level]\ntable", "[level]\nadress = 3\ntable"))
    failed = []
    d = tempfile.mkdtemp(prefix="acequia-fieldcfg-")
    p = os.path.join(d, "acequia.toml")

    def check(text):
        with open(p, "w") as f:
            f.write(text)
        r = subprocess.run([ACEQUIA, "check", "--config", p], capture_output=True, text=True, timeout=30)
        return r.returncode, r.stdout + r.stderr

    rc, out = check(config(d))
    ok = rc == 0 and "gates CAN can0 nodes [1,2,3]" in out and "WARNING" not in out
    print(("ok    " if ok else "FAIL  ") + "good field config passes and is summarised")
    if not ok:
        failed.append(out)
    # valid but unwise: a slow worst-case cycle is a warning, not a refusal
    rc, out = check(config(d, SENSORS + "\nresponse_timeout_s = 1.0\nretries = 2"))
    ok = rc == 0 and "WARNING: sensor link tcp:127.0.0.1:15190" in out and "healthy ones on the link go bad" in out
    print(("ok    " if ok else "FAIL  ") + "a worst-case cycle longer than bad_after_s is warned about (not refused)")
    if not ok:
        failed.append(out)
    # one silent sensor holds up the others by (retries+1) x response_timeout_s: 0.2 s at 20x real
    # time is 4 s of plant time against level_stale_s = 5 s; 0.05 s is 1 s and passes quietly
    rc, out = check(config(d, SENSORS + "\nresponse_timeout_s = 0.1", scale=20.0))
    ok = (rc == 0 and "one silent device holds up every other read on the link by 0.20 s" in out
          and "4.0 s of plant time at 20x" in out and "supervision.level_stale_s (5 s)" in out)
    print(("ok    " if ok else "FAIL  ") + "a silent device holding up the link past half the stale window is warned about")
    if not ok:
        failed.append(out)
    rc, out = check(config(d, SENSORS + "\nresponse_timeout_s = 0.05", scale=20.0))
    ok = rc == 0 and "holds up every other read" not in out
    print(("ok    " if ok else "FAIL  ") + "... and a link that fits the stale window is not")
    if not ok:
        failed.append(out)
    rc, out = check(config(d) + "[can]\nrestart_ms = 0\n")
    ok = rc == 0 and "WARNING: can.restart_ms = 0: after a bus-off" in out
    print(("ok    " if ok else "FAIL  ") + "CAN gates with can.restart_ms = 0 are warned about (not refused)")
    if not ok:
        failed.append(out)
    rtu = """transport = "rtu"
device = "/dev/ttyUSB0"
baud = 19200
parity = "even"
unit_ids = [11, 12, 13]"""
    cases = [
        ("unknown sensor key", config(d, SENSORS + "\nspeed = 3"), "hal.sensors.speed is not a known key"),
        ("unknown transport", config(d, SENSORS.replace('"tcp"', '"udp"')), "hal.sensors.transport must be tcp or rtu"),
        ("host not an address", config(d, SENSORS.replace("127.0.0.1", "plc.local")), "hal.sensors.host must be an IPv4"),
        ("port out of range", config(d, SENSORS.replace("15190", "70000")), "hal.sensors.port must be in 1..65535"),
        ("unit id out of range", config(d, SENSORS.replace("[11, 12, 13]", "[11, 12, 300]")), "hal.sensors.unit_ids"),
        ("one sensor missing", config(d, SENSORS.replace("[11, 12, 13]", "[11, 12]")), "one sensor per pool"),
        ("RTU without device", config(d, rtu.replace('device = "/dev/ttyUSB0"\n', "")), "hal.sensors.device"),
        ("odd baud rate", config(d, rtu.replace("19200", "12345")), "hal.sensors.baud must be a standard rate"),
        ("bad parity", config(d, rtu.replace('"even"', '"mark"')), "hal.sensors.parity must be none, even or odd"),
        ("TCP key on RTU", config(d, rtu + '\nhost = "10.0.0.1"'), 'hal.sensors.host does not apply to transport = "rtu"'),
        ("poll slower than the loop", config(d, SENSORS.replace("0.05", "0.5"), scale=10.0),
         "hal.sensors.poll_period_s 0.5 s is longer than the loop's sensor period"),
        ("unknown gate bus", config(d, gates='bus = "profinet"\nnode_ids = [1, 2, 3]'), "hal.gates.bus must be can or modbus"),
        ("node id out of range", config(d, gates=CAN.replace("[1, 2, 3]", "[1, 2, 200]")), "hal.gates.node_ids[2] must be in 1..127, got 200"),
        ("controller node is a gate", config(d, gates=CAN + "\ncontroller_node = 2"), "hal.gates.controller_node"),
        ("one gate missing", config(d, gates=CAN.replace("[1, 2, 3]", "[1, 2]")), "one actuator per gate"),
        ("heartbeat timeout absurd", config(d, gates=CAN + "\nheartbeat_timeout_s = 0"), "hal.gates.heartbeat_timeout_s"),
        ("gate unit is a sensor on the same link",
         config(d, gates='bus = "modbus"\n' + SENSORS.replace("[11, 12, 13]", "[13, 22, 23]")), "unit 13 is also a level sensor"),
        ("shared link with other settings",
         config(d, gates='bus = "modbus"\n' + SENSORS.replace("[11, 12, 13]", "[21, 22, 23]").replace("0.05", "0.02")),
         "hal.gates.poll_period_s differs from hal.sensors.poll_period_s, but hal.gates shares the link "
         "tcp:127.0.0.1:15190 with hal.sensors"),
        ("profile file missing", config(d, SENSORS + '\nprofile = "/nonexistent/p.toml"'), "/nonexistent/p.toml: cannot open file"),
        ("profile of the wrong kind", config(d, SENSORS + f'\nprofile = "{SRC}/deploy/devices/acequia-gate-actuator.toml"'),
         'profile.kind must be "level-sensor" here'),
        ("profile with a bad key", config(d, SENSORS + f'\nprofile = "{BADPROFILE}"'), "level.adress is not a known key"),
        ("sensor unit twice", config(d, SENSORS.replace("[11, 12, 13]", "[11, 12, 12]")), "unit 12 is listed twice"),
        ("gate node twice", config(d, gates=CAN.replace("[1, 2, 3]", "[1, 1, 2]")), "node 1 is listed twice"),
        ("quality would flap", config(d, SENSORS + "\nuncertain_after_s = 0.01"),
         "hal.sensors.uncertain_after_s 0.01 s is shorter than poll_period_s"),
        ("sensors without kind = field", config(d).replace('kind = "field"', 'kind = "sim"'), "hal.sensors"),
        ("no [hal.gates]", config(d).replace("[hal.gates]\n" + CAN, ""), "hal.gates"),
    ]
    for what, text, expect in cases:
        rc, out = check(text)
        ok = rc == 2 and expect in out and p in out
        print(("ok    " if ok else "FAIL  ") + f"{what}: exit {rc}, names the key")
        if not ok:
            failed.append(f"{what}: {out.strip()}")
    # run: nothing answers on port 15190 and there is no CAN interface here -> refused, exit 3
    with open(p, "w") as f:
        f.write(config(d, gates='bus = "modbus"\n' + SENSORS.replace("[11, 12, 13]", "[21, 22, 23]")))
    r = subprocess.run([ACEQUIA, "run", "--config", p, "--no-rt"], capture_output=True, text=True, timeout=60)
    out = r.stdout + r.stderr
    ok = r.returncode == 3 and "no good reading within 10 s from level sensor 1 (unit 11)" in out and \
        "nothing was commanded" in out and not os.path.exists(os.path.join(d, "state", "state.toml"))
    print(("ok    " if ok else "FAIL  ") + f"devices not answering: start-up refused (exit {r.returncode}), named, nothing commanded")
    if not ok:
        failed.append(out[-1500:])
    with open(p, "w") as f:
        f.write(config(d).replace('node_ids = [1, 2, 3]', 'node_ids = [1, 2, 3]') + '[can]\ninterface = "nocan7"\n')
    r = subprocess.run([ACEQUIA, "run", "--config", p, "--no-rt"], capture_output=True, text=True, timeout=60)
    out = r.stdout + r.stderr
    ok = r.returncode == 3 and "CAN" in out and "nothing was commanded" in out
    print(("ok    " if ok else "FAIL  ") + f"CAN interface unavailable: start-up refused (exit {r.returncode})")
    if not ok:
        failed.append(out[-1500:])
    if failed:
        print("\n".join(failed))
        sys.exit(1)
    print("all checks passed")


if __name__ == "__main__":
    main()
