#!/usr/bin/env python3
"""The Debian package: build it with CPack, check its contents and maintainer scripts, run lintian
and systemd-analyze (verify, security --offline), install it into a throw-away root and run the
installed binary: `check` against the installed default config (and an invalid one), and the
installed unit's command line under a fake NOTIFY_SOCKET with WATCHDOG_USEC."""
import glob
import os
import sys
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import unittest

BUILD = os.environ.get("ACEQUIA_BUILD", "build")
# Tags we accept, with the reason (docs/OPERATIONS.md repeats it).
EXPLAINED = {
    "no-manual-page": "every executable documents itself with --help, which docs/OPERATIONS.md quotes",
}


class Package(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        r = subprocess.run(["cpack", "-G", "DEB"], cwd=BUILD, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
        debs = sorted(glob.glob(os.path.join(BUILD, "acequia_*_amd64.deb")))
        assert debs, "no package built"
        cls.deb = debs[-1]
        cls.root = tempfile.mkdtemp(prefix="acequia_root_")
        subprocess.run(["dpkg-deb", "-x", cls.deb, cls.root], check=True)
        ctl = tempfile.mkdtemp(prefix="acequia_ctl_")
        subprocess.run(["dpkg-deb", "-e", cls.deb, ctl], check=True)
        cls.ctl = ctl

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.root, ignore_errors=True)
        shutil.rmtree(cls.ctl, ignore_errors=True)

    def test_contents_and_maintainer_scripts(self):
        for f in ["usr/bin/acequia", "usr/bin/acequiactl", "usr/bin/acequia-design", "usr/bin/acequia-sim",
                  "etc/acequia/acequia.toml", "lib/systemd/system/acequia.service",
                  "usr/share/acequia/sites/pac-upc/site.toml", "usr/share/acequia/sites/pac-upc/gains.toml",
                  "usr/share/doc/acequia/OPERATIONS.md", "usr/share/doc/acequia/SAFETY.md",
                  "usr/share/doc/acequia/copyright", "usr/share/doc/acequia/changelog.gz"]:
            self.assertTrue(os.path.exists(os.path.join(self.root, f)), f)
        with open(os.path.join(self.ctl, "conffiles")) as f:
            conf = f.read()
        self.assertIn("/etc/acequia/acequia.toml", conf)
        self.assertIn("/etc/acequia/gains.toml", conf)  # the operator's gains survive upgrades
        self.assertTrue(os.path.exists(os.path.join(self.root, "lib/systemd/network/80-acequia-can.network")))
        with open(os.path.join(self.ctl, "postinst")) as f:
            post = f.read()
        self.assertIn("adduser --system", post)
        self.assertNotRegex(post, r"(?m)^\s*(systemctl|deb-systemd-invoke|deb-systemd-helper)[^\n]*(start|enable)",
                            "the package must not start a controller by itself")

    @unittest.skipUnless(shutil.which("lintian"), "lintian not installed")
    def test_lintian(self):
        r = subprocess.run(["lintian", self.deb], capture_output=True, text=True, timeout=600)
        tags = [l for l in r.stdout.splitlines() if re.match(r"^[EWI]: ", l)]
        print("\nlintian:\n  " + "\n  ".join(tags or ["(clean)"]))
        for t in tags:
            name = t.split()[2]
            self.assertIn(name, EXPLAINED, f"unexplained lintian tag: {t}")

    def test_systemd_analyze(self):
        unit = os.path.join(self.root, "lib/systemd/system/acequia.service")
        with open(unit) as f:
            text = f.read()
        # Verify against the host's systemd, with the binaries of the extracted package.
        d = tempfile.mkdtemp()
        copy = os.path.join(d, "acequia.service")
        with open(copy, "w") as f:
            f.write(text.replace("/usr/bin/acequia", os.path.join(self.root, "usr/bin/acequia")))
        r = subprocess.run(["systemd-analyze", "verify", copy], capture_output=True, text=True, timeout=120)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        r = subprocess.run(["systemd-analyze", "security", "--offline=yes", unit], capture_output=True, text=True,
                           timeout=120)
        m = re.search(r"Overall exposure level for acequia.service: ([0-9.]+)", r.stdout)
        self.assertIsNotNone(m, r.stdout + r.stderr)
        print(f"\nsystemd-analyze security --offline=yes: exposure {m.group(1)}")
        self.assertLessEqual(float(m.group(1)), 3.0)
        for needed in ["Type=notify", "WatchdogSec=", "Restart=on-failure", "StartLimitBurst=", "TimeoutStopSec=",
                       "LimitRTPRIO=", "LimitMEMLOCK=infinity", "ExecStopPost=", "ProtectSystem=strict",
                       "NoNewPrivileges=yes", "RestrictAddressFamilies=", "DeviceAllow="]:
            self.assertIn(needed, text)
        self.assertNotRegex(text, r"(?m)^RestrictRealtime=", "RestrictRealtime would forbid SCHED_FIFO")

    def _rooted_config(self, extra=""):
        # The installed config with its absolute run-time directories moved into the throw-away
        # root (what a chroot would give); its site and gains paths are relative and need nothing.
        with open(os.path.join(self.root, "etc/acequia/acequia.toml")) as f:
            text = f.read()
        for d in ("/var/log/acequia", "/var/lib/acequia", "/run/acequia"):
            text = text.replace(d, self.root + d)
        # The shipped config keeps the real-time defaults (SCHED_FIFO 80, mlockall); not in a test.
        if "[realtime]" not in text:
            text += "\n[realtime]\npriority = 0\nlock_memory = false\n"
        p = os.path.join(self.root, "etc/acequia/acequia.toml")
        with open(p, "w") as f:
            f.write(text + extra)
        return p

    def test_installed_firmware_links_only_what_it_runs(self):
        acequia = os.path.join(self.root, "usr/bin/acequia")
        r = subprocess.run([sys.executable, os.path.join(os.path.dirname(__file__), "link_boundary.py"), acequia],
                           capture_output=True, text=True, timeout=60)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)

    def test_installed_binary_checks_the_installed_config(self):
        acequia = os.path.join(self.root, "usr/bin/acequia")
        cfg = os.path.join(self.root, "etc/acequia/acequia.toml")
        r = subprocess.run([acequia, "check", "--config", cfg], capture_output=True, text=True, timeout=60)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
        self.assertIn("valid", r.stdout)
        bad = os.path.join(self.root, "bad.toml")
        with open(cfg) as f, open(bad, "w") as g:
            g.write(f.read().replace("[hal]", "[hal]\nspeed = 3"))
        r = subprocess.run([acequia, "check", "--config", bad], capture_output=True, text=True, timeout=60)
        self.assertEqual(r.returncode, 2)
        self.assertIn("hal.speed is not a known key", r.stderr)

    def test_install_gains_validates_before_replacing(self):
        acequia = os.path.join(self.root, "usr/bin/acequia")
        cfg = self._rooted_config()
        active = os.path.join(self.root, "etc/acequia/gains.toml")
        with open(active) as f:
            before = f.read()
        bad = os.path.join(self.root, "not_gains.toml")
        with open(bad, "w") as f:
            f.write(before[: len(before) // 2])
        r = subprocess.run([acequia, "install-gains", "--config", cfg, bad], capture_output=True, text=True, timeout=60)
        self.assertEqual(r.returncode, 2)
        self.assertIn("refused, the active gains are unchanged", r.stderr)
        with open(active) as f:
            self.assertEqual(f.read(), before)
        paper = os.path.join(self.root, "usr/share/acequia/sites/pac-upc/gains-paper.toml")
        r = subprocess.run([acequia, "install-gains", "--config", cfg, paper], capture_output=True, text=True, timeout=60)
        self.assertEqual(r.returncode, 0, r.stderr)
        with open(active) as f:
            self.assertIn('design = "paper"', f.read())
        with open(active + ".bak") as f:
            self.assertEqual(f.read(), before)
        # and the CAN network file is generated from the configuration
        r = subprocess.run([acequia, "can-network", "--config", cfg], capture_output=True, text=True, timeout=60)
        self.assertIn("Name=can0", r.stdout)
        self.assertIn("BitRate=250000", r.stdout)

    def test_installed_unit_command_line_notifies_systemd(self):
        with open(os.path.join(self.root, "lib/systemd/system/acequia.service")) as f:
            unit = f.read()
        cmd = re.search(r"^ExecStart=(.*)$", unit, re.M).group(1).split()
        cmd = [os.path.join(self.root, c.lstrip("/")) if c.startswith("/") else c for c in cmd]
        self._rooted_config("\n")
        for d in ("var/log/acequia", "var/lib/acequia", "run/acequia"):
            os.makedirs(os.path.join(self.root, d), exist_ok=True)
        ns = os.path.join(self.root, "notify.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        srv.bind(ns)
        srv.settimeout(0.2)
        env = dict(os.environ, NOTIFY_SOCKET=ns, WATCHDOG_USEC="2000000")
        p = subprocess.Popen(cmd + ["--no-rt"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        msgs = []
        t0 = time.time()
        while time.time() - t0 < 4.0:
            try:
                msgs.append(srv.recv(4096).decode())
            except socket.timeout:
                pass
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
        self.assertEqual(p.returncode, 0, out)
        self.assertTrue(any("READY=1" in m for m in msgs), msgs)
        self.assertGreaterEqual(sum("WATCHDOG=1" in m for m in msgs), 2, msgs)


if __name__ == "__main__":
    unittest.main(verbosity=2)
