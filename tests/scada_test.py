#!/usr/bin/env python3
"""The SCADA Modbus TCP server of the firmware (docs/SCADA.md), against peers nobody here wrote:
mbpoll (libmodbus-based command-line master) and python3-pymodbus (Debian's /usr/bin/python3), with
`acequia run` on the simulated canal at a time scale. Reads match the operator socket, allowlisted
writes reach the loop, everything else is refused with the documented exception and changes nothing,
wrong unit ids get exception 0x0B, the [scada] section is validated by `acequia check`, the
server binds only to the configured address, and at its connection limits an active master is never
dropped for newcomers (idle bursts from several addresses, max_clients newcomers; idle connections
still make room after evict_idle_after_s). Ports 15020-15029 only."""
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import unittest

from pymodbus.client import ModbusTcpClient

sys.path.insert(0, os.path.dirname(__file__))
from testlib import ACEQUIA, CTL, SITE, check_config, sim_config  # noqa: E402,F401
import testlib  # noqa: E402

MBPOLL = shutil.which("mbpoll")

PORT_RW, PORT_RO, PORT_BUSY, PORT_CHECK, PORT_EVICT, PORT_EVICT_IDLE, PORT_CRASH = (15020, 15021, 15022, 15023, 15024,
                                                                     15025, 15026)
# The map (docs/SCADA.md): PDU addresses; mbpoll's -r is address + 1.
IR_POOL, IR_GATE, STRIDE = 100, 300, 20
HR_ACK, HR_SETPOINT = 1, 100
ILLEGAL_FUNCTION, ILLEGAL_DATA_ADDRESS, ILLEGAL_DATA_VALUE, GATEWAY_TARGET = 1, 2, 3, 11


def base_config(d, scada, scale=20.0):
    return sim_config(d, extra=scada, scale=scale)


def scada_section(port, writes=True, allow='["setpoint.1", "ack"]', extra=""):
    return (f'[scada]\nenabled = true\nbind = "127.0.0.1"\nport = {port}\nunit_id = 1\n'
            f'writes_enabled = {"true" if writes else "false"}\nallowlist = {allow}\n{extra}')


