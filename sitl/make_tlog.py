#!/usr/bin/env python3
"""Simulated ArduPilot- or PX4-like vehicle that writes a .tlog with known truth.

Independent of the Rust code (pymavlink + numpy + stdlib only), so it can serve as an outside
oracle for vrwcal's ingestion and estimators. The truth (trajectory, attitude, accelerometer,
GPS and the real-world effects) is simulated by sitl/physics.py, the same module the live
sitl/mock_vehicle.py uses; sitl/personality.py turns it into each autopilot's messages.

Messages (boot time = the physics clock; record timestamps are unix_start + boot time):
  - ardupilot: RAW_IMU at --imu-rate-hz (milli-g, gyro mrad/s = body rates of the attitude);
    px4: HIGHRES_IMU (m/s^2, rad/s)
  - ATTITUDE_QUATERNION at --attitude-rate-hz, on a grid offset by --attitude-offset-s from the
    IMU's (so ingestion must interpolate to each IMU sample's own time), body rates filled in;
    the grid starts before the first IMU sample and ends after the last
  - feedback gps: GPS_RAW_INT (fix 3, WGS-84, vel/cog, h_acc/v_acc/vel_acc in MAVLink 2 only) or
    local: LOCAL_POSITION_NED, at --feedback-rate-hz
  - HEARTBEAT (ArduCopter or PX4, armed flag in base_mode) and EXTENDED_SYS_STATE (landed
    state) at 1 Hz; PARAM_VALUE of the loop rate / IMU filter / EKF noise parameters once at
    the start (ArduPilot SCHED_LOOP_RATE, INS_ACCEL_FILTER, EK3_ACC_P_NSE, EK3_VELNE_M_NSE,
    EK3_POSNE_M_NSE; PX4 EKF2_PREDICT_US, IMU_ACCEL_CUTOFF, EKF2_ACC_NOISE, EKF2_GPS_V_NOISE,
    EKF2_GPS_P_NOISE; PX4 integers bytewise as PX4 sends them)

Armed: throughout, or with --ground-s G from 2 s before take-off to 2 s after landing; never with
--stationary (a vehicle standing still on the bench, landed throughout).
--corrupt-fraction damages that fraction of frames (half flip one byte, half lose a random
tail); --drop-fraction loses that fraction of frames after their sequence number was given (the
tlog then has sequence gaps, as behind a lossy radio; drawn from their own random stream, so the
physics and the frames kept are those of the lossless run); the truth JSON counts what was written
intact and what was dropped, by message. The physics options are listed under
"physics" and "real-world effects" in --help; the truth JSON records every one of them.
"""

