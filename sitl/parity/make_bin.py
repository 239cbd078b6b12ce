#!/usr/bin/env python3
"""Simulated ArduPilot vehicle that writes an onboard DataFlash log (.bin) with known truth.

Independent of the Rust code (numpy + stdlib struct only; WGS-84 from sitl/physics.py),
so it serves as an outside oracle for vrwcal's DataFlash reader and its at-rest calibration.

Log layout, as ArduPilot writes it:
  --style current (ArduPilot 4.x): FMT, UNIT, MULT, FMTU, PARM (QNff), MSG, EV, MODE, and
      IMU (TimeUS, I instance), ATT (centidegree 'c'/'C'), GPS (TimeUS, I, Status, GMS, GWk, ...)
      followed by GPA (HAcc, VAcc, SAcc).
  --style 2014 (ArduCopter 3.1): FMT only; IMU / IMU2 (TimeMS), ATT (TimeMS), GPS whose TimeMS is
      GPS time of week and whose T is boot time (ms), PARM (Nf), EV with no time.

Physics (SI; NED world, FRD body):
  - flight: still on the ground for --still-s seconds (landed, EV LAND_COMPLETE), then armed,
    NOT_LANDED and a smooth trajectory (a few m/s) faded in over 5 s (smoothstep window), so position,
    velocity and acceleration stay consistent;
  - attitude: fixed small tilt while still, a slow turn with 10 deg of roll/pitch in flight;
  - accelerometer f_meas = R_nb^T (a - g) + b + n, n white with per-sample std sqrt(S_j * rate),
    two-sided PSD S_j (m^2/s^3) per body axis, independent per IMU instance;
  - gyro: white, 2e-3 rad/s per sample (not integrated by vrwcal);
  - GPS at --gps-rate-hz: position + white noise (--pos-std), velocity + white noise (--vel-std),
    Status 3 (3-D fix), arriving --gps-delay-s after its measurement time.

Prints nothing; writes the log and, with --truth-out, a JSON of what was simulated.
"""

import argparse
import json
import math
import os
import struct
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from physics import GRAVITY_MSS, ned_to_geodetic  # noqa: E402


def trajectory(t):
    """NED position (m), velocity (m/s), acceleration (m/s^2) at times t (N,): a few m/s."""
    import numpy as np

    amp = np.array([20.0, 15.0, 2.0])
    w = 2.0 * np.pi / np.array([60.0, 45.0, 30.0])
    ph = np.array([0.0, 0.7, 0.0])
    arg = np.outer(t, w) + ph
    return amp * np.sin(arg), amp * w * np.cos(arg), -amp * w * w * np.sin(arg)


def attitude(t, heading_rate_dps, tilt_deg):
    """ZYX Euler angles (rad) at times t: a slow turn with a few degrees of roll and pitch."""
    import numpy as np

    tilt = math.radians(tilt_deg)
    yaw = math.radians(20.0) + math.radians(heading_rate_dps) * t
    roll = tilt * np.sin(2.0 * np.pi * t / 20.0)
    pitch = tilt * np.sin(2.0 * np.pi * t / 27.0 + 0.5)
    return roll, pitch, yaw, None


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

MAGIC = b"\xa3\x95"

# Field sizes of the DataFlash format characters (AP_Logger/LogStructure.h).
SIZES = {"a": 64, "b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "n": 4, "N": 16, "Z": 64,
         "c": 2, "C": 2, "e": 4, "E": 4, "L": 4, "d": 8, "M": 1, "q": 8, "Q": 8}
STRUCT = {"a": "32h", "b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "n": "4s", "N": "16s",
          "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i", "d": "d", "M": "B", "q": "q",
          "Q": "Q"}
SCALE = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}

