#!/usr/bin/env python3
"""The onboard EKF's GPS innovations of a PX4 ULog, summarised with pyulog (the oracle of
vrwcal's `onboard_ekf_innovations` for PX4): per component the RMS innovation over the samples
that were fused (logged non-zero) and the mean of innovation^2 / variance over the samples whose
innovation and variance (same timestamp, same instance) are both non-zero. Whole log, instance 0.

Prints JSON: {"records", "rms": {...}, "mean_nis": {...}}.
"""

import json
import sys

import numpy as np
from pyulog import ULog

FIELDS = {"vel_n": "gps_hvel[0]", "vel_e": "gps_hvel[1]", "vel_d": "gps_vvel",
          "pos_n": "gps_hpos[0]", "pos_e": "gps_hpos[1]", "pos_d": "gps_vpos"}


def main(path):
    log = ULog(path, ["estimator_innovations", "estimator_innovation_variances"])
    topics = {(d.name, d.multi_id): d.data for d in log.data_list}
    innov = topics[("estimator_innovations", 0)]
    var = topics.get(("estimator_innovation_variances", 0))
    out = {"records": int(len(innov["timestamp"])), "rms": {}, "mean_nis": {}}
    for name, field in FIELDS.items():
        v = innov[field].astype(np.float64)
        used = v != 0.0
        if used.any():
            out["rms"][name] = float(np.sqrt(np.mean(v[used] ** 2)))
        if var is not None:
            s = dict(zip(var["timestamp"].tolist(), var[field].astype(np.float64).tolist()))
            pairs = [(x, s[t]) for t, x in zip(innov["timestamp"].tolist(), v.tolist())
                     if t in s and x != 0.0 and s[t] > 0.0]
            if pairs:
                out["mean_nis"][name] = float(np.mean([x * x / sv for x, sv in pairs]))
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
