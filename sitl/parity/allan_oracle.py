#!/usr/bin/env python3
"""Writes the Allan-deviation oracle of tests/allan.rs: a small accelerometer-like series and the
overlapping Allan deviation that the allantools package (an independent implementation) gives.

Series: 4096 samples at 100 Hz of 9.80665 m/s^2 + white noise of two-sided PSD 2e-3 m^2/s^3
(per-sample std sqrt(S_v * rate)) + a slow rate random walk (steps of 1e-4 m/s^2), numpy seed 11.
Output: tests/fixtures/allan/series.txt (one sample a line, 17 significant digits) and
tests/fixtures/allan/allantools_oadev.json (factors m, taus, adev).
Usage: allan_oracle.py [OUT_DIR]
"""

import json
import os
import sys

import allantools
import numpy as np


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "fixtures", "allan")
    rate, s_v, n = 100.0, 2e-3, 4096
    rng = np.random.default_rng(11)
    y = 9.80665 + rng.standard_normal(n) * np.sqrt(s_v * rate) + np.cumsum(rng.standard_normal(n) * 1e-4)
    with open(os.path.join(out, "series.txt"), "w") as f:
        for v in y:
            f.write("%.17g\n" % v)
    factors = [2 ** k for k in range(0, 11) if 4 * 2 ** k <= n]
    taus, adev, _err, _ns = allantools.oadev(y, rate=rate, data_type="freq", taus=np.array(factors) / rate)
    with open(os.path.join(out, "allantools_oadev.json"), "w") as f:
        json.dump({"rate_hz": rate, "s_v": s_v, "allantools": allantools.__version__,
                   "m": [int(round(t * rate)) for t in taus], "tau_s": [float(t) for t in taus],
                   "adev": [float(a) for a in adev]}, f, indent=1)


if __name__ == "__main__":
    main()
