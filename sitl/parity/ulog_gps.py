#!/usr/bin/env python3
"""The GPS fixes of PX4 ULogs as pyulog reads them, as JSON, for vrwcal's real-flight tests.

For each file and each receiver (its device_id, else the sensor_gps instance): the 3-D fixes
(fix_type >= 3) per topic, the distinct fixes (a fix logged in vehicle_gps_position and in
sensor_gps counted once: the same time_utc_usec, or timestamp_sample where PX4 fills it), and the
distinct fixes logged while vehicle_land_detected says in the air. Usage: ulog_gps.py LOG.ulg ...
"""

import json
import sys

import numpy as np
from pyulog import ULog


def in_air_spans(u):
    """(start, end) boot times in µs while landed == 0."""
    d = [x for x in u.data_list if x.name == "vehicle_land_detected"]
    if not d:
        return []
    t, landed = d[0].data["timestamp"], d[0].data["landed"]
    spans, since = [], None
    for ti, li in zip(t, landed):
        if li == 0 and since is None:
            since = int(ti)
        elif li != 0 and since is not None:
            spans.append((since, int(ti)))
            since = None
    if since is not None:
        spans.append((since, int(u.last_timestamp)))
    return spans


def summarise(path):
    u = ULog(path, ["vehicle_gps_position", "sensor_gps", "vehicle_land_detected"])
    spans = in_air_spans(u)
    receivers = {}
    for d in u.data_list:
        if d.name not in ("vehicle_gps_position", "sensor_gps"):
            continue
        x = d.data
        for i in range(len(x["timestamp"])):
            if x["fix_type"][i] < 3:
                continue
            dev = int(x["device_id"][i]) if "device_id" in x and x["device_id"][i] > 0 else None
            key = "device %d" % dev if dev is not None else "instance %d" % (d.multi_id if d.name == "sensor_gps" else 0)
            r = receivers.setdefault(key, {"vehicle_gps_position": 0, "sensor_gps": 0, "fixes": {}})
            r[d.name] += 1
            ts = int(x["timestamp_sample"][i]) if "timestamp_sample" in x else 0
            fix = ("boot", ts) if ts > 0 else ("utc", int(x["time_utc_usec"][i]))
            r["fixes"].setdefault(fix, int(x["timestamp"][i]))
    out = {}
    for key, r in receivers.items():
        times = np.array(sorted(r["fixes"].values()), dtype=np.int64)
        air = sum(int(((times >= a) & (times < b)).sum()) for a, b in spans)
        out[key] = {"vehicle_gps_position": r["vehicle_gps_position"], "sensor_gps": r["sensor_gps"],
                    "distinct": len(times), "distinct_in_air": air,
                    "max_spacing_s": float(np.diff(times).max() * 1e-6) if len(times) > 1 else None}
    return {"file": path, "receivers": out,
            "in_air_s": float(sum(b - a for a, b in spans) * 1e-6)}


def main():
    print(json.dumps([summarise(p) for p in sys.argv[1:]], sort_keys=True))


if __name__ == "__main__":
    main()
