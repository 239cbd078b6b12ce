#!/usr/bin/env python3
"""A live simulated vehicle speaking MAVLink 2 like ArduCopter or PX4, with known truth.

The truth comes from sitl/physics.py (the same simulation make_tlog.py writes to tlogs), the
wire format from sitl/personality.py. Connects over UDP or TCP on loopback, serves the parameter
protocol and message-interval commands the way each autopilot does, injects link faults on
request, and at exit (duration end, SIGTERM or SIGINT) writes a JSON record of its truth and of
every PARAM_SET it received (see sitl/README.md for every field).

Links (repeatable; everything the vehicle sends goes to every link):
  --listen udp:HOST:PORT   bind, wait for the ground station, reply to the last sender (as a
                           vehicle SITL does); PORT 0 picks a free port
  --listen tcp:HOST:PORT   TCP server, one client at a time (a new one replaces the old)
  --connect udpout:HOST:PORT / --connect tcp:HOST:PORT
Each bound address is printed on stdout, flushed: "LISTENING udp 127.0.0.1:NNNNN".

Behaviour per personality
  ardupilot: HEARTBEAT as ArduCopter (armed flag in base_mode); RAW_IMU (IMU 0) and SCALED_IMU2
    (IMU 1, its own noise) in milli-g, ATTITUDE, ATTITUDE_QUATERNION, GPS_RAW_INT (h_acc,
    v_acc, vel_acc), EXTENDED_SYS_STATE. PARAM_SET: value cast to the parameter's type, echoed
    as PARAM_VALUE with param_index 65535 on every link; unknown names get no answer; the
    param_type of a PARAM_SET is ignored. SET_MESSAGE_INTERVAL: interval rounded to whole ms,
    rate capped at 0.8 SCHED_LOOP_RATE. REQUEST_DATA_STREAM sets whole groups (RAW_SENSORS:
    RAW_IMU, SCALED_IMU2; EXTENDED_STATUS: GPS_RAW_INT, EXTENDED_SYS_STATE; EXTRA1: ATTITUDE;
    ALL); ATTITUDE_QUATERNION is in no group (only SET_MESSAGE_INTERVAL moves it).
  px4: HEARTBEAT as PX4; HIGHRES_IMU in m/s^2; PARAM_SET must carry the parameter's own
    param_type (REAL32 for floats; else STATUSTEXT "[pm] param types mismatch" and no echo);
    integers travel bytewise in the float field; echoes carry the real index; an unknown name
    gets STATUSTEXT "[pm] unknown param: NAME". SET_MESSAGE_INTERVAL in µs as asked;
    REQUEST_DATA_STREAM is ignored (PX4 does not implement it).
Both: MAV_CMD_SET_MESSAGE_INTERVAL (param2 -1 = off, 0 = default) and
MAV_CMD_GET_MESSAGE_INTERVAL answered with COMMAND_ACK (and MESSAGE_INTERVAL);
MAV_CMD_REQUEST_MESSAGE (a streamed message, or AUTOPILOT_VERSION with the parameter-encoding
capability bit: ArduPilot C_CAST, PX4 BYTEWISE) and MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES; other
commands get COMMAND_ACK UNSUPPORTED. Message timestamps are boot time in simulated time.
--signing-key FILE signs every outgoing frame (MAVLink 2 signing, link id = link index) and
refuses unsigned or badly signed frames unless --allow-unsigned (counted in the truth record).

Pacing: --pace clock (default) runs simulated time at --speed times the wall clock. --pace
lockstep runs it as fast as the ground station takes the data in: every 0.1 s simulated the
vehicle sends TIMESYNC (tc1 0, ts1 = simulated ns since start) and never runs more than
--lockstep-window-s ahead of the newest answered ts1 (a ground station answers after taking in
everything sent before; vrwcal does). While blocked it keeps serving the link and re-sends its
last TIMESYNC every 0.5 s of wall time (a datagram can be lost). While it sends nothing (link
cut, reboot silence) there is nothing to pace by: that stretch runs at --speed. It prints
"SIM_TIME_S T" on stdout every 10 simulated seconds (flushed) so a test can follow it.

Faults: --drop P (each frame, both directions), --corrupt P (one byte of an outgoing frame
flipped), --gps-outage T0:T1 (no GPS_RAW_INT), --link-cut T0:T1 (nothing sent, everything
received is discarded), --reboot-at T (silent for --reboot-silence-s, then boot time restarts
from 0 and stream rates are back to their defaults; parameters kept), --ignore-param-set,
--reject-param NAME (echo of the old value + STATUSTEXT), --stream-override T (a second ground
station resets the stream rates at T: ArduPilot REQUEST_DATA_STREAM ALL at
--stream-override-hz, PX4 every stream back to its default). All times are simulated seconds
since the start.
"""

import argparse
import json
import math
import os
import select
import signal
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 frames

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

