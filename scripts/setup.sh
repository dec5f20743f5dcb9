#!/usr/bin/env bash
# Installs what dgsg's tests and tools need beyond cargo, idempotently:
#   - a Python virtual environment with the Rerun CLI (rerun-sdk), the ONNX Runtime library (onnxruntime),
#     the onnx package (scripts/make_test_models.py writes the tests' tiny models with it) and plyfile (the
#     map tests read and write 3DGS PLY files with it, as other tools do), and ftfy and regex, which open_clip's
#     tokenizer imports;
#   - CLIP's BPE vocabulary and open_clip's tokenizer.py, extracted from the open_clip_torch wheel into
#     $DGSG_TOOLS/clip/ (tests/clip_tokenizer.rs compares dgsg's tokenizer with it through
#     scripts/clip_reference_tokens.py);
#   - Mesa's lavapipe Vulkan driver, for the GPU backend's tests on machines without a GPU (root only).
# Prints nothing to do when everything is present. Writes $DGSG_TOOLS/env.sh, which scripts/test.sh sources.
set -euo pipefail

RERUN_VERSION=0.36.3
ORT_VERSION=1.31.1
ONNX_VERSION=1.23.2
PLYFILE_VERSION=1.1.5
FTFY_VERSION=6.3.1
REGEX_VERSION=2026.12.10
OPEN_CLIP_VERSION=4.3.0
DGSG_TOOLS="${DGSG_TOOLS:-$HOME/.cache/dgsg/tools}"
venv="$DGSG_TOOLS/venv"

python_bin="$(command -v python3 || true)"
if [ -z "$python_bin" ]; then
  echo "setup: python3 is needed to install the Rerun CLI, ONNX Runtime and onnx (apt-get install python3 python3-venv)" >&2
  exit 1
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating $venv"
  mkdir -p "$DGSG_TOOLS"
  "$python_bin" -m venv "$venv"
fi

# Read the whole output first: `grep -q` would stop early, and pip's broken pipe would fail under pipefail.
have() {
  local shown
  shown="$("$venv/bin/python" -m pip show "$1" 2>/dev/null || true)"
  grep -qx "Version: $2" <<<"$shown"
}
missing=()
have rerun-sdk "$RERUN_VERSION" || missing+=("rerun-sdk==$RERUN_VERSION")
have onnxruntime "$ORT_VERSION" || missing+=("onnxruntime==$ORT_VERSION")
have onnx "$ONNX_VERSION" || missing+=("onnx==$ONNX_VERSION")
have plyfile "$PLYFILE_VERSION" || missing+=("plyfile==$PLYFILE_VERSION")
have ftfy "$FTFY_VERSION" || missing+=("ftfy==$FTFY_VERSION")
have regex "$REGEX_VERSION" || missing+=("regex==$REGEX_VERSION")
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${missing[@]}"
fi

ort_lib="$("$venv/bin/python" - <<'PY'
import os, onnxruntime
print(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so.1.31.1"))
PY
)"
if [ ! -f "$ort_lib" ]; then
  echo "setup: the onnxruntime wheel has no $ort_lib" >&2
  exit 1
fi

# Only two files of the wheel are needed, and installing it would pull in torch; --no-deps fetches the wheel alone.
clip_dir="$DGSG_TOOLS/clip"
if [ ! -f "$clip_dir/bpe_simple_vocab_16e6.txt.gz" ] || [ ! -f "$clip_dir/tokenizer.py" ]; then
  echo "setup: extracting CLIP's vocabulary and tokenizer from open_clip_torch==$OPEN_CLIP_VERSION"
  wheel_dir="$(mktemp -d)"
  trap 'rm -rf "$wheel_dir"' EXIT
  "$venv/bin/python" -m pip download --quiet --disable-pip-version-check --no-deps --dest "$wheel_dir" \
    "open_clip_torch==$OPEN_CLIP_VERSION"
  mkdir -p "$clip_dir"
  "$venv/bin/python" - "$wheel_dir" "$clip_dir" <<'PY'
import glob, os, sys, zipfile
wheel_dir, clip_dir = sys.argv[1:]
(wheel,) = glob.glob(os.path.join(wheel_dir, "open_clip_torch-*.whl"))
with zipfile.ZipFile(wheel) as archive:
    for name in ("bpe_simple_vocab_16e6.txt.gz", "tokenizer.py"):
        # Written under a temporary name first, so that an interrupted run is not taken for a finished one.
        target = os.path.join(clip_dir, name)
        with archive.open("open_clip/" + name) as source, open(target + ".part", "wb") as out:
            out.write(source.read())
        os.replace(target + ".part", target)
PY
  rm -rf "$wheel_dir"
  trap - EXIT
fi

# The Vulkan driver is only needed by the GPU backend's tests; install it when we can, never fail on it.
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  echo "setup: installing mesa-vulkan-drivers (lavapipe)"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null) ||
    echo "setup: could not install mesa-vulkan-drivers; GPU tests will report no adapter" >&2
fi

cat > "$DGSG_TOOLS/env.sh" <<ENV
# Written by scripts/setup.sh
export DGSG_RERUN_CLI="$venv/bin/rerun"
export ORT_DYLIB_PATH="$ort_lib"
export DGSG_PYTHON="$venv/bin/python"
export DGSG_CLIP_VOCAB="$clip_dir/bpe_simple_vocab_16e6.txt.gz"
export RERUN_ANALYTICS=false
ENV
