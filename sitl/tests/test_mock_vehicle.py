"""mock_vehicle.py driven by a pymavlink client over loopback: the parameter protocol of each
personality, message intervals in force, faults, reboot, and the truth record at exit."""

import math
import signal
import struct
import time

import numpy as np
import pytest
from pymavlink import mavutil

import physics

REAL32, INT32 = 9, 6


def param_set(m, name, value, ptype=REAL32):
    m.conn.mav.param_set_send(1, 1, name.encode(), value, ptype)


def param_read(m, name):
    m.conn.mav.param_request_read_send(1, 1, name.encode(), -1)


def set_interval(m, msg_id, interval_us):
    m.conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                 interval_us, 0, 0, 0, 0, 0)
    return m.recv("COMMAND_ACK", 3.0, lambda a: a.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)


def is_param(name):
    return lambda p: p.param_id == name


def test_ardupilot_parameter_protocol(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "5")
    hb = m.recv("HEARTBEAT", 5.0)
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == 2
    assert not hb.base_mode & 128
    param_read(m, "SCHED_LOOP_RATE")
    p = m.recv("PARAM_VALUE", 3.0, is_param("SCHED_LOOP_RATE"))
    assert p.param_value == 400 and p.param_index != 65535
    for name, value in (("AHRS_EKF_TYPE", 3), ("EK3_ENABLE", 1), ("INS_ACCEL_FILTER", 20)):
        param_read(m, name)
        assert m.recv("PARAM_VALUE", 3.0, is_param(name)).param_value == value
    param_read(m, "NO_SUCH_PARAM")  # ArduPilot does not answer an unknown name
    assert m.recv(["PARAM_VALUE", "STATUSTEXT"], 1.5) is None
    param_set(m, "EK3_ACC_P_NSE", 0.12, ptype=INT32)  # ArduPilot ignores param_type
    echo = m.recv("PARAM_VALUE", 3.0, is_param("EK3_ACC_P_NSE"))
    assert echo.param_index == 65535 and echo.param_value == pytest.approx(0.12, abs=1e-7)
    assert echo.param_value != 0.12  # the float32 round trip
    param_set(m, "SCHED_LOOP_RATE", 300.4)  # an integer parameter keeps whole numbers
    assert m.recv("PARAM_VALUE", 3.0, is_param("SCHED_LOOP_RATE")).param_value == 300
    m.conn.mav.param_request_list_send(1, 1)
    listed = {}
    end = time.monotonic() + 3
    while time.monotonic() < end and (not listed or len(listed) < next(iter(listed.values())).param_count):
        p = m.recv("PARAM_VALUE", 1.0)
        if p is not None and p.param_index != 65535:
            listed[p.param_id] = p
    assert len(listed) == next(iter(listed.values())).param_count >= 10
    assert sorted(p.param_index for p in listed.values()) == list(range(len(listed)))
    truth = m.stop()
    assert truth["exit_reason"] == "SIGTERM"
    sets = truth["param_sets"]
    assert [(s["name"], s["outcome"]) for s in sets] == [("EK3_ACC_P_NSE", "applied"), ("SCHED_LOOP_RATE", "applied")]
    assert sets[0]["t_sim_s"] >= 0 and sets[0]["src_system"] == 255
    assert truth["params_final"]["EK3_ACC_P_NSE"] == pytest.approx(0.12, abs=1e-7)
    assert truth["params_final"]["SCHED_LOOP_RATE"] == 300
    # The truth's parameter at the final loop rate: dt = round(0.012 * 300) / 300.
    assert truth["param"]["dt_s"] == pytest.approx(4 / 300)
    assert truth["param"]["value"] == pytest.approx(math.sqrt(max(truth["s_v_body_m2ps3"]) / (4 / 300)))