import personality  # noqa: E402
import physics  # noqa: E402

SYSID, COMPID = 1, 1

# Default stream rates (Hz; 0 = off) and the messages each personality can stream.
DEFAULT_RATES = {
    "ardupilot": {"HEARTBEAT": 1.0, "RAW_IMU": 50.0, "SCALED_IMU2": 0.0, "ATTITUDE": 10.0,
                  "ATTITUDE_QUATERNION": 25.0, "GPS_RAW_INT": 5.0, "EXTENDED_SYS_STATE": 1.0},
    "px4": {"HEARTBEAT": 1.0, "HIGHRES_IMU": 50.0, "ATTITUDE": 0.0, "ATTITUDE_QUATERNION": 50.0,
            "GPS_RAW_INT": 5.0, "EXTENDED_SYS_STATE": 1.0},
}
IMU_STREAMS = {"RAW_IMU": 0, "SCALED_IMU2": 1, "HIGHRES_IMU": 0}
# ArduPilot REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) -> messages they set.
AP_GROUPS = {1: ["RAW_IMU", "SCALED_IMU2"], 2: ["GPS_RAW_INT", "EXTENDED_SYS_STATE"], 10: ["ATTITUDE"]}
AP_GROUPS[0] = [m for g in (1, 2, 10) for m in AP_GROUPS[g]]


def msg_id(name):
    return getattr(mavlink, "MAVLINK_MSG_ID_" + name)


def parse_interval(text, what):
    t0, sep, t1 = text.partition(":")
    try:
        v0, v1 = float(t0), float(t1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected T0:T1 in seconds, got {text!r}")
    if not sep or v1 <= v0:
        raise argparse.ArgumentTypeError(f"{what}: expected T0:T1 with T1 > T0, got {text!r}")
    return (v0, v1)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot")
    p.add_argument("--listen", action="append", default=[], metavar="udp|tcp:HOST:PORT")
    p.add_argument("--connect", action="append", default=[], metavar="udpout|tcp:HOST:PORT")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second (--pace clock; with --pace lockstep only while "
                        "the vehicle sends nothing: link cut, reboot silence)")
    p.add_argument("--pace", choices=["clock", "lockstep"], default="clock",
                   help="clock: simulated time runs --speed times the wall clock (for people watching); "
                        "lockstep: as fast as the ground station takes the data in, paced by its TIMESYNC "
                        "answers (for tests: the outcome does not depend on the machine's load)")
    p.add_argument("--lockstep-window-s", type=float, default=1.0,
                   help="lockstep: run at most this many simulated seconds ahead of the newest answered "
                        "TIMESYNC")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds, then exit")
    p.add_argument("--armed", action="store_true", help="armed from the start")
    p.add_argument("--arm-at", type=float, default=None, metavar="T", help="arm at simulated time T")
    p.add_argument("--imu-rate-hz", type=float, default=None, help="default IMU stream rate")
    p.add_argument("--gps-rate-hz", type=float, default=None, help="default GPS_RAW_INT rate")
    p.add_argument("--attitude-rate-hz", type=float, default=None, help="default ATTITUDE_QUATERNION rate")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="initial parameter value (repeatable)")
    p.add_argument("--drop", type=float, default=0.0, metavar="P")
    p.add_argument("--corrupt", type=float, default=0.0, metavar="P")
    p.add_argument("--gps-outage", type=lambda s: parse_interval(s, "--gps-outage"), default=None,
                   metavar="T0:T1")
    p.add_argument("--link-cut", type=lambda s: parse_interval(s, "--link-cut"), default=None,
                   metavar="T0:T1")
    p.add_argument("--reboot-at", type=float, default=None, metavar="T")
    p.add_argument("--reboot-silence-s", type=float, default=2.0)
    p.add_argument("--ignore-param-set", action="store_true")
    p.add_argument("--reject-param", action="append", default=[], metavar="NAME")
    p.add_argument("--stream-override", type=float, default=None, metavar="T")
    p.add_argument("--stream-override-hz", type=float, default=4.0)
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing: 32-byte key (raw, or 64 hex digits); outgoing frames signed, "
                        "unsigned or badly signed incoming frames refused")
    p.add_argument("--allow-unsigned", action="store_true", help="with --signing-key: accept unsigned frames")
    p.add_argument("--tlog", default=None, metavar="FILE", help="write the sent stream as a .tlog")
    p.add_argument("--truth-out", default=None, metavar="FILE", help="truth JSON written at exit")
    p.add_argument("--unix-start-s", type=float, default=1_700_000_000.0,
                   help="Unix time of simulated time 0 (tlog record timestamps)")
    physics.add_physics_args(p, {"manoeuvre": "sines", "attitude_model": "thrust",
                                 "heading_amp_deg": 30.0, "s_v": [1.5e-3, 1.5e-3, 3e-3],
                                 "internal_rate_hz": 1000.0})
    a = p.parse_args(argv)
    if not a.listen and not a.connect:
        p.error("give at least one --listen or --connect")
    if a.speed <= 0 or (a.duration is not None and a.duration <= 0):
        p.error("--speed and --duration must be positive")
    if not a.lockstep_window_s > 0:
        p.error("--lockstep-window-s must be positive")
    if not (0 <= a.drop < 1 and 0 <= a.corrupt < 1):
        p.error("--drop and --corrupt are probabilities in [0, 1)")
    physics.check_physics_args(p, a)
    a.params = personality.default_params(a.autopilot)
    types = personality.param_types(a.autopilot)
    if a.imu_filter_hz is not None:
        a.params[personality.FILTER_PARAM[a.autopilot]] = a.imu_filter_hz
    for item in a.param:
        name, sep, value = item.partition("=")
        if not sep or name not in a.params:
            p.error(f"--param {item}: expected NAME=VALUE with NAME one of {', '.join(a.params)}")
        try:
            a.params[name] = personality.coerce(float(value), types[name])
        except ValueError:
            p.error(f"--param {item}: {value!r} is not a number")
    a.key = None
    if a.signing_key is not None:
        try:
            raw = open(a.signing_key, "rb").read()
        except OSError as e:
            p.error(f"--signing-key {a.signing_key}: {e}")
        text = raw.strip()
        if len(text) == 64 and all(c in b"0123456789abcdefABCDEF" for c in text):
            a.key = bytes.fromhex(text.decode())
        elif len(raw) == 32:
            a.key = raw
        else:
            p.error(f"--signing-key {a.signing_key}: expected 32 raw bytes or 64 hex digits, got {len(raw)} bytes")
    for name in a.reject_param:
        if name not in a.params:
            p.error(f"--reject-param {name}: not a parameter of {a.autopilot}")
    return a