import argparse
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import physics  # noqa: E402
import personality  # noqa: E402


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output .tlog path")
    p.add_argument("--truth-out", required=True, help="output truth JSON path")
    p.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot")
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--imu-rate-hz", type=float, default=100.0)
    p.add_argument("--attitude-rate-hz", type=float, default=50.0,
                   help="ATTITUDE_QUATERNION rate (Hz); equal to the IMU rate with offset 0 stamps "
                        "attitude at the IMU times")
    p.add_argument("--attitude-offset-s", type=float, default=0.007,
                   help="offset of the attitude time grid against the IMU's (s)")
    p.add_argument("--feedback", choices=["gps", "local"], default="gps")
    p.add_argument("--feedback-rate-hz", type=float, default=5.0)
    p.add_argument("--corrupt-fraction", type=float, default=0.0,
                   help="fraction of frames to damage (flip a byte or truncate)")
    p.add_argument("--drop-fraction", type=float, default=0.0,
                   help="fraction of frames lost on the link, at random after their sequence number was "
                        "given (a lossy radio: the receiver sees sequence gaps)")
    p.add_argument("--outage", type=float, nargs=2, default=None, metavar=("START_S", "LENGTH_S"),
                   help="no feedback in [START_S, START_S + LENGTH_S) of boot time")
    p.add_argument("--mavlink2", action="store_true", help="MAVLink 2 frames (default MAVLink 1)")
    p.add_argument("--gps-unix-time", action="store_true",
                   help="stamp GPS_RAW_INT.time_usec in Unix time (MAVLink allows either)")
    p.add_argument("--unix-start-s", type=float, default=1_700_000_000.0,
                   help="Unix time of boot (s); record timestamps are this + boot time")
    p.add_argument("--boot-offset-s", type=float, default=10.0,
                   help="boot time of the first sample (s)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter value for the log's PARAM_VALUE (repeatable)")
    p.add_argument("--no-params", action="store_true", help="write no PARAM_VALUE messages")
    p.add_argument("--stationary", action="store_true",
                   help="a vehicle standing still on the bench: --manoeuvre static, level, constant "
                        "heading, disarmed and landed (ON_GROUND) throughout; the truth JSON gives "
                        "the S_v an at-rest calibration of the messages should find")
    physics.add_physics_args(p)
    a = p.parse_args(argv)
    if a.stationary:
        if a.ground_s > 0:
            p.error("--stationary stands still throughout; it takes no --ground-s")
        a.manoeuvre, a.heading_rate_dps, a.heading_amp_deg, a.tilt_deg = "static", 0.0, 0.0, 0.0
    if a.duration_s <= 0 or a.imu_rate_hz <= 0 or a.feedback_rate_hz <= 0 or a.attitude_rate_hz <= 0:
        p.error("durations and rates must be positive")
    if not 0.0 <= a.drop_fraction < 1.0:
        p.error("--drop-fraction is a probability in [0, 1)")
    if not 0.0 <= a.corrupt_fraction <= 1.0:
        p.error("--corrupt-fraction must be in [0, 1]")
    physics.check_physics_args(p, a)
    params = personality.default_params(a.autopilot)
    if a.imu_filter_hz is not None:
        params[personality.FILTER_PARAM[a.autopilot]] = a.imu_filter_hz
    types = personality.param_types(a.autopilot)
    for item in a.param:
        name, sep, value = item.partition("=")
        if not sep or name not in params:
            p.error(f"--param {item}: expected NAME=VALUE with NAME one of {', '.join(params)}")
        try:
            params[name] = personality.coerce(float(value), types[name])
        except ValueError:
            p.error(f"--param {item}: {value!r} is not a number")
    a.params = params
    return a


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
    t0, t_end = a.boot_offset_s, a.boot_offset_s + a.duration_s
    cfg = physics.config_from_args(a, t0, t_end)
    veh = physics.Vehicle(cfg)
    imu = veh.imu_sensor(0)
    gps = veh.gps_receiver()
    att = veh.attitude_reporter()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    px4 = a.autopilot == "px4"

    # ---- IMU ----
    n_imu = int(math.floor(a.duration_s * a.imu_rate_hz))
    t_imu = imu.grid(t0 + np.arange(n_imu) / a.imu_rate_hz)
    acc, gyro = imu.sample(t_imu)

    # ---- attitude, on its own grid bracketing the IMU samples ----
    att_dt = 1.0 / a.attitude_rate_hz
    if a.attitude_offset_s == 0.0 and a.attitude_rate_hz == a.imu_rate_hz:
        t_att = t_imu.copy()
    else:
        first = t0 + a.attitude_offset_s - att_dt * math.ceil(a.attitude_offset_s / att_dt + 1e-9)
        if first > t0:
            first -= att_dt
        n_att = int(math.ceil((t_imu[-1] - first) / att_dt + 1e-9)) + 1 if n_imu else 0
        t_att = first + np.arange(n_att) * att_dt
    q_att, rates_att = att.sample(t_att)

    # ---- feedback ----
    n_fb = int(math.floor(a.duration_s * a.feedback_rate_hz))
    t_fb = t0 + np.arange(n_fb) / a.feedback_rate_hz
    if a.outage is not None:
        o0, olen = t0 + a.outage[0], a.outage[1]
        t_fb = t_fb[(t_fb < o0) | (t_fb >= o0 + olen)]
    n_fb = len(t_fb)
    fix = gps.sample(t_fb)

    # ---- 1 Hz: heartbeat (armed) and landed state ----
    n_hb = int(math.floor(a.duration_s))
    t_hb = t0 + np.arange(n_hb, dtype=float)
    landed = veh.landed_state(t_hb)
    if a.stationary:
        landed[:] = physics.LANDED_ON_GROUND
        armed_from, armed_to = math.inf, -math.inf  # never armed
    elif cfg.ground_s > 0:
        armed_from, armed_to = t0 + cfg.ground_s - 2.0, t_end - cfg.ground_s + 2.0
    else:
        armed_from, armed_to = -math.inf, math.inf
    armed = (t_hb >= armed_from) & (t_hb <= armed_to)

    def us(t):
        return np.rint(np.asarray(t) * 1e6).astype(np.int64)

    # (boot µs, kind, index): merged so sequence numbers increase with time.
    kinds = [(us(t_imu), 0), (us(t_att), 1), (us(t_fb), 2), (us(t_hb), 3), (us(t_hb), 4)]
    if not a.no_params:
        kinds.append((np.full(len(personality.TLOG_PARAMS[a.autopilot]), int(round(t0 * 1e6))), 5))
    order = np.concatenate([np.stack([tt, np.full(len(tt), k, np.int64), np.arange(len(tt))], axis=1)
                            for tt, k in kinds])
    order = order[np.lexsort((order[:, 2], order[:, 1], order[:, 0]))]

    types = personality.param_types(a.autopilot)
    all_names = [n for n, _, _ in personality.PARAMS[a.autopilot]]
    acc_l, gyro_l = acc.tolist(), gyro.tolist()
    q_l, r_l = q_att.tolist(), rates_att.tolist()
    t_imu_l, t_att_l = t_imu.tolist(), t_att.tolist()
    pos_l, vel_l = fix["pos_ned"].tolist(), fix["vel_ned"].tolist()
    lat_l, lon_l, h_l = fix["lat_deg"].tolist(), fix["lon_deg"].tolist(), fix["alt_m"].tolist()
    t_fb_l = t_fb.tolist()
    unix_start_us = int(round(a.unix_start_s * 1e6))
    events = []
    seq = 0

    def pack(msg):
        nonlocal seq
        mav.seq = seq
        seq = (seq + 1) % 256
        return msg.pack(mav)

    for t_us, kind, i in order.tolist():
        if kind == 0:
            if px4:
                msg = personality.highres_imu(mav, t_imu_l[i], acc_l[i], gyro_l[i])
            else:
                msg = personality.raw_imu(mav, t_imu_l[i], acc_l[i], gyro_l[i])
        elif kind == 1:
            msg = personality.attitude_quaternion(mav, t_att_l[i], q_l[i], r_l[i])
        elif kind == 2:
            if a.feedback == "gps":
                gps_time_us = int(round(t_fb_l[i] * 1e6)) + (unix_start_us if a.gps_unix_time else 0)
                msg = personality.gps_raw_int(mav, gps_time_us, lat_l[i], lon_l[i], h_l[i], vel_l[i],
                                              fix["h_acc_m"], fix["v_acc_m"], fix["vel_acc_mps"],
                                              extensions=a.mavlink2)
            else:
                msg = mav.local_position_ned_encode(int(round(t_fb_l[i] * 1e3)), *pos_l[i], *vel_l[i])
        elif kind == 3:
            msg = personality.heartbeat(mav, mavlink, a.autopilot, bool(armed[i]))
        elif kind == 4:
            msg = mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, int(landed[i]))
        else:
            name = personality.TLOG_PARAMS[a.autopilot][i]
            msg = mav.param_value_encode(personality.param_id_bytes(name),
                                         personality.wire_value(a.autopilot, a.params[name], types[name]),
                                         types[name], len(all_names), all_names.index(name))
        events.append((t_us, pack(msg), msg.get_type()))

    # ---- write, corrupting a fraction of frames ----
    rng = veh.rng("manoeuvre", k=99)  # its own stream: damage never moves the physics
    n_events = len(events)
    corrupt = rng.random(n_events) < a.corrupt_fraction
    kind_flip = rng.random(n_events) < 0.5
    u_pos = rng.random(n_events)
    u_val = rng.integers(1, 256, n_events)
    intact = {}
    corrupted = {"flip": 0, "truncate": 0}
    drop = veh.rng("manoeuvre", k=98).random(n_events) < a.drop_fraction
    dropped = {}
    chunks = []
    for k, (t_us, frame, name) in enumerate(events):
        if drop[k]:
            dropped[name] = dropped.get(name, 0) + 1
            continue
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

    quantum = physics.GRAVITY_MSS / 1000.0
    eff = cfg.effects
    truth = {
        "generator": "sitl/make_tlog.py",
        "autopilot": a.autopilot,
        "s_v_body_m2ps3": list(a.s_v),
        "vrw_body_mps_per_sqrt_s": [math.sqrt(s) for s in a.s_v],
        # Per-sample std of the accelerometer noise in the messages (band-limited: the filter's
        # output, sqrt(S_v fs sum h^2); otherwise sqrt(S_v rate)).
        "accel_sample_std_mps2": np.sqrt(imu.per_sample_variance(a.imu_rate_hz)).tolist(),
        "accel_bias_body_mps2": list(a.bias),
        "accel_bias_gm": {"sigma_mps2": a.bias_gm_sigma, "tau_s": a.bias_gm_tau},
        "accel_quantum_mps2": None if px4 else quantum,
        # Rounding to 1 milli-g adds white noise of variance quantum^2/12 per sample.
        "accel_quantisation_psd_m2ps3": 0.0 if px4 else quantum * quantum / 12.0 / a.imu_rate_hz,
        "stationary": a.stationary,
        # What at-rest calibration of these messages should find per body axis: the sensor's S_v
        # plus the rounding's white noise (unfiltered IMU only; with --imu-filter-hz the
        # samples are band-limited and this sum does not apply).
        "at_rest_s_v_m2ps3": None if not a.stationary or eff.imu_filter_hz is not None else
        [s + (0.0 if px4 else quantum * quantum / 12.0 / a.imu_rate_hz) for s in a.s_v],
        "gravity_mps2": physics.GRAVITY_MSS,
        "imu_message": "HIGHRES_IMU" if px4 else "RAW_IMU",
        "imu_rate_hz": a.imu_rate_hz,
        "imu_filter": None if eff.imu_filter_hz is None else {
            "kind": "2nd-order Butterworth low-pass (bilinear, pre-warped)",
            "cutoff_hz": eff.imu_filter_hz, "internal_rate_hz": cfg.internal_rate_hz},
        # Delta-v variance of the integrated samples / (S_v T): 1 + 2 sum |H(m rate)|^2.
        "imu_delta_v_variance_factor": veh.imu_delta_v_variance_factor(a.imu_rate_hz),
        "gyro": "body rates of the reported attitude's truth (finite difference, rad/s FRD)",
        "attitude_message": "ATTITUDE_QUATERNION",
        "attitude_rate_hz": a.attitude_rate_hz,
        "attitude_offset_s": a.attitude_offset_s,
        "feedback": a.feedback,
        "feedback_message": "GPS_RAW_INT" if a.feedback == "gps" else "LOCAL_POSITION_NED",
        "feedback_rate_hz": a.feedback_rate_hz,
        "pos_std_m": a.pos_std,
        "vel_std_mps": a.vel_std,
        "gps_real_std": {"pos_m": gps.pos_real_std_m, "vel_mps": gps.vel_real_std_mps},
        "gps_claimed_acc": {"h_acc_m": fix["h_acc_m"], "v_acc_m": fix["v_acc_m"],
                            "vel_acc_mps": fix["vel_acc_mps"]},
        "gps_accuracy_fields_sent": a.feedback == "gps" and a.mavlink2,
        "effects": physics.asdict(eff),
        "params": a.params,
        "params_in_log": [] if a.no_params else personality.TLOG_PARAMS[a.autopilot],
        "ekf": physics.implied_param(a.autopilot, a.s_v, a.params),
        "origin": {"lat_deg": a.origin[0], "lon_deg": a.origin[1], "alt_m": a.origin[2],
                   "alt_reference": "WGS-84 ellipsoid (the sim has no geoid; alt = alt_ellipsoid)"},
        "duration_s": a.duration_s,
        "boot_offset_s": a.boot_offset_s,
        "unix_start_us": unix_start_us,
        "heading_rate_dps": a.heading_rate_dps,
        "tilt_deg": a.tilt_deg,
        "manoeuvre": a.manoeuvre,
        "attitude_model": a.attitude_model,
        "landed": None if cfg.ground_s <= 0 else {
            "ground_s": cfg.ground_s, "ramp_s": cfg.ramp_s,
            "takeoff_boot_s": t0 + cfg.ground_s, "in_air_boot_s": [t0 + cfg.ground_s + cfg.ramp_s,
                                                                   t_end - cfg.ground_s - cfg.ramp_s],
            "landed_boot_s": t_end - cfg.ground_s},
        "armed_boot_s": [None if math.isinf(armed_from) else armed_from,
                         None if math.isinf(armed_to) else armed_to],
        "outage": None if a.outage is None else {"start_s": a.outage[0], "length_s": a.outage[1]},
        "seed": a.seed,
        "mavlink2": a.mavlink2,
        "physics": cfg.to_json(),
        "trajectory": {"legacy": "p = [20 sin(2pi t/60), 15 sin(2pi t/45 + 0.7), 2 sin(2pi t/30)] m NED, "
                                 "t = boot time",
                       "sines": "seeded sums of sinusoids, peak horizontal accel --accel-amp-mps2",
                       "static": "at rest"}[a.manoeuvre],
        "attitude": "ZYX: yaw = 20 deg + heading_rate t (+ heading_amp sin(2pi t/40)), "
                    + ("roll = tilt sin(2pi t/20), pitch = tilt sin(2pi t/27 + 0.5)"
                       if a.attitude_model == "sines" else "tilt along the thrust (a multirotor)"),
        "counts": {
            "imu_samples": n_imu,
            "attitude_samples": len(t_att),
            "feedback_samples": n_fb,
            "frames_written": n_events,
            "frames_corrupted": int((corrupt & ~drop).sum()),
            "frames_dropped": int(drop.sum()),
            "dropped_by_message": dropped,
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
