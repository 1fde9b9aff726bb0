#!/usr/bin/env python3
"""Soak of the real process: `acequia run` on the simulated canal at 1000x real time for
ACEQUIA_SOAK_HOURS simulated hours (default 6: about 22 s of wall time; 720 is the month of the
in-process soak, about 45 min), with operator commands through acequiactl as it goes and small
rotation limits. Asserts that the process stays up and answers, that its files stay within what
the rotation settings allow (actions.log and telemetry rotated, the oldest dropped), that its
resident memory and open file descriptors do not grow after the first quarter, and that it stops
cleanly. Prints the figures (docs/SAFETY.md quotes them)."""
import os
import random
import re
import shutil
import sys
import tempfile
import time
import unittest

sys.path.insert(0, os.path.dirname(__file__))
from testlib import Box, sim_config, wait_for  # noqa: E402

HOURS = float(os.environ.get("ACEQUIA_SOAK_HOURS", "6"))
SCALE = 1000.0
ACTION_MAX, ACTION_FILES = 65536, 2
TELEM_MAX, TELEM_FILES = 262144, 2


def proc_kb(pid, key):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def n_fds(pid):
    return len(os.listdir(f"/proc/{pid}/fd"))


def dir_files(d):
    out = {}
    for n in os.listdir(d):
        p = os.path.join(d, n)
        if os.path.isfile(p):
            out[n] = os.path.getsize(p)
    return out


class FirmwareSoak(unittest.TestCase):
    def test_hours_at_1000x(self):
        d = tempfile.mkdtemp(prefix="acequia_soak_")
        try:
            cfg = sim_config(d, scale=SCALE).replace(
                "[logging]\n",
                f"[logging]\naction_log_max_bytes = {ACTION_MAX}\naction_log_files = {ACTION_FILES}\n"
                f"telemetry_max_bytes = {TELEM_MAX}\ntelemetry_files = {TELEM_FILES}\n")
            box = Box(d, cfg, args=("--duration", str(HOURS * 3600.0)))
            pid = box.p.pid
            wall = HOURS * 3600.0 / SCALE
            rng = random.Random(7)
            t0 = time.monotonic()
            quarter_rss = quarter_fds = None
            max_rss = 0
            commands = 0
            st = box.status()
            base = {p: float(re.search(rf"pool {p} \([^)]*\): level [-0-9.]+ m setpoint ([-0-9.]+) m", st).group(1))
                    for p in (1, 2, 3)}
            while box.alive() and time.monotonic() - t0 < wall - 1.5:
                time.sleep(1.0)
                if not box.alive():
                    break
                rss = proc_kb(pid, "VmRSS")
                max_rss = max(max_rss, rss)
                if quarter_rss is None and time.monotonic() - t0 >= wall / 4:
                    quarter_rss, quarter_fds = rss, n_fds(pid)
                # an operator: status, now and then a small setpoint change or an ack
                rc, out = box.ctl("status")
                self.assertEqual(rc, 0, out)
                commands += 1
                r = rng.random()
                if r < 0.3:
                    p = rng.randint(1, 3)
                    rc, out = box.ctl("setpoint", str(p), f"{base[p] + rng.uniform(-0.02, 0.02):.3f}", "0.0001")
                    self.assertEqual(rc, 0, out)
                    commands += 1
                elif r < 0.4:
                    rc, out = box.ctl("ack")
                    commands += 1
            self.assertTrue(box.alive(), "acequia died:\n" + box.log())
            end_rss, end_fds = proc_kb(pid, "VmRSS"), n_fds(pid)
            hwm = proc_kb(pid, "VmHWM")
            log_files = dir_files(os.path.join(d, "log"))
            rc = box.p.wait(timeout=wall + 30)  # --duration ends it
            box.logf.close()
            self.assertEqual(rc, 0, box.log())
            total = sum(log_files.values())
            print(f"soak_firmware: {HOURS:g} simulated hours at {SCALE:g}x, {commands} operator commands; "
                  f"VmRSS at 1/4 {quarter_rss} kB, end {end_rss} kB, VmHWM {hwm} kB; fds {quarter_fds} -> "
                  f"{end_fds}; log folder {total} B in {sorted(log_files)}")
            # files: what the rotation settings allow, and rotation did happen
            self.assertIn("actions.log.1", log_files, sorted(log_files))
            self.assertIn("telemetry.csv.1", log_files, sorted(log_files))
            self.assertNotIn(f"actions.log.{ACTION_FILES + 1}", log_files)
            self.assertNotIn(f"telemetry.csv.{TELEM_FILES + 1}", log_files)
            for n, size in log_files.items():
                if n.startswith("actions.log"):
                    self.assertLessEqual(size, ACTION_MAX + 4096, n)
                if n.startswith("telemetry.csv"):
                    self.assertLessEqual(size, TELEM_MAX + 4096, n)
            # memory and descriptors: flat after the first quarter (a page or two of slack)
            self.assertIsNotNone(quarter_rss, "ran too short to sample")
            self.assertLessEqual(end_rss - quarter_rss, 512, f"VmRSS grew {quarter_rss} -> {end_rss} kB")
            self.assertLessEqual(end_fds, quarter_fds, "file descriptors leaked")
            self.assertNotIn("CRITICAL", box.log())
        finally:
            shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    unittest.main()