# ArduPilot LogEvent ids (AP_Logger/AP_Logger.h).
EV_ARMED, EV_DISARMED, EV_LAND_COMPLETE, EV_NOT_LANDED = 10, 11, 18, 28
# ArduCopter 3.1 (defines.h): DATA_AUTO_ARMED, and DATA_TAKEOFF, which set_takeoff_complete(true) logs
# once airborne; in real 3.1.3 logs it follows NOT_LANDED by 1-3 s.
EV_AUTO_ARMED, EV_TAKEOFF = 15, 16
TAKEOFF_EVENT_DELAY_S = 1.7


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--truth-out")
    p.add_argument("--style", choices=["current", "2014"], default="current")
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--still-s", type=float, default=None,
                   help="seconds on the ground before take-off (default: the whole log)")
    p.add_argument("--imu-rate-hz", type=float, default=400.0)
    p.add_argument("--imus", type=int, default=2, choices=[1, 2, 3])
    p.add_argument("--gps-rate-hz", type=float, default=5.0)
    p.add_argument("--gps-delay-s", type=float, default=0.0)
    p.add_argument("--att-rate-hz", type=float, default=50.0)
    p.add_argument("--s-v", type=float, nargs=3, default=[1e-3, 1e-3, 2e-3])
    p.add_argument("--bias", type=float, nargs=3, default=[0.02, -0.015, 0.03])
    p.add_argument("--pos-std", type=float, default=0.3)
    p.add_argument("--vel-std", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--boot-offset-s", type=float, default=10.0)
    p.add_argument("--origin", type=float, nargs=3, default=[30.2672, -97.7431, 150.0])
    p.add_argument("--sched-loop-rate", type=int, default=400)
    p.add_argument("--batch-rate-hz", type=float, default=0.0,
                   help="write IMU batch-sampler accelerometer batches (ISBH/ISBD) at this sensor rate "
                        "(current style; 0: none)")
    p.add_argument("--batch-samples", type=int, default=1000, help="samples per batch (INS_LOG_BAT_CNT)")
    p.add_argument("--batch-every-s", type=float, default=2.0, help="one batch every this many seconds")
    p.add_argument("--ekf-rate-hz", type=float, default=0.0,
                   help="write the onboard EKF3's XKF3 innovations and XKF4 test ratios at this rate "
                        "(current style; 0: none)")
    p.add_argument("--ekf-filter", type=int, choices=[2, 3], default=3,
                   help="EKF3 (XKF3/XKF4, SV as uint16 'H') or EKF2 (NKF3/NKF4, SV as 'c')")
    p.add_argument("--ekf-innov-std", type=float, nargs=2, default=[0.1, 0.3],
                   help="sigma of the simulated velocity (m/s) and position (m) innovations")
    p.add_argument("--ekf-innov-var", type=float, nargs=2, default=[0.02, 0.18],
                   help="innovation variance the simulated EKF claims, velocity (m^2/s^2) and position (m^2)")
    p.add_argument("--vibe", type=float, nargs=3, default=None,
                   help="write VIBE records (current style, 10 Hz, every IMU) with these constant levels "
                        "x y z (m/s^2)")
    p.add_argument("--vibe-clips", type=int, default=0,
                   help="IMU 0's cumulative clipping count in VIBE, rising evenly to this at the end")
    return p.parse_args(argv)


class Writer:
    """DataFlash records: FMT first, then data by name."""

    def __init__(self, f):
        self.f = f
        self.types = {}
        self.next_type = 129
        fmt = self._define(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Labels")
        self.fmt_fmt = fmt

    def _define(self, type_id, name, fmt, labels):
        length = 3 + sum(SIZES[c] for c in fmt)
        packer = struct.Struct("<" + "".join(STRUCT[c] for c in fmt))
        scales = [SCALE.get(c) for c in fmt]
        self.types[name] = (type_id, packer, scales, fmt)
        body = struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), labels.encode())
        self.f.write(MAGIC + bytes([128]) + body)
        return type_id

    def define(self, name, fmt, labels):
        t = self.next_type
        self.next_type += 1
        self._define(t, name, fmt, labels)

    def write(self, name, *values):
        type_id, packer, scales, fmt = self.types[name]
        vals = []
        for v, s, c in zip(values, scales, fmt):
            if c == "a":
                vals.extend(int(x) for x in v)
                continue
            if isinstance(v, str):
                v = v.encode()
            elif s is not None:
                v = int(round(v * s))
            elif c in "bBhHiIqQM":
                v = int(v)
            vals.append(v)
        self.f.write(MAGIC + bytes([type_id]) + packer.pack(*vals))