# ---------------------------------------------------------------- links

class Link:
    """One transport: bytes out (send), bytes in (poll), its own MAVLink sequence and parser."""

    def __init__(self, kind, host, port):
        self.kind = kind
        self.mav = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self.peer = None
        self.sock = None
        self.client = None
        if kind == "udp-listen":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((host, port))
        elif kind == "udp-connect":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((host if host in ("127.0.0.1", "localhost") else "0.0.0.0", 0))
            self.peer = (host, port)
        elif kind == "tcp-listen":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.sock.listen(1)
        elif kind == "tcp-connect":
            self.peer = (host, port)
            self.client = socket.create_connection(self.peer, timeout=5)
            self.client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for s in (self.sock, self.client):
            if s is not None:
                s.setblocking(False)
        self.bound = self.sock.getsockname() if self.sock is not None else None

    def fds(self):
        return [s for s in (self.sock, self.client) if s is not None]

    def send(self, buf):
        try:
            if self.kind.startswith("udp"):
                if self.peer is not None:
                    self.sock.sendto(buf, self.peer)
            elif self.client is not None:
                self.client.sendall(buf)
        except (BlockingIOError, ConnectionError, OSError):
            if self.kind == "tcp-listen" and self.client is not None:
                self.client.close()
                self.client = None

    def poll(self, readable):
        """Bytes received on the readable sockets (accepts a new TCP client)."""
        out = []
        if self.kind.startswith("udp") and self.sock in readable:
            while True:
                try:
                    data, addr = self.sock.recvfrom(65536)
                except (BlockingIOError, ConnectionError, OSError):
                    break
                if self.kind == "udp-listen":
                    self.peer = addr  # reply to the last sender
                out.append(data)
        if self.kind == "tcp-listen" and self.sock in readable:
            try:
                conn, _ = self.sock.accept()
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if self.client is not None:
                    self.client.close()
                self.client = conn
            except (BlockingIOError, OSError):
                pass
        elif self.client is not None and self.client in readable:
            try:
                data = self.client.recv(65536)
                if data:
                    out.append(data)
                else:
                    self.client.close()
                    self.client = None
            except (BlockingIOError, ConnectionError, OSError):
                pass
        return out


def open_link(spec, listen):
    scheme, _, rest = spec.partition(":")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(f"error: bad link {spec!r}: expected SCHEME:HOST:PORT")
    scheme = scheme.lower()
    if listen and scheme in ("udp", "udpin"):
        kind = "udp-listen"
    elif listen and scheme in ("tcp", "tcpin"):
        kind = "tcp-listen"
    elif not listen and scheme in ("udpout", "udp"):
        kind = "udp-connect"
    elif not listen and scheme in ("tcp", "tcpout"):
        kind = "tcp-connect"
    else:
        raise SystemExit(f"error: bad link {spec!r}: --listen takes udp:/tcp:, --connect udpout:/tcp:")
    try:
        link = Link(kind, host, int(port))
    except OSError as e:
        raise SystemExit(f"error: cannot open {spec}: {e}")
    proto = "udp" if kind.startswith("udp") else "tcp"
    if link.bound is not None and listen:
        print(f"LISTENING {proto} {link.bound[0]}:{link.bound[1]}", flush=True)
    else:
        print(f"SENDING {proto} {host}:{port}", flush=True)
    return link


