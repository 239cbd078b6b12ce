#!/usr/bin/env python3
"""Simulated ArduPilot-like vehicle that writes a .tlog with known truth.

Independent of the Rust code (pymavlink + numpy + stdlib only), so it can serve as an outside
oracle for vrwcal's ingestion and estimators.

Physics (all SI; NED world frame, FRD body frame):
  - position  p(t) = [20 sin(2 pi t/60), 15 sin(2 pi t/45 + 0.7), 2 sin(2 pi t/30)] m  (a few m/s)
  - attitude  yaw = yaw0 + heading_rate * t, roll = tilt sin(2 pi t/20),
              pitch = tilt sin(2 pi t/27 + 0.5), ZYX Euler (R_nb = Rz(yaw) Ry(pitch) Rx(roll));
              not dynamically consistent with the trajectory, which ingestion does not need
  - specific force  f_body = R_nb^T (a_ned - g_ned), g_ned = [0, 0, 9.80665] m/s^2
  - accelerometer  f_meas = f_body + b + n, n white per body axis j with per-sample std
              sqrt(S_j * imu_rate) (discrete white noise of two-sided PSD S_j, m^2/s^3),
              b a small constant bias
  - RAW_IMU   xacc/yacc/zacc = round(f_meas * 1000 / 9.80665) milli-g (ArduPilot convention),
              time_usec = boot time; gyro/mag fields are 0 (not simulated)
  - ATTITUDE_QUATERNION at the IMU rate, the true attitude (q1..q4 = w,x,y,z body FRD -> NED),
              time_boot_ms = boot time rounded to ms
  - feedback  gps: GPS_RAW_INT, fix_type 3, lat/lon/alt from NED + white position noise through
              an exact WGS-84 local tangent plane at the origin; vel/cog from the noisy horizontal
              velocity; h_acc/v_acc = pos_std (mm), vel_acc = vel_std (mm/s) (MAVLink 2 only:
              MAVLink 1 frames cannot carry these extension fields). alt and alt_ellipsoid are
              both the ellipsoidal height (the sim has no geoid). eph/epv are fixed DOPs (x100).
              local: LOCAL_POSITION_NED with noisy position and velocity.
  - HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA)

Record timestamps are unix_start + boot time. --corrupt-fraction damages that fraction of frames
(half flip one byte, half lose a random tail); the truth JSON counts what was written intact.
"""

import argparse
import json
import math
import os
import sys
import time

GRAVITY_MSS = 9.80665
# WGS-84
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output .tlog path")
    p.add_argument("--truth-out", required=True, help="output truth JSON path")
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--imu-rate-hz", type=float, default=100.0)
    p.add_argument("--feedback", choices=["gps", "local"], default="gps")
    p.add_argument("--feedback-rate-hz", type=float, default=5.0)
    p.add_argument("--s-v", type=float, nargs=3, default=[1e-3, 1e-3, 2e-3], metavar=("X", "Y", "Z"),
                   help="true accelerometer white-noise PSD per body axis (two-sided, m^2/s^3)")
    p.add_argument("--bias", type=float, nargs=3, default=[0.02, -0.015, 0.03], metavar=("X", "Y", "Z"),
                   help="constant accelerometer bias per body axis (m/s^2)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--heading-rate-dps", type=float, default=3.0)
    p.add_argument("--tilt-deg", type=float, default=10.0)
    p.add_argument("--pos-std", type=float, default=0.5, help="feedback position noise std per axis (m)")
    p.add_argument("--vel-std", type=float, default=0.1, help="feedback velocity noise std per axis (m/s)")
    p.add_argument("--corrupt-fraction", type=float, default=0.0,
                   help="fraction of frames to damage (flip a byte or truncate)")
    p.add_argument("--outage", type=float, nargs=2, default=None, metavar=("START_S", "LENGTH_S"),
                   help="no feedback in [START_S, START_S + LENGTH_S) of boot time")
    p.add_argument("--mavlink2", action="store_true", help="MAVLink 2 frames (default MAVLink 1)")
    p.add_argument("--origin", type=float, nargs=3, default=[30.2672, -97.7431, 150.0],
                   metavar=("LAT_DEG", "LON_DEG", "ALT_M"))
    p.add_argument("--gps-unix-time", action="store_true",
                   help="stamp GPS_RAW_INT.time_usec in Unix time (MAVLink allows either)")
    p.add_argument("--unix-start-s", type=float, default=1_700_000_000.0,
                   help="Unix time of boot (s); record timestamps are this + boot time")
    p.add_argument("--boot-offset-s", type=float, default=10.0,
                   help="boot time of the first sample (s)")
    a = p.parse_args(argv)
    if a.duration_s <= 0 or a.imu_rate_hz <= 0 or a.feedback_rate_hz <= 0:
        p.error("durations and rates must be positive")
    if any(s < 0 for s in a.s_v) or a.pos_std < 0 or a.vel_std < 0:
        p.error("noise levels must be non-negative")
    if not 0.0 <= a.corrupt_fraction <= 1.0:
        p.error("--corrupt-fraction must be in [0, 1]")
    return a


