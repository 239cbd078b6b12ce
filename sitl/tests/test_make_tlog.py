"""make_tlog.py's logs read back with pymavlink: messages, units, attitude off the IMU grid,
gyro = body rates of the attitude, parameters and landed state, both personalities."""

import json
import math
import struct
import subprocess
import sys

import numpy as np
from pymavlink import mavutil

from conftest import MAKE_TLOG

GRAVITY = 9.80665


def make(tmp_path, *args):
    out, truth = tmp_path / "sim.tlog", tmp_path / "sim.json"
    subprocess.run([sys.executable, MAKE_TLOG, "--out", str(out), "--truth-out", str(truth), "--mavlink2",
                    *args], check=True, timeout=120)
    msgs = []
    log = mavutil.mavlink_connection(str(out))
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            msgs.append(m)
    log.close()
    return msgs, json.loads(truth.read_text())


def of(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def test_ardupilot_log_attitude_gyro_params_and_landed_state(tmp_path):
    msgs, truth = make(tmp_path, "--duration-s", "60", "--imu-rate-hz", "100", "--attitude-rate-hz", "25",
                       "--attitude-offset-s", "0.013", "--seed", "3", "--tilt-deg", "10",
                       "--heading-rate-dps", "6", "--ground-s", "10", "--ramp-s", "5",
                       "--param", "SCHED_LOOP_RATE=300")
    imu, att = of(msgs, "RAW_IMU"), of(msgs, "ATTITUDE_QUATERNION")
    assert len(imu) == 6000 and truth["counts"]["imu_samples"] == 6000
    t_imu = np.array([m.time_usec for m in imu]) / 1e6
    t_att = np.array([m.time_boot_ms for m in att]) / 1e3
    assert abs(np.median(np.diff(t_att)) - 0.04) < 1e-9
    assert t_att[0] <= t_imu[0] and t_att[-1] >= t_imu[-1]  # every IMU sample is bracketed
    # Attitude stamps are off the IMU grid (10 ms): 13 ms offset.
    assert np.all(np.abs((t_att * 1000) % 10 - 3) < 1e-6)
    # Gyro (mrad/s) = body rate of the attitude: compare with 2 vec(q_k* q_{k+1}) / dt of the
    # reported attitude at the interval's midpoint (independent of the simulator's finite difference).
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in att])
    w, x, y, z = q[:-1].T
    w2, x2, y2, z2 = q[1:].T
    rel = np.stack([w * x2 - x * w2 - y * z2 + z * y2, w * y2 + x * z2 - y * w2 - z * x2,
                    w * z2 - x * y2 + y * x2 - z * w2], axis=1)
    rate_att = 2 * rel / np.diff(t_att)[:, None]
    mid = (t_att[1:] + t_att[:-1]) / 2
    gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu]) / 1000.0
    ok = (mid > t_imu[0]) & (mid < t_imu[-1])
    gyro_mid = np.column_stack([np.interp(mid[ok], t_imu, gyro[:, j]) for j in range(3)])
    assert np.abs(gyro).max() > 0.05  # the rates are not zero
    assert np.abs(gyro_mid - rate_att[ok]).max() < 2e-3  # 1 mrad/s quantisation + curvature
    # Parameters, with the override, as ArduPilot sends them (float values, real index).
    pv = {m.param_id: m for m in of(msgs, "PARAM_VALUE")}
    assert set(pv) == {"SCHED_LOOP_RATE", "INS_ACCEL_FILTER", "EK3_ACC_P_NSE", "EK3_VELNE_M_NSE",
                       "EK3_POSNE_M_NSE"}
    assert pv["SCHED_LOOP_RATE"].param_value == 300 and pv["INS_ACCEL_FILTER"].param_value == 20
    assert abs(pv["EK3_ACC_P_NSE"].param_value - 0.35) < 1e-7
    assert truth["ekf"]["dt_s"] == 4 / 300 and truth["params"]["SCHED_LOOP_RATE"] == 300
    # Landed state and armed flag follow the flight.
    ess = of(msgs, "EXTENDED_SYS_STATE")
    hb = of(msgs, "HEARTBEAT")
    states = [m.landed_state for m in ess]
    assert states[0] == 1 and states[12] == 3 and states[30] == 2 and states[47] == 4 and states[-1] == 1
    armed = [bool(m.base_mode & 128) for m in hb]
    assert not armed[0] and armed[10] and armed[30] and not armed[-1]
    assert all(m.autopilot == 3 for m in hb)
    # A level accelerometer on the ground reads -g on z (milli-g), plus noise.
    f_z = np.array([m.zacc for m in imu[:500]])
    assert abs(f_z.mean() + 1000 - 1000 * 0.03 / GRAVITY) < 5 * f_z.std() / math.sqrt(500) + 1


def test_px4_log_highres_imu_bytewise_params_and_truth_of_every_effect(tmp_path):
    msgs, truth = make(tmp_path, "--autopilot", "px4", "--duration-s", "30", "--imu-rate-hz", "50",
                       "--seed", "4", "--imu-filter-hz", "15", "--gps-latency-s", "0.1",
                       "--gps-vel-gm-sigma", "0.08", "--acc-claim-factor", "0.5", "--attitude-error-deg", "0.3",
                       "--manoeuvre", "sines", "--attitude-model", "thrust")
    hi = of(msgs, "HIGHRES_IMU")
    assert len(hi) == 1500 and not of(msgs, "RAW_IMU")
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in hi])
    assert -11.5 < acc[:, 2].mean() < -9.0 and abs(acc[:, 0].mean()) < 0.2  # m/s^2, thrust on body z
    assert all(m.fields_updated & 0b111111 == 0b111111 for m in hi)
    pv = {m.param_id: m for m in of(msgs, "PARAM_VALUE")}
    pred = pv["EKF2_PREDICT_US"]
    assert pred.param_type == 6 and struct.unpack("<i", struct.pack("<f", pred.param_value))[0] == 10000
    assert pv["IMU_ACCEL_CUTOFF"].param_value == 15.0
    assert all(m.autopilot == 12 for m in of(msgs, "HEARTBEAT"))
    gps = of(msgs, "GPS_RAW_INT")
    real_vel = math.hypot(0.1, 0.08)
    assert all(m.vel_acc == round(500 * real_vel) for m in gps)  # claims half the real std
    assert truth["effects"] == {"gps_latency_s": 0.1, "gps_vel_gm_sigma": 0.08, "gps_vel_gm_tau": 1.0,
                                "gps_pos_gm_sigma": 0.0, "gps_pos_gm_tau": 60.0, "acc_claim_factor": 0.5,
                                "imu_filter_hz": 15.0, "attitude_error_deg": 0.3, "attitude_error_tau_s": 30.0}
    assert truth["ekf"]["name"] == "EKF2_ACC_NOISE" and truth["ekf"]["dt_s"] == 0.01
    assert truth["imu_filter"]["cutoff_hz"] == 15.0 and truth["imu_delta_v_variance_factor"] > 1.0
    for key in ("s_v_body_m2ps3", "accel_sample_std_mps2", "accel_quantisation_psd_m2ps3", "imu_rate_hz",
                "feedback_rate_hz", "pos_std_m", "vel_std_mps", "counts", "origin", "unix_start_us"):
        assert key in truth, key