# ---------------------------------------------------------------- the vehicle

class MockVehicle:
    """The vehicle's state (parameters, stream rates, boot time, faults) and its handlers: telemetry
    for a span of simulated time out, MAVLink messages in, the truth record at the end."""

    def __init__(self, a, links):
        self.a = a
        self.events = []
        self.links = links
        self.ap = a.autopilot
        self.px4 = a.autopilot == "px4"
        end = a.duration if a.duration is not None else math.inf
        self.cfg = physics.config_from_args(a, 0.0, end)
        self.veh = physics.Vehicle(self.cfg)
        self.imus = {}
        self.gps = self.veh.gps_receiver()
        self.att = self.veh.attitude_reporter()
        # Separate fault streams for the telemetry, for replies and for what comes in: the frames
        # that come in (ground-station HEARTBEATs at 1 Hz of *wall* time, TIMESYNC answers) and the
        # replies sent (resent TIMESYNC while blocked) depend on timing, and with one stream they
        # shifted which telemetry frames were dropped or corrupted from run to run of one seed.
        # Telemetry: one stream per message, so a rate change of one (EXTENDED_SYS_STATE asked
        # for at 2 Hz) does not move which frames of another (RAW_IMU) are hit.
        self.telemetry_fault_rngs = {}
        self.reply_fault_rng = self.veh.rng("manoeuvre", k=78)
        self.in_fault_rng = self.veh.rng("manoeuvre", k=79)
        self.params = dict(a.params)
        self.params_initial = dict(a.params)
        self.types = personality.param_types(self.ap)
        self.names = [n for n, _, _ in personality.PARAMS[self.ap]]
        self.defaults = dict(DEFAULT_RATES[self.ap])
        imu_name = "HIGHRES_IMU" if self.px4 else "RAW_IMU"
        for key, name in (("imu_rate_hz", imu_name), ("gps_rate_hz", "GPS_RAW_INT"),
                          ("attitude_rate_hz", "ATTITUDE_QUATERNION")):
            if getattr(a, key) is not None:
                self.defaults[name] = getattr(a, key)
        self.by_id = {msg_id(n): n for n in self.defaults}
        self.boot_origin = 0.0
        self.silent_until = -math.inf
        self.rebooted = False
        self.overridden = False
        self.streams = {}
        self.reset_streams(0.0)
        self.param_sets = []
        self.sent = {}
        self.received = {}
        self.faults = {"dropped_out": 0, "dropped_in": 0, "corrupted": 0, "cut_out": 0, "cut_in": 0}
        if a.key is not None:
            # MAVLink 2 signing timestamp: 10 µs units since 2015-01-01 (pymavlink increments it).
            stamp = int((time.time() - 1420070400) * 1e5)
            for i, link in enumerate(links):
                link.mav.signing.secret_key = a.key
                link.mav.signing.sign_outgoing = True
                link.mav.signing.link_id = i
                link.mav.signing.timestamp = stamp
                link.mav.signing.allow_unsigned_callback = (lambda _mav, _id: True) if a.allow_unsigned else None
        self.faults["refused_signature"] = 0
        self.pacer = None  # a LockstepPacer with --pace lockstep (set by run)
        self.tlog = open(a.tlog, "wb") if a.tlog else None
        self.unix_start_us = int(round(a.unix_start_s * 1e6))

    # --- streams
    def reset_streams(self, t):
        self.streams = {}
        for name, hz in self.defaults.items():
            self.set_rate(name, hz, t)

    def set_rate(self, name, hz, t):
        interval = 1.0 / hz if hz and hz > 0 else None
        if interval is not None and name in IMU_STREAMS and self.cfg.effects.imu_filter_hz is not None:
            interval = max(interval, 1.0 / self.cfg.internal_rate_hz)
        old = self.streams.get(name)
        self.streams[name] = {"interval": interval,
                              "next": t + (interval or 0.0) if old is None or old["interval"] is None
                              else min(old["next"], t + (interval or 0.0))}
        if old is not None and old["interval"] != interval:
            self.events.append({"t_sim_s": round(t, 6), "event": "rate", "message": name,
                                "rate_hz": 0.0 if interval is None else 1.0 / interval})

    def rate_hz(self, name):
        iv = self.streams[name]["interval"]
        return 0.0 if iv is None else 1.0 / iv

    def armed(self, t):
        return self.a.armed or (self.a.arm_at is not None and t >= self.a.arm_at)

    def boot_s(self, t):
        return t - self.boot_origin

    # --- producing the telemetry of (t0, t1]
    def produce(self, t0, t1):
        out = []  # (t, order, msg)
        for order, (name, st) in enumerate(self.streams.items()):
            iv = st["interval"]
            if iv is None or st["next"] > t1:
                continue
            n = int(math.floor((t1 - st["next"]) / iv + 1e-9)) + 1
            times = st["next"] + iv * np.arange(n)
            st["next"] = float(times[-1] + iv)
            times = times[times >= self.silent_until]
            if name == "GPS_RAW_INT" and self.a.gps_outage is not None:
                o0, o1 = self.a.gps_outage
                times = times[(times < o0) | (times >= o1)]
            if len(times) == 0:
                continue
            out.extend((float(t), order, m) for t, m in zip(times, self.messages(name, times)))
        out.sort(key=lambda x: (x[0], x[1]))
        for t, _, m in out:
            self.send(m, t, telemetry=True)

    def messages(self, name, times):
        tb = [self.boot_s(t) for t in times.tolist()]
        mav = self.links[0].mav  # encoders only fill fields; each link packs with its own seq
        if name in IMU_STREAMS:
            imu = self.imus.get(name)
            if imu is None:
                imu = self.imus[name] = self.veh.imu_sensor(IMU_STREAMS[name])
            times = imu.grid(times)
            acc, gyro = imu.sample(times)
            enc = {"RAW_IMU": personality.raw_imu, "SCALED_IMU2": personality.scaled_imu2,
                   "HIGHRES_IMU": personality.highres_imu}[name]
            return [enc(mav, b, f, w) for b, f, w in zip(tb, acc.tolist(), gyro.tolist())]
        if name == "ATTITUDE_QUATERNION":
            q, w = self.att.sample(times)
            return [personality.attitude_quaternion(mav, b, qq, ww) for b, qq, ww in zip(tb, q.tolist(), w.tolist())]
        if name == "ATTITUDE":
            q, w = self.att.sample(times)
            rpy = np.column_stack(physics.quat_to_euler(q))
            return [personality.attitude_euler(mav, b, e, ww) for b, e, ww in zip(tb, rpy.tolist(), w.tolist())]
        if name == "GPS_RAW_INT":
            fx = self.gps.sample(times)
            return [personality.gps_raw_int(mav, int(round(b * 1e6)), la, lo, h, v, fx["h_acc_m"],
                                            fx["v_acc_m"], fx["vel_acc_mps"])
                    for b, la, lo, h, v in zip(tb, fx["lat_deg"].tolist(), fx["lon_deg"].tolist(),
                                               fx["alt_m"].tolist(), fx["vel_ned"].tolist())]
        if name == "EXTENDED_SYS_STATE":
            return [mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, int(s))
                    for s in self.veh.landed_state(times)]
        if name == "HEARTBEAT":
            return [personality.heartbeat(mav, mavlink, self.ap, self.armed(t)) for t in times.tolist()]
        raise KeyError(name)

    def in_cut(self, t):
        c = self.a.link_cut
        return c is not None and c[0] <= t < c[1]

    def send(self, msg, t, links=None, telemetry=False):
        """Sends one message stamped at simulated time t on the given links (default all);
        `telemetry`: a streamed sample (its faults come from the telemetry's own stream)."""
        name = msg.get_type()
        if self.in_cut(t) or t < self.silent_until:
            self.faults["cut_out"] += 1
            return
        if telemetry:
            rng = self.telemetry_fault_rngs.get(name)
            if rng is None:
                rng = self.telemetry_fault_rngs[name] = self.veh.rng("manoeuvre", k=1000 + msg_id(name))
        else:
            rng = self.reply_fault_rng
        for i, link in enumerate(self.links if links is None else links):
            buf = msg.pack(link.mav)
            link.mav.seq = (link.mav.seq + 1) % 256
            if self.a.drop and rng.random() < self.a.drop:
                self.faults["dropped_out"] += 1
                continue
            if self.a.corrupt and rng.random() < self.a.corrupt:
                b = bytearray(buf)
                b[int(rng.integers(0, len(b)))] ^= int(rng.integers(1, 256))
                buf = bytes(b)
                self.faults["corrupted"] += 1
            link.send(buf)
            if self.tlog is not None and link is self.links[0]:
                self.tlog.write((self.unix_start_us + int(round(t * 1e6))).to_bytes(8, "big") + buf)
        self.sent[name] = self.sent.get(name, 0) + 1

    # --- scheduled events
    def pending_events(self, t0, t1):
        a = self.a
        times = []
        if a.reboot_at is not None and not self.rebooted:
            times.append(a.reboot_at)
        if a.stream_override is not None and not self.overridden:
            times.append(a.stream_override)
        return sorted(t for t in times if t0 < t <= t1)

    def scheduled(self, t):
        a = self.a
        if a.reboot_at is not None and not self.rebooted and t >= a.reboot_at:
            self.rebooted = True
            self.silent_until = a.reboot_at + a.reboot_silence_s
            self.boot_origin = self.silent_until
            self.reset_streams(self.silent_until)
            self.events.append({"t_sim_s": a.reboot_at, "event": "reboot",
                                "back_at_s": self.silent_until})
        if a.stream_override is not None and not self.overridden and t >= a.stream_override:
            self.overridden = True
            self.events.append({"t_sim_s": round(t, 6), "event": "stream_override"})
            if self.px4:
                self.reset_streams(t)
            else:
                self.data_stream(0, a.stream_override_hz, 1, t)

    # --- incoming
    def receive(self, link, data, t):
        try:
            msgs = link.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        for m in msgs:
            name = m.get_type()
            if name == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self.faults["refused_signature"] += 1
                continue
            if self.in_cut(t) or t < self.silent_until:
                self.faults["cut_in"] += 1
                self.lost(m, t, "lost_link_cut")
                continue
            if self.a.drop and self.in_fault_rng.random() < self.a.drop:
                self.faults["dropped_in"] += 1
                self.lost(m, t, "lost_dropped")
                continue
            self.received[name] = self.received.get(name, 0) + 1
            handler = getattr(self, "on_" + name.lower(), None)
            if handler is not None:
                handler(link, m, t)

    def on_timesync(self, link, m, t):
        """An answer to one of our TIMESYNC requests moves the lockstep pacer on."""
        if m.tc1 != 0 and self.pacer is not None:
            self.pacer.answered(m.ts1 * 1e-9)

    def silent(self, t):
        """Nothing goes out at t (link cut, reboot silence)."""
        return self.in_cut(t) or t < self.silent_until

    def lost(self, m, t, outcome):
        if m.get_type() == "PARAM_SET":
            self.record_set(m, t, outcome)

    def for_us(self, m):
        return m.target_system in (0, SYSID)

    def param_value(self, name, index):
        ptype = self.types[name]
        return mavlink.MAVLink_param_value_message(
            personality.param_id_bytes(name), personality.wire_value(self.ap, self.params[name], ptype),
            ptype, len(self.names), index)

    def statustext(self, severity, text, t, link=None):
        self.send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]), t,
                  None if link is None else [link])
        self.events.append({"t_sim_s": round(t, 6), "event": "statustext", "text": text})

    def on_param_request_read(self, link, m, t):
        if not self.for_us(m):
            return
        if m.param_index >= 0:
            if m.param_index >= len(self.names):
                return
            name = self.names[m.param_index]
        else:
            name = m.param_id
        if name not in self.params:
            if self.px4:
                self.statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}", t, link)
            return  # ArduPilot does not answer an unknown name
        self.send(self.param_value(name, self.names.index(name)), t, [link])

    def on_param_request_list(self, link, m, t):
        if not self.for_us(m):
            return
        for i, name in enumerate(self.names):
            self.send(self.param_value(name, i), t, [link])

    def record_set(self, m, t, outcome, applied=None):
        rec = {"t_sim_s": round(t, 6), "boot_ms": int(round(self.boot_s(t) * 1e3)),
               "name": m.param_id, "value": m.param_value, "param_type": m.param_type,
               "src_system": m.get_srcSystem(), "src_component": m.get_srcComponent(),
               "outcome": outcome}
        if applied is not None:
            rec["applied"] = applied
        self.param_sets.append(rec)

    def on_param_set(self, link, m, t):
        if not self.for_us(m):
            return
        name = m.param_id
        if self.a.ignore_param_set:
            self.record_set(m, t, "ignored")
            return
        if name not in self.params:
            self.record_set(m, t, "unknown_name")
            if self.px4:
                self.statustext(mavlink.MAV_SEVERITY_ERROR, f"[pm] unknown param: {name}", t, link)
            return
        ptype = self.types[name]
        index = self.names.index(name)
        echo_index = index if self.px4 else 65535
        if self.px4 and m.param_type != ptype:
            self.record_set(m, t, "type_mismatch")
            self.statustext(mavlink.MAV_SEVERITY_ERROR, "[pm] param types mismatch", t, link)
            return
        if name in self.a.reject_param:
            self.record_set(m, t, "rejected")
            self.send(self.param_value(name, echo_index), t)
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"{name}: value rejected", t)
            return
        value = personality.coerce(personality.from_wire(self.ap, m.param_value, ptype), ptype)
        self.params[name] = value
        self.record_set(m, t, "applied", value)
        self.send(self.param_value(name, echo_index), t)  # to every link

    def ack(self, link, m, result, t):
        self.send(mavlink.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(),
                                                      m.get_srcComponent()), t, [link])

    def on_command_long(self, link, m, t):
        if not self.for_us(m):
            return
        if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = self.by_id.get(int(m.param1))
            if name is None:
                self.ack(link, m, mavlink.MAV_RESULT_DENIED, t)
                return
            us = m.param2
            if us < 0:
                hz = 0.0
            elif us == 0:
                hz = self.defaults[name]
            elif self.px4:
                hz = 1e6 / us
            else:
                ms = max(1, int(round(us / 1000.0)))  # ArduPilot keeps whole milliseconds
                hz = min(1000.0 / ms, 0.8 * float(self.params["SCHED_LOOP_RATE"]))
            self.set_rate(name, hz, t)
            self.ack(link, m, mavlink.MAV_RESULT_ACCEPTED, t)
        elif m.command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self.by_id.get(int(m.param1))
            if name is None:
                self.ack(link, m, mavlink.MAV_RESULT_DENIED, t)
                return
            hz = self.rate_hz(name)
            self.ack(link, m, mavlink.MAV_RESULT_ACCEPTED, t)
            self.send(mavlink.MAVLink_message_interval_message(int(m.param1),
                                                               int(round(1e6 / hz)) if hz > 0 else -1),
                      t, [link])
        elif m.command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
                      if m.command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(m.param1))
            if wanted == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self.ack(link, m, mavlink.MAV_RESULT_ACCEPTED, t)
                self.send(self.autopilot_version(), t, [link])
            elif wanted in self.by_id and self.by_id[wanted] != "HEARTBEAT":
                self.ack(link, m, mavlink.MAV_RESULT_ACCEPTED, t)
                self.send(self.messages(self.by_id[wanted], np.array([t]))[0], t, [link])
            else:
                self.ack(link, m, mavlink.MAV_RESULT_DENIED, t)
        else:
            self.ack(link, m, mavlink.MAV_RESULT_UNSUPPORTED, t)

    def autopilot_version(self):
        """AUTOPILOT_VERSION with the capability bits a client reads for the parameter encoding:
        ArduPilot PARAM_ENCODE_C_CAST, PX4 PARAM_ENCODE_BYTEWISE; both MAVLINK2, PARAM_FLOAT,
        SET_ATTITUDE_TARGET etc. left out (not simulated)."""
        caps = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        caps |= (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.px4
                 else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255 if self.px4 else (4 << 24) | (5 << 16) | (7 << 8) | 255
        return mavlink.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                         0, 0, 0)

    def data_stream(self, stream_id, rate_hz, start_stop, t):
        for name in AP_GROUPS.get(stream_id, []):
            if name in self.streams:
                self.set_rate(name, float(rate_hz) if start_stop else 0.0, t)

    def on_request_data_stream(self, link, m, t):
        if self.px4 or not self.for_us(m):
            return
        self.events.append({"t_sim_s": round(t, 6), "event": "request_data_stream",
                            "stream_id": m.req_stream_id, "rate_hz": m.req_message_rate,
                            "start": m.start_stop})
        self.data_stream(m.req_stream_id, m.req_message_rate, m.start_stop, t)

    # --- the record
    def truth(self, reason, t_end):
        s_v = list(self.cfg.s_v)
        return {
            "generator": "sitl/mock_vehicle.py",
            "autopilot": self.ap,
            "exit_reason": reason,
            "sim_time_end_s": round(t_end, 6),
            "speed": self.a.speed,
            "seed": self.a.seed,
            "s_v": dict(zip("xyz", s_v)),
            "s_v_body_m2ps3": s_v,
            "param": physics.implied_param(self.ap, s_v, self.params),
            "param_sets": self.param_sets,
            "params_initial": self.params_initial,
            "params_final": self.params,
            "rates_final_hz": {n: self.rate_hz(n) for n in self.streams},
            "armed": {"from_start": self.a.armed, "arm_at_s": self.a.arm_at,
                      "at_end": self.armed(t_end)},
            "faults": {"drop": self.a.drop, "corrupt": self.a.corrupt,
                       "gps_outage_s": self.a.gps_outage, "link_cut_s": self.a.link_cut,
                       "reboot_at_s": self.a.reboot_at, "reboot_silence_s": self.a.reboot_silence_s,
                       "ignore_param_set": self.a.ignore_param_set,
                       "reject_param": self.a.reject_param, "stream_override_s": self.a.stream_override,
                       "stream_override_hz": self.a.stream_override_hz},
            "effects": physics.asdict(self.cfg.effects),
            "imu_delta_v_variance_factor": {n: self.veh.imu_delta_v_variance_factor(self.rate_hz(n))
                                            for n in IMU_STREAMS if n in self.streams
                                            and self.rate_hz(n) > 0},
            "gps_real_std": {"pos_m": self.gps.pos_real_std_m, "vel_mps": self.gps.vel_real_std_mps},
            "physics": self.cfg.to_json(),
            "events": self.events,
            "counts": {"sent": self.sent, "received": self.received, **self.faults},
        }