def test_px4_parameter_protocol(mock):
    m = mock("--autopilot", "px4", "--speed", "5")
    hb = m.recv("HEARTBEAT", 5.0)
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    param_read(m, "EKF2_PREDICT_US")
    p = m.recv("PARAM_VALUE", 3.0, is_param("EKF2_PREDICT_US"))
    assert p.param_type == INT32 and struct.unpack("<i", struct.pack("<f", p.param_value))[0] == 10000
    param_read(m, "IMU_ACCEL_CUTOFF")
    assert m.recv("PARAM_VALUE", 3.0, is_param("IMU_ACCEL_CUTOFF")).param_value == 30.0
    param_set(m, "EKF2_ACC_NOISE", 0.2, ptype=INT32)  # wrong type: refused with a STATUSTEXT
    st = m.recv("STATUSTEXT", 3.0)
    assert st is not None and "param types mismatch" in st.text
    assert m.recv("PARAM_VALUE", 1.0, is_param("EKF2_ACC_NOISE")) is None
    param_set(m, "EKF2_ACC_NOISE", 0.2)
    echo = m.recv("PARAM_VALUE", 3.0, is_param("EKF2_ACC_NOISE"))
    assert echo.param_index == 0 and echo.param_value == pytest.approx(0.2, abs=1e-7)
    param_read(m, "NOPE")
    st = m.recv("STATUSTEXT", 3.0)
    assert st is not None and "unknown param" in st.text
    truth = m.stop(signal.SIGINT)
    assert truth["exit_reason"] == "SIGINT"
    assert [s["outcome"] for s in truth["param_sets"]] == ["type_mismatch", "applied"]
    assert truth["param"]["name"] == "EKF2_ACC_NOISE" and truth["param"]["dt_s"] == pytest.approx(0.01)


def imu_times(msgs, name):
    return np.array([(x.time_usec / 1e6) if hasattr(x, "time_usec") else x.time_boot_ms / 1e3
                     for x in msgs if x.get_type() == name])


def test_message_interval_changes_the_rate_in_force(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "2")
    assert m.recv("RAW_IMU", 5.0) is not None
    ack = set_interval(m, 27, 10000)  # RAW_IMU at 100 Hz
    assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.3)
    t = imu_times(m.collect(1.5, "RAW_IMU"), "RAW_IMU")
    assert len(t) > 200 and np.median(np.diff(t)) == pytest.approx(0.010, abs=2e-6)
    # 3333 µs: ArduPilot keeps whole ms (3 ms = 333 Hz) and caps at 0.8 x 400 Hz = 320 Hz.
    set_interval(m, 27, 3333)
    time.sleep(0.3)
    t = imu_times(m.collect(1.0, "RAW_IMU"), "RAW_IMU")
    assert np.median(np.diff(t)) == pytest.approx(1 / 320, abs=2e-6)
    set_interval(m, 27, -1)  # off
    time.sleep(0.5)
    assert m.collect(1.0, "RAW_IMU") == []
    ack = set_interval(m, 9999, 1000)  # not a stream this vehicle has
    assert ack.result == mavutil.mavlink.MAV_RESULT_DENIED
    truth = m.stop()
    assert truth["rates_final_hz"]["RAW_IMU"] == 0.0


def test_px4_message_interval_in_microseconds(mock):
    m = mock("--autopilot", "px4", "--speed", "1")
    assert m.recv("HIGHRES_IMU", 5.0) is not None
    assert set_interval(m, 105, 4000).result == mavutil.mavlink.MAV_RESULT_ACCEPTED  # 250 Hz
    time.sleep(0.3)
    t = imu_times(m.collect(1.0, "HIGHRES_IMU"), "HIGHRES_IMU")
    assert np.median(np.diff(t)) == pytest.approx(0.004, abs=2e-6)


