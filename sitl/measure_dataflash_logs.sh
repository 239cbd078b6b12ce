#!/usr/bin/env bash
# Measures vrwcal on real ArduCopter 3.1.3 DataFlash logs that may not be committed (no licence):
# github:joeydouglas/dataflash_logs. Reproduces the figures in docs/onboard-logs-and-at-rest.md ("Onboard logs", measured).
#
#   git clone --bare https://github.com/joeydouglas/dataflash_logs /tmp/dataflash_logs.git
#   sitl/measure_dataflash_logs.sh /tmp/dataflash_logs.git [OUT_DIR]
#
# Extracts the .bin files into OUT_DIR (default /tmp/vrwcal-dataflash-logs), runs
# `vrwcal replay FILE --json --out OUT_DIR/figures` on each and prints, per log: time in air, IMU
# samples used, S_v ± σ per axis, the parameter (and whether it had to be clamped), the
# recommendation, the verdict's reasons (kinds) and the at-rest figure or why there is none.
set -euo pipefail
git_dir=${1:?usage: $0 GIT_DIR [OUT_DIR]}
out=${2:-/tmp/vrwcal-dataflash-logs}
repo=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out/figures"
cargo build --release --manifest-path "$repo/Cargo.toml" --quiet
git --git-dir="$git_dir" ls-tree --name-only HEAD | grep '\.bin$' | while read -r name; do
    git --git-dir="$git_dir" show "HEAD:$name" > "$out/$name"
    "$repo/target/release/vrwcal" replay "$out/$name" --json --out "$out/figures" \
        > "$out/${name%.bin}.json" 2> "$out/${name%.bin}.err" || echo "$name: replay failed, see $out/${name%.bin}.err"
done
python3 - "$out" <<'PY'
import glob, json, re, sys
for path in sorted(glob.glob(sys.argv[1] + "/*.json")):
    try:
        s = json.load(open(path))
    except ValueError:
        continue
    p, r = s["params"], s["recommendation"]
    print(f"== {path}: {s.get('vehicle')}, {s['time_in_air_s']:.0f} s in air, {s['imu_samples']} IMU samples used")
    print("   S_v " + ", ".join(f"{k} {v:.2e}±{(s['s_v_std'][k] or 0):.1e}" for k, v in s["s_v"].items()))
    if p:
        print(f"   {p['name']} {p['unclamped']:.3f} (clamped: {p['clamped']}); recommendation: {r and r['value']}")
    kinds = sorted({re.sub(r"[-+]?\d[\d.e+-]*", "#", x.split(":")[0]) for x in s["verdict"]["reasons"]})
    print(f"   verdict ok={s['verdict']['ok']}, {len(s['verdict']['reasons'])} reasons: " + "; ".join(kinds))
    a = s["at_rest"]
    print("   at rest: " + (f"{a['duration_s']:.0f} s, S_v {a['s_v']}, {a['density_ug_per_rthz']} ug/rtHz, Allan VRW {a['allan_vrw']}"
                           if a else f"none ({s['at_rest_reason']})"))
PY
