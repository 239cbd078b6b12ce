"""What an ArduPilot (ArduCopter) or PX4 vehicle puts on the wire, shared by make_tlog.py and
mock_vehicle.py: parameters with their real defaults and types, HEARTBEAT fields, and the
encoders that turn physics samples (SI, body FRD) into the autopilot's messages and units.

Sources (public): ArduPilot libraries/GCS_MAVLink (RAW_IMU / SCALED_IMU2 accel in milli-g =
accel * 1000 / GRAVITY_MSS, gyro in mrad/s; PARAM_VALUE values cast to float, echo of a
PARAM_SET with param_index 65535), AP_NavEKF3 (EK3_ACC_P_NSE 0.35, EK3_VELNE_M_NSE 0.3,
EK3_POSNE_M_NSE 0.5); PX4 src/modules/mavlink (HIGHRES_IMU in m/s^2 and rad/s; parameters
encoded bytewise: an INT32 parameter travels as its four bytes in the float field), ekf2 params
(EKF2_ACC_NOISE 0.35, EKF2_PREDICT_US 10000, EKF2_GPS_V_NOISE 0.3, EKF2_GPS_P_NOISE 0.5),
sensors (IMU_ACCEL_CUTOFF 30).
"""

import struct

from physics import GRAVITY_MSS

# MAV_PARAM_TYPE
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9

# (name, default, MAV_PARAM_TYPE), in index order.
PARAMS = {
    "ardupilot": [
        ("AHRS_EKF_TYPE", 3, INT8),
        ("EK3_ENABLE", 1, INT8),
        ("EK3_ACC_P_NSE", 0.35, REAL32),
        ("EK3_VELNE_M_NSE", 0.3, REAL32),
        ("EK3_VELD_M_NSE", 0.5, REAL32),
        ("EK3_POSNE_M_NSE", 0.5, REAL32),
        ("EK3_ALT_M_NSE", 2.0, REAL32),
        ("INS_ACCEL_FILTER", 20, INT16),
        ("INS_GYRO_FILTER", 20, INT16),
        ("SCHED_LOOP_RATE", 400, INT16),
        ("SYSID_THISMAV", 1, INT16),
    ],
    "px4": [
        ("EKF2_ACC_NOISE", 0.35, REAL32),
        ("EKF2_GPS_P_NOISE", 0.5, REAL32),
        ("EKF2_GPS_V_NOISE", 0.3, REAL32),
        ("EKF2_GYR_NOISE", 0.015, REAL32),
        ("EKF2_PREDICT_US", 10000, INT32),
        ("IMU_ACCEL_CUTOFF", 30.0, REAL32),
        ("IMU_GYRO_CUTOFF", 40.0, REAL32),
        ("MAV_SYS_ID", 1, INT32),
    ],
}

# The parameters a tlog carries (issue 10: the IMU filter, loop rate and EKF noise settings).
TLOG_PARAMS = {
    "ardupilot": ["SCHED_LOOP_RATE", "INS_ACCEL_FILTER", "EK3_ACC_P_NSE", "EK3_VELNE_M_NSE",
                  "EK3_POSNE_M_NSE"],
    "px4": ["EKF2_PREDICT_US", "IMU_ACCEL_CUTOFF", "EKF2_ACC_NOISE", "EKF2_GPS_V_NOISE",
            "EKF2_GPS_P_NOISE"],
}

# The parameter that holds the accelerometer filter cutoff.
FILTER_PARAM = {"ardupilot": "INS_ACCEL_FILTER", "px4": "IMU_ACCEL_CUTOFF"}
ACC_NOISE_PARAM = {"ardupilot": "EK3_ACC_P_NSE", "px4": "EKF2_ACC_NOISE"}

ARDUCOPTER_BASE_MODE = 1 | 16 | 64  # CUSTOM_MODE_ENABLED | STABILIZE | MANUAL_INPUT (= 81)
PX4_BASE_MODE = 1 | 4 | 8 | 16  # CUSTOM_MODE_ENABLED | AUTO | GUIDED | STABILIZE (= 29)
ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED


def default_params(autopilot):
    return {name: value for name, value, _ in PARAMS[autopilot]}


def param_types(autopilot):
    return {name: ptype for name, _, ptype in PARAMS[autopilot]}


def coerce(value, ptype):
    """The value a parameter of this type holds after a set (integers round)."""
    return float(value) if ptype == REAL32 else int(round(value))