def test_stream_override_resets_the_rates(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "2", "--stream-override", "6")
    assert m.recv("RAW_IMU", 5.0) is not None
    set_interval(m, 27, 10000)
    msgs = m.collect(4.0, ["RAW_IMU"])
    t = imu_times(msgs, "RAW_IMU")
    before, after = t[(t > 1.5) & (t < 5.5)], t[t > 7]
    assert np.median(np.diff(before)) == pytest.approx(0.01, abs=1e-5)
    assert np.median(np.diff(after)) == pytest.approx(0.25, abs=1e-5)  # Mission Planner's 4 Hz
    truth = m.stop()
    assert any(e["event"] == "stream_override" for e in truth["events"])


def test_link_cut_is_silent_both_ways_and_a_param_set_in_it_is_lost(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "4", "--link-cut", "4:8")
    before = m.recv("RAW_IMU", 5.0, lambda x: x.time_usec > 3.5e6)
    assert before is not None
    got = m.collect(0.6)  # crosses into the cut (4 s sim = 1 s wall after start)
    assert all((getattr(x, "time_usec", 0) or getattr(x, "time_boot_ms", 0) * 1000) < 4.0e6 for x in got
               if hasattr(x, "time_usec") or hasattr(x, "time_boot_ms"))
    param_set(m, "EK3_ACC_P_NSE", 0.2)  # sent during the cut
    t_wait = time.monotonic()
    after = m.recv(None, 3.0)
    silence = time.monotonic() - t_wait
    assert after is not None and silence > 0.25  # the cut ends at 8 s sim = 2 s wall
    first_t = [x for x in m.collect(0.5, "RAW_IMU")][0].time_usec
    assert first_t >= 8.0e6
    truth = m.stop()
    assert [s["outcome"] for s in truth["param_sets"]] == ["lost_link_cut"]
    assert truth["params_final"]["EK3_ACC_P_NSE"] == 0.35
    assert truth["counts"]["cut_out"] > 0


def test_reboot_restarts_boot_time_and_keeps_parameters(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "4", "--reboot-at", "6")
    param_set(m, "EK3_ACC_P_NSE", 0.25)
    assert m.recv("PARAM_VALUE", 3.0, is_param("EK3_ACC_P_NSE")) is not None
    t = imu_times(m.collect(3.5, "RAW_IMU"), "RAW_IMU")
    jump = int(np.argmin(np.diff(t)))
    assert np.diff(t)[jump] < -5.0  # boot time went back
    assert t[jump] > 5.9 and t[jump + 1] < 0.1
    param_read(m, "EK3_ACC_P_NSE")
    p = m.recv("PARAM_VALUE", 3.0, is_param("EK3_ACC_P_NSE"))
    assert p.param_value == pytest.approx(0.25, abs=1e-7)
    truth = m.stop()
    assert [e for e in truth["events"] if e["event"] == "reboot"][0]["back_at_s"] == 8.0


def test_ignored_and_rejected_param_sets(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "4", "--ignore-param-set")
    param_set(m, "EK3_ACC_P_NSE", 0.2)
    assert m.recv("PARAM_VALUE", 1.5) is None
    assert m.stop()["param_sets"][0]["outcome"] == "ignored"
    r = mock("--autopilot", "ardupilot", "--speed", "4", "--reject-param", "EK3_ACC_P_NSE")
    param_set(r, "EK3_ACC_P_NSE", 0.2)
    echo = r.recv("PARAM_VALUE", 3.0, is_param("EK3_ACC_P_NSE"))
    assert echo.param_value == pytest.approx(0.35, abs=1e-7)  # the old value
    st = r.recv("STATUSTEXT", 3.0)
    assert st is not None and "EK3_ACC_P_NSE" in st.text
    truth = r.stop()
    assert truth["param_sets"][0]["outcome"] == "rejected" and truth["params_final"]["EK3_ACC_P_NSE"] == 0.35


