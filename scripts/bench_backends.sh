#!/usr/bin/env bash
# `dgsg run` of a scenario's mapping session on both backends, at the scenario's committed resolution and at
# 640×480, one after the other in the same invocation (so the figures share a machine and its load). Prints
# one table row per run (docs/BENCHMARKS.md, "Mapping on both backends"): the mapping session's metrics, the
# engine's time (run.json timings.total_seconds) and the Optimize and Associate stages' mean ms per frame.
#
#   scripts/bench_backends.sh [SCENARIO_TOML] [MAX_FRAMES] [OUT_DIR]
#
# SCENARIO_TOML defaults to scenarios/living_room.toml, MAX_FRAMES to 20 (0: the whole session; on lavapipe
# a 640×480 frame takes over ten seconds), OUT_DIR to a temporary folder. BACKENDS="cpu gpu" and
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
echo "| size | backend | frames | recon.psnr (dB) | recon.ssim | semseg.miou | Gaussians | instances | graph nodes | s | Optimize ms | Associate ms |"
echo "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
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
        "$dgsg" run "$sequence" --config "$config" --out "$run" --quiet --backend "$backend" > /dev/null
        python3 - "$run" "$size" "$backend" <<'EOF'
import json, sys
run, size, backend = sys.argv[1:]
info = json.load(open(f"{run}/run.json"))
metrics = json.load(open(f"{run}/metrics.json"))  # flat: "recon.psnr" and the like
timings = info["timings"]
stage_ms = {s["stage"]: s["mean_ms"] for s in timings["stages"]}
def get(key, fmt):
    value = metrics.get(key)
    return fmt.format(value) if isinstance(value, (int, float)) else ""
print(f"| {size} | {backend}: {info.get('renderer', '')} | {info['frames']} | {get('recon.psnr', '{:.3f}')} | "
      f"{get('recon.ssim', '{:.5f}')} | {get('semseg.miou', '{:.5f}')} | {get('map.gaussians', '{:.0f}')} | "
      f"{get('instances.count', '{:.0f}')} | {get('graph.nodes', '{:.0f}')} | {timings['total_seconds']:.0f} | "
      f"{stage_ms.get('optimize', 0):.0f} | {stage_ms.get('associate', 0):.0f} |")
EOF
    done
done
echo "runs in $out"