class LockstepPacer:
    """--pace lockstep: how far simulated time may run, from the ground station's TIMESYNC answers.

    Requests go out every SYNC_EVERY_S of simulated time (ts1 = simulated ns since start); the
    vehicle may run up to WINDOW ahead of the newest answered ts1. While it is blocked, the last
    request is sent again every RESEND_WALL_S of wall time. While the vehicle is silent (cut,
    reboot) nothing can be answered, so simulated time runs at --speed from where it was."""

    SYNC_EVERY_S = 0.1
    RESEND_WALL_S = 0.5
    STEP_S = 0.1

    def __init__(self, v, window_s, speed):
        self.v = v
        self.window_s = window_s
        self.speed = speed
        self.answered_s = 0.0
        self.next_sync_s = 0.0
        self.last_sent_s = None
        self.last_sent_wall = -math.inf
        self.free_from = None  # (simulated s, wall s) where a silent stretch began

    def answered(self, ts1_s):
        if self.last_sent_s is not None and ts1_s <= self.last_sent_s + 1e-9:
            self.answered_s = max(self.answered_s, ts1_s)

    def request(self, t):
        self.v.send(mavlink.MAVLink_timesync_message(0, int(round(t * 1e9))), t)
        self.last_sent_s = t
        self.last_sent_wall = time.monotonic()
        self.next_sync_s = t + self.SYNC_EVERY_S

    def target(self, t_done):
        """The simulated time to produce up to now (> t_done when the vehicle may move on)."""
        if self.v.silent(t_done):
            if self.free_from is None:
                self.free_from = (t_done, time.monotonic())
            t0, w0 = self.free_from
            return min(t0 + (time.monotonic() - w0) * self.speed, t_done + self.STEP_S)
        self.free_from = None
        return min(self.answered_s + self.window_s, t_done + self.STEP_S)

    def after_step(self, t_done, blocked):
        """Sends the periodic request, and re-sends the last one while blocked."""
        if self.v.silent(t_done):
            return
        if t_done >= self.next_sync_s:
            self.request(t_done)
        elif blocked and (self.last_sent_s is None or abs(self.last_sent_s - t_done) > 1e-6
                          or time.monotonic() - self.last_sent_wall >= self.RESEND_WALL_S):
            self.request(t_done)


