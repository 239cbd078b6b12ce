"""Tools nobody here wrote, in the loop: MAVProxy routing between the mock vehicle and a pymavlink
client (a parameter write confirmed through it), and MAVSDK's ParamServer/TelemetryServer as the
vehicle (sitl/mavsdk_vehicle.py). Both come from sitl/requirements-e2e.txt."""

import json
import os
import shutil
import struct
import subprocess
import sys
import sysconfig
import time

from pymavlink import mavutil

from conftest import SITL, Mock


def udpin_client():
    c = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=191)
    return c, c.port.getsockname()[1]


def recv(c, types, timeout, cond=None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = c.recv_match(type=types, blocking=True, timeout=0.2)
        if m is not None and (cond is None or cond(m)):
            return m
    return None


def test_mavproxy_routes_telemetry_and_a_confirmed_param_write(tmp_path):
    # The interpreter's own scripts directory first: `python3 -m pip install` does not refresh
    # pyenv's shims, so PATH may not know a freshly installed mavproxy.py.
    exe = os.path.join(sysconfig.get_path("scripts"), "mavproxy.py")
    if not os.path.exists(exe):
        exe = shutil.which("mavproxy.py")
    assert exe, "mavproxy.py not found: pip install --no-deps -r sitl/requirements-e2e.txt"
    mock = Mock(["--autopilot", "ardupilot", "--speed", "1"], tmp_path / "truth.json")
    client, port = udpin_client()
    mp = subprocess.Popen([sys.executable, exe, f"--master=udpout:127.0.0.1:{mock.port}", f"--out=udpout:127.0.0.1:{port}",
                           "--daemon", "--non-interactive", f"--state-basedir={tmp_path}"],
                          stdout=open(tmp_path / "mavproxy.log", "w"), stderr=subprocess.STDOUT)
    try:
        hb = recv(client, "HEARTBEAT", 60.0, lambda m: m.get_srcSystem() == 1)  # MAVProxy starts slowly
        assert hb is not None, (tmp_path / "mavproxy.log").read_text()[-2000:]
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert recv(client, "RAW_IMU", 5.0) is not None
        echo = None
        for _ in range(3):  # what MAVProxy and QGroundControl do: up to 3 tries, ~1 s apart
            client.mav.param_set_send(1, 1, b"EK3_ACC_P_NSE", 0.2, 9)
            echo = recv(client, "PARAM_VALUE", 1.5,
                        lambda m: m.param_id == "EK3_ACC_P_NSE" and abs(m.param_value - 0.2) < 1e-6)
            if echo is not None:
                break
        assert echo is not None and echo.param_index == 65535
    finally:
        mp.terminate()
        try:
            mp.wait(15)
        except subprocess.TimeoutExpired:
            mp.kill()
            mp.wait(5)
        truth = mock.stop()
        mock.close()
        client.close()
    assert truth["params_final"]["EK3_ACC_P_NSE"] == 0.2 or abs(truth["params_final"]["EK3_ACC_P_NSE"] - 0.2) < 1e-6
    assert any(s["outcome"] == "applied" and s["src_system"] == 255 for s in truth["param_sets"])


def test_mavsdk_vehicle_serves_params_and_telemetry(tmp_path):
    truth_path = tmp_path / "mavsdk.json"
    p = subprocess.Popen([sys.executable, os.path.join(SITL, "mavsdk_vehicle.py"), "--listen", "udp:127.0.0.1:0",
                          "--speed", "2", "--truth-out", str(truth_path)],
                         stdout=subprocess.PIPE, stderr=open(tmp_path / "mavsdk.log", "w"), text=True)
    try:
        line = p.stdout.readline().split()
        assert line[:2] == ["LISTENING", "udp"], line
        port = int(line[2].rsplit(":", 1)[1])
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=191)
        c.mav.heartbeat_send(6, 8, 0, 0, 0)
        hb = recv(c, "HEARTBEAT", 10.0)
        assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        c.mav.param_request_read_send(1, 1, b"EKF2_PREDICT_US", -1)
        pv = recv(c, "PARAM_VALUE", 3.0, lambda m: m.param_id == "EKF2_PREDICT_US")
        assert pv.param_type == 6 and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 10000
        c.mav.param_set_send(1, 1, b"EKF2_ACC_NOISE", 0.2, 6)  # wrong type: MAVSDK answers PARAM_ERROR
        err = recv(c, "PARAM_ERROR", 3.0)
        assert err is not None and err.param_id == "EKF2_ACC_NOISE"
        c.mav.param_set_send(1, 1, b"EKF2_ACC_NOISE", 0.2, 9)
        echo = recv(c, "PARAM_VALUE", 3.0, lambda m: m.param_id == "EKF2_ACC_NOISE")
        assert abs(echo.param_value - 0.2) < 1e-7 and echo.param_index == 0
        got = {}
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            m = c.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                got.setdefault(m.get_type(), []).append(m)
        for name in ("HIGHRES_IMU", "GPS_RAW_INT", "ATTITUDE", "EXTENDED_SYS_STATE"):
            assert name in got, (name, sorted(got))
        imu = got["HIGHRES_IMU"]
        assert len(imu) > 100 and -12 < imu[-1].zacc < -8
        assert got["GPS_RAW_INT"][-1].h_acc == 500 and got["GPS_RAW_INT"][-1].fix_type == 3
        seqs = [m.get_seq() for ms in got.values() for m in ms]
        assert len(set(seqs)) > 200  # one sequence counter for the whole stream
        c.close()
    finally:
        p.terminate()
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
        p.stdout.close()
    truth = json.loads(truth_path.read_text())
    assert truth["mavsdk_version"].startswith("v4.1")
    assert abs(truth["params_final"]["EKF2_ACC_NOISE"] - 0.2) < 1e-7  # MAVSDK's own ParamServer holds it
    assert [c["name"] for c in truth["param_changes"]] == ["EKF2_ACC_NOISE"]
    assert truth["param"]["name"] == "EKF2_ACC_NOISE" and truth["param"]["dt_s"] == 0.01