def test_frame_loss_matches_the_drop_probability(mock):
    p = 0.1
    m = mock("--autopilot", "ardupilot", "--speed", "10", "--drop", str(p), "--imu-rate-hz", "100")
    msgs = m.collect(3.0)
    seqs = [x.get_seq() for x in msgs]
    gaps = [(b - a) % 256 - 1 for a, b in zip(seqs, seqs[1:])]
    lost, n = sum(gaps), len(seqs) + sum(gaps)
    assert n > 2000
    assert abs(lost / n - p) < 5 * math.sqrt(p * (1 - p) / n)


def test_corrupted_frames_fail_their_crc(mock):
    # One datagram per frame: each is parsed on its own (pymavlink's stream parser would also
    # lose intact neighbours of a frame whose length byte was damaged, which is its own matter).
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    p = 0.05
    m = mock("--autopilot", "ardupilot", "--speed", "10", "--corrupt", str(p), "--imu-rate-hz", "100")
    m.conn.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(0.5)
    sock.sendto(mavlink2.MAVLink(None, 255, 190).heartbeat_encode(6, 8, 0, 0, 0).pack(
        mavlink2.MAVLink(None, 255, 190)), ("127.0.0.1", m.port))
    good = bad = 0
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        try:
            data = sock.recv(65536)
        except socket.timeout:
            continue
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        msgs = [x for x in (parser.parse_buffer(data) or []) if x.get_type() != "BAD_DATA"]
        good, bad = good + (len(msgs) == 1), bad + (len(msgs) != 1)
    sock.close()
    n = good + bad
    assert n > 2000
    assert abs(bad / n - p) < 5 * math.sqrt(p * (1 - p) / n), (bad, n)
    assert m.stop()["counts"]["corrupted"] > 0


def test_gps_outage_and_arming(mock):
    m = mock("--autopilot", "ardupilot", "--speed", "10", "--gps-outage", "5:15", "--arm-at", "20")
    msgs = m.collect(3.0, ["GPS_RAW_INT", "HEARTBEAT"])
    t_gps = np.array([x.time_usec for x in msgs if x.get_type() == "GPS_RAW_INT"]) / 1e6
    assert len(t_gps) > 50 and not np.any((t_gps >= 5) & (t_gps < 15))
    assert np.any(t_gps < 5) and np.any(t_gps >= 15)
    armed = [bool(x.base_mode & 128) for x in msgs if x.get_type() == "HEARTBEAT"]
    assert not armed[0] and armed[-1]
    gps = [x for x in msgs if x.get_type() == "GPS_RAW_INT"][0]
    assert gps.fix_type == 3 and gps.h_acc == 500 and gps.vel_acc == 100


def test_tcp_server_and_duration_end(mock, tmp_path):
    tlog = tmp_path / "live.tlog"
    m = mock("--autopilot", "px4", "--speed", "10", "--duration", "20", "--tlog", str(tlog),
             listen="tcp:127.0.0.1:0")
    assert m.proto == "tcp"
    param_read(m, "EKF2_ACC_NOISE")
    assert m.recv("PARAM_VALUE", 3.0, is_param("EKF2_ACC_NOISE")).param_value == pytest.approx(0.35)
    m.proc.wait(10)
    truth = m.stop()
    assert truth["exit_reason"] == "duration" and truth["sim_time_end_s"] == 20.0
    # The tlog holds the stream that was sent, stamped in simulated time from --unix-start-s.
    log = mavutil.mavlink_connection(str(tlog))
    counts, stamps = {}, []
    while True:
        x = log.recv_match()
        if x is None:
            break
        counts[x.get_type()] = counts.get(x.get_type(), 0) + 1
        stamps.append(x._timestamp)
    log.close()
    for name in ("HIGHRES_IMU", "GPS_RAW_INT", "ATTITUDE_QUATERNION", "HEARTBEAT"):
        assert counts[name] == truth["counts"]["sent"][name], name
    assert counts["HIGHRES_IMU"] == 1000  # 50 Hz for 20 s
    assert stamps == sorted(stamps) and 1.7e9 <= stamps[0] and stamps[-1] <= 1.7e9 + 20.0


