#!/usr/bin/env python3
"""Measures how often `vrwcal replay` refuses good simulated flights and catches each real effect.

For every case and seed: sitl/make_tlog.py writes a flight (GPS 10 Hz, sigma 0.05 m / 0.03 m/s,
true S_v 6e-4 m^2/s^3, IMU 100 Hz unless the case says otherwise, 5 min), `vrwcal replay --json`
judges it (manoeuvres of 1.5 m/s^2 with a multirotor's thrust attitude, 15 s on the ground at
each end), and the script counts verdict.ok and whether a recommendation was made. A good flight
refused is a false refusal; an effect flight accepted is a miss. Prints one line per case and the
reasons of every false refusal and miss.

    python3 sitl/diag_rates.py --seeds 20 --vrwcal target/release/vrwcal
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

BASE = ["--duration-s", "300", "--feedback-rate-hz", "10", "--pos-std", "0.05", "--vel-std", "0.03",
        "--s-v", "6e-4", "6e-4", "6e-4", "--mavlink2", "--manoeuvre", "sines", "--accel-amp-mps2", "1.5",
        "--attitude-model", "thrust", "--ground-s", "15"]
CASES = {
    "good": [],
    "latency 0.12 s": ["--gps-latency-s", "0.12"],
    "GM vel 0.08 m/s tau 1 s": ["--gps-vel-gm-sigma", "0.08", "--gps-vel-gm-tau", "1.0"],
    "claims half": ["--acc-claim-factor", "0.5"],
    "attitude 0.3 deg": ["--attitude-error-deg", "0.3"],
    "20 Hz LP IMU at 25 Hz": ["--imu-filter-hz", "20", "--imu-rate-hz", "25"],
}

# What each kind of reason says (a phrase of the verdict's sentences).
KINDS = {
    "nis": "do not match their predicted variance:",
    "whiteness": "are not white",
    "held_out": "held-out innovations",
    "noise_floor": "high-band noise floor",
    "imu_sampling": "low-pass filter",
    "clock": "clocks disagree",
    "uncertain": "too uncertain",
    "clamped": "needed clamping",
    "no_estimate": "no estimate",
}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=100)
    p.add_argument("--vrwcal", default="target/release/vrwcal")
    p.add_argument("--cases", nargs="*", default=list(CASES))
    a = p.parse_args()
    here = os.path.dirname(os.path.abspath(__file__))
    with tempfile.TemporaryDirectory() as tmp:
        for case in a.cases:
            refused, recommended, failures, caught_by, ratios = 0, 0, [], {}, []
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                tlog = os.path.join(tmp, "f.tlog")
                truth = os.path.join(tmp, "f.json")
                args = BASE + CASES[case]
                if "--imu-rate-hz" not in args:
                    args = args + ["--imu-rate-hz", "100"]
                subprocess.run([sys.executable, os.path.join(here, "make_tlog.py"), "--out", tlog,
                                "--truth-out", truth, "--seed", str(seed)] + args, check=True,
                               stdout=subprocess.DEVNULL)
                out = subprocess.run([a.vrwcal, "replay", tlog, "--json"], capture_output=True, text=True)
                if out.returncode != 0:
                    refused += 1
                    failures.append((seed, [out.stderr.strip()[-300:]]))
                    continue
                s = json.loads(out.stdout)
                ok = s["verdict"]["ok"]
                ratios.append(max(s["s_v"].values()) / 6e-4)
                for kind in {k for r in s["verdict"]["reasons"] for k in KINDS if KINDS[k] in r}:
                    caught_by[kind] = caught_by.get(kind, 0) + 1
                recommended += s["recommendation"] is not None
                if not ok:
                    refused += 1
                if ok == (case != "good"):
                    failures.append((seed, s["verdict"]["reasons"], s["s_v"]))
            rate = refused / a.seeds
            ratios.sort()
            print(f"{case:26s} refused {refused}/{a.seeds} ({100 * rate:.0f} %), recommended {recommended}, "
                  f"median max-axis S_v/truth {ratios[len(ratios) // 2]:.2f}, refused by {caught_by}", flush=True)
            for f in failures:
                print("   ", json.dumps(f)[:1500], flush=True)


if __name__ == "__main__":
    main()