def ned_to_geodetic(ned, origin):
    """Exact WGS-84: local NED offsets (N x 3, m) at origin (lat deg, lon deg, h m) -> lat, lon, h."""
    import numpy as np

    lat0, lon0, h0 = math.radians(origin[0]), math.radians(origin[1]), origin[2]
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    n0 = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    ecef0 = np.array([(n0 + h0) * cl * co, (n0 + h0) * cl * so, (n0 * (1.0 - WGS84_E2) + h0) * sl])
    # Columns: north, east, down unit vectors in ECEF.
    r = np.array([[-sl * co, -so, -cl * co],
                  [-sl * so, co, -cl * so],
                  [cl, 0.0, -sl]])
    ecef = ecef0 + ned @ r.T
    x, y, z = ecef[:, 0], ecef[:, 1], ecef[:, 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(6):  # converges to < 1e-12 rad in 3-4 iterations near the surface
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    h = p / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), h


def trajectory(t):
    """NED position (m), velocity (m/s), acceleration (m/s^2) at times t (N,)."""
    import numpy as np

    amp = np.array([20.0, 15.0, 2.0])
    w = 2.0 * np.pi / np.array([60.0, 45.0, 30.0])
    ph = np.array([0.0, 0.7, 0.0])
    arg = np.outer(t, w) + ph
    pos = amp * np.sin(arg)
    vel = amp * w * np.cos(arg)
    acc = -amp * w * w * np.sin(arg)
    return pos, vel, acc


def attitude(t, heading_rate_dps, tilt_deg):
    """ZYX Euler angles (rad) and the unit quaternion (w, x, y, z) body FRD -> NED at times t."""
    import numpy as np

    tilt = math.radians(tilt_deg)
    yaw = math.radians(20.0) + math.radians(heading_rate_dps) * t
    roll = tilt * np.sin(2.0 * np.pi * t / 20.0)
    pitch = tilt * np.sin(2.0 * np.pi * t / 27.0 + 0.5)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    q = np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=1)
    return roll, pitch, yaw, q


