#!/usr/bin/env python3
"""End-to-end tests of the firmware executable `acequia` and of `acequiactl`, against the simulated
canal in real time at a time scale: bad configurations, SIGTERM mid-move, restart with torn, stale,
mismatched and valid state files, the systemd notification protocol (READY, WATCHDOG, and WATCHDOG
stopping when the loop stalls), and a wall-clock jump (libfaketime)."""
import hashlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import unittest

sys.path.insert(0, os.path.dirname(__file__))
from testlib import ACEQUIA, ACEQUIA_FIELD, BIN, CTL, SITE, SRC, Box, check_config, sim_config  # noqa: E402,F401


def base_config(d, extra="", scale=20.0, gates="", scenario=None):
    return sim_config(d, extra=gates + extra, scale=scale, scenario=scenario)


def reseal(text):
    pos = text.rfind("\n[checksum]\n")
    body = text[: pos + 1]
    return body + "[checksum]\nsha256 = \"" + hashlib.sha256(body.encode()).hexdigest() + "\"\n"


class Firmware(unittest.TestCase):
    def setUp(self):
        self.d = tempfile.mkdtemp(prefix="acequia_fw_")

    def tearDown(self):
        shutil.rmtree(self.d, ignore_errors=True)

    def check(self, text):
        return check_config(self.d, text)

    def test_check_prints_a_summary(self):
        rc, out, _ = self.check(base_config(self.d))
        self.assertEqual(rc, 0, out)
        self.assertIn("valid", out)
        self.assertIn("3 pools, 3 gates", out)
        self.assertIn("fault action: hold position, stop motor", out)

    def test_the_field_binary_carries_no_simulator(self):
        # The simulated canal is acequia-sitl's (one more HAL backend); the field binary refuses it by
        # name, check and run alike (exit 2, nothing started), and says which binary runs it.
        p = os.path.join(self.d, "sim.toml")
        with open(p, "w") as f:
            f.write(base_config(self.d))
        for cmd in (["check"], ["run", "--no-rt"]):
            r = subprocess.run([ACEQUIA_FIELD] + cmd + ["--config", p], capture_output=True, text=True, timeout=30)
            self.assertEqual(r.returncode, 2, r.stdout + r.stderr)
            self.assertIn('hal.kind = "sim" is not carried by this binary', r.stderr)
            self.assertIn("acequia-sitl", r.stderr)
        self.assertFalse(os.path.exists(os.path.join(self.d, "state")), "nothing may start")
        r = subprocess.run([ACEQUIA_FIELD, "--help"], capture_output=True, text=True, timeout=30)
        self.assertIn("field devices only", r.stdout)

    def test_bad_configurations_are_refused_naming_file_and_key(self):
        good = base_config(self.d)
        bad_site = os.path.join(self.d, "site_other.toml")
        with open(os.path.join(SITE, "site.toml")) as f:
            other = f.read().replace("tau_s = 45.0", "tau_s = 46.0")
        with open(bad_site, "w") as f:
            f.write(other)
        trunc = os.path.join(self.d, "gains_trunc.toml")
        with open(os.path.join(SITE, "gains.toml")) as f:
            g = f.read()
        with open(trunc, "w") as f:
            f.write(g[: len(g) // 3])
        fifo = os.path.join(self.d, "site.fifo")
        os.mkfifo(fifo)
        cases = [
            ("unknown key", good + "[loop]\nspeed = 3\n", "loop.speed is not a known key"),
            ("wrong type", good.replace("priority = 0", 'priority = "high"'), "realtime.priority must be an integer"),
            ("out of range", good.replace("time_scale = 20.0", "time_scale = 0"), "hal.time_scale must be in"),
            ("missing file", good.replace(f"{SITE}/site.toml", "/nonexistent/site.toml"),
             "site.file names /nonexistent/site.toml: cannot open file"),
            ("site is a FIFO", good.replace(f"{SITE}/site.toml", fifo), "site.file names " + fifo + ": not a regular file"),
            ("site is /dev/zero", good.replace(f"{SITE}/site.toml", "/dev/zero"), "/dev/zero: not a regular file"),
            ("control period zero", good + "[loop]\ncontrol_period_s = 0\n", "loop.control_period_s must be in (0, 3600]"),
            ("control period nan", good + "[loop]\ncontrol_period_s = nan\n", "loop.control_period_s must be finite"),
            ("control period not a multiple", good + "[loop]\ncontrol_period_s = 2.5\n",
             "loop.control_period_s must be a whole multiple of loop.sensor_period_s"),
            ("socket path too long", good + f"[control]\nsocket = \"/tmp/{'x' * 120}.sock\"\n",
             "control.socket resolves to"),
            ("gains for another model", good.replace(f"{SITE}/site.toml", bad_site), "provenance.model_hash"),
            ("truncated gains", good.replace(f"{SITE}/gains.toml", trunc), "checksum"),
            ("control period", good + "[loop]\ncontrol_period_s = 5.0\n", "dimensions.ts_s is 10 s"),
            ("sensor period", good + "[loop]\nsensor_period_s = 2.0\n", "loop.sensor_period_s is 2 s"),
            ("preset outside travel", good + '[[gates]]\nfault_action = "preset"\npreset_opening_m = 0.9\n'
             '[[gates]]\n[[gates]]\n', "gates[0].preset_opening_m must lie within"),
            ("socket open to others", good + "[control]\nsocket_mode = 0o666\n", "control.socket_mode"),
            ("unknown HAL", good.replace('kind = "sim"', 'kind = "profibus"'), "got 'profibus'"),
            ("overspeed factor", good + "[supervision]\ngate_overspeed_factor = 1.0\n",
             "supervision.gate_overspeed_factor must be > 1"),
            ("overspeed window", good + "[supervision]\ngate_overspeed_window_s = 0\n",
             "supervision.gate_overspeed_window_s must be in (0, 120] s, got 0"),
            # Directories run must write: before, check passed them and run could not keep its logs.
            ("log directory below a file", good.replace(f'directory = "{self.d}/log"', 'directory = "/etc/hostname/log"'),
             "logging.directory = /etc/hostname/log: /etc/hostname is not a directory"),
            ("log directory not writable", good.replace(f'directory = "{self.d}/log"', 'directory = "/proc/acequia/log"'),
             "logging.directory = /proc/acequia/log: cannot create a file in /proc"),
            ("state directory not writable", good.replace(f'directory = "{self.d}/state"', 'directory = "/sys/acequia"'),
             "state.directory = /sys/acequia: cannot create a file in /sys"),
        ]
        # Issue 20, item 7: every threshold and period has an upper bound (level_stale_s = 1e308 used to
        # pass and turn stale detection off), and the rules against the sensor period (1 s here) hold.
        for key, bound in (("level_max_rate_m_s", "(0, 0.1] m/s"), ("level_noise_m", "(0, 0.1] m"),
                           ("level_bad_after_s", "(0, 600] s"), ("level_stale_s", "(0, 600] s"),
                           ("level_stuck_s", "(0, 3600] s"), ("level_stuck_change_m", "(0, 0.5] m"),
                           ("level_stuck_trend_window_s", "[60, 21600] s"), ("gate_stall_s", "(0, 600] s"),
                           ("gate_stall_tol_m", "(0, 0.1] m"), ("gate_uncommanded_m", "(0, 0.2] m"),
                           ("gate_overspeed_factor", "(0, 10]"), ("gate_overspeed_window_s", "(0, 120] s")):
            cases.append((f"{key} = 1e308", good + f"[supervision]\n{key} = 1e308\n",
                          f"supervision.{key} must be in {bound}, got 1e+308"))
        cases += [
            ("stuck window below two sensor periods", good + "[supervision]\nlevel_stuck_s = 1.5\n",
             "supervision.level_stuck_s must be at least two sensor periods (2 s"),
            ("stall window below two sensor periods", good + "[supervision]\ngate_stall_s = 1\n",
             "supervision.gate_stall_s must be at least two sensor periods (2 s"),
            ("trend window below a minute", good + "[supervision]\nlevel_stuck_trend_window_s = 30\n",
             "supervision.level_stuck_trend_window_s must be in [60, 21600] s, got 30"),
            ("state kept a year", good.replace("[state]\n", "[state]\nmax_age_s = 3e7\n"),
             "state.max_age_s must be in (0, 86400] s, got 30000000"),
            ("state saved a day apart", good.replace("[state]\n", "[state]\nsave_period_s = 86400\n"),
             "state.save_period_s must be in [0.01, 3600] s, got 86400"),
            ("state older than its save period", good.replace("[state]\n", "[state]\nmax_age_s = 30\n"),
             "state.max_age_s must be more than state.save_period_s = 60 s"),
        ]
        for what, text, expect in cases:
            with self.subTest(what):
                rc, out, p = self.check(text)
                self.assertEqual(rc, 2, out)
                self.assertIn(expect, out)
                named = [p, "/nonexistent", trunc, os.path.join(SITE, "gains.toml"), "/dev/zero"]
                self.assertTrue(any(n in out for n in named), out)
        # run with a bad config: refused before anything exists, no gate commanded
        p = os.path.join(self.d, "bad_run.toml")
        with open(p, "w") as f:
            f.write(cases[0][1])
        r = subprocess.run([ACEQUIA, "run", "--config", p], capture_output=True, text=True, timeout=30)
        self.assertEqual(r.returncode, 2)
        self.assertFalse(os.path.exists(os.path.join(self.d, "state")), "a refused config must not start anything")

    def test_sigterm_mid_move_stops_motors_persists_and_exits_0(self):
        b = Box(self.d, base_config(self.d, scale=50.0))
        rc, out = b.ctl("setpoint", "1", "0.90")
        self.assertEqual((rc, out.strip()), (0, "ok"))
        time.sleep(1.0)  # 50 s of plant time: the gates are on their way
        st = b.status()
        self.assertRegex(st, r"gate 1 .*driven-by gpc-gpi")
        rc, took = b.stop()
        self.assertEqual(rc, 0, b.log())
        self.assertLess(took, 5.0)
        self.assertIn("stopped on signal 15", b.log())
        with open(os.path.join(self.d, "log", "actions.log")) as f:
            last = f.read().strip().splitlines()[-3:]
        self.assertTrue(all("reason=stop" in l for l in last), last)
        with open(os.path.join(self.d, "state", "state.toml")) as f:
            state = f.read()
        self.assertIn("[checksum]", state)
        self.assertRegex(state, r"setpoint_m = \[0\.9")

    # Issue 20, item 3: a PI gain that is wrong, not damaged, is refused whatever the checksum (kp =
    # -0.77, 0 and 1e300 and ti_s = 1e-300 used to pass `acequia check` resealed), and so is a gains
    # file whose gains are each in range but do not stabilise the site's model; `check` and `run` both
    # refuse it (exit 2) naming the file, and `check` prints the radii of a good one.
    def test_gains_that_do_not_hold_their_model_are_refused_by_check_and_run(self):
        with open(os.path.join(SITE, "gains.toml")) as f:
            g = f.read()
        kp, ti = "kp = [0.77372440306113288, ", "ti_s = [13.181863275860417, "
        cases = [
            ("kp negative", kp, "kp = [-0.77372440306113288, ", r"pi\.kp\[0\] must be in \(0, 1000\]"),
            ("kp zero", kp, "kp = [0, ", r"pi\.kp\[0\] must be in \(0, 1000\]"),
            ("kp 1e300", kp, "kp = [1e300, ", r"pi\.kp\[0\] must be in \(0, 1000\]"),
            ("ti 1e-300", ti, "ti_s = [1e-300, ", r"pi\.ti_s\[0\] must be in \[1, 86400\]"),
            ("kp ten times: unstable", kp, "kp = [7.7372440306113288, ",
             r"pi\.kp does not stabilise the site's model: the nominal PI closed loop has spectral radius "
             r"1\.[0-9]+ >= 1"),
        ]
        for what, old, new, expect in cases:
            with self.subTest(what):
                self.assertIn(old, g)
                bad = os.path.join(self.d, "gains_" + what.replace(" ", "_").replace(":", "") + ".toml")
                with open(bad, "w") as f:
                    f.write(reseal(g.replace(old, new, 1)))
                text = base_config(self.d).replace(f"{SITE}/gains.toml", bad)
                rc, out, p = self.check(text)
                self.assertEqual(rc, 2, out)
                self.assertIn(bad, out)
                self.assertRegex(out, expect)
                r = subprocess.run([ACEQUIA, "run", "--config", p], capture_output=True, text=True, timeout=30)
                self.assertEqual(r.returncode, 2, r.stdout + r.stderr)
                self.assertIn(bad, r.stderr)
                self.assertRegex(r.stderr, expect)
                self.assertFalse(os.path.exists(os.path.join(self.d, "state")), "a refused gains file started it")
        # The shipped file: its radii (acequia-design printed 0.931457 for this design's GPC).
        rc, out, _ = self.check(base_config(self.d))
        self.assertEqual(rc, 0, out)
        self.assertRegex(out, r"nominal closed-loop spectral radius on the site's model \(per control period, < 1: "
                              r"stable\): GPC 0\.931457, GPC\+GPI 0\.931457 \(observers 0\.[0-9]+\), PI 0\.9[0-9]+")

    # Issue 20, item 12: a 12.9 MB schedule used to be accepted and lock 70 MB; a schedule is at most
    # 1 MiB (20 000 entries), refused naming the key that names it.
    def test_an_oversized_schedule_is_refused_naming_the_key(self):
        sched = os.path.join(self.d, "huge.csv")
        with open(sched, "w") as f:  # a valid schedule otherwise: times forward, levels in the band
            t = 0
            while f.tell() < 12_900_000:
                f.write("".join(f"{t + k},{1 + k % 3},0.8{k % 10}\n" for k in range(1000)))
                t += 1000
        rc, out, p = self.check(base_config(self.d, extra=f'[loop]\nschedule = "{sched}"\n'))
        self.assertEqual(rc, 2, out)
        self.assertIn(f"{p}: loop.schedule names {sched}: ", out)
        self.assertIn("bytes, more than the 1048576 bytes", out)

    def _state_run(self, state_text):
        os.makedirs(os.path.join(self.d, "state"), exist_ok=True)
        if state_text is not None:
            with open(os.path.join(self.d, "state", "state.toml"), "w") as f:
                f.write(state_text)
        b = Box(self.d, base_config(self.d, scale=5.0))
        time.sleep(0.5)
        st = b.status()
        rc, _ = b.stop()
        self.assertEqual(rc, 0)
        return b.log(), st

    def _saved_state(self):
        b = Box(self.d, base_config(self.d, scale=50.0))
        self.assertEqual(b.ctl("setpoint", "2", "0.87")[0], 0)
        self.assertEqual(b.ctl("manual", "3", "0.33")[0], 0)
        b.stop()
        with open(os.path.join(self.d, "state", "state.toml")) as f:
            return f.read()

    def test_restart_with_valid_torn_stale_and_mismatched_state(self):
        saved = self._saved_state()
        self.assertIn("version = 2", saved)
        log, st = self._state_run(saved)
        self.assertIn("restored", log)
        self.assertRegex(st, r"pool 2 .*target 0\.8700")
        self.assertRegex(st, r"gate 3 .*mode manual")
        log, st = self._state_run(saved[: len(saved) // 2])
        self.assertIn("not used (torn", log)
        self.assertRegex(st, r"pool 2 .*target 0\.8000")
        self.assertTrue(os.path.exists(os.path.join(self.d, "state", "state.toml.unused")), "the torn file is kept")
        # A file saved "in 1970" (or any wall-clock time, in another boot) is restored: its age is
        # never judged on the wall clock. Before: thrown away as stale, faults and setpoints lost.
        old = reseal(re.sub(r'boot_id = "[^"]*"', 'boot_id = "0f0e0d0c-0b0a-0908-0706-050403020100"',
                            re.sub(r"wall_unix_s = [0-9.e+]+", "wall_unix_s = 1000.0", saved)))
        log, st = self._state_run(old)
        self.assertIn("restored", log)
        self.assertIn("saved before this boot", log)
        self.assertIn("1970-01-01T00:16:40Z then", log)
        self.assertIn("the disturbance estimates are not used", log)
        self.assertRegex(st, r"pool 2 .*target 0\.8700")
        other = reseal(re.sub(r'config_hash = "[0-9a-f]+"', 'config_hash = "00"', saved))
        log, _ = self._state_run(other)
        self.assertIn("not used (mismatched", log)
        # Latched faults survive a restart: the gate stays stopped until an operator re-arms.
        faulted = reseal(re.sub(r"gate_faults = \[0, 0, 0\]", "gate_faults = [1, 0, 0]", saved))
        log, st = self._state_run(faulted)
        self.assertRegex(st, r"gate 1 .*driven-by fault-hold .*faults stall")
        self.assertIn("latched faults: gate 1 stall", log)
        # A state file of the previous firmware (version 1) is still read.
        v1 = ("version = 1\n" + re.search(r'config_hash = "[0-9a-f]+"\n', saved).group(0) +
               "saved_unix_s = 1000.0\nn_pools = 3\nn_gates = 3\nbox_mode = 0\nbox_faults = 0\n"
               "setpoint_m = [0.8, 0.86, 0.8]\nlevel_faults = [0, 0, 4]\ndisturbance_rate_m_s = [0, 0, 0]\n"
               "gate_mode = [0, 0, 0]\nmanual_m = [0.3, 0.3, 0.3]\nlast_opening_m = [0.3, 0.3, 0.3]\n"
               "gate_faults = [0, 0, 0]\n[checksum]\nsha256 = \"\"\n")
        log, st = self._state_run(reseal(v1))
        self.assertIn("restored (version 1", log)
        self.assertRegex(st, r"pool 2 .*target 0\.8600")
        self.assertRegex(st, r"pool 3 .*faults rate")

    def _faketime_env(self, spec):
        lib = subprocess.run(["sh", "-c", "ls /usr/lib/*/faketime/libfaketime.so.1 | head -1"], capture_output=True,
                             text=True).stdout.strip()
        return {"LD_PRELOAD": lib, "FAKETIME": spec, "DONT_FAKE_MONOTONIC": "1"}

    @unittest.skipUnless(shutil.which("faketime"), "faketime not installed")
    def test_latched_faults_and_setpoints_survive_a_crash_and_a_wrong_clock(self):
        # Pool 1's sensor gives NaN from plant time 2 s: its fault latches 5 s later. A setpoint is
        # answered ok, and the controller is killed (no shutdown save). Restarts with the wall clock a
        # day back, two hours ahead, at 1970 (an RTC reset) and in 2099 all find the fault latched
        # and the setpoint; so does a normal start after a run whose clock read 2099. Before: the
        # state was judged on the wall clock (and saved only every 60 s): faults cleared, setpoints
        # at their defaults, an info line only.
        sc = os.path.join(self.d, "nan.toml")
        with open(sc, "w") as f:
            f.write('[scenario]\nname = "nan"\nduration_s = 100000\n[[events]]\nt_s = 2.0\nkind = "sensor_nan"\n'
                    'pool = 1\n')
        cfg = base_config(self.d, scale=20.0, scenario=sc)
        b = Box(self.d, cfg)
        wait_for_status = time.time()
        while "faults not-finite" not in b.status():
            self.assertLess(time.time() - wait_for_status, 10.0, "the NaN fault did not latch")
            time.sleep(0.05)
        self.assertEqual(b.ctl("setpoint", "2", "0.86"), (0, "ok\n"))
        b.kill()
        plain = base_config(self.d, scale=20.0)  # the NaN is gone: only the latch keeps the fault
        for spec in ["-1d", "+2h", "@1970-01-01 00:00:05", "@2099-06-01 12:00:00"]:
            with self.subTest(clock=spec):
                b = Box(self.d, plain, env=self._faketime_env(spec))
                st = b.status()
                b.kill()
                self.assertRegex(st, r"pool 1 .*faults not-finite")
                self.assertRegex(st, r"pool 2 .*target 0\.8600")
                self.assertIn("restored", b.log())
                self.assertIn("(reported only)", b.log())
        # Saved while the clock read 2099 (the last run above), started with the right clock.
        b = Box(self.d, plain)
        st = b.status()
        b.stop()
        self.assertRegex(st, r"pool 1 .*faults not-finite")
        self.assertRegex(st, r"pool 2 .*target 0\.8600")
        self.assertIn("2099-06-01", b.log())

    def test_write_errors_are_counted_shown_and_logged(self):
        # The telemetry file on a full disk (/dev/full: every write fails with ENOSPC). Before: rows
        # lost without a word. Now: counted, shown by status, warned about, and said at shutdown.
        os.makedirs(os.path.join(self.d, "log"), exist_ok=True)
        os.symlink("/dev/full", os.path.join(self.d, "log", "telemetry.csv"))
        b = Box(self.d, base_config(self.d, scale=50.0))
        time.sleep(1.0)
        st = b.status()
        rc, _ = b.stop()
        self.assertEqual(rc, 0)
        self.assertRegex(st, r"storage: telemetry .*telemetry\.csv: \d+ rows lost in \d+ failed writes "
                             r"\(last: No space left on device\)")
        log = b.log()
        self.assertRegex(log, r"warning\s+write error: \d+ telemetry rows")
        self.assertRegex(log, r"stopped on signal 15: motors stopped, state saved \(save #\d+\); \d+ telemetry "
                              r"rows and 0 action-log lines could not be written")
        # The state's own file cannot be replaced (its folder is read-only to the keeper: a file in
        # the way of the temporary file). An acknowledged command then says it was not saved.
        b = Box(self.d, base_config(self.d, scale=50.0))
        os.mkdir(os.path.join(self.d, "state", "state.toml.tmp"))
        rc, out = b.ctl("setpoint", "1", "0.84")
        st = b.status()
        rc2, _ = b.stop()
        self.assertEqual(rc, 2, out)
        self.assertIn("error: applied, but not saved to", out)
        self.assertIn("it would not survive a restart", out)
        self.assertIn("state: NOT SAVED", st)
        self.assertIn("state NOT saved", b.log())
        self.assertNotRegex(b.log(), r"motors stopped, state saved")

    def test_notify_ready_watchdog_and_watchdog_stops_when_the_loop_stalls(self):
        ns = os.path.join(self.d, "notify.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        srv.bind(ns)
        srv.settimeout(0.1)
        sc = os.path.join(self.d, "hang.toml")
        with open(sc, "w") as f:
            # At plant time 30 s (3 s of wall time at 10x) the HAL blocks for 2.5 s of wall time.
            f.write('[scenario]\nname = "hang"\nduration_s = 600\n[[events]]\nt_s = 30.0\nkind = "hal_hang"\n'
                    'pool = 1\nvalue = 2.5\n')
        b = Box(self.d, base_config(self.d, scale=10.0, scenario=sc),
                env={"NOTIFY_SOCKET": ns, "WATCHDOG_USEC": "300000"})
        msgs = []
        t0 = time.time()
        while time.time() - t0 < 8.0:
            try:
                m = srv.recv(4096).decode()
                msgs.append((time.time() - t0, m))
            except socket.timeout:
                pass
        rc, _ = b.stop()
        try:
            while True:
                msgs.append((time.time() - t0, srv.recv(4096).decode()))
        except socket.timeout:
            pass
        self.assertEqual(rc, 0)
        self.assertTrue(any("READY=1" in m for _, m in msgs), msgs[:3])
        dogs = [t for t, m in msgs if "WATCHDOG=1" in m]
        self.assertGreater(len(dogs), 10)
        gaps = [b2 - a for a, b2 in zip(dogs, dogs[1:])]
        self.assertGreater(max(gaps), 1.5, "WATCHDOG kept coming while the loop was stalled")
        stall_end = dogs[gaps.index(max(gaps)) + 1]
        self.assertTrue(any(t > stall_end + 0.5 for t in dogs), "WATCHDOG did not resume after the stall")
        self.assertTrue(any("STOPPING=1" in m for _, m in msgs))
        self.assertIn("overrun", b.log())

    def test_schedule_telemetry_rotation_and_status(self):
        sched = os.path.join(self.d, "schedule.csv")
        with open(sched, "w") as f:
            f.write("t_s,pool,level_m,ramp_m_s\n20,1,0.84,0.001\n40,3,0.82\n")
        extra = f'[loop]\nschedule = "{sched}"\n'
        text = base_config(self.d, scale=50.0).replace("[logging]\n", "[logging]\ntelemetry_max_bytes = 4096\n")
        b = Box(self.d, text + extra)
        time.sleep(1.5)  # 75 s of plant time
        st = b.status()
        rc, _ = b.stop()
        self.assertEqual(rc, 0)
        self.assertRegex(st, r"pool 1 .*target 0\.8400")
        self.assertRegex(st, r"pool 3 .*target 0\.8200")
        self.assertRegex(st, r"phases max \[us\]: read [0-9.]+ supervise")
        self.assertIn("schedule: pool 1 setpoint 0.8400 m", b.log())
        self.assertTrue(os.path.exists(os.path.join(self.d, "log", "telemetry.csv.1")), "telemetry was not rotated")
        self.assertLessEqual(os.path.getsize(os.path.join(self.d, "log", "telemetry.csv")), 4096 + 512)
        # A schedule that leaves the sensor range is refused at start-up, naming file and line.
        with open(sched, "w") as f:
            f.write("10,1,0.84\n20,2,7.0\n")
        rc, out, _ = self.check(text + extra)
        self.assertEqual(rc, 2)
        self.assertIn(f"{sched}:2: level_m must lie in the sensor range", out)

    @unittest.skipUnless(shutil.which("faketime"), "faketime not installed")
    def test_wall_clock_jump_changes_nothing(self):
        tsf = os.path.join(self.d, "faketime.rc")
        with open(tsf, "w") as f:
            f.write("+0\n")
        lib = subprocess.run(["sh", "-c", "ls /usr/lib/*/faketime/libfaketime.so.1 | head -1"], capture_output=True,
                             text=True).stdout.strip()
        env = {"LD_PRELOAD": lib, "FAKETIME_TIMESTAMP_FILE": tsf, "FAKETIME_NO_CACHE": "1", "DONT_FAKE_MONOTONIC": "1"}
        b = Box(self.d, base_config(self.d, scale=10.0), env=env)

        def tick():
            return int(re.search(r"^tick (\d+)", b.status()).group(1))

        time.sleep(1.0)
        t1, w1 = tick(), time.monotonic()
        with open(tsf, "w") as f:
            f.write("+1d\n")  # the wall clock jumps a day ahead (an NTP step)
        time.sleep(1.0)
        with open(tsf, "w") as f:
            f.write("-2h\n")  # and back behind where it was
        time.sleep(1.0)
        t2, w2 = tick(), time.monotonic()
        st = b.status()
        rc, _ = b.stop()
        self.assertEqual(rc, 0)
        if os.environ.get("ACEQUIA_SANITIZER"):
            # Under ThreadSanitizer (scripts/sanitize.sh) the loop is 5-15x slower and its start-up tick is
            # late: the run checks the threads, not real-time deadlines. Tick rate and overruns are the
            # normal build's to check.
            self.assertGreater(t2, t1)
            return
        rate = (t2 - t1) / (w2 - w1)
        self.assertAlmostEqual(rate, 10.0, delta=1.5)  # 10 ticks per second at 10x, jumps or not
        self.assertRegex(st, r"overruns 0 skipped 0")


if __name__ == "__main__":
    unittest.main(verbosity=2)
