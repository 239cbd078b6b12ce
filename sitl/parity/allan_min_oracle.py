#!/usr/bin/env python3
"""The overlapping Allan deviation and its minimum by allantools (an independent implementation),
for tests/imu_noise.rs: the bias-instability floor is read at the curve's minimum.

Usage: allan_min_oracle.py SERIES_FILE RATE_HZ M1,M2,...
SERIES_FILE: one sample a line (a rate: m/s^2 or rad/s). Prints JSON: tau_s, adev (at the factors
given), and the minimum (tau_s, adev) over them.
"""

import json
import sys

import allantools
import numpy as np


def main():
    path, rate, factors = sys.argv[1], float(sys.argv[2]), [int(m) for m in sys.argv[3].split(",")]
    y = np.loadtxt(path)
    taus, adev, _err, _ns = allantools.oadev(y, rate=rate, data_type="freq", taus=np.array(factors) / rate)
    i = int(np.argmin(adev))
    json.dump({"allantools": allantools.__version__, "tau_s": [float(t) for t in taus],
               "adev": [float(a) for a in adev], "min_tau_s": float(taus[i]), "min_adev": float(adev[i])},
              sys.stdout)


if __name__ == "__main__":
    main()
