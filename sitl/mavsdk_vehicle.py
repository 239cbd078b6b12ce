#!/usr/bin/env python3
"""A vehicle whose parameter protocol and telemetry come from MAVSDK (PyPI `mavsdk`, whose wheel
ships the C++ core): ParamServer serves and confirms the parameters, TelemetryServer publishes
GPS_RAW_INT, ATTITUDE and EXTENDED_SYS_STATE, all driven by the truth of sitl/physics.py.

What MAVSDK 4.1.0 cannot do, and what this script does instead (sitl/README.md, "MAVSDK"):
  - TelemetryServer.publish_imu / publish_scaled_imu / publish_raw_imu are unimplemented in the
    C++ core (telemetry_server_impl.cpp: "// TODO :)  return {};", every call returns
    Result.UNKNOWN): HIGHRES_IMU frames are packed here with pymavlink and put into the same
    byte stream, under MAVSDK's system and component ids.
  - Its HEARTBEAT as an autopilot names MAV_TYPE_GENERIC / MAV_AUTOPILOT_GENERIC with base_mode
    0, and no API changes that: with --heartbeat-as px4 (default) each MAVSDK HEARTBEAT is
    re-packed as a PX4 quadrotor's (armed flag from --armed / --arm-at); --heartbeat-as mavsdk
    leaves it as MAVSDK sends it.
  - MAVSDK answers SET_MESSAGE_INTERVAL with ACCEPTED but the rates of published messages are
    the application's: this script applies the intervals it sees for HIGHRES_IMU, GPS_RAW_INT
    and ATTITUDE itself.
MAVSDK runs on a "raw://" connection: this script owns the UDP socket, hands received bytes to
MAVSDK and re-packs every frame MAVSDK sends (pymavlink, one sequence counter for the whole
stream, MAVSDK's ids kept). Parameters are served the PX4 way by MAVSDK itself: integers
bytewise, real param_index in echoes.

  python3 sitl/mavsdk_vehicle.py --listen udp:127.0.0.1:0 --truth-out truth.json
  -> prints "LISTENING udp 127.0.0.1:NNNNN"; at exit (SIGTERM/SIGINT/--duration) writes the truth.
"""

import argparse
import json
import math
import os
import select
import signal
import socket
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

import personality  # noqa: E402
import physics  # noqa: E402

PARAM_SETS = {
    "px4": [("EKF2_ACC_NOISE", 0.35, float), ("EKF2_GPS_P_NOISE", 0.5, float),
            ("EKF2_GPS_V_NOISE", 0.3, float), ("EKF2_PREDICT_US", 10000, int),
            ("IMU_ACCEL_CUTOFF", 30.0, float)],
    "ardupilot": [("AHRS_EKF_TYPE", 3, int), ("EK3_ENABLE", 1, int), ("EK3_ACC_P_NSE", 0.35, float),
                  ("EK3_VELNE_M_NSE", 0.3, float), ("EK3_POSNE_M_NSE", 0.5, float),
                  ("INS_ACCEL_FILTER", 20, int), ("SCHED_LOOP_RATE", 400, int)],
}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", default=None, metavar="udp:HOST:PORT", help="bind; reply to the last sender")
    p.add_argument("--connect", default=None, metavar="udpout:HOST:PORT")
    p.add_argument("--params", choices=["px4", "ardupilot"], default="px4",
                   help="which autopilot's parameter names MAVSDK serves")
    p.add_argument("--heartbeat-as", choices=["px4", "mavsdk"], default="px4")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--armed", action="store_true")
    p.add_argument("--arm-at", type=float, default=None)
    p.add_argument("--imu-rate-hz", type=float, default=50.0)
    p.add_argument("--gps-rate-hz", type=float, default=5.0)
    p.add_argument("--attitude-rate-hz", type=float, default=25.0)
    p.add_argument("--truth-out", default=None)
    physics.add_physics_args(p, {"manoeuvre": "sines", "attitude_model": "thrust", "heading_amp_deg": 30.0,
                                 "s_v": [1.5e-3, 1.5e-3, 3e-3], "internal_rate_hz": 1000.0})
    a = p.parse_args(argv)
    if (a.listen is None) == (a.connect is None):
        p.error("give exactly one of --listen or --connect")
    physics.check_physics_args(p, a)
    return a


