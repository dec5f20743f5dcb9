#!/usr/bin/env bash
# `dgsg run` of a scenario's mapping session on both backends, at the scenario's committed resolution and at
# 640×480, one after the other in the same invocation (so the figures share a machine and its load). Prints
# one table row per run: wall seconds, seconds per frame, the mapping metrics and the renderer that ran.
#
#   scripts/bench_backends.sh [SCENARIO_TOML] [MAX_FRAMES] [OUT_DIR]
#
# SCENARIO_TOML defaults to scenarios/living_room.toml, MAX_FRAMES to 20 (0: the whole session; on lavapipe
# a 640×480 frame takes tens of seconds), OUT_DIR to a temporary folder. BACKENDS="cpu gpu" and
# SIZES="native 640x480" choose what runs; DGSG (default: the release build) the binary.
set -euo pipefail
cd "$(dirname "$0")/.."
scenario=${1:-scenarios/living_room.toml}
max_frames=${2:-20}
out=${3:-$(mktemp -d -t dgsg-bench-backends.XXXXXX)}
backends=${BACKENDS:-cpu gpu}
sizes=${SIZES:-native 640x480}
target=${CARGO_TARGET_DIR:-target}
dgsg=${DGSG:-$target/release/dgsg}
[[ -x $dgsg ]] || { echo "no dgsg binary at $dgsg: run cargo build --release (or set DGSG)" >&2; exit 2; }
mkdir -p "$out"

config="$out/mapping_only.toml"
printf '[source]\nsessions = ["mapping"]\nmax_frames = %s\n' "$max_frames" > "$config"

name=$(basename "$scenario" .toml)
echo "| scenario | size | backend | renderer | frames | wall s | s / frame | recon.psnr | semseg.miou | Gaussians |"
echo "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"
for size in $sizes; do
    # Each size's sequence is generated before anything is timed; the other sizes are the same room with only
    # [camera] width and height changed (the generator keeps the field of view, so the intrinsics scale).
    toml=$scenario
    if [[ $size != native ]]; then
        toml="$out/${name}_${size}.toml"
        awk -v w="${size%x*}" -v h="${size#*x}" '
            /^\[/ { in_camera = ($0 == "[camera]") }
            in_camera && /^width *=/ { print "width = " w; next }
            in_camera && /^height *=/ { print "height = " h; next }
            { print }' "$scenario" > "$toml"
    fi
    sequence="$out/${name}_${size}"
    "$dgsg" scenario generate "$toml" --out "$sequence" --quiet
    for backend in $backends; do
        run="$out/$name-$size-$backend"
        start=$(date +%s.%N)
        "$dgsg" run "$sequence" --config "$config" --out "$run" --quiet --backend "$backend" > /dev/null
        end=$(date +%s.%N)
        python3 - "$run" "$name" "$size" "$backend" "$start" "$end" <<'EOF'
import json, sys
run, name, size, backend, start, end = sys.argv[1:]
info = json.load(open(f"{run}/run.json"))
metrics = json.load(open(f"{run}/metrics.json"))
flat = {}
def walk(prefix, value):
    if isinstance(value, dict):
        for k, v in value.items():
            walk(f"{prefix}.{k}" if prefix else k, v)
    else:
        flat[prefix] = value
walk("", metrics)
frames = info["frames"]
wall = float(end) - float(start)
per_frame = f"{wall / frames:.2f}" if frames else ""
def get(key, fmt):
    value = flat.get(key)
    return fmt.format(value) if isinstance(value, (int, float)) else ""
print(f"| {name} | {size} | {backend} | {info.get('renderer', '')} | {frames} | {wall:.1f} | {per_frame} | "
      f"{get('recon.psnr', '{:.3f}')} | {get('semseg.miou', '{:.5f}')} | {get('map.gaussians', '{:.0f}')} |")
EOF
    done
done
echo "runs in $out"