def run(a):
    stop = {"reason": None}

    def on_signal(signum, _frame):
        stop["reason"] = signal.Signals(signum).name

    # Before the LISTENING line: a test that reads it may stop the vehicle at once (its ground
    # station failed), and a SIGTERM before the handler killed the vehicle with no truth record
    # and no output, which hid the ground station's own error (tests/write_ask.rs).
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    links = [open_link(s, True) for s in a.listen] + [open_link(s, False) for s in a.connect]
    v = MockVehicle(a, links)
    tick_wall_s = 0.005
    wall0 = time.monotonic()
    t_done = 0.0
    # At most this much simulated time per step: a vehicle that falls behind (a loaded machine,
    # a high --speed) catches up in bounded steps instead of one large, memory-hungry batch.
    max_step_s = 0.25
    pacer = v.pacer = LockstepPacer(v, a.lockstep_window_s, a.speed) if a.pace == "lockstep" else None
    progress_every_s = 10.0
    next_progress_s = progress_every_s
    while stop["reason"] is None:
        if pacer is not None:
            t_clock = pacer.target(t_done)
        else:
            t_clock = (time.monotonic() - wall0) * a.speed
        if a.duration is not None:
            t_clock = min(t_clock, a.duration)
        t_now = max(t_done, min(t_clock, t_done + max_step_s))
        # Scheduled events (reboot, stream override) take effect at their own simulated time.
        for t_event in v.pending_events(t_done, t_now):
            v.produce(t_done, t_event)
            t_done = max(t_done, t_event)
            v.scheduled(t_event)
        v.scheduled(t_now)
        if t_now > t_done:
            v.produce(t_done, t_now)
            t_done = t_now
        if a.duration is not None and t_done >= a.duration:
            stop["reason"] = "duration"
        if pacer is not None:
            pacer.after_step(t_done, blocked=t_done >= pacer.target(t_done))
        if t_done >= next_progress_s:
            print(f"SIM_TIME_S {t_done:.3f}", flush=True)
            next_progress_s = t_done + progress_every_s
        fds = [fd for link in links for fd in link.fds()]
        busy = t_done < (pacer.target(t_done) if pacer is not None else t_clock)
        try:
            readable, _, _ = select.select(fds, [], [], 0.0 if busy else tick_wall_s)
        except InterruptedError:
            continue
        for link in links:
            for data in link.poll(readable):
                v.receive(link, data, t_done)
    if v.tlog is not None:
        v.tlog.close()
    if a.truth_out:
        tmp = a.truth_out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(v.truth(stop["reason"], t_done), f, indent=2)
            f.write("\n")
        os.replace(tmp, a.truth_out)
    return 0


def main(argv=None):
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