def gps_ned_velocity(msgs):
    t = np.array([x.time_usec for x in msgs]) / 1e6
    speed = np.array([x.vel for x in msgs]) / 100.0
    cog = np.radians(np.array([x.cog for x in msgs]) / 100.0)
    return t, np.column_stack([speed * np.cos(cog), speed * np.sin(cog)])


def test_gps_latency_is_measurable_on_the_live_stream(mock):
    m = mock("--autopilot", "px4", "--speed", "20", "--duration", "120", "--gps-rate-hz", "10",
             "--gps-latency-s", "0.2", "--vel-std", "0.05", "--accel-amp-mps2", "2", "--seed", "5")
    msgs = m.collect(5.0, "GPS_RAW_INT")
    truth = m.stop()
    t, v = gps_ned_velocity(msgs)
    assert len(t) > 500
    cfg = truth["physics"]
    cfg["effects"] = physics.Effects(**cfg["effects"])
    veh = physics.Vehicle(physics.PhysicsConfig(**{**cfg, "flight_end_s": math.inf}))
    lags = np.arange(0.0, 0.401, 0.01)
    resid = [np.mean((v - veh.kinematics(t - L)[1][:, :2]) ** 2) for L in lags]
    assert abs(lags[int(np.argmin(resid))] - 0.2) < 0.011


def test_band_limited_imu_over_mavlink_inflates_delta_v_variance(mock):
    # PX4 HIGHRES_IMU carries floats (no milli-g quantisation); at rest, level, 20 Hz filter,
    # IMU at 10 Hz: the prediction 1 + 2 sum |H(10 m)|^2 is computed here (analog Butterworth).
    s_v = 0.01
    m = mock("--autopilot", "px4", "--speed", "100", "--duration", "900", "--manoeuvre", "static",
             "--tilt-deg", "0", "--heading-rate-dps", "0", "--heading-amp-deg", "0", "--attitude-model", "sines",
             "--imu-filter-hz", "20", "--imu-rate-hz", "10", "--s-v", str(s_v), str(s_v), str(s_v),
             "--gps-rate-hz", "1", "--attitude-rate-hz", "1", "--seed", "6")
    msgs = m.collect(11.0, "HIGHRES_IMU")
    truth = m.stop()
    acc = np.array([[x.xacc, x.yacc, x.zacc] for x in msgs], dtype=float)
    assert len(acc) > 7000
    dv = (acc - acc.mean(axis=0)) / 10.0
    block = 20
    n = len(dv) // block
    sums = dv[: n * block].reshape(n, block, 3).sum(axis=1)
    ratio = sums.var(axis=0, ddof=1).mean() / (s_v * block / 10.0)
    f = np.arange(1, 200_000) * 10.0
    pred = 1 + 2 * np.sum(1 / (1 + (f / 20.0) ** 4))
    assert abs(ratio / pred - 1) < 4 * math.sqrt(2 / (3 * n)), (ratio, pred, n)
    assert truth["imu_delta_v_variance_factor"]["HIGHRES_IMU"] == pytest.approx(pred, rel=1e-2)  # bilinear warping < 1 %
    # The truth is still the sensor's S_v: the EKF integrates the unfiltered delta velocity.
    assert truth["s_v_body_m2ps3"] == [s_v] * 3