def wire_value(autopilot, value, ptype):
    """PARAM_VALUE.param_value: ArduPilot casts to float; PX4 sends integers bytewise."""
    if autopilot == "px4" and ptype in (INT8, INT16, INT32):
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def from_wire(autopilot, param_value, ptype):
    """Inverse of wire_value, for a PARAM_SET's param_value."""
    if autopilot == "px4" and ptype in (INT8, INT16, INT32):
        return struct.unpack("<i", struct.pack("<f", param_value))[0]
    return param_value


def param_id_bytes(name):
    return name.encode()[:16]


def heartbeat(mav, mavlink, autopilot, armed):
    if autopilot == "px4":
        return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                    PX4_BASE_MODE | (ARMED_FLAG if armed else 0), 3 << 16,
                                    mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY)
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                ARDUCOPTER_BASE_MODE | (ARMED_FLAG if armed else 0), 0,
                                mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY)


def _i16(x):
    return max(-32768, min(32767, int(round(x))))


def raw_imu(mav, t_boot_s, acc, gyro):
    """ArduPilot RAW_IMU: IMU 0, milli-g and mrad/s, time_usec = boot time."""
    k = 1000.0 / GRAVITY_MSS
    return mav.raw_imu_encode(int(round(t_boot_s * 1e6)), _i16(acc[0] * k), _i16(acc[1] * k),
                              _i16(acc[2] * k), _i16(gyro[0] * 1000), _i16(gyro[1] * 1000),
                              _i16(gyro[2] * 1000), 0, 0, 0)


def scaled_imu2(mav, t_boot_s, acc, gyro):
    """ArduPilot SCALED_IMU2: IMU 1, milli-g and mrad/s, time_boot_ms."""
    k = 1000.0 / GRAVITY_MSS
    return mav.scaled_imu2_encode(int(round(t_boot_s * 1e3)), _i16(acc[0] * k), _i16(acc[1] * k),
                                  _i16(acc[2] * k), _i16(gyro[0] * 1000), _i16(gyro[1] * 1000),
                                  _i16(gyro[2] * 1000), 0, 0, 0)


HIGHRES_ACCEL_GYRO = 0b111111  # fields_updated: xacc..zacc, xgyro..zgyro


def highres_imu(mav, t_boot_s, acc, gyro):
    """PX4 HIGHRES_IMU: m/s^2 and rad/s, time_usec = boot time."""
    return mav.highres_imu_encode(int(round(t_boot_s * 1e6)), float(acc[0]), float(acc[1]),
                                  float(acc[2]), float(gyro[0]), float(gyro[1]), float(gyro[2]),
                                  0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 25.0, HIGHRES_ACCEL_GYRO)


def attitude_quaternion(mav, t_boot_s, q, rates):
    return mav.attitude_quaternion_encode(int(round(t_boot_s * 1e3)), float(q[0]), float(q[1]),
                                          float(q[2]), float(q[3]), float(rates[0]),
                                          float(rates[1]), float(rates[2]))


def attitude_euler(mav, t_boot_s, rpy, rates):
    return mav.attitude_encode(int(round(t_boot_s * 1e3)), float(rpy[0]), float(rpy[1]),
                               float(rpy[2]), float(rates[0]), float(rates[1]), float(rates[2]))


def gps_raw_int(mav, time_usec, lat_deg, lon_deg, alt_m, vel_ned, h_acc_m, v_acc_m, vel_acc_mps,
                extensions=True):
    """GPS_RAW_INT, fix 3: alt = alt_ellipsoid (no geoid), vel/cog from the horizontal velocity,
    h_acc/v_acc (mm) and vel_acc (mm/s) only in MAVLink 2 (extension fields)."""
    import math

    speed = math.hypot(vel_ned[0], vel_ned[1])
    vel_cms = max(0, min(65534, int(round(speed * 100.0))))
    cog = int(round(math.degrees(math.atan2(vel_ned[1], vel_ned[0])) % 360.0 * 100.0)) % 36000
    alt_mm = int(round(alt_m * 1000.0))
    ext = dict(alt_ellipsoid=alt_mm, h_acc=int(round(h_acc_m * 1000)), v_acc=int(round(v_acc_m * 1000)),
               vel_acc=int(round(vel_acc_mps * 1000))) if extensions else {}
    return mav.gps_raw_int_encode(int(time_usec), 3, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)),
                                  alt_mm, 120, 180, vel_cms, cog, 14, **ext)
