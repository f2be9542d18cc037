#!/usr/bin/env bash
# The project's test command (README, "Tests"). CI runs exactly this through .ci/run.
#
#   1. formatting and clippy (warnings are errors);
#   2. every test of the workspace on the CPU backends (flex, ndarray);
#   3. the GPU code path: the backend test built with `--features wgpu`, run on a software
#      Vulkan adapter (Mesa lavapipe, Debian package `mesa-vulkan-drivers`).
#
# GAA_SKIP_WGPU=1 skips step 3 (it adds a ~15 min cold build on 2 cores).
# Steps 1–2 build the OOD reader (`data/ood`), which needs `libhdf5-dev` and `pkg-config`.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "cargo fmt --check"
cargo fmt --all -- --check

# The OOD reader needs the HDF5 C library (libhdf5-dev); GAA_SKIP_OOD=1 leaves it out.
features=(--features data/ood)
if [ "${GAA_SKIP_OOD:-0}" = 1 ]; then features=(); fi

step "cargo clippy (workspace, all targets, -D warnings)"
cargo clippy --workspace --all-targets "${features[@]}" -- -D warnings

step "cargo test --workspace (flex + ndarray)"
cargo test --workspace "${features[@]}"

if [ "${GAA_SKIP_WGPU:-0}" = 1 ]; then
  step "wgpu backend test skipped (GAA_SKIP_WGPU=1)"
  exit 0
fi

step "wgpu backend test on Mesa lavapipe"
icd=${VK_DRIVER_FILES:-/usr/share/vulkan/icd.d/lvp_icd.x86_64.json}
if [ ! -f "$icd" ]; then
  echo "error: no lavapipe Vulkan driver at $icd." >&2
  echo "       Install it with: apt-get install -y mesa-vulkan-drivers (or set GAA_SKIP_WGPU=1)." >&2
  exit 1
fi
export VK_DRIVER_FILES="$icd"
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
# Autotuning only slows a correctness test down.
export CUBECL_AUTOTUNE_LEVEL=${CUBECL_AUTOTUNE_LEVEL:-minimal}
cargo test -p trainer --features wgpu --test backends