class RawLink:
    """The UDP socket MAVSDK's raw:// connection talks through."""

    def __init__(self, a):
        spec = a.listen or a.connect
        scheme, _, rest = spec.partition(":")
        host, _, port = rest.rpartition(":")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if a.listen:
            if scheme not in ("udp", "udpin"):
                raise SystemExit(f"error: --listen takes udp:HOST:PORT, got {spec!r}")
            self.sock.bind((host, int(port)))
            self.peer = None
            self.listening = True
            h, pt = self.sock.getsockname()
            print(f"LISTENING udp {h}:{pt}", flush=True)
        else:
            if scheme not in ("udpout", "udp"):
                raise SystemExit(f"error: --connect takes udpout:HOST:PORT, got {spec!r}")
            self.sock.bind(("127.0.0.1", 0))
            self.peer = (host, int(port))
            self.listening = False
            print(f"SENDING udp {host}:{port}", flush=True)
        self.sock.setblocking(False)
        self.lock = threading.Lock()

    def send(self, buf):
        with self.lock:
            if self.peer is not None:
                try:
                    self.sock.sendto(buf, self.peer)
                except OSError:
                    pass

    def recv_all(self):
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, OSError):
                return out
            if self.listening:
                self.peer = addr  # reply to the last sender, as a vehicle SITL does
            out.append(data)


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    from mavsdk.component_type import ComponentType
    from mavsdk.mavsdk import Configuration, Mavsdk
    from mavsdk.plugins.param_server import ParamServer
    from mavsdk.plugins.telemetry_server import (AngularVelocityBody, EulerAngle, FixType, GpsInfo,
                                                 LandedState, RawGps, TelemetryServer, VtolState)

    link = RawLink(a)
    end = a.duration if a.duration is not None else math.inf
    cfg = physics.config_from_args(a, 0.0, end)
    veh = physics.Vehicle(cfg)
    imu, gps, att = veh.imu_sensor(0), veh.gps_receiver(), veh.attitude_reporter()

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    ids = {"sys": 1, "comp": 1}
    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # one sequence for the stream
    out_parser = mavlink.MAVLink(None)
    out_parser.robust_parsing = True
    in_parser = mavlink.MAVLink(None)
    in_parser.robust_parsing = True
    t_sim = {"now": 0.0}
    armed = {"now": a.armed}
    lock = threading.Lock()

    def repack(msg, sysid, compid):
        """Packs msg under (sysid, compid) with this stream's next sequence number."""
        packer.srcSystem, packer.srcComponent = sysid, compid
        buf = msg.pack(packer, force_mavlink1=False)
        packer.seq = (packer.seq + 1) % 256
        return buf

    def from_mavsdk(data):
        with lock:
            try:
                msgs = out_parser.parse_buffer(data) or []
            except mavlink.MAVError:
                msgs = []
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    continue
                ids["sys"], ids["comp"] = msg.get_srcSystem(), msg.get_srcComponent()
                if msg.get_type() == "HEARTBEAT" and a.heartbeat_as == "px4":
                    msg = personality.heartbeat(packer, mavlink, "px4", armed["now"])
                link.send(repack(msg, ids["sys"], ids["comp"]))

    sdk.subscribe_raw_bytes_to_be_sent(from_mavsdk)
    sdk.add_any_connection("raw://")
    server = sdk.server_component()
    params = ParamServer(server)
    telem = TelemetryServer(server)
    for name, value, kind in PARAM_SETS[a.params]:
        if kind is float:
            params.provide_param_float(name, float(value))
        else:
            params.provide_param_int(name, int(value))
    changes, sets_received = [], []
    params.subscribe_changed_param_float(
        lambda p, *_: changes.append({"t_sim_s": round(t_sim["now"], 6), "name": p.name, "value": p.value}))
    params.subscribe_changed_param_int(
        lambda p, *_: changes.append({"t_sim_s": round(t_sim["now"], 6), "name": p.name, "value": p.value}))

    rates = {"HIGHRES_IMU": a.imu_rate_hz, "GPS_RAW_INT": a.gps_rate_hz, "ATTITUDE": a.attitude_rate_hz}
    nxt = {k: 0.0 for k in rates}
    ids_by_msg = {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: "HIGHRES_IMU",
                  mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: "GPS_RAW_INT", mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE"}
    counts = {k: 0 for k in rates}

    def to_mavsdk(data, t):
        try:
            msgs = in_parser.parse_buffer(data) or []
        except mavlink.MAVError:
            msgs = []
        for m in msgs:
            if m.get_type() == "PARAM_SET":
                sets_received.append({"t_sim_s": round(t, 6), "name": m.param_id, "value": m.param_value,
                                      "param_type": m.param_type, "src_system": m.get_srcSystem()})
            elif (m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                  and int(m.param1) in ids_by_msg):
                name = ids_by_msg[int(m.param1)]
                rates[name] = 0.0 if m.param2 < 0 else (
                    {"HIGHRES_IMU": a.imu_rate_hz, "GPS_RAW_INT": a.gps_rate_hz,
                     "ATTITUDE": a.attitude_rate_hz}[name] if m.param2 == 0 else 1e6 / m.param2)
                nxt[name] = t
        sdk.pass_received_raw_bytes(data)

    stop = {"reason": None}

    def on_signal(signum, _frame):
        stop["reason"] = signal.Signals(signum).name

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    wall0 = time.monotonic()
    t_done = 0.0
    last_ess = -1.0
    while stop["reason"] is None:
        t_now = (time.monotonic() - wall0) * a.speed
        if a.duration is not None and t_now >= a.duration:
            t_now, stop["reason"] = a.duration, "duration"
        t_sim["now"] = t_now
        armed["now"] = a.armed or (a.arm_at is not None and t_now >= a.arm_at)
        for name, hz in rates.items():
            if hz <= 0 or nxt[name] > t_now:
                continue
            n = int(math.floor((t_now - nxt[name]) * hz + 1e-9)) + 1
            times = nxt[name] + np.arange(n) / hz
            nxt[name] = float(times[-1] + 1 / hz)
            counts[name] += n
            if name == "HIGHRES_IMU":
                acc, gyro = imu.sample(times)
                with lock:
                    for t, f, w in zip(times.tolist(), acc.tolist(), gyro.tolist()):
                        link.send(repack(personality.highres_imu(packer, t, f, w), ids["sys"], ids["comp"]))
            elif name == "GPS_RAW_INT":
                fx = gps.sample(times)
                for t, la, lo, h, v in zip(times.tolist(), fx["lat_deg"].tolist(), fx["lon_deg"].tolist(),
                                           fx["alt_m"].tolist(), fx["vel_ned"].tolist()):
                    speed = math.hypot(v[0], v[1])
                    cog = math.degrees(math.atan2(v[1], v[0])) % 360.0
                    telem.publish_raw_gps(RawGps(int(round(t * 1e6)), la, lo, h, 1.2, 1.8, speed, cog, h,
                                                 fx["h_acc_m"], fx["v_acc_m"], fx["vel_acc_mps"], 0.0, 0.0),
                                          GpsInfo(14, FixType.FIX_3D))
            else:
                q, w = att.sample(times)
                roll, pitch, yaw = physics.quat_to_euler(q)
                for t, r, pt, y, ww in zip(times.tolist(), roll.tolist(), pitch.tolist(), yaw.tolist(), w.tolist()):
                    telem.publish_attitude(EulerAngle(math.degrees(r), math.degrees(pt), math.degrees(y),
                                                      int(round(t * 1e6))),
                                           AngularVelocityBody(ww[0], ww[1], ww[2]))
        if t_now - last_ess >= 1.0:
            last_ess = t_now
            state = int(veh.landed_state(np.array([t_now]))[0])
            telem.publish_extended_sys_state(VtolState.UNDEFINED, LandedState(
                {1: LandedState.ON_GROUND, 2: LandedState.IN_AIR, 3: LandedState.TAKING_OFF,
                 4: LandedState.LANDING}[state]))
        t_done = t_now
        r, _, _ = select.select([link.sock], [], [], 0.005)
        if r:
            for data in link.recv_all():
                to_mavsdk(data, t_done)

    final = {}
    for name, _, kind in PARAM_SETS[a.params]:
        try:
            final[name] = (params.retrieve_param_float(name) if kind is float
                           else params.retrieve_param_int(name))
        except Exception as e:  # a parameter MAVSDK cannot return is recorded, not fatal
            final[name] = f"error: {e}"
    autopilot = a.params
    ekf_params = {n: v for n, v in final.items() if not isinstance(v, str)}
    truth = {
        "generator": "sitl/mavsdk_vehicle.py",
        "mavsdk_version": sdk.version(),
        "autopilot": autopilot,
        "heartbeat_as": a.heartbeat_as,
        "exit_reason": stop["reason"],
        "sim_time_end_s": round(t_done, 6),
        "seed": a.seed,
        "s_v": dict(zip("xyz", cfg.s_v)),
        "s_v_body_m2ps3": list(cfg.s_v),
        "param": physics.implied_param(autopilot, cfg.s_v, ekf_params),
        "param_sets": sets_received,
        "param_changes": changes,
        "params_final": final,
        "rates_final_hz": rates,
        "counts": counts,
        "physics": cfg.to_json(),
    }
    sdk.destroy()
    if a.truth_out:
        with open(a.truth_out + ".tmp", "w") as f:
            json.dump(truth, f, indent=2)
            f.write("\n")
        os.replace(a.truth_out + ".tmp", a.truth_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