class Box(testlib.Box):
    """A running acequia in a temporary folder (no real-time set-up), a few ticks after it came up."""

    def __init__(self, d, cfg_text):
        super().__init__(d, cfg_text, args=("--no-rt",))
        time.sleep(0.3)  # a few ticks

    def pool(self, p):
        m = re.search(rf"^pool {p} .*level ([0-9.]+) m setpoint ([0-9.]+) m \(target ([0-9.]+)\)", self.status(),
                      re.M)
        assert m, self.status()
        return tuple(float(x) for x in m.groups())

    def stop(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            self.p.wait(timeout=10)
        if not self.logf.closed:
            self.logf.close()
        return self.p.returncode


def mbpoll(port, *args, write=(), unit=1):
    """One mbpoll run (-1: poll once; `write`: values to write); returns (rc, {reference: value}, output)."""
    r = subprocess.run([MBPOLL, "-m", "tcp", "-p", str(port), "-a", str(unit), "-1", "-o", "1"] + list(args) +
                       ["127.0.0.1"] + list(write),
                       capture_output=True, text=True, timeout=20)
    out = r.stdout + r.stderr
    vals = {int(m.group(1)): m.group(2) for m in re.finditer(r"^\[(\d+)\]:\s+(\S+)", out, re.M)}
    return r.returncode, vals, out


def f32_regs(v):
    hi, lo = struct.unpack(">HH", struct.pack(">f", v))  # high word first (docs/SCADA.md)
    return [hi, lo]


def regs_f32(r):
    return struct.unpack(">f", struct.pack(">HH", r[0], r[1]))[0]


def exception_code(resp):
    return getattr(resp, "exception_code", None) if resp.isError() else None


def connect_from(ip, port):
    """A raw TCP connection to the server from source address ip (every 127.x.y.z is this machine:
    distinct peers for the per-peer bound)."""
    c = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    c.bind((ip, 0))
    c.settimeout(2)
    c.connect(("127.0.0.1", port))
    return c


def closed_by_server(c, timeout=2):
    """True if the server closed (or reset) connection c; False if it is still open after timeout s."""
    c.settimeout(timeout)
    try:
        return c.recv(16) == b""
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False


def read_ir(c, tid, addr=0, n=3):
    """One FC 4 request on raw connection c; returns the reply (b"" if the server closed it)."""
    pdu = bytes([4]) + struct.pack(">HH", addr, n)
    c.sendall(struct.pack(">HHHB", tid, 0, len(pdu) + 1, 1) + pdu)
    want, got = 7 + 2 + 2 * n, b""
    while len(got) < want:
        chunk = c.recv(want - len(got))
        if not chunk:
            return b""
        got += chunk
    return got


class Poller(threading.Thread):
    """A SCADA master polling FC 4 at about 10 Hz on one connection from source address `src`; notes
    whether the server ever closed that connection (it never reconnects)."""

    def __init__(self, port, src="127.0.0.1"):
        super().__init__(daemon=True)
        self.c = connect_from(src, port)
        self.src = src
        self.ok = 0
        self.lost = None
        self.halt = threading.Event()

    def run(self):
        tid = 0
        while not self.halt.is_set():
            tid = (tid + 1) & 0xFFFF
            try:
                r = read_ir(self.c, tid)
            except OSError as e:
                self.lost = repr(e)
                return
            if not r:
                self.lost = "closed by the server"
                return
            if struct.unpack(">H", r[:2])[0] != tid or r[7] != 4:
                self.lost = "wrong reply " + r.hex()
                return
            self.ok += 1
            time.sleep(0.1)

    def finish(self):
        self.halt.set()
        self.join(timeout=5)
        self.c.close()


@unittest.skipUnless(MBPOLL, "mbpoll not installed")
class ScadaReadWrite(unittest.TestCase):
    """One controller with SCADA on 127.0.0.1:15020, unit 1, writes enabled for setpoint.1 and ack."""

    @classmethod
    def setUpClass(cls):
        cls.d = tempfile.mkdtemp(prefix="acequia_scada_")
        # Room for every client of these tests (who makes room at the limits: ScadaEviction*).
        cls.box = Box(cls.d, base_config(cls.d, scada_section(PORT_RW, extra="max_clients = 8\n"
                                                                           "max_clients_per_peer = 3\n")))
        cls.mb = ModbusTcpClient("127.0.0.1", port=PORT_RW, timeout=2)
        assert cls.mb.connect()

    @classmethod
    def tearDownClass(cls):
        cls.mb.close()
        rc = cls.box.stop()
        log = cls.box.log()
        shutil.rmtree(cls.d, ignore_errors=True)
        assert rc == 0, log

    def write_sp(self, pool, value, unit=1):
        return self.mb.write_registers(HR_SETPOINT + 2 * (pool - 1), f32_regs(value), slave=unit)

    def test_1_mbpoll_reads_level_matching_the_operator_socket(self):
        rc, v, out = mbpoll(PORT_RW, "-t", "3:float", "-B", "-r", str(IR_POOL + 1), "-c", "3")
        self.assertEqual(rc, 0, out)
        level, setpoint, target = (float(v[IR_POOL + 1 + k]) for k in (0, 2, 4))
        lv, sp, tg = self.box.pool(1)
        self.assertAlmostEqual(level, lv, delta=0.01)
        self.assertAlmostEqual(setpoint, sp, delta=1e-4)
        self.assertAlmostEqual(target, tg, delta=1e-4)
        # 16-bit box block: map version 1, 3 pools, 3 gates, loop alive (status bit 0), ticking.
        rc, v, out = mbpoll(PORT_RW, "-t", "3", "-r", "1", "-c", "8")
        self.assertEqual(rc, 0, out)
        self.assertEqual([int(v[k]) for k in (1, 2, 3)], [1, 3, 3], out)
        self.assertEqual(int(v[6]) & 1, 1, "loop-alive bit: " + out)
        hb1 = int(v[8])
        time.sleep(0.3)
        _, v, _ = mbpoll(PORT_RW, "-t", "3", "-r", "8")
        self.assertNotEqual(int(v[8]), hb1, "heartbeat did not move")
        # The same through pymodbus; gate 1 position vs the operator socket.
        r = self.mb.read_input_registers(IR_GATE, 2, slave=1)
        self.assertFalse(r.isError(), r)
        pos = float(re.search(r"^gate 1 .*position ([0-9.]+) m", self.box.status(), re.M).group(1))
        self.assertAlmostEqual(regs_f32(r.registers), pos, delta=0.01)

    def test_2_setpoint_write_reaches_the_loop(self):
        rc, _, out = mbpoll(PORT_RW, "-t", "4:float", "-B", "-r", str(HR_SETPOINT + 1), write=["0.85"])
        self.assertEqual(rc, 0, out)
        self.assertIn("Written 1 references", out)
        t0 = time.time()
        while self.box.pool(1)[2] != 0.85 and time.time() - t0 < 5:
            time.sleep(0.05)
        self.assertEqual(self.box.pool(1)[2], 0.85)
        _, v, _ = mbpoll(PORT_RW, "-t", "4:float", "-B", "-r", str(HR_SETPOINT + 1))
        self.assertAlmostEqual(float(v[HR_SETPOINT + 1]), 0.85, places=5)
        self.assertRegex(self.box.log(), r"operator command accepted \(scada from 127\.0\.0\.1:\d+\): setpoint 1 0\.8500")
        # While the level moves towards the new setpoint, SCADA, the operator socket and the telemetry agree.
        time.sleep(1.0)  # 20 s of plant time
        _, v, _ = mbpoll(PORT_RW, "-t", "3:float", "-B", "-r", str(IR_POOL + 1))
        self.assertAlmostEqual(float(v[IR_POOL + 1]), self.box.pool(1)[0], delta=0.01)
        with open(os.path.join(self.d, "log", "telemetry.csv")) as f:
            rows = f.read().strip().splitlines()
        h1 = float(rows[-1].split(",")[rows[0].split(",").index("h1_m")])
        self.assertAlmostEqual(float(v[IR_POOL + 1]), h1, delta=0.01)
        # ack (allowlisted, write 1)
        r = self.mb.write_register(HR_ACK, 1, slave=1)
        self.assertFalse(r.isError(), r)

    def test_3_non_allowlisted_write_is_refused_and_changes_nothing(self):
        before2, before1 = self.box.pool(2)[2], self.box.pool(1)[2]
        rc, _, out = mbpoll(PORT_RW, "-t", "4:float", "-B", "-r", str(HR_SETPOINT + 3), write=["0.87"])
        self.assertNotEqual(rc, 0, out)
        self.assertIn("Illegal data address", out)
        self.assertEqual(exception_code(self.write_sp(2, 0.87)), ILLEGAL_DATA_ADDRESS)
        # A write of pools 1 and 2 together: refused whole, pool 1 (allowlisted) untouched too.
        r = self.mb.write_registers(HR_SETPOINT, f32_regs(0.83) + f32_regs(0.87), slave=1)
        self.assertEqual(exception_code(r), ILLEGAL_DATA_ADDRESS)
        # Half of a float, a reserved register, a register beyond the map, a coil write.
        self.assertEqual(exception_code(self.mb.write_register(HR_SETPOINT, 16000, slave=1)), ILLEGAL_DATA_ADDRESS)
        self.assertEqual(exception_code(self.mb.write_register(50, 1, slave=1)), ILLEGAL_DATA_ADDRESS)
        self.assertEqual(exception_code(self.mb.write_register(9000, 1, slave=1)), ILLEGAL_DATA_ADDRESS)
        self.assertEqual(exception_code(self.mb.write_coil(0, True, slave=1)), ILLEGAL_FUNCTION)
        time.sleep(0.3)  # several ticks
        self.assertEqual(self.box.pool(2)[2], before2)
        self.assertEqual(self.box.pool(1)[2], before1)
        self.assertIn("setpoint.2 is not in scada.allowlist", self.box.log())

    def test_4_wrong_unit_gets_gateway_target_exception(self):
        r = self.mb.read_input_registers(IR_POOL, 2, slave=2)
        self.assertEqual(exception_code(r), GATEWAY_TARGET)
        before = self.box.pool(1)[2]
        self.assertEqual(exception_code(self.write_sp(1, 0.82, unit=7)), GATEWAY_TARGET)
        self.assertEqual(exception_code(self.mb.read_input_registers(IR_POOL, 2, slave=0)), GATEWAY_TARGET)
        rc, _, out = mbpoll(PORT_RW, "-t", "3", "-r", "1", unit=2)
        self.assertNotEqual(rc, 0, out)
        time.sleep(0.2)
        self.assertEqual(self.box.pool(1)[2], before)
        self.assertFalse(self.mb.read_input_registers(IR_POOL, 2, slave=1).isError())  # still served

    def test_5_invalid_values_are_refused_with_illegal_data_value(self):
        before = self.box.pool(1)[2]
        for v in (float("nan"), float("inf"), 9.0, -1.0):
            with self.subTest(v):
                self.assertEqual(exception_code(self.write_sp(1, v)), ILLEGAL_DATA_VALUE)
        rc, _, out = mbpoll(PORT_RW, "-t", "4:float", "-B", "-r", str(HR_SETPOINT + 1), write=["9.5"])
        self.assertNotEqual(rc, 0, out)
        self.assertIn("Illegal data value", out)
        self.assertEqual(exception_code(self.mb.write_register(HR_ACK, 2, slave=1)), ILLEGAL_DATA_VALUE)
        time.sleep(0.2)
        self.assertEqual(self.box.pool(1)[2], before)
        self.assertIn("value outside the allowed range", self.box.log())

    def test_7f_function_codes_of_0x80_and_above_get_illegal_function(self):
        """libmodbus answered FC 0x83 with what looked like a normal FC 3 reply (0x83 + 0x80 wraps to
        0x03); a function code with the top bit set is an exception code, never a request."""
        c = connect_from("127.0.0.11", PORT_RW)
        try:
            for fc in (0x80, 0x83, 0x84, 0x90, 0xFF, 0x2B, 0x05):
                with self.subTest(fc=hex(fc)):
                    pdu = bytes([fc]) + struct.pack(">HH", 0, 1)
                    c.sendall(struct.pack(">HHHB", fc, 0, len(pdu) + 1, 1) + pdu)
                    r = c.recv(64)
                    self.assertEqual(len(r), 9, r.hex())
                    self.assertEqual(r[7], fc | 0x80, r.hex())
                    self.assertEqual(r[8], 0x01, r.hex())  # ILLEGAL FUNCTION
        finally:
            c.close()

    def test_7b_a_client_that_never_reads_its_replies_is_dropped(self):
        """Found in review: a client flooding requests without reading the replies filled the
        send buffer and blocked the server thread (and the firmware's shutdown) for good."""
        s = socket.create_connection(("127.0.0.1", PORT_RW), timeout=2)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        pdu = bytes([4]) + struct.pack(">HH", 0, 100)
        adu = struct.pack(">HHHB", 1, 0, len(pdu) + 1, 1) + pdu
        s.setblocking(False)
        t0 = time.time()
        dropped = False
        while time.time() - t0 < 20 and not dropped and "not reading its replies" not in self.box.log():
            try:
                s.send(adu * 50)
            except BlockingIOError:
                time.sleep(0.01)
            except (BrokenPipeError, ConnectionResetError):
                dropped = True
        try:
            self.assertTrue(dropped or "not reading its replies" in self.box.log(),
                            "the flooding client was not dropped")
            t1 = time.time()
            self.assertFalse(self.mb.read_input_registers(IR_POOL, 2, slave=1).isError(),
                             "the server still serves the other client")
            self.assertLess(time.time() - t1, 2.0)
        finally:
            s.close()
            time.sleep(0.3)

    def test_7c_a_client_that_trickles_a_request_holds_only_its_own_connection(self):
        """A request sent a byte every 0.3 s used to hold the server thread inside libmodbus (its byte
        timeout, 0.5 s, restarts on every byte) for the whole 3.6 s: other clients timed out. The
        server frames requests itself from non-blocking reads and drops a client whose request is
        not whole within 0.5 s of its first byte; the others are served throughout."""
        import threading
        pdu = bytes([4]) + struct.pack(">HH", IR_POOL, 2)
        adu = struct.pack(">HHHB", 7, 0, len(pdu) + 1, 1) + pdu
        s = socket.create_connection(("127.0.0.1", PORT_RW), timeout=2)
        result = {"sent": 0, "closed": False}

        def trickle():
            for b in adu:
                try:
                    s.send(bytes([b]))
                except OSError:  # reset by the server
                    result["closed"] = True
                    return
                result["sent"] += 1
                time.sleep(0.3)
            s.settimeout(1.0)
            try:
                result["closed"] = s.recv(64) == b""  # answered (not dropped) if it gets a reply
            except OSError:
                result["closed"] = True

        other = ModbusTcpClient("127.0.0.1", port=PORT_RW, timeout=1.0, retries=0)
        self.assertTrue(other.connect())
        th = threading.Thread(target=trickle)
        try:
            th.start()
            t0 = time.time()
            reads = 0
            while th.is_alive() and time.time() - t0 < 10:
                r = other.read_input_registers(IR_POOL, 2, slave=1)
                self.assertFalse(r.isError(), f"the other client was not served while {result['sent']} "
                                              f"bytes of the slow request were in: {r}")
                reads += 1
                time.sleep(0.1)
            th.join(timeout=5)
            self.assertGreaterEqual(reads, 5)
            self.assertTrue(result["closed"], "the trickling client was served, not dropped")
            self.assertIn("and not the rest within 0.5 s", self.box.log())
        finally:
            th.join(timeout=5)
            s.close()
            other.close()
            time.sleep(0.3)

    def test_7d_requests_are_framed_by_their_header(self):
        """Two requests in one segment get two replies; a read request with trailing bytes gets
        ILLEGAL_DATA_VALUE; a header whose protocol id is not 0 closes the connection."""
        pdu = bytes([4]) + struct.pack(">HH", 0, 3)
        two = struct.pack(">HHHB", 21, 0, len(pdu) + 1, 1) + pdu + struct.pack(">HHHB", 22, 0, len(pdu) + 1, 1) + pdu
        s = socket.create_connection(("127.0.0.1", PORT_RW), timeout=2)
        try:
            s.sendall(two)
            want = 2 * (7 + 2 + 6)  # MBAP + fc + byte count + 3 registers, twice
            got = b""
            while len(got) < want:
                chunk = s.recv(want - len(got))
                self.assertTrue(chunk, f"connection closed after {len(got)} bytes")
                got += chunk
            self.assertEqual(struct.unpack(">H", got[0:2])[0], 21)
            self.assertEqual(struct.unpack(">H", got[15:17])[0], 22)
            self.assertEqual(got[7], 4)
            self.assertEqual(got[15 + 7], 4)
            self.assertEqual(struct.unpack(">H", got[9:11])[0], 1)  # map version (docs/SCADA.md IR 0)
            long_pdu = pdu + b"\x00\x00"
            s.sendall(struct.pack(">HHHB", 23, 0, len(long_pdu) + 1, 1) + long_pdu)
            r = s.recv(64)
            self.assertEqual(len(r), 9, r)
            self.assertEqual(r[7], 0x84)
            self.assertEqual(r[8], ILLEGAL_DATA_VALUE)
            s.sendall(struct.pack(">HHHB", 24, 1, len(pdu) + 1, 1) + pdu)
            try:
                r = s.recv(64)
            except ConnectionResetError:
                r = b""
            self.assertEqual(r, b"", "a frame with protocol id 1 was answered")
            self.assertIn("malformed Modbus TCP header (protocol id 1", self.box.log())
        finally:
            s.close()
            time.sleep(0.3)

    def test_8_binds_only_to_the_configured_address(self):
        s = socket.create_connection(("127.0.0.1", PORT_RW), timeout=2)
        s.close()
        others = ["127.0.0.2"]  # the whole of 127/8 is local on Linux
        ip = shutil.which("ip")
        if ip:
            out = subprocess.run([ip, "-4", "-o", "addr", "show"], capture_output=True, text=True).stdout
            others += [a for a in re.findall(r"inet (\d+\.\d+\.\d+\.\d+)/", out) if not a.startswith("127.")]
        for a in others:
            with self.subTest(a):
                with self.assertRaises(OSError):
                    socket.create_connection((a, PORT_RW), timeout=2).close()
        if len(others) == 1:
            self.skipTest("no non-loopback IPv4 address on this box; checked 127.0.0.2 only")


class ScadaEviction(unittest.TestCase):
    """max_clients = 4, max_clients_per_peer = 2, evict_idle_after_s at its default: a newcomer may
    take the place of a connection of its own address, or of one idle (no complete request) longer
    than evict_idle_after_s; otherwise it is refused. So an active master keeps its connection
    whatever idle newcomers do (docs/SCADA.md, "Connections")."""

    @classmethod
    def setUpClass(cls):
        cls.d = tempfile.mkdtemp(prefix="acequia_scada_evict_")
        cls.box = Box(cls.d, base_config(cls.d, scada_section(PORT_EVICT, extra="max_clients = 4\n"
                                                                              "max_clients_per_peer = 2\n")))

    @classmethod
    def tearDownClass(cls):
        rc = cls.box.stop()
        log = cls.box.log()
        shutil.rmtree(cls.d, ignore_errors=True)
        assert rc == 0, log

    def settle(self, conns):
        for c in conns:
            c.close()
        time.sleep(0.3)  # the server notices the closes

    def test_a_idle_bursts_from_two_addresses_never_drop_an_active_poller(self):
        """Issue 20 item 5: bursts of 4 idle connections from 2 addresses (2 each: within
        max_clients_per_peer) used to disconnect an active 10 Hz poller again and again (the
        "longest idle" client was the busy one: the newcomers had just connected). Now they cannot
        evict it: at the limit a newcomer displaces only a connection of its own address (or one
        idle for evict_idle_after_s), else it is refused."""
        p = Poller(PORT_EVICT)
        p.start()
        try:
            testlib.wait_for(lambda: p.ok >= 3 or p.lost, 10, what="the poller's first replies")
            t0 = time.monotonic()
            bursts = 0
            while time.monotonic() - t0 < 4 and p.lost is None:
                burst = []
                for ip in ("127.0.0.2", "127.0.0.2", "127.0.0.3", "127.0.0.3"):
                    try:
                        burst.append(connect_from(ip, PORT_EVICT))
                    except OSError:
                        pass  # refused before the connect completed: as good
                time.sleep(0.3)
                self.settle(burst)
                bursts += 1
            self.assertIsNone(p.lost, f"the active poller was disconnected after {bursts} bursts")
            n = p.ok
            testlib.wait_for(lambda: p.ok > n or p.lost, 5, what="the poller's next reply")
            self.assertIsNone(p.lost)
            self.assertGreaterEqual(bursts, 5)
            log = self.box.log()
            self.assertIn("(the limit)", log, "the bursts never filled the server")
            # At the limit each newcomer displaced a connection of its own address (or was refused).
            self.assertNotRegex(log, r"\(the limit\): 127\.0\.0\.1:", "the poller was chosen to make room")
        finally:
            p.finish()
            time.sleep(0.3)

    def test_b_max_clients_newcomers_do_not_evict_busy_clients(self):
        """max_clients newcomers, each from its own address, used to evict every existing client,
        busy or not. Now a server full of busy clients refuses them all and keeps every busy one."""
        pollers = [Poller(PORT_EVICT, ip) for ip in ("127.0.0.4", "127.0.0.4", "127.0.0.5", "127.0.0.5")]
        for p in pollers:
            p.start()
        newcomers = []
        try:
            testlib.wait_for(lambda: all(p.ok >= 3 or p.lost for p in pollers), 10, what="every poller's replies")
            for ip in ("127.0.0.6", "127.0.0.7", "127.0.0.8", "127.0.0.9"):
                try:
                    newcomers.append(connect_from(ip, PORT_EVICT))
                except OSError:
                    pass
            for c in newcomers:
                self.assertTrue(closed_by_server(c), "a newcomer was kept on a server full of busy clients")
            counts = [p.ok for p in pollers]
            testlib.wait_for(lambda: all(p.ok > n or p.lost for p, n in zip(pollers, counts)), 5,
                             what="every poller's next reply")
            for p in pollers:
                self.assertIsNone(p.lost, f"busy client from {p.src} evicted for a newcomer")
            self.assertIn("refused", self.box.log())
        finally:
            for p in pollers:
                p.finish()
            self.settle(newcomers)

    def test_c_a_peer_at_its_limit_gives_up_its_own_connection_only(self):
        """A third connection from an address that holds max_clients_per_peer = 2 takes the place of
        that address's own idlest one (never used first), never another address's."""
        p = Poller(PORT_EVICT, "127.0.0.10")
        p.start()
        mine = []
        try:
            testlib.wait_for(lambda: p.ok >= 3 or p.lost, 10, what="the poller's first replies")
            mine = [connect_from("127.0.0.11", PORT_EVICT) for _ in range(2)]
            self.assertEqual(read_ir(mine[1], 5)[:2], b"\x00\x05")  # mine[1] used, mine[0] never
            third = connect_from("127.0.0.11", PORT_EVICT)
            mine.append(third)
            self.assertEqual(read_ir(third, 6)[:2], b"\x00\x06", "the newcomer was not served")
            self.assertTrue(closed_by_server(mine[0]), "the peer's never-used connection was kept")
            self.assertEqual(read_ir(mine[1], 7)[:2], b"\x00\x07", "the peer's used connection was dropped")
            n = p.ok
            testlib.wait_for(lambda: p.ok > n or p.lost, 5, what="the poller's next reply")
            self.assertIsNone(p.lost, "another address's connection was evicted")
            self.assertIn("clients from 127.0.0.11 (the limit)", self.box.log())
        finally:
            p.finish()
            self.settle(mine)


class ScadaEvictionIdle(unittest.TestCase):
    """evict_idle_after_s = 1: at max_clients, a connection idle (no complete request) for longer
    makes room for a newcomer; never-used connections first, then the longest idle."""

    @classmethod
    def setUpClass(cls):
        cls.d = tempfile.mkdtemp(prefix="acequia_scada_evict_idle_")
        cls.box = Box(cls.d, base_config(cls.d, scada_section(
            PORT_EVICT_IDLE, extra="max_clients = 4\nmax_clients_per_peer = 2\nevict_idle_after_s = 1.0\n")))

    @classmethod
    def tearDownClass(cls):
        rc = cls.box.stop()
        log = cls.box.log()
        shutil.rmtree(cls.d, ignore_errors=True)
        assert rc == 0, log

    def test_idle_connections_make_room_once_idle_long_enough(self):
        """Four idle connections used to lock every SCADA client out for 60 s (before the first
        eviction rule); they still cannot hold the server beyond evict_idle_after_s."""
        p = Poller(PORT_EVICT_IDLE)
        p.start()
        conns = []
        try:
            testlib.wait_for(lambda: p.ok >= 3 or p.lost, 10, what="the poller's first replies")
            used = connect_from("127.0.0.5", PORT_EVICT_IDLE)
            conns.append(used)
            self.assertEqual(read_ir(used, 1)[:2], b"\x00\x01")
            never1 = connect_from("127.0.0.6", PORT_EVICT_IDLE)
            never2 = connect_from("127.0.0.7", PORT_EVICT_IDLE)
            conns += [never1, never2]  # the server is full: the poller and these three
            time.sleep(1.5)  # all three idle for longer than evict_idle_after_s; the poller is not
            for ip, tid, victim, what in (("127.0.0.8", 2, never1, "the never-used connection idle longest"),
                                          ("127.0.0.9", 3, never2, "the other never-used connection"),
                                          ("127.0.0.12", 4, used, "the used connection idle longest")):
                c = connect_from(ip, PORT_EVICT_IDLE)
                conns.append(c)
                self.assertEqual(read_ir(c, tid)[:2], struct.pack(">H", tid), f"the newcomer from {ip} was not served")
                self.assertTrue(closed_by_server(victim), f"{what} did not make room")
            n = p.ok
            testlib.wait_for(lambda: p.ok > n or p.lost, 5, what="the poller's next reply")
            self.assertIsNone(p.lost, "the active poller was evicted")
            self.assertRegex(self.box.log(), r"\(the limit\): 127\.0\.0\.6:\d+ \(never used, connected [0-9.]+ s ago\) "
                                             r"disconnected for 127\.0\.0\.8:")
        finally:
            p.finish()
            for c in conns:
                c.close()
            time.sleep(0.3)


@unittest.skipUnless(MBPOLL, "mbpoll not installed")
class ScadaConfigAndStartup(unittest.TestCase):
    def setUp(self):
        self.d = tempfile.mkdtemp(prefix="acequia_scada_")

    def tearDown(self):
        shutil.rmtree(self.d, ignore_errors=True)

    def check(self, text):
        return check_config(self.d, text)

    def test_6_writes_disabled_refuses_every_write(self):
        box = Box(self.d, base_config(self.d, scada_section(PORT_RO, writes=False)))
        try:
            before = box.pool(1)[2]
            mb = ModbusTcpClient("127.0.0.1", port=PORT_RO, timeout=2)
            self.assertTrue(mb.connect())
            self.assertEqual(exception_code(mb.write_registers(HR_SETPOINT, f32_regs(0.86), slave=1)), ILLEGAL_FUNCTION)
            self.assertEqual(exception_code(mb.write_register(HR_ACK, 1, slave=1)), ILLEGAL_FUNCTION)
            self.assertEqual(exception_code(mb.write_register(0, 3, slave=1)), ILLEGAL_FUNCTION)
            self.assertFalse(mb.read_input_registers(IR_POOL, 2, slave=1).isError())  # reads still work
            mb.close()
            rc, _, out = mbpoll(PORT_RO, "-t", "4:float", "-B", "-r", str(HR_SETPOINT + 1), write=["0.86"])
            self.assertNotEqual(rc, 0, out)
            self.assertIn("Illegal function", out)
            time.sleep(0.2)
            self.assertEqual(box.pool(1)[2], before)
            self.assertIn("writes are disabled", box.log())
        finally:
            self.assertEqual(box.stop(), 0)

    def test_10_an_answered_write_survives_a_crash_and_a_refused_rearm_is_an_exception(self):
        # Before: a write was answered as soon as it was queued (before the loop applied it, and the
        # state was saved every 60 s): killed right after the answer, the controller came back with the
        # old setpoint; a re-arm the loop refused ("still latched") was answered as accepted.
        sc = os.path.join(self.d, "nan.toml")
        with open(sc, "w") as f:
            f.write('[scenario]\nname = "nan"\nduration_s = 100000\n[[events]]\nt_s = 1.0\nkind = "sensor_nan"\n'
                    'pool = 2\n')
        cfg = sim_config(self.d, extra=scada_section(PORT_CRASH, allow='["setpoint.1", "rearm"]'), scale=20.0,
                         scenario=sc)
        box = Box(self.d, cfg)
        try:
            mb = ModbusTcpClient("127.0.0.1", port=PORT_CRASH, timeout=3)
            self.assertTrue(mb.connect())
            t0 = time.time()
            while "faults not-finite" not in box.status():
                self.assertLess(time.time() - t0, 10, "pool 2's NaN did not latch")
                time.sleep(0.05)
            self.assertEqual(exception_code(mb.write_register(2, 1, slave=1)), 4)  # rearm: still latched
            self.assertRegex(box.log(), r"answered with exception 0x04: the loop refused it: still latched")
            r = mb.write_registers(HR_SETPOINT, f32_regs(0.86), slave=1)
            self.assertFalse(r.isError(), r)
            box.p.send_signal(signal.SIGKILL)  # at once after the answer: no shutdown save
            box.p.wait()
            mb.close()
        finally:
            box.stop()
        box = Box(self.d, sim_config(self.d, extra=scada_section(PORT_CRASH), scale=20.0))
        try:
            self.assertEqual(box.pool(1)[2], 0.86)
            self.assertRegex(box.status(), r"pool 2 .*faults not-finite")
        finally:
            self.assertEqual(box.stop(), 0)

    def test_7_check_validates_the_scada_section(self):
        rc, out, _ = self.check(base_config(self.d, ""))
        self.assertEqual(rc, 0, out)
        self.assertIn("scada: off", out)
        rc, out, _ = self.check(base_config(self.d, scada_section(PORT_CHECK)))
        self.assertEqual(rc, 0, out)
        self.assertIn(f"scada: Modbus TCP on 127.0.0.1:{PORT_CHECK} unit 1", out)
        self.assertIn("writes allowed to setpoint.1, ack", out)
        cases = [
            ("unknown key", scada_section(PORT_CHECK, extra="prot = 502\n"), "scada.prot is not a known key"),
            ("port range", scada_section(70000), "scada.port must be in 1..65535, got 70000"),
            ("port zero", scada_section(0), "scada.port must be in 1..65535"),
            ("bind name", scada_section(PORT_CHECK).replace('"127.0.0.1"', '"localhost"'),
             "scada.bind must be an IPv4 address literal"),
            ("unit id", scada_section(PORT_CHECK).replace("unit_id = 1", "unit_id = 0"), "scada.unit_id must be in 1..247"),
            ("unknown item", scada_section(PORT_CHECK, allow='["setpoint.1", "flow.2"]'), "scada.allowlist[1]"),
            ("no such pool", scada_section(PORT_CHECK, allow='["setpoint.4"]'), "'setpoint.4' is not a writable"),
            ("wrong type", scada_section(PORT_CHECK).replace("enabled = true", 'enabled = "yes"', 1), "scada.enabled"),
        ]
        for what, sc, expect in cases:
            with self.subTest(what):
                rc, out, p = self.check(base_config(self.d, sc))
                self.assertEqual(rc, 2, out)
                self.assertIn(expect, out)
                self.assertIn(p, out)

    def test_9_address_in_use_is_a_startup_failure_before_the_loop(self):
        blocker = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        blocker.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        blocker.bind(("127.0.0.1", PORT_BUSY))
        blocker.listen(1)
        try:
            cfg = os.path.join(self.d, "acequia.toml")
            with open(cfg, "w") as f:
                f.write(base_config(self.d, scada_section(PORT_BUSY)))
            r = subprocess.run([ACEQUIA, "run", "--config", cfg, "--no-rt"], capture_output=True, text=True,
                               timeout=30)
            self.assertEqual(r.returncode, 3, r.stdout + r.stderr)
            self.assertIn(f"cannot listen on 127.0.0.1:{PORT_BUSY}", r.stderr)
            self.assertNotIn("running:", r.stderr)  # the loop never ran
            self.assertFalse(os.path.exists(os.path.join(self.d, "state", "state.toml")), "state was written")
        finally:
            blocker.close()


if __name__ == "__main__":
    unittest.main(verbosity=2)