def test_connect_udpout_sends_first_to_a_listening_ground_station(tmp_path):
    import subprocess
    import sys

    from conftest import MOCK

    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    port = gcs.port.getsockname()[1]
    truth = tmp_path / "out.json"
    p = subprocess.Popen([sys.executable, MOCK, "--connect", f"udpout:127.0.0.1:{port}", "--speed", "5",
                          "--duration", "10", "--truth-out", str(truth)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().split()[:2] == ["SENDING", "udp"]
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.get_srcSystem() == 1  # nothing was sent to the vehicle first
        gcs.mav.param_request_read_send(1, 1, b"EK3_ACC_P_NSE", -1)
        pv = None
        end = time.monotonic() + 3
        while pv is None and time.monotonic() < end:
            pv = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        assert pv is not None and pv.param_value == pytest.approx(0.35)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(5)
        p.stdout.close()
        gcs.close()
    import json
    assert json.loads(truth.read_text())["exit_reason"] == "duration"


def test_autopilot_version_names_each_personalitys_param_encoding(mock):
    for autopilot, bit in (("ardupilot", mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST),
                           ("px4", mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)):
        m = mock("--autopilot", autopilot, "--speed", "2")
        m.conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                     mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        ack = m.recv("COMMAND_ACK", 3.0, lambda a: a.command == mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE)
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        v = m.recv("AUTOPILOT_VERSION", 3.0)
        assert v is not None and v.capabilities & bit and v.capabilities & mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_signing_refuses_unsigned_frames_and_signs_its_own(mock, tmp_path):
    key = bytes(range(32))
    key_file = tmp_path / "key.hex"
    key_file.write_text(key.hex())
    m = mock("--autopilot", "ardupilot", "--speed", "2", "--signing-key", str(key_file))
    param_set(m, "EK3_ACC_P_NSE", 0.3)  # unsigned: refused, no echo
    assert m.recv("PARAM_VALUE", 1.5, is_param("EK3_ACC_P_NSE")) is None
    m.conn.setup_signing(key, sign_outgoing=True)  # the client now checks signatures too
    hb = m.recv("HEARTBEAT", 3.0)
    assert hb is not None and hb._signed  # the vehicle's frames carry a valid signature
    param_set(m, "EK3_ACC_P_NSE", 0.25)
    echo = m.recv("PARAM_VALUE", 3.0, is_param("EK3_ACC_P_NSE"))
    assert echo is not None and echo.param_value == pytest.approx(0.25, abs=1e-7)
    truth = m.stop()
    assert truth["counts"]["refused_signature"] >= 1
    assert [s["value"] for s in truth["param_sets"]] == [pytest.approx(0.25, abs=1e-7)]


def test_lockstep_runs_only_as_far_as_the_answers_allow(mock):
    """--pace lockstep: unanswered, the vehicle stops a window ahead and re-sends its last TIMESYNC
    (about every 0.5 s of wall time); answered, it runs on, far faster than --speed."""
    m = mock("--pace", "lockstep", "--speed", "1", "--lockstep-window-s", "1")
    newest = None
    end = time.monotonic() + 2.0
    requests = []
    while time.monotonic() < end:
        msg = m.recv(["TIMESYNC", "RAW_IMU"], 0.5)
        if msg is None:
            continue
        if msg.get_type() == "RAW_IMU":
            newest = msg.time_usec
        elif msg.tc1 == 0:
            requests.append((time.monotonic(), msg.ts1))
    # Blocked: no sample later than the window (boot time = simulated time here), and the same
    # request again and again.
    assert newest is not None and newest <= 1.0e6 + 1
    blocked = [r for r in requests if r[1] == requests[-1][1]]
    assert len(blocked) >= 2 and blocked[-1][1] <= 1.0e9 + 1
    gaps = np.diff([r[0] for r in blocked])
    assert np.all(gaps > 0.3), gaps
    # Answered (tc1 = our clock, ts1 echoed), it moves on: 20 simulated s in under 10 s of wall
    # time at --speed 1.
    end = time.monotonic() + 10.0
    t_sim = 0.0
    while time.monotonic() < end and t_sim < 20.0:
        msg = m.recv("TIMESYNC", 0.5, lambda t: t.tc1 == 0)
        if msg is None:
            continue
        m.conn.mav.timesync_send(time.monotonic_ns(), msg.ts1)
        t_sim = msg.ts1 * 1e-9
    assert t_sim >= 20.0, t_sim
    truth = m.stop()
    assert truth["counts"]["received"].get("TIMESYNC", 0) >= 100
