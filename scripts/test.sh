#!/usr/bin/env bash
# The test command: installs the tools the tests need (scripts/setup.sh), then runs every test of the
# workspace. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# shellcheck disable=SC1091
source "${DGSG_TOOLS:-$HOME/.cache/dgsg/tools}/env.sh"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/dgsg/target}"
cargo test --workspace "$@"