def rotation_body_to_ned(roll, pitch, yaw):
    """R_nb (N x 3 x 3) = Rz(yaw) Ry(pitch) Rx(roll)."""
    import numpy as np

    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty((len(roll), 3, 3))
    r[:, 0, 0] = cy * cp
    r[:, 0, 1] = cy * sp * sr - sy * cr
    r[:, 0, 2] = cy * sp * cr + sy * sr
    r[:, 1, 0] = sy * cp
    r[:, 1, 1] = sy * sp * sr + cy * cr
    r[:, 1, 2] = sy * sp * cr - cy * sr
    r[:, 2, 0] = -sp
    r[:, 2, 1] = cp * sr
    r[:, 2, 2] = cp * cr
    return r


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    if a.mavlink2:
        os.environ["MAVLINK20"] = "1"
    import numpy as np
    if a.mavlink2:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink
    else:
        from pymavlink.dialects.v10 import ardupilotmega as mavlink

    started = time.time()
    rng = np.random.default_rng(a.seed)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    # ---- IMU and attitude at the IMU rate ----
    n_imu = int(math.floor(a.duration_s * a.imu_rate_hz))
    t_imu = a.boot_offset_s + np.arange(n_imu) / a.imu_rate_hz
    _, _, acc_ned = trajectory(t_imu)
    roll, pitch, yaw, q = attitude(t_imu, a.heading_rate_dps, a.tilt_deg)
    r_nb = rotation_body_to_ned(roll, pitch, yaw)
    g_ned = np.array([0.0, 0.0, GRAVITY_MSS])
    f_body = np.einsum("nji,nj->ni", r_nb, acc_ned - g_ned)  # R^T (a - g)
    s_v = np.array(a.s_v)
    sample_std = np.sqrt(s_v * a.imu_rate_hz)
    f_meas = f_body + np.array(a.bias) + rng.standard_normal((n_imu, 3)) * sample_std
    acc_mg = np.clip(np.rint(f_meas * 1000.0 / GRAVITY_MSS), -32768, 32767).astype(np.int64)
    t_imu_us = np.rint(t_imu * 1e6).astype(np.int64)
    t_imu_ms = np.rint(t_imu * 1e3).astype(np.int64)

    # ---- feedback ----
    n_fb = int(math.floor(a.duration_s * a.feedback_rate_hz))
    t_fb = a.boot_offset_s + np.arange(n_fb) / a.feedback_rate_hz
    if a.outage is not None:
        o0, olen = a.boot_offset_s + a.outage[0], a.outage[1]
        keep = (t_fb < o0) | (t_fb >= o0 + olen)
    else:
        keep = np.ones(n_fb, dtype=bool)
    t_fb = t_fb[keep]
    n_fb = len(t_fb)
    pos_fb, vel_fb, _ = trajectory(t_fb)
    pos_meas = pos_fb + rng.standard_normal((n_fb, 3)) * a.pos_std
    vel_meas = vel_fb + rng.standard_normal((n_fb, 3)) * a.vel_std
    t_fb_us = np.rint(t_fb * 1e6).astype(np.int64)
    t_fb_ms = np.rint(t_fb * 1e3).astype(np.int64)

    # (boot time µs, order within a tick, packed frame, message name)
    events = []
    seq = 0

    def pack(msg):
        nonlocal seq
        mav.seq = seq
        seq = (seq + 1) % 256
        return msg.pack(mav)

    # Pack in time order (so sequence numbers increase with time): merge the three streams.
    n_hb = int(math.floor(a.duration_s))
    t_hb_us = np.rint((a.boot_offset_s + np.arange(n_hb)) * 1e6).astype(np.int64)
    if a.feedback == "gps":
        lat, lon, h = ned_to_geodetic(pos_meas, a.origin)
        lat_e7 = np.rint(lat * 1e7).astype(np.int64)
        lon_e7 = np.rint(lon * 1e7).astype(np.int64)
        alt_mm = np.rint(h * 1000.0).astype(np.int64)
        speed = np.hypot(vel_meas[:, 0], vel_meas[:, 1])
        vel_cms = np.clip(np.rint(speed * 100.0), 0, 65534).astype(np.int64)
        cog_cdeg = np.rint(np.degrees(np.arctan2(vel_meas[:, 1], vel_meas[:, 0])) % 360.0 * 100.0)
        cog_cdeg = (cog_cdeg.astype(np.int64)) % 36000
        pos_mm = int(round(a.pos_std * 1000.0))
        vel_mms = int(round(a.vel_std * 1000.0))

    order = np.concatenate([
        np.stack([t_imu_us, np.zeros(n_imu, np.int64), np.arange(n_imu)], axis=1),
        np.stack([t_fb_us, np.ones(n_fb, np.int64), np.arange(n_fb)], axis=1),
        np.stack([t_hb_us, np.full(n_hb, 2, np.int64), np.arange(n_hb)], axis=1),
    ])
    order = order[np.lexsort((order[:, 1], order[:, 0]))]

    acc_l = acc_mg.tolist()
    q_l = q.astype(float).tolist()
    t_imu_us_l, t_imu_ms_l = t_imu_us.tolist(), t_imu_ms.tolist()
    for t_us, kind, i in order.tolist():
        if kind == 0:
            x, y, z = acc_l[i]
            events.append((t_us, pack(mav.raw_imu_encode(t_imu_us_l[i], x, y, z, 0, 0, 0, 0, 0, 0)),
                           "RAW_IMU"))
            w, qx, qy, qz = q_l[i]
            events.append((t_us, pack(mav.attitude_quaternion_encode(t_imu_ms_l[i], w, qx, qy, qz,
                                                                     0.0, 0.0, 0.0)),
                           "ATTITUDE_QUATERNION"))
        elif kind == 1:
            if a.feedback == "gps":
                ext = dict(alt_ellipsoid=int(alt_mm[i]), h_acc=pos_mm, v_acc=pos_mm, vel_acc=vel_mms) \
                    if a.mavlink2 else {}
                gps_time_us = int(t_fb_us[i]) + (int(round(a.unix_start_s * 1e6)) if a.gps_unix_time else 0)
                msg = mav.gps_raw_int_encode(gps_time_us, 3, int(lat_e7[i]), int(lon_e7[i]),
                                             int(alt_mm[i]), 120, 180, int(vel_cms[i]),
                                             int(cog_cdeg[i]), 14, **ext)
                events.append((t_us, pack(msg), "GPS_RAW_INT"))
            else:
                px, py, pz = (float(v) for v in pos_meas[i])
                vx, vy, vz = (float(v) for v in vel_meas[i])
                msg = mav.local_position_ned_encode(int(t_fb_ms[i]), px, py, pz, vx, vy, vz)
                events.append((t_us, pack(msg), "LOCAL_POSITION_NED"))
        else:
            msg = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                       mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                       mavlink.MAV_STATE_ACTIVE)
            events.append((t_us, pack(msg), "HEARTBEAT"))

    # ---- write, corrupting a fraction of frames ----
    unix_start_us = int(round(a.unix_start_s * 1e6))
    n_events = len(events)
    corrupt = rng.random(n_events) < a.corrupt_fraction
    kind_flip = rng.random(n_events) < 0.5
    u_pos = rng.random(n_events)
    u_val = rng.integers(1, 256, n_events)
    intact = {}
    corrupted = {"flip": 0, "truncate": 0}
    chunks = []
    for k, (t_us, frame, name) in enumerate(events):
        if corrupt[k]:
            frame = bytearray(frame)
            if kind_flip[k]:
                frame[int(u_pos[k] * len(frame))] ^= int(u_val[k])
                corrupted["flip"] += 1
            else:
                frame = frame[: 1 + int(u_pos[k] * (len(frame) - 1))]
                corrupted["truncate"] += 1
            frame = bytes(frame)
        else:
            intact[name] = intact.get(name, 0) + 1
        chunks.append((unix_start_us + t_us).to_bytes(8, "big"))
        chunks.append(frame)
    with open(a.out, "wb") as f:
        f.write(b"".join(chunks))

    quantum = GRAVITY_MSS / 1000.0
    truth = {
        "generator": "sitl/make_tlog.py",
        "s_v_body_m2ps3": list(a.s_v),
        "vrw_body_mps_per_sqrt_s": [math.sqrt(s) for s in a.s_v],
        "accel_sample_std_mps2": sample_std.tolist(),
        "accel_bias_body_mps2": list(a.bias),
        "accel_quantum_mps2": quantum,
        # Rounding to 1 milli-g adds white noise of variance quantum^2/12 per sample.
        "accel_quantisation_psd_m2ps3": quantum * quantum / 12.0 / a.imu_rate_hz,
        "gravity_mps2": GRAVITY_MSS,
        "imu_rate_hz": a.imu_rate_hz,
        "attitude_rate_hz": a.imu_rate_hz,
        "feedback": a.feedback,
        "feedback_message": "GPS_RAW_INT" if a.feedback == "gps" else "LOCAL_POSITION_NED",
        "feedback_rate_hz": a.feedback_rate_hz,
        "pos_std_m": a.pos_std,
        "vel_std_mps": a.vel_std,
        "gps_accuracy_fields_sent": a.feedback == "gps" and a.mavlink2,
        "origin": {"lat_deg": a.origin[0], "lon_deg": a.origin[1], "alt_m": a.origin[2],
                   "alt_reference": "WGS-84 ellipsoid (the sim has no geoid; alt = alt_ellipsoid)"},
        "duration_s": a.duration_s,
        "boot_offset_s": a.boot_offset_s,
        "unix_start_us": unix_start_us,
        "heading_rate_dps": a.heading_rate_dps,
        "tilt_deg": a.tilt_deg,
        "outage": None if a.outage is None else {"start_s": a.outage[0], "length_s": a.outage[1]},
        "seed": a.seed,
        "mavlink2": a.mavlink2,
        "trajectory": "p = [20 sin(2pi t/60), 15 sin(2pi t/45 + 0.7), 2 sin(2pi t/30)] m NED, t = boot time",
        "attitude": "ZYX: yaw = 20 deg + heading_rate t, roll = tilt sin(2pi t/20), "
                    "pitch = tilt sin(2pi t/27 + 0.5)",
        "counts": {
            "imu_samples": n_imu,
            "feedback_samples": n_fb,
            "frames_written": n_events,
            "frames_corrupted": int(corrupt.sum()),
            "corrupted_by_kind": corrupted,
            "intact_by_message": intact,
        },
        "tlog_bytes": sum(len(c) for c in chunks),
        "generation_seconds": round(time.time() - started, 3),
    }
    with open(a.truth_out, "w") as f:
        json.dump(truth, f, indent=2)
        f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
