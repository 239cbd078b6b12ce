#!/usr/bin/env bash
# Reproduces docs/methods-and-accuracy.md's table of the six 20-minute make_tlog scenarios ("20 min, one effect"):
# seeds 11-16, the default `vrwcal replay` (mlx, latency estimated). Prints per scenario S_v/truth
# on x, y, z with the relative σ, the latency found and the recommended EK3_ACC_P_NSE.
#
#   sitl/readme_scenarios.sh [OUT_DIR]     (default /tmp/vrwcal-readme-scenarios)
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
out=${1:-/tmp/vrwcal-readme-scenarios}
mkdir -p "$out"
cargo build --release --manifest-path "$repo/Cargo.toml" --quiet
base=(--duration-s 1200 --imu-rate-hz 100 --attitude-rate-hz 50 --feedback-rate-hz 10 --mavlink2
      --s-v 6e-4 6e-4 6e-4 --pos-std 0.05 --vel-std 0.03 --manoeuvre sines --accel-amp-mps2 1.5
      --attitude-model thrust --ground-s 0)
names=(none latency gm claim attitude all)
effects=(""
         "--gps-latency-s 0.12"
         "--gps-vel-gm-sigma 0.08 --gps-vel-gm-tau 1"
         "--acc-claim-factor 0.5"
         "--attitude-error-deg 0.3 --attitude-error-tau-s 30"
         "--gps-latency-s 0.12 --gps-vel-gm-sigma 0.08 --gps-vel-gm-tau 1 --acc-claim-factor 0.5 --attitude-error-deg 0.3 --attitude-error-tau-s 30")
for i in "${!names[@]}"; do
    name=${names[$i]}
    # shellcheck disable=SC2086 # the effect flags are meant to split
    [ -f "$out/$name.tlog" ] || python3 "$repo/sitl/make_tlog.py" --out "$out/$name.tlog" \
        --truth-out "$out/$name.truth.json" "${base[@]}" ${effects[$i]} --seed $((11 + i)) > /dev/null
    "$repo/target/release/vrwcal" replay "$out/$name.tlog" --json > "$out/$name.json" 2> "$out/$name.err" || true
    python3 - "$out/$name.json" "$name" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
sv, sd, lat, rec = d["s_v"], d["s_v_std"], d["latency"], d["recommendation"]
ratios = " ".join(f"{sv[a] / 6e-4:.2f}" for a in "xyz")
rel = "–".join(sorted({f"{100 * sd[a] / sv[a]:.0f}" for a in "xyz"}, key=float))
print(f"{sys.argv[2]:9} {ratios} ({rel} %), {1e3 * lat['delay_s']:.0f} ± {1e3 * lat['std_s']:.0f} ms: "
      f"{'%.3f' % rec['value'] if rec else 'refused: ' + '; '.join(d['verdict']['reasons'])}")
PY
done
