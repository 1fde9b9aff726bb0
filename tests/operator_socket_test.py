#!/usr/bin/env python3
"""The controller survives its clients (issue: nothing kills it): the operator socket against
clients that close early, send garbage, numbers that used to be truncated, stay silent, trickle
bytes, or come too many at once; a second controller on the same state directory; acequiactl
against controllers that do not answer properly."""
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import unittest

sys.path.insert(0, os.path.dirname(__file__))
from testlib import ACEQUIA, CTL, Box, ctl, raw_client, read_all, sim_config, wait_for  # noqa: E402

COMMANDS = ["status", "setpoint 1 0.81", "setpoint 2 0.80 0.001", "mode 1 hold", "mode all auto",
            "manual 2 0.30", "mode 2 auto", "ack", "rearm", "bogus", "setpoint 9 1", ""]


class OperatorSocket(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.d = tempfile.mkdtemp(prefix="acequia_sock_")
        extra = "[control]\nmax_clients = 4\nclient_timeout_s = 1.0\n"
        cls.box = Box(cls.d, sim_config(cls.d, extra=extra, scale=10.0))

    @classmethod
    def tearDownClass(cls):
        cls.box.kill()
        shutil.rmtree(cls.d, ignore_errors=True)

    def setpoint(self, pool):
        st = self.box.status()
        m = re.search(rf"pool {pool} \([^)]*\): level [-0-9.]+ m setpoint ([-0-9.]+) m", st)
        return float(m.group(1))

    def test_1_clients_that_close_without_reading_never_kill_it(self):
        for cmd in COMMANDS:
            for rst in (False, True):
                with self.subTest(cmd=cmd, reset=rst):
                    # The earlier clients' commands wait for the loop's next tick; with control.max_clients
                    # of them waiting (a loaded machine), the server refuses a newcomer ("too many operator
                    # clients at once; try again") and closes it, which this client sees as EPIPE/ECONNRESET.
                    # That is the documented answer, so try again, as the message says, until it is taken.
                    t0 = time.time()
                    while True:
                        s = raw_client(self.box.sock)
                        try:
                            s.sendall((cmd + "\n").encode())
                            break
                        except (BrokenPipeError, ConnectionResetError):
                            s.close()
                            self.assertLess(time.time() - t0, 10.0, "the server refused every client for 10 s")
                            time.sleep(0.1)
                    if rst:  # close with a reset: the server's write fails with EPIPE/ECONNRESET
                        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    s.close()
        time.sleep(1.0)  # every answer has been attempted by now (the loop ticks at 10 Hz)
        self.assertTrue(self.box.alive(), "acequia died:\n" + self.box.log())
        self.assertIn("tick", self.box.status())

    def test_2_numbers_are_parsed_strictly(self):
        before = self.setpoint(1)
        bad = [
            ("setpoint", "65537", "0.85"), ("setpoint", "-2147483648", "0.85"), ("setpoint", "10abc", "0.85"),
            ("setpoint", "1.9", "0.85"), ("setpoint", str(2 ** 40 + 1), "0.85"), ("setpoint", "+1", "0.85"),
            ("setpoint", "0", "0.85"), ("setpoint", "1", "0.85abc"), ("setpoint", "1", "nan"),
            ("setpoint", "1", "inf"), ("setpoint", "1", "0x1p-1"), ("setpoint", "1", "0.85", "0.001", "extra"),
            ("mode", "65538", "hold"), ("mode", "1.0", "hold"), ("mode", "1", "fast"),
            ("manual", "65539", "0.3"), ("manual", "1", "0.3", "x"), ("manual", "-1", "0.3"),
        ]
        for words in bad:
            with self.subTest(words=" ".join(words)):
                rc, out = self.box.ctl(*words)
                self.assertEqual(rc, 1, out)
                self.assertTrue(out.startswith("refused:"), out)
        self.assertEqual(self.setpoint(1), before, "a refused command changed a setpoint")
        rc, out = self.box.ctl("setpoint", "1", "0.8123")
        self.assertEqual((rc, out.strip()), (0, "ok"))
        self.assertAlmostEqual(self.setpoint(1), 0.8123, places=4)

    def test_3_a_silent_or_trickling_client_does_not_hold_the_others(self):
        silent = raw_client(self.box.sock)
        stop = threading.Event()

        def trickle():
            s = raw_client(self.box.sock)
            for ch in "status\n":
                if stop.is_set():
                    break
                try:
                    s.send(ch.encode())
                except OSError:
                    break
                time.sleep(0.3)
            s.close()

        t = threading.Thread(target=trickle)
        t.start()
        try:
            for _ in range(3):
                t0 = time.monotonic()
                rc, out = self.box.ctl("status", timeout=10)
                dt = time.monotonic() - t0
                self.assertEqual(rc, 0, out)
                self.assertLess(dt, 0.8, f"status took {dt:.2f} s beside a silent and a trickling client")
        finally:
            stop.set()
            t.join()
        # The silent client is told off and disconnected at its deadline (client_timeout_s = 1).
        silent.settimeout(5)
        self.assertIn("error: no whole command line within 1 s", read_all(silent))
        silent.close()

    def test_4_too_many_idle_clients_are_evicted(self):
        idle = [raw_client(self.box.sock) for _ in range(6)]  # more than max_clients = 4
        time.sleep(0.2)
        t0 = time.monotonic()
        rc, out = self.box.ctl("status", timeout=10)
        self.assertEqual(rc, 0, out)
        # Idle clients make room once idle for 0.5 s; the others are refused (after their line) or
        # time out: every one of them is told why it is disconnected.
        self.assertLess(time.monotonic() - t0, 3.0)
        told = {"disconnected to make room": 0, "try again": 0, "no whole command line": 0}
        for s in idle:
            s.settimeout(3)
            a = read_all(s)
            for k in told:
                told[k] += k in a
            s.close()
        self.assertGreaterEqual(told["disconnected to make room"], 1, told)
        self.assertEqual(sum(told.values()), 6, told)
        self.assertTrue(self.box.alive())

    def test_5_a_second_controller_on_the_same_state_directory_is_refused(self):
        r = subprocess.run([ACEQUIA, "run", "--config", self.box.cfg], capture_output=True, text=True, timeout=30)
        self.assertEqual(r.returncode, 3, r.stdout + r.stderr)
        self.assertRegex(r.stdout + r.stderr, r"another acequia \(pid \d+\) is already running with the state "
                                              r"directory")
        self.assertTrue(self.box.alive())
        self.assertIn("tick", self.box.status())  # and the first one still has its socket

    def test_6_parallel_commands_on_a_busy_socket_all_get_their_answer(self):
        # 50 acequiactl at once against max_clients = 4. Before: the server closed a newcomer with its
        # line unread (a reset: "Connection reset by peer", 4 of 50 lost) and acequiactl did not retry.
        # Now the server reads the line before it says "try again", and acequiactl tries again.
        results = [None] * 50

        def one(i):
            results[i] = ctl(self.box.sock, "setpoint", "1", f"{0.80 + 0.0001 * (i % 10):.4f}", timeout=60)

        ts = [threading.Thread(target=one, args=(i,)) for i in range(50)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        bad = [r for r in results if r != (0, "ok\n")]
        self.assertEqual(bad, [], f"{len(bad)} of 50 did not get ok")
        self.assertTrue(self.box.alive())

    def test_7_a_second_controller_on_the_same_socket_is_refused(self):
        # Another state directory, the same socket path. Before: it started without a word, took the
        # socket over, and deleted the path when it stopped; the first kept running the gates unreachable.
        d2 = tempfile.mkdtemp(prefix="acequia_sock2_")
        try:
            cfg = os.path.join(d2, "acequia.toml")
            with open(cfg, "w") as f:
                f.write(sim_config(d2, extra=f'[control]\nsocket = "{self.box.sock}"\n', scale=10.0))
            r = subprocess.run([ACEQUIA, "run", "--config", cfg], capture_output=True, text=True, timeout=30)
            self.assertEqual(r.returncode, 3, r.stdout + r.stderr)
            self.assertRegex(r.stdout + r.stderr, r"another acequia \(pid \d+\) is already running with the "
                                                  r"operator socket " + re.escape(self.box.sock))
            self.assertTrue(os.path.exists(self.box.sock))
            self.assertIn("tick", self.box.status())  # the first one still answers
        finally:
            shutil.rmtree(d2, ignore_errors=True)

    def test_8_a_controller_never_removes_a_socket_it_did_not_bind(self):
        d2 = tempfile.mkdtemp(prefix="acequia_sock3_")
        try:
            b = Box(d2, sim_config(d2, scale=10.0))
            # Someone else's socket now sits at the path (the first one's file moved away).
            os.rename(b.sock, b.sock + ".moved")
            other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            other.bind(b.sock)
            rc, _ = b.stop()
            self.assertEqual(rc, 0, b.log())
            self.assertTrue(os.path.exists(b.sock), "the controller removed a socket it did not bind")
            other.close()
        finally:
            shutil.rmtree(d2, ignore_errors=True)


class Acequiactl(unittest.TestCase):
    """acequiactl fails on anything but a whole answer, and never waits past --timeout."""

    def setUp(self):
        self.d = tempfile.mkdtemp(prefix="acequia_ctl_")
        self.path = os.path.join(self.d, "fake.sock")
        self.srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.srv.bind(self.path)
        self.srv.listen(4)

    def tearDown(self):
        self.srv.close()
        shutil.rmtree(self.d, ignore_errors=True)

    def serve(self, answer, close=True, delay=0.0):
        def run():
            c, _ = self.srv.accept()
            c.recv(1024)
            time.sleep(delay)
            if answer is not None:
                c.sendall(answer)
            if close:
                c.close()
            else:
                time.sleep(5)
                c.close()
        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    def serve_sequence(self, answers):
        """One connection per answer, in turn; the lines received are kept in self.lines."""
        self.lines = []

        def run():
            for answer in answers:
                try:
                    self.srv.settimeout(3.0)
                    c, _ = self.srv.accept()
                except OSError:
                    return
                data = b""
                while not data.endswith(b"\n"):
                    b = c.recv(1024)
                    if not b:
                        break
                    data += b
                self.lines.append(data.decode().strip())
                c.sendall(answer)
                c.close()
        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    def test_never_answers(self):
        self.serve(None, close=False)
        t0 = time.monotonic()
        rc, out = ctl(self.path, "status", "--timeout", "1")
        self.assertEqual(rc, 2, out)
        self.assertIn("no whole answer within 1 s", out)
        self.assertLess(time.monotonic() - t0, 3.0)

    def test_empty_answer(self):
        self.serve(b"")
        rc, out = ctl(self.path, "status")
        self.assertEqual(rc, 2, out)
        self.assertIn("closed without a whole answer", out)

    def test_answer_without_newline(self):
        self.serve(b"ok")
        rc, out = ctl(self.path, "ack")
        self.assertEqual(rc, 2, out)

    def test_whole_answers(self):
        self.serve(b"ok\n")
        self.assertEqual(ctl(self.path, "ack")[0], 0)
        self.serve(b"refused: bad index\n")
        self.assertEqual(ctl(self.path, "ack")[0], 1)

    def test_only_well_formed_answers_count_and_nothing_else_is_shown(self):
        # Before: any answer not starting with "refused" exited 0, garbage included, and was printed.
        for answer, words in [(b"OK\n", ["ack"]), (b"okay\n", ["ack"]), (b"ok\nmore\n", ["ack"]),
                              (b"\x1b[2Jok\n", ["ack"]), (b"HTTP/1.1 200 OK\r\n\r\n", ["ack"]),
                              (b"garbage\n", ["status"]), (b"ok\n", ["status"]), (b"tick 5 \x00\n", ["status"]),
                              (b"refused:\n", ["ack"])]:
            with self.subTest(answer=answer, words=words):
                self.serve(answer)
                rc, out = ctl(self.path, *words)
                self.assertEqual(rc, 2, out)
                self.assertIn("not shown", out)
                self.assertNotIn(answer.decode(errors="replace").strip(), out.replace("acequiactl", ""))
        self.serve(b"tick 5 mode auto\npool 1 ...\n")
        rc, out = ctl(self.path, "status")
        self.assertEqual((rc, out), (0, "tick 5 mode auto\npool 1 ...\n"))
        self.serve(b"error: the loop did not answer\n")
        self.assertEqual(ctl(self.path, "ack")[0], 2)

    def test_a_busy_controller_is_asked_again(self):
        # The first two connections are told to try again (as acequia does at its client limit, after
        # reading the line); the third is answered. acequiactl retries with a pause and exits 0.
        self.serve_sequence([b"error: too many operator clients at once; try again\n"] * 2 + [b"ok\n"])
        t0 = time.monotonic()
        rc, out = ctl(self.path, "setpoint", "1", "0.85")
        self.assertEqual((rc, out.strip()), (0, "ok"))
        self.assertEqual(self.lines, ["setpoint 1 0.85"] * 3)
        self.assertLess(time.monotonic() - t0, 5.0)
        # Busy until the deadline: exit 2, saying so.
        self.serve_sequence([b"error: too many operator clients at once; try again\n"] * 1000)
        rc, out = ctl(self.path, "ack", "--timeout", "1")
        self.assertEqual(rc, 2, out)
        self.assertIn("stayed busy", out)

    def test_no_controller(self):
        rc, out = ctl(os.path.join(self.d, "nothing.sock"), "status")
        self.assertEqual(rc, 2)
        self.assertIn("is acequia running?", out)


if __name__ == "__main__":
    unittest.main(verbosity=2)