def smoothstep(t, t0, width):
    """Window w(t) rising 0 -> 1 over [t0, t0 + width], with w' and w'' (C1 smoothstep 3x^2-2x^3)."""
    import numpy as np

    x = np.clip((t - t0) / width, 0.0, 1.0)
    inside = (x > 0.0) & (x < 1.0)
    w = 3 * x ** 2 - 2 * x ** 3
    dw = np.where(inside, (6 * x - 6 * x ** 2) / width, 0.0)
    ddw = np.where(inside, (6 - 12 * x) / width ** 2, 0.0)
    return w, dw, ddw


def motion(t, still_s, a):
    """NED position, velocity, acceleration and ZYX Euler angles at boot times t."""
    import numpy as np

    t_rel = t - a.boot_offset_s
    w, dw, ddw = smoothstep(t_rel, still_s, 5.0)
    tf = t_rel - still_s
    p, v, acc = trajectory(tf)
    # The trajectory relative to its value at take-off, so the vehicle does not jump.
    p0, v0, a0 = trajectory(np.zeros(1))
    p = p - p0
    pos = w[:, None] * p
    vel = dw[:, None] * p + w[:, None] * v
    accel = ddw[:, None] * p + 2 * dw[:, None] * v + w[:, None] * acc
    roll_f, pitch_f, yaw_f, _ = attitude(tf, 3.0, 10.0)
    # On the ground: 1.5 deg of roll, -2 deg of pitch, yaw 20 deg; in flight the turning attitude.
    roll = (1 - w) * math.radians(1.5) + w * roll_f
    pitch = (1 - w) * math.radians(-2.0) + w * pitch_f
    yaw = (1 - w) * math.radians(20.0) + w * yaw_f
    return pos, vel, accel, roll, pitch, yaw


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    import numpy as np

    rng = np.random.default_rng(a.seed)
    still_s = a.duration_s if a.still_s is None else a.still_s
    current = a.style == "current"

    n_imu = int(math.floor(a.duration_s * a.imu_rate_hz))
    t_imu = a.boot_offset_s + np.arange(n_imu) / a.imu_rate_hz
    _, _, acc_ned, roll, pitch, yaw = motion(t_imu, still_s, a)
    r_nb = rotation_body_to_ned(roll, pitch, yaw)
    g_ned = np.array([0.0, 0.0, GRAVITY_MSS])
    f_body = np.einsum("nji,nj->ni", r_nb, acc_ned - g_ned)
    sample_std = np.sqrt(np.array(a.s_v) * a.imu_rate_hz)
    f_meas = [f_body + np.array(a.bias) + rng.standard_normal((n_imu, 3)) * sample_std
              for _ in range(a.imus)]
    gyro = [rng.standard_normal((n_imu, 3)) * 2e-3 for _ in range(a.imus)]

    att_every = max(1, int(round(a.imu_rate_hz / a.att_rate_hz)))
    gps_every = max(1, int(round(a.imu_rate_hz / a.gps_rate_hz)))
    gps_idx = np.arange(0, n_imu, gps_every)
    t_gps = t_imu[gps_idx]
    pos, vel, _, _, _, _ = motion(t_gps, still_s, a)
    pos_meas = pos + rng.standard_normal(pos.shape) * a.pos_std
    vel_meas = vel + rng.standard_normal(vel.shape) * a.vel_std
    lat, lon, h = ned_to_geodetic(pos_meas, a.origin)
    # GPS time: week 2300, time of week such that boot time 0 is 100 000 s into the week.
    tow_ms = np.rint((t_gps + 100_000.0) * 1000.0).astype(np.int64)
    arrival_us = np.rint((t_gps + a.gps_delay_s) * 1e6).astype(np.int64)
    gps_at = {int(i): k for k, i in enumerate(gps_idx)}
    takeoff_idx = int(math.ceil(still_s * a.imu_rate_hz)) if still_s < a.duration_s else None

    params = {"SCHED_LOOP_RATE": float(a.sched_loop_rate), "INS_ACCEL_FILTER": 20.0,
              "EK3_ACC_P_NSE": 0.35, "EK3_VELNE_M_NSE": 0.5, "AHRS_EKF_TYPE": 3.0}

    with open(a.out, "wb") as f:
        w = Writer(f)
        if current:
            w.define("UNIT", "QbZ", "TimeUS,Id,Label")
            w.define("MULT", "Qbd", "TimeUS,Id,Mult")
            w.define("FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds")
            w.define("PARM", "QNff", "TimeUS,Name,Value,Default")
            w.define("MSG", "QZ", "TimeUS,Message")
            w.define("EV", "QB", "TimeUS,Id")
            w.define("MODE", "QMBB", "TimeUS,Mode,ModeNum,Rsn")
            w.define("IMU", "QBffffffIIfBBHH",
                     "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz")
            w.define("ATT", "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF")
            w.define("GPS", "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U")
            w.define("GPA", "QBCCCCfBIH", "TimeUS,I,VDop,HAcc,VAcc,SAcc,YAcc,VV,SMS,Delta")
            # As libraries/AP_NavEKF3/LogStructure.h defines them.
            # As libraries/AP_InertialSensor/LogStructure.h defines them.
            w.define("ISBH", "QHBBHHQf", "TimeUS,N,type,instance,mul,smp_cnt,SampleUS,smp_rate")
            w.define("ISBD", "QHHaaa", "TimeUS,N,seqno,x,y,z")
            # libraries/AP_InertialSensor/AP_InertialSensor_Logging.cpp (4.x): one record per IMU.
            w.define("VIBE", "QBfffI", "TimeUS,IMU,VibeX,VibeY,VibeZ,Clip")
            w.define("XKF3", "QBcccccchhhccff", "TimeUS,C,IVN,IVE,IVD,IPN,IPE,IPD,IMX,IMY,IMZ,IYAW,IVT,RErr,ErSc")
            w.define("XKF4", "QBHHHHHfffHBIHb", "TimeUS,C,SV,SP,SH,SM,SVT,errRP,OFN,OFE,FS,TS,SS,GPS,PI")
            # libraries/AP_NavEKF2/LogStructure.h: the same innovations; SV..SVT are 'c' there.
            w.define("NKF3", "QBcccccchhhccff", "TimeUS,C,IVN,IVE,IVD,IPN,IPE,IPD,IMX,IMY,IMZ,IYAW,IVT,RErr,ErSc")
            w.define("NKF4", "QBcccccfbbHBIHb", "TimeUS,C,SV,SP,SH,SM,SVT,errRP,OFN,OFE,FS,TS,SS,GPS,PI")
            for uid, label in [(ord("s"), "s"), (ord("o"), "m/s/s"), (ord("E"), "rad/s"), (ord("d"), "deg"),
                               (ord("m"), "m"), (ord("n"), "m/s"), (ord("D"), "deglatitude"),
                               (ord("U"), "deglongitude"), (ord("-"), "")]:
                w.write("UNIT", 0, uid, label)
            for mid, mult in [(ord("F"), 1e-6), (ord("0"), 1.0), (ord("B"), 1e-2), (ord("C"), 1e-3),
                              (ord("G"), 1e-7), (ord("-"), 0.0)]:
                w.write("MULT", 0, mid, mult)
            imu_type = w.types["IMU"][0]
            w.write("FMTU", 0, imu_type, "s#EEEooo-------", "F--------------")
            w.write("FMTU", 0, w.types["GPS"][0], "s#-s-S-DUmnhnh-", "F--C-0BGGB000--")
            w.write("MSG", 0, "ArduCopter V4.5.7 (simulated by sitl/parity/make_bin.py)")
            for name, value in params.items():
                w.write("PARM", 0, name, value, value)
            w.write("EV", int(t_imu[0] * 1e6), EV_LAND_COMPLETE)
            w.write("MODE", int(t_imu[0] * 1e6), 0, 0, 0)
        else:
            w.define("PARM", "Nf", "Name,Value")
            w.define("MSG", "Z", "Message")
            w.define("EV", "B", "Id")
            w.define("MODE", "Mh", "Mode,ThrCrs")
            w.define("IMU", "Iffffff", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
            w.define("IMU2", "Iffffff", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
            w.define("ATT", "IccccCC", "TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw")
            w.define("GPS", "BIHBcLLeeEefI", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T")
            w.write("MSG", "ArduCopter V3.1.3 (simulated by sitl/parity/make_bin.py)")
            for name, value in params.items():
                w.write("PARM", name, value)
            w.write("EV", EV_LAND_COMPLETE)
            w.write("MODE", 0, 0)

        batch_every = int(round(a.batch_every_s * a.imu_rate_hz)) if current and a.batch_rate_hz > 0 else 0
        # AP_InertialSensor's accelerometer batch multiplier: INT16_MAX / (16 g), as uint16.
        batch_mul = int(32767 / (16 * GRAVITY_MSS))
        batch_n = batch_samples = 0
        batch_sum = np.zeros(3)
        ekf_every = int(round(a.imu_rate_hz / a.ekf_rate_hz)) if current and a.ekf_rate_hz > 0 else 0
        vibe_every = int(round(a.imu_rate_hz / 10.0))
        n_vibe = 0
        # What the written (quantised) values give in the air, for the truth file.
        ekf_sq = np.zeros(6)
        ekf_ratio_sq = np.zeros(3)
        ekf_n = 0
        ekf_gate = 5.0  # EK3_*_I_GATE default 500 -> max(0.01 * 500, 1) sigma
        pending_gps = []  # (arrival_us, k)
        n_gps_written = 0
        for i in range(n_imu):
            t_us = int(round(t_imu[i] * 1e6))
            t_ms = int(round(t_imu[i] * 1e3))
            if takeoff_idx is not None and i == takeoff_idx:
                if current:
                    w.write("EV", t_us, EV_ARMED)
                    w.write("EV", t_us, EV_NOT_LANDED)
                else:
                    w.write("EV", EV_ARMED)
                    w.write("EV", EV_NOT_LANDED)
                    w.write("EV", EV_AUTO_ARMED)
            if (not current and takeoff_idx is not None
                    and i == takeoff_idx + int(round(TAKEOFF_EVENT_DELAY_S * a.imu_rate_hz))):
                w.write("EV", EV_TAKEOFF)
            for k in range(a.imus):
                fm, gm = f_meas[k][i], gyro[k][i]
                if current:
                    w.write("IMU", t_us, k, gm[0], gm[1], gm[2], fm[0], fm[1], fm[2], 0, 0, 25.0, 1, 1,
                            int(a.imu_rate_hz), int(a.imu_rate_hz))
                else:
                    w.write("IMU" if k == 0 else "IMU2", t_ms, gm[0], gm[1], gm[2], fm[0], fm[1], fm[2])
            if i % att_every == 0:
                rd, pd, yd = math.degrees(roll[i]), math.degrees(pitch[i]), math.degrees(yaw[i]) % 360.0
                if current:
                    w.write("ATT", t_us, rd, rd, pd, pd, yd, yd, 0.0, 0.0, 3)
                else:
                    w.write("ATT", t_ms, rd, rd, pd, pd, yd, yd)
            if batch_every and i % batch_every == 0:
                # A burst of --batch-samples at the sensor rate: the body's specific force at this
                # instant plus white noise of the same PSD, quantised to 1/mul.
                raw = np.round((f_body[i] + np.array(a.bias)
                                + rng.standard_normal((a.batch_samples, 3))
                                * np.sqrt(np.array(a.s_v) * a.batch_rate_hz)) * batch_mul)
                raw = np.clip(raw, -32768, 32767).astype(np.int64)
                w.write("ISBH", t_us, batch_n & 0xFFFF, 0, 0, batch_mul, a.batch_samples, t_us, a.batch_rate_hz)
                for seq in range((a.batch_samples + 31) // 32):
                    chunk = np.zeros((32, 3), dtype=np.int64)
                    part = raw[seq * 32:(seq + 1) * 32]
                    chunk[:len(part)] = part
                    w.write("ISBD", t_us, batch_n & 0xFFFF, seq, chunk[:, 0], chunk[:, 1], chunk[:, 2])
                batch_n += 1
                batch_samples += a.batch_samples
                batch_sum += raw.sum(axis=0) / batch_mul
            if a.vibe is not None and current and i % vibe_every == 0:
                for k in range(a.imus):
                    clips = int(a.vibe_clips * i // max(n_imu - 1, 1)) if k == 0 else 0
                    w.write("VIBE", t_us, k, a.vibe[0], a.vibe[1], a.vibe[2], clips)
                    n_vibe += 1 if k == 0 else 0
            if ekf_every and i % ekf_every == 0:
                sv, sp = a.ekf_innov_std
                nu = rng.standard_normal(6) * np.array([sv, sv, sv, sp, sp, sp])
                nu = np.round(nu * 100.0) / 100.0  # 'c': centi-units
                var_v, var_p = a.ekf_innov_var
                # AP_NavEKF3_PosVelFusion.cpp: test ratios, SV = 100 sqrt(ratio) ('H' with multiplier 0.01)
                ratios = [np.sum(nu[:3] ** 2) / (3 * var_v * ekf_gate ** 2),
                          np.sum(nu[3:5] ** 2) / (2 * var_p * ekf_gate ** 2),
                          nu[5] ** 2 / (var_p * ekf_gate ** 2)]
                shs = [int(round(100.0 * math.sqrt(r))) for r in ratios]
                if a.ekf_filter == 3:
                    w.write("XKF3", t_us, 0, *nu, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                    w.write("XKF4", t_us, 0, shs[0], shs[1], shs[2], 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0)
                else:
                    # The same int16 100*sqrt(ratio), in a 'c' field (the writer multiplies by 100).
                    w.write("NKF3", t_us, 0, *nu, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                    w.write("NKF4", t_us, 0, *(v / 100.0 for v in shs), 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0)
                if takeoff_idx is not None and i >= takeoff_idx:
                    ekf_n += 1
                    ekf_sq += nu ** 2
                    ekf_ratio_sq += (np.array(shs) / 100.0) ** 2
            if i in gps_at:
                pending_gps.append((int(arrival_us[gps_at[i]]), gps_at[i]))
            while pending_gps and pending_gps[0][0] <= t_us:
                arr, k = pending_gps.pop(0)
                n_gps_written += 1
                vn, ve, vd = vel_meas[k]
                spd = math.hypot(vn, ve)
                crs = math.degrees(math.atan2(ve, vn)) % 360.0
                week_ms = int(tow_ms[k]) % (7 * 86_400_000)
                if current:
                    w.write("GPS", arr, 0, 3, week_ms, 2300, 14, 0.8, lat[k], lon[k], h[k], spd, crs, vd, 0.0, 1)
                    w.write("GPA", arr, 0, 1.2, a.pos_std, a.pos_std * 1.5, a.vel_std, 0.0, 1,
                            week_ms & 0xFFFFFFFF, 200)
                else:
                    w.write("GPS", 3, week_ms, 2300, 14, 0.8, lat[k], lon[k], -pos_meas[k][2], h[k], spd, crs,
                            vd, arr // 1000)

    if a.truth_out:
        truth = {
            "style": a.style, "s_v": a.s_v, "bias": a.bias, "imu_rate_hz": a.imu_rate_hz, "imus": a.imus,
            "n_imu": n_imu, "n_att": (n_imu + att_every - 1) // att_every, "n_gps": n_gps_written,
            "still_s": still_s, "duration_s": a.duration_s, "pos_std": a.pos_std, "vel_std": a.vel_std,
            "gps_delay_s": a.gps_delay_s, "seed": a.seed, "params": params,
        }
        if n_vibe:
            last_clips = int(a.vibe_clips * ((n_imu - 1) // vibe_every * vibe_every) // max(n_imu - 1, 1))
            truth["vibe"] = {"records_per_imu": n_vibe, "levels": a.vibe, "clips_imu0": last_clips}
        if batch_n:
            truth["accel_batches"] = {"batches": batch_n, "samples": batch_samples, "rate_hz": a.batch_rate_hz,
                                      "multiplier": batch_mul, "sum": batch_sum.tolist()}
        if ekf_n:
            names = ["vel_n", "vel_e", "vel_d", "pos_n", "pos_e", "pos_d"]
            truth["onboard_ekf"] = {
                "records_in_air": ekf_n,
                "rms": dict(zip(names, np.sqrt(ekf_sq / ekf_n).tolist())),
                "mean_nis": dict(zip(["vel", "pos_ne", "hgt"], (ekf_ratio_sq / ekf_n * ekf_gate ** 2).tolist())),
                "expected_nis": {"vel": a.ekf_innov_std[0] ** 2 / a.ekf_innov_var[0],
                                 "pos_ne": a.ekf_innov_std[1] ** 2 / a.ekf_innov_var[1],
                                 "hgt": a.ekf_innov_std[1] ** 2 / a.ekf_innov_var[1]},
            }
        with open(a.truth_out, "w") as f:
            json.dump(truth, f, indent=1, sort_keys=True)


if __name__ == "__main__":
    main()
