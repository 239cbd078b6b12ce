#!/usr/bin/env python3
"""What pyulog reads from PX4 ULogs, as JSON, for vrwcal's parity test.

For each file: per topic and multi id (as "topic/multi_id") of the topics vrwcal uses, the sample
count and, per numeric field vrwcal reads, the sum, first and last value; and the parameter count
with the sum of the initial values. Usage: ulog_parity.py LOG.ulg [LOG.ulg ...]
"""

import json
import sys

from pyulog import ULog

TOPICS = ["sensor_combined", "vehicle_attitude", "vehicle_gps_position", "sensor_gps",
          "vehicle_land_detected", "vehicle_status"]
FIELDS = ["timestamp", "timestamp_sample", "accelerometer_timestamp_relative", "accelerometer_m_s2[0]",
          "accelerometer_m_s2[1]", "accelerometer_m_s2[2]", "accelerometer_integral_dt", "q[0]", "q[1]",
          "q[2]", "q[3]", "lat", "lon", "alt", "latitude_deg", "longitude_deg", "altitude_msl_m", "vel_n_m_s",
          "vel_e_m_s", "vel_d_m_s", "eph", "epv", "s_variance_m_s", "fix_type", "device_id", "time_utc_usec",
          "landed", "arming_state"]


def summarise(path):
    u = ULog(path, TOPICS)
    topics = {}
    for d in u.data_list:
        per = {"count": int(len(d.data["timestamp"])), "fields": {}}
        for f in FIELDS:
            if f in d.data:
                col = d.data[f].astype("float64")
                per["fields"][f] = {"sum": float(col.sum()), "first": float(col[0]), "last": float(col[-1])}
        topics["%s/%d" % (d.name, d.multi_id)] = per
    params = u.initial_parameters
    return {"file": path, "topics": topics, "n_params": len(params),
            "param_sum": float(sum(float(v) for v in params.values()))}


def main():
    print(json.dumps([summarise(p) for p in sys.argv[1:]], sort_keys=True))


if __name__ == "__main__":
    main()
