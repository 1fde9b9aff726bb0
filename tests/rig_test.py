#!/usr/bin/python3
"""acequia-rig (the simulated bench) against peers nobody here wrote: mbpoll (Modbus TCP and RTU
master) and python3-pymodbus (Modbus TCP client), over a socat pty pair for RTU.

Run with Debian's /usr/bin/python3 (it has pymodbus 3.0.0rc1):
  ACEQUIA_BUILD=build ACEQUIA_SRC=. /usr/bin/python3 tests/rig_test.py

The CAN side runs inside the vcan VM (this kernel has no AF_CAN): tests/rig_can_vm.sh, registered
as the CTest rig_can_vm. Exit status non-zero on the first failed check.
"""
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import tomllib

BUILD = os.environ.get("ACEQUIA_BUILD", "build")
SRC = os.environ.get("ACEQUIA_SRC", os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
RIG = os.path.join(BUILD, "bin", "acequia-rig")
SITE = os.path.join(SRC, "deploy", "sites", "pac-upc", "site.toml")
PORT = 15110
SCALE = 20.0
LOS_S = 1.0

failures = 0


def check(cond, what):
    global failures
    print(("PASS " if cond else "FAIL ") + what, flush=True)
    if not cond:
        failures += 1
        raise SystemExit(1)


def f32_regs(v):
    hi, lo = struct.unpack(">HH", struct.pack(">f", v))
    return [hi, lo]


def regs_f32(r):
    return struct.unpack(">f", struct.pack(">HH", r[0], r[1]))[0]


class Control:
    def __init__(self, path):
        self.path = path

    def cmd(self, line):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(5)
        s.connect(self.path)
        s.sendall((line + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
        s.close()
        return buf.decode().strip()

    def plant_s(self):
        return float(re.search(r"plant_s=([0-9.]+)", self.cmd("time")).group(1))


def mbpoll(args, timeout=10):
    p = subprocess.run(["mbpoll"] + args, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout + p.stderr


def mbpoll_values(out):
    return [v for v in re.findall(r"^\[\d+\]:\s+(\S+)", out, re.M)]


def main():
    from pymodbus.client import ModbusTcpClient
    from pymodbus.exceptions import ModbusException

    site = tomllib.load(open(SITE, "rb"))
    level1 = site["pools"][0]["level_op_m"]
    gate1 = site["gates"][0]
    rate = gate1["max_rate_m_s"]
    tmp = tempfile.mkdtemp(prefix="rig_test_")
    ctl_path = os.path.join(tmp, "ctl.sock")
    trace = os.path.join(tmp, "trace.csv")
    pty_a, pty_b = os.path.join(tmp, "a"), os.path.join(tmp, "b")
    scen = os.path.join(tmp, "offtake3.toml")
    with open(scen, "w") as f:  # pool 3 drains from t = 0 (a level that moves, for RTU = TCP)
        f.write('[scenario]\nname = "rig-test"\ndescription = "offtake on pool 3"\nduration_s = 600\n'
                '[[events]]\nt_s = 0.0\nkind = "offtake"\npool = 3\nvalue = 0.5\n')

    procs = []
    try:
        socat = subprocess.Popen(["socat", "-d", "-d", f"pty,raw,echo=0,link={pty_a}",
                                  f"pty,raw,echo=0,link={pty_b}"], stderr=subprocess.DEVNULL)
        procs.append(socat)
        for _ in range(100):
            if os.path.exists(pty_a) and os.path.exists(pty_b):
                break
            time.sleep(0.05)
        check(os.path.exists(pty_a) and os.path.exists(pty_b), "socat pty pair is up")

        # bad options: exit 2
        r = subprocess.run([RIG, "--site", SITE, "--modbus-tcp", "127.0.0.1:15119", "--time-scale", "-1"],
                           capture_output=True, text=True, timeout=10)
        check(r.returncode == 2, f"bad --time-scale exits 2 (got {r.returncode})")
        r = subprocess.run([RIG, "--site", SITE, "--gates", "can"], capture_output=True, text=True, timeout=10)
        check(r.returncode == 2 and "--can-if" in r.stderr, "--gates can without --can-if exits 2")
        r = subprocess.run([RIG, "--site", "/nonexistent.toml", "--modbus-tcp", "127.0.0.1:15119"],
                           capture_output=True, text=True, timeout=10)
        check(r.returncode == 2, "a missing site file exits 2")

        rig_log = open(os.path.join(tmp, "rig.log"), "w")
        rig = subprocess.Popen([RIG, "--site", SITE, "--scenario", scen, "--modbus-tcp", f"127.0.0.1:{PORT}",
                                "--modbus-rtu", pty_a, "--baud", "19200", "--parity", "N", "--gates",
                                "modbus", "--time-scale", str(SCALE), "--los-timeout", str(LOS_S),
                                "--control", ctl_path, "--trace", trace], stderr=rig_log)
        procs.append(rig)
        ctl = Control(ctl_path)
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", PORT), timeout=0.2).close()
                if os.path.exists(ctl_path):
                    break
            except OSError:
                pass
            time.sleep(0.05)
        check(rig.poll() is None, "rig started (Modbus TCP, RTU, Modbus gates, control socket)")

        # a pymodbus client stays connected while mbpoll connects too: several clients at once
        cli = ModbusTcpClient("127.0.0.1", port=PORT, timeout=1, retries=0)
        check(cli.connect(), "pymodbus connected")

        rc, out = mbpoll(["-m", "tcp", "-p", str(PORT), "-a", "11", "-t", "3:float", "-B", "-r", "1", "-c",
                          "1", "-1", "127.0.0.1"])
        vals = mbpoll_values(out)
        check(rc == 0 and len(vals) == 1 and abs(float(vals[0]) - level1) < 0.01,
              f"mbpoll TCP: sensor unit 11 IR 0-1 float (high word first) = {vals} ~ site level {level1} m")

        rr = cli.read_input_registers(0, 4, slave=11)
        check(not rr.isError() and abs(regs_f32(rr.registers) - level1) < 0.01 and rr.registers[2] == 0,
              f"pymodbus on the same rig at the same time: unit 11 IR 0-3 = {getattr(rr, 'registers', rr)}")
        c0 = rr.registers[3]
        time.sleep(3.0 / SCALE)
        c1 = cli.read_input_registers(0, 4, slave=11).registers[3]
        check(c1 - c0 >= 2, f"measurement counter IR 3 runs: {c0} -> {c1} over 3 plant s")

        # gate 1 on Modbus: write a target, see it approached at the rate limit
        rr = cli.read_input_registers(0, 4, slave=21)
        p0 = regs_f32(rr.registers)
        echo0 = rr.registers[3]
        check(abs(p0 - gate1["opening_op_m"]) < 1e-4, f"gate unit 21 opening IR 0-1 = {p0:.4f} m (operating point)")
        target = 0.40
        wr = cli.write_registers(0, f32_regs(target) + [0x0001], slave=21)
        check(not wr.isError(), "pymodbus writes unit 21 HR 0-2: target 0.40 m, control word enable")
        t_a = ctl.plant_s()
        pa = regs_f32(cli.read_input_registers(0, 4, slave=21).registers)
        writes = 1
        t_end = time.time() + 0.8
        while time.time() < t_end:  # keep writing (the actuator's loss-of-signal timer)
            time.sleep(0.2)
            check(not cli.write_registers(0, f32_regs(target) + [0x0001], slave=21).isError(), "re-write")
            writes += 1
        rr = cli.read_input_registers(0, 4, slave=21)
        t_b = ctl.plant_s()
        pb = regs_f32(rr.registers)
        moved_rate = (pb - pa) / (t_b - t_a)
        check(abs(moved_rate - rate) < 0.25 * rate,
              f"opening moves toward the target at the rate limit: {pa:.4f} -> {pb:.4f} m in "
              f"{t_b - t_a:.1f} plant s = {moved_rate * 1000:.3f} mm/s (limit {rate * 1000:.3f})")
        check(rr.registers[2] & 0x01, f"status IR 2 has 'moving' (0x{rr.registers[2]:02x})")
        check(rr.registers[3] == (echo0 + writes) & 0xFFFF,
              f"echo counter IR 3 counts accepted writes: {echo0} -> {rr.registers[3]} ({writes} writes)")

        # refused targets: exception ILLEGAL_DATA_VALUE (3), nothing accepted
        wr = cli.write_registers(0, f32_regs(float("nan")) + [0x0001], slave=21)
        check(wr.isError() and getattr(wr, "exception_code", None) == 3,
              f"NaN target refused with exception 3: {wr}")
        wr = cli.write_registers(0, f32_regs(0.90) + [0x0001], slave=21)
        check(wr.isError() and getattr(wr, "exception_code", None) == 3,
              f"out-of-range target 0.90 m refused with exception 3: {wr}")
        e2 = cli.read_input_registers(0, 4, slave=21).registers[3]
        check(e2 == (echo0 + writes) & 0xFFFF, f"refused writes do not count: echo {e2}")

        # unknown unit: gateway target failed to respond (0x0B)
        rr = cli.read_input_registers(0, 2, slave=99)
        check(rr.isError() and getattr(rr, "exception_code", None) == 0x0B,
              f"unknown unit 99 answered with exception 0x0B: {rr}")

        # loss of signal: no write for > los-timeout wall -> the motor stops where it stands
        time.sleep(LOS_S + 0.4)
        p1 = regs_f32(cli.read_input_registers(0, 4, slave=21).registers)
        time.sleep(0.5)
        rr = cli.read_input_registers(0, 4, slave=21)
        p2 = regs_f32(rr.registers)
        st = ctl.cmd("status")
        check(p1 == p2 and p2 < target - 0.005 and not (rr.registers[2] & 0x03),
              f"LOS: no write for {LOS_S + 0.4:.1f} s wall: gate stopped at {p2:.4f} m short of {target} "
              f"(status 0x{rr.registers[2]:02x})")
        check(re.search(r"los=1,", st) is not None, f"control status shows los for gate 1: {st[:160]}...")
        cli.write_registers(0, f32_regs(target) + [0x0001], slave=21)
        time.sleep(0.3)
        p3 = regs_f32(cli.read_input_registers(0, 4, slave=21).registers)
        check(p3 > p2 + 0.002, f"a new write clears the LOS stop: {p2:.4f} -> {p3:.4f} m")
        cli.write_registers(0, f32_regs(p3) + [0x0000], slave=21)  # disable before LOS trips again

        # fault injection through the control socket
        rep = ctl.cmd("sensor 1 silent")
        check(rep.startswith("ok"), f"control: 'sensor 1 silent' -> {rep}")
        try:
            rr = cli.read_input_registers(0, 4, slave=11)
            silent = rr.isError() and getattr(rr, "exception_code", None) is None
        except ModbusException:
            silent = True
        cli.close()
        check(silent, "unit 11 no longer answers at all")
        cli = ModbusTcpClient("127.0.0.1", port=PORT, timeout=1, retries=0)
        cli.connect()
        rr = cli.read_input_registers(0, 4, slave=12)
        check(not rr.isError() and abs(regs_f32(rr.registers) - site["pools"][1]["level_op_m"]) < 0.05,
              "unit 12 still answers")
        rc, out = mbpoll(["-m", "tcp", "-p", str(PORT), "-a", "11", "-t", "3", "-o", "0.3", "-r", "1", "-c", "4",
                          "-1", "127.0.0.1"])
        check(rc != 0 or "failed" in out.lower() or "timed out" in out.lower(),
              "mbpoll agrees: unit 11 silent")
        check(ctl.cmd("sensor 1 ok").startswith("ok"), "control: 'sensor 1 ok'")
        rr = cli.read_input_registers(0, 4, slave=11)
        check(not rr.isError(), "unit 11 answers again")

        check(ctl.cmd("sensor 2 nan").startswith("ok"), "control: 'sensor 2 nan'")
        time.sleep(2.5 / SCALE)
        rr = cli.read_input_registers(0, 4, slave=12)
        check(math.isnan(regs_f32(rr.registers)) and rr.registers[2] == 0,
              f"sensor 2 reads NaN with status 0 ({rr.registers})")
        ctl.cmd("sensor 2 ok")
        check(ctl.cmd("sensor 3 range").startswith("ok"), "control: 'sensor 3 range'")
        time.sleep(2.5 / SCALE)
        rr = cli.read_input_registers(0, 4, slave=13)
        check(abs(regs_f32(rr.registers) - 9.99) < 1e-4 and rr.registers[2] & 0x02,
              f"sensor 3 reads 9.99 with status bit 1 ({rr.registers})")
        ctl.cmd("sensor 3 ok")
        check(ctl.cmd("sensor 1 stuck").startswith("ok"), "control: 'sensor 1 stuck'")
        time.sleep(2.5 / SCALE)
        a = cli.read_input_registers(0, 4, slave=11).registers
        time.sleep(3.0 / SCALE)
        b = cli.read_input_registers(0, 4, slave=11).registers
        check(a[:2] == b[:2] and b[3] != a[3], f"stuck sensor: value frozen, counter runs ({a} -> {b})")
        ctl.cmd("sensor 1 ok")
        check(ctl.cmd("device 22 silent").startswith("ok"), "control: 'device 22 silent'")
        try:
            rr = cli.read_input_registers(0, 4, slave=22)
            silent = rr.isError() and getattr(rr, "exception_code", None) is None
        except ModbusException:
            silent = True
        cli.close()
        check(silent, "gate unit 22 silent")
        cli = ModbusTcpClient("127.0.0.1", port=PORT, timeout=1, retries=0)
        cli.connect()
        ctl.cmd("device 22 ok")
        check(not cli.read_input_registers(0, 4, slave=22).isError(), "'device 22 ok': unit 22 answers again")
        check(ctl.cmd("gate 2 fault").startswith("ok"), "control: 'gate 2 fault'")
        rr = cli.read_input_registers(0, 4, slave=22)
        check(rr.registers[2] & 0x04, f"gate 2 status has the fault bit (0x{rr.registers[2]:02x})")
        ctl.cmd("gate 2 ok")
        check(ctl.cmd("sensor 9 nan").startswith("error"), "control: a bad index is an error")
        check(ctl.cmd("frobnicate").startswith("error"), "control: an unknown command is an error")

        # RTU: the same rig on a socat pty pair; garbage on the line first, then a libmodbus master
        fd = os.open(pty_b, os.O_RDWR | os.O_NOCTTY)
        os.write(fd, b"\x0b\x04\x00\x00\xff\xff\x12")  # a truncated request with a bad CRC
        os.close(fd)
        time.sleep(0.05)
        ok = False
        for attempt in range(10):  # the level moves: compare when both reads see the same measurement
            rc, out = mbpoll(["-m", "rtu", "-a", "13", "-b", "19200", "-P", "none", "-t", "3", "-r", "1", "-c", "4",
                              "-1", pty_b])
            rtu = [int(v) for v in mbpoll_values(out)]
            tcp = cli.read_input_registers(0, 4, slave=13).registers
            if rc == 0 and len(rtu) == 4 and rtu[3] == tcp[3]:
                ok = rtu == tcp
                break
        check(ok, f"RTU (mbpoll on the pty) and TCP read the same sensor 3 registers: {rtu} / {tcp}")
        rc, out = mbpoll(["-m", "rtu", "-a", "11", "-b", "19200", "-P", "none", "-t", "3:float", "-B", "-r", "1",
                          "-c", "1", "-1", pty_b])
        vals = mbpoll_values(out)
        tcp1 = regs_f32(cli.read_input_registers(0, 2, slave=11).registers)
        check(rc == 0 and len(vals) == 1 and abs(float(vals[0]) - tcp1) < 0.002,
              f"RTU: sensor unit 11 level {vals} m = TCP {tcp1:.4f} m (pool 1 rises: gate 1 was opened)")
        rc, out = mbpoll(["-m", "rtu", "-a", "21", "-b", "19200", "-P", "none", "-t", "3:float", "-B", "-r", "1",
                          "-c", "1", "-1", pty_b])
        check(rc == 0 and len(mbpoll_values(out)) == 1, f"RTU: gate unit 21 opening {mbpoll_values(out)}")
        rc, out = mbpoll(["-m", "rtu", "-a", "40", "-b", "19200", "-P", "none", "-t", "3", "-o", "0.3", "-r", "1",
                          "-1", pty_b])
        check(len(mbpoll_values(out)) == 0, "RTU: a unit nobody serves stays silent")
        st = ctl.cmd("status")
        m = re.search(r"rtu_frames=(\d+) rtu_crc_errors=(\d+)", st)
        check(m and int(m.group(1)) >= 4 and int(m.group(2)) >= 1,
              f"RTU counters: frames {m.group(1) if m else '?'}, CRC/framing errors {m.group(2) if m else '?'}")

        # trace and shutdown
        cli.close()
        rig.send_signal(signal.SIGTERM)
        rc = rig.wait(timeout=10)
        check(rc == 0, f"SIGTERM: exit 0 (got {rc})")
        rows = open(trace).read().strip().splitlines()
        check(rows[0] == "t_s,level_1_m,level_2_m,level_3_m,gate_1_m,gate_2_m,gate_3_m" and len(rows) > 20,
              f"trace CSV: header and {len(rows) - 1} rows, one per plant second")
        last = [float(x) for x in rows[-1].split(",")]
        first = [float(x) for x in rows[1].split(",")]
        check(last[3] < first[3] - 0.001 and last[4] > first[4] + 0.005,
              f"trace: pool 3 drains ({first[3]:.4f} -> {last[3]:.4f} m), gate 1 opened "
              f"({first[4]:.4f} -> {last[4]:.4f} m)")

        # --duration: runs that many plant seconds and exits 0 by itself
        t0 = time.time()
        r = subprocess.run([RIG, "--site", SITE, "--modbus-tcp", "127.0.0.1:15112", "--time-scale", "50",
                            "--duration", "30"], capture_output=True, text=True, timeout=20)
        dt = time.time() - t0
        check(r.returncode == 0 and 0.4 < dt < 3.0, f"--duration 30 at x50 exits 0 after {dt:.2f} s wall")
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
        if os.path.exists(os.path.join(tmp, "rig.log")):
            print("---- rig log (tail) ----")
            print("".join(open(os.path.join(tmp, "rig.log")).readlines()[-25:]), end="")
    print(f"rig_test: all checks passed" if failures == 0 else f"rig_test: {failures} failed")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
