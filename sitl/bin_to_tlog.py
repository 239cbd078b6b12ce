#!/usr/bin/env python3
"""Converts an ArduPilot DataFlash .bin log into the .tlog a ground station would have recorded.

An outside check of `vrwcal replay`'s .bin reader (issue 11: "replay on the .bin sees at least the
IMU samples a tlog conversion of the same flight holds, and lands on the same horizontal S_v"):
pymavlink's DFReader reads the log (its own FMT handling and scaling, not vrwcal's), and
pymavlink's encoder writes the messages ArduPilot streams:

| .bin record          | tlog message   | notes |
| -------------------- | -------------- | ----- |
| IMU (first instance) | RAW_IMU        | milli-g, mrad/s (ArduPilot's RAW_IMU units), time_usec = boot time |
| ATT                  | ATTITUDE       | Roll/Pitch/Yaw (deg) -> rad, time_boot_ms |
| GPS (Status >= 3)    | GPS_RAW_INT    | boot-time stamp (T in 2014-era logs, else TimeUS); vel/cog from Spd/GCrs; h_acc/v_acc/vel_acc from GPA when present (else 0: unknown) |
| PARM                 | PARAM_VALUE    | REAL32 |
| EV 10 / 11           | HEARTBEAT      | 1 Hz, armed flag from the last ARMED (10) / DISARMED (11) event |

GPS_RAW_INT has no vertical velocity, so the tlog's vertical feedback is position only: compare
horizontal S_v. Each record is stamped Unix time = --unix-start-s + boot time.

    python3 sitl/bin_to_tlog.py LOG.bin OUT.tlog
"""
import argparse
import math
import os
import sys

os.environ["MAVLINK20"] = "1"

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import personality  # noqa: E402  (the same message encoders as the simulated vehicles)


def boot_us(m):
    """A record's boot time (µs): TimeUS, or TimeMS x 1000 (2014-era logs); None without either
    (2014-era PARM and EV records)."""
    names = m.get_fieldnames()
    if "TimeUS" in names:
        return int(m.TimeUS)
    if "TimeMS" in names:
        return int(m.TimeMS) * 1000
    return None


def gps_boot_us(m):
    """A GPS record's boot time: 2014-era logs carry GPS time of week in TimeMS and boot ms in T."""
    if "T" in m.get_fieldnames() and "TimeUS" not in m.get_fieldnames():
        return int(m.T) * 1000
    return boot_us(m)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bin")
    p.add_argument("tlog")
    p.add_argument("--unix-start-s", type=float, default=1.4e9, help="Unix time of boot (s)")
    a = p.parse_args(argv)

    from pymavlink import DFReader
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    log = DFReader.DFReader_binary(a.bin, zero_time_base=True)
    unix0_us = int(round(a.unix_start_s * 1e6))
    counts = {}
    armed = False
    next_heartbeat_us = None
    last_gpa = None
    last_us = 0
    seq = 0
    with open(a.tlog, "wb") as out:

        def emit(t_us, msg):
            nonlocal seq
            mav.seq = seq
            seq = (seq + 1) % 256
            out.write((unix0_us + t_us).to_bytes(8, "big"))
            out.write(msg.pack(mav))
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1

        while True:
            m = log.recv_msg()
            if m is None:
                break
            kind = m.get_type()
            if kind not in ("IMU", "ATT", "GPS", "PARM", "EV", "GPA"):
                continue
            t = gps_boot_us(m) if kind == "GPS" else boot_us(m)
            if t is None:
                t = last_us  # untimed records: at the newest time seen
            else:
                last_us = max(last_us, t)
            if kind in ("IMU", "ATT", "GPS"):
                if next_heartbeat_us is None:
                    next_heartbeat_us = t
                while t >= next_heartbeat_us:
                    emit(next_heartbeat_us, personality.heartbeat(mav, mavlink, "ardupilot", armed))
                    next_heartbeat_us += 1_000_000
            if kind == "IMU" and getattr(m, "I", 0) == 0:
                acc = (m.AccX, m.AccY, m.AccZ)
                gyro = (m.GyrX, m.GyrY, m.GyrZ)
                emit(t, personality.raw_imu(mav, t * 1e-6, acc, gyro))
            elif kind == "ATT":
                r, pch, y = (math.radians(v) for v in (m.Roll, m.Pitch, m.Yaw))
                emit(t, mav.attitude_encode(t // 1000, r, pch, y, 0.0, 0.0, 0.0))
            elif kind == "GPA":
                last_gpa = m
            elif kind == "GPS" and getattr(m, "I", 0) == 0 and m.Status >= 3:
                crs = math.radians(m.GCrs)
                vel = (m.Spd * math.cos(crs), m.Spd * math.sin(crs), 0.0)
                h_acc = getattr(last_gpa, "HAcc", 0.0) if last_gpa else 0.0
                v_acc = getattr(last_gpa, "VAcc", 0.0) if last_gpa else 0.0
                s_acc = getattr(last_gpa, "SAcc", 0.0) if last_gpa else 0.0
                emit(t, personality.gps_raw_int(mav, t, m.Lat, m.Lng, m.Alt, vel, h_acc, v_acc, s_acc))
            elif kind == "PARM":
                name = m.Name.encode() if isinstance(m.Name, str) else m.Name
                emit(t, mav.param_value_encode(name, float(m.Value), mavlink.MAV_PARAM_TYPE_REAL32, 0, 0))
            elif kind == "EV":
                if m.Id == 10:
                    armed = True
                elif m.Id == 11:
                    armed = False
    print(" ".join(f"{k} {v}" for k, v in sorted(counts.items())))


if __name__ == "__main__":
    main()
