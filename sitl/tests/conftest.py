"""Shared fixtures: start a mock vehicle on a free loopback port, talk to it with pymavlink,
always stop it. Every wait is bounded (wall-clock timeouts), nothing leaves 127.0.0.1."""

import json
import os
import signal
import subprocess
import sys
import time

os.environ["MAVLINK20"] = "1"  # before pymavlink: the client speaks MAVLink 2 as the vehicle does

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

SITL = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, SITL)
MOCK = os.path.join(SITL, "mock_vehicle.py")
MAKE_TLOG = os.path.join(SITL, "make_tlog.py")


class Mock:
    """A running mock_vehicle.py and a pymavlink client connected to it."""

    def __init__(self, args, truth_path, listen="udp:127.0.0.1:0"):
        self.truth_path = str(truth_path)
        cmd = [sys.executable, MOCK, "--listen", listen, "--truth-out", self.truth_path] + list(args)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self._readline(10.0)
        assert line.startswith("LISTENING "), f"mock printed {line!r}; stderr: {self._stderr()}"
        _, proto, addr = line.split()
        self.proto = proto
        self.port = int(addr.rsplit(":", 1)[1])
        if proto == "udp":
            self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}",
                                                   source_system=255, source_component=190)
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # the vehicle replies to the last sender
        else:
            self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.port}",
                                                   source_system=255, source_component=190)

    def _readline(self, timeout):
        import select
        r, _, _ = select.select([self.proc.stdout], [], [], timeout)
        return self.proc.stdout.readline().strip() if r else ""

    def _stderr(self):
        if self.proc.poll() is not None:
            return self.proc.stderr.read()
        return "(running)"

    def recv(self, types=None, timeout=2.0, cond=None):
        """The next message of the given types (and satisfying cond), or None after timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(type=types, blocking=True, timeout=min(0.2, end - time.monotonic()))
            if m is not None and m.get_type() != "BAD_DATA" and (cond is None or cond(m)):
                return m
        return None

    def collect(self, wall_s, types=None):
        """Every message (of the given types) received during wall_s seconds."""
        out = []
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            m = self.conn.recv_match(type=types, blocking=True, timeout=min(0.2, max(0.0, end - time.monotonic())))
            if m is not None and m.get_type() != "BAD_DATA":
                out.append(m)
        return out

    def stop(self, sig=signal.SIGTERM):
        """Stops the vehicle (SIGTERM by default) and returns its truth record."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        with open(self.truth_path) as f:
            return json.load(f)

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.conn.close()
        for s in (self.proc.stdout, self.proc.stderr):
            s.close()


@pytest.fixture
def mock(tmp_path):
    """mock(*args, listen=...) starts a vehicle; all are stopped after the test."""
    started = []

    def start(*args, listen="udp:127.0.0.1:0"):
        m = Mock(args, tmp_path / f"truth{len(started)}.json", listen)
        started.append(m)
        return m

    yield start
    for m in started:
        m.close()
