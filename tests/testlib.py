"""Shared helpers of acequia's process-level tests (firmware, operator socket, SCADA, bench): where
the binaries and the site are, a box configuration on the simulated canal, a running firmware in a
temporary folder, the operator's command line, and waiting for a condition.

Environment: ACEQUIA_BUILD (the build tree; ACEQUIA_BIN, its firmware folder, for older callers)
and ACEQUIA_SRC (the source tree)."""
import os
import signal
import socket
import subprocess
import time

SRC = os.environ.get("ACEQUIA_SRC", os.getcwd())
BUILD = os.environ.get("ACEQUIA_BUILD") or (
    os.path.dirname(os.environ["ACEQUIA_BIN"]) if "ACEQUIA_BIN" in os.environ else os.path.join(SRC, "build"))
BIN = os.environ.get("ACEQUIA_BIN", os.path.join(BUILD, "bin"))
SITE = os.path.join(SRC, "deploy", "sites", "pac-upc")
# The firmware on the simulated canal is acequia-sitl (the field binary carries no simulator); the
# field binary itself, for the tests of field devices and of what it refuses.
ACEQUIA = os.path.join(BIN, "acequia-sitl")
ACEQUIA_FIELD = os.path.join(BIN, "acequia")
CTL = os.path.join(BIN, "acequiactl")
RIG = os.path.join(BUILD, "bin", "acequia-rig")


def wait_for(pred, timeout, step=0.05, what="condition"):
    """Polls pred() until it returns something truthy; returns it, or raises after timeout s."""
    t0 = time.monotonic()
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(step)


def listening(sock_path):
    """True when something accepts connections on the Unix socket (the connection is closed at once)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(sock_path)
        return True
    except OSError:
        return False
    finally:
        s.close()


def sim_config(d, extra="", scale=20.0, scenario=None):
    """A box configuration on the simulated canal, logs and state under d."""
    sc = f'scenario = "{scenario}"\n' if scenario else ""
    return f"""[site]
file = "{SITE}/site.toml"
gains = "{SITE}/gains.toml"
[hal]
kind = "sim"
time_scale = {scale}
{sc}[realtime]
priority = 0
lock_memory = false
[logging]
directory = "{d}/log"
[state]
directory = "{d}/state"
{extra}"""


def check_config(d, text, name="c.toml"):
    """`acequia check` on a configuration written to d/name: (exit status, output, path)."""
    p = os.path.join(d, name)
    with open(p, "w") as f:
        f.write(text)
    r = subprocess.run([ACEQUIA, "check", "--config", p], capture_output=True, text=True, timeout=60)
    return r.returncode, r.stdout + r.stderr, p


def ctl(sock, *words, timeout=20):
    """acequiactl against sock: (exit status, stdout + stderr)."""
    r = subprocess.run([CTL, "--socket", sock] + list(words), capture_output=True, text=True, timeout=timeout)
    return r.returncode, r.stdout + r.stderr


class Box:
    """A running `acequia run` in folder d, with its own configuration file."""

    def __init__(self, d, cfg_text, env=None, prefix=None, args=(), sock=None, wait=True):
        self.d = d
        self.cfg = os.path.join(d, "acequia.toml")
        with open(self.cfg, "w") as f:
            f.write(cfg_text)
        self.sock = sock or os.path.join(d, "state", "acequia.sock")
        self.logpath = os.path.join(d, "run.log")
        self.logf = open(self.logpath, "w")
        e = dict(os.environ)
        e.update(env or {})
        self.p = subprocess.Popen((prefix or []) + [ACEQUIA, "run", "--config", self.cfg] + list(args),
                                  stdout=self.logf, stderr=subprocess.STDOUT, env=e)
        if wait:
            # Listening, not merely there: a controller killed before this one leaves its socket file.
            wait_for(lambda: listening(self.sock) or self.p.poll() is not None, 10, what="the socket")
            if self.p.poll() is not None:
                raise AssertionError("acequia did not come up:\n" + self.log())

    def ctl(self, *words, timeout=20):
        return ctl(self.sock, *words, timeout=timeout)

    def status(self):
        rc, out = self.ctl("status")
        assert rc == 0, out
        return out

    def alive(self):
        return self.p.poll() is None

    def stop(self, timeout=5.0):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        t0 = time.time()
        rc = self.p.wait(timeout=timeout)
        self.logf.close()
        return rc, time.time() - t0

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        if not self.logf.closed:
            self.logf.close()

    def log(self):
        if not self.logf.closed:
            self.logf.flush()
        with open(self.logpath) as f:
            return f.read()


def raw_client(sock_path, timeout=5.0):
    """A raw connection to a Unix socket (for clients that misbehave)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(sock_path)  # blocking: waits while the listener's backlog is full, as acequiactl does
    s.settimeout(timeout)
    return s


def read_all(s):
    out = b""
    while True:
        try:
            b = s.recv(65536)
        except socket.timeout:
            break
        if not b:
            break
        out += b
    return out.decode(errors="replace")
