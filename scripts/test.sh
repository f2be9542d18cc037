#!/usr/bin/env bash
# The project's test command (README, "Tests"). CI runs exactly this through .ci/run.
#
#   1. formatting and clippy (warnings are errors);
#   2. every test of the workspace on the CPU backends (flex, ndarray);
#   3. within step 2, the GPU code path (`trainer/wgpu`) on a software Vulkan adapter (Mesa
#      lavapipe, Debian package `mesa-vulkan-drivers`).
#
# GAA_SKIP_WGPU=1 leaves the GPU backend out of the build (and its tests out of the run).
# The build includes the OOD reader (`data/ood`), which needs `libhdf5-dev` and `pkg-config`.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "cargo fmt --check"
cargo fmt --all -- --check

# One feature set for clippy and every test build, so Burn is compiled once for the tests (a
# second feature set would rebuild the whole Burn stack, ~20 min cold on 2 cores):
#   data/ood     the OOD reader; needs the HDF5 C library (libhdf5-dev). GAA_SKIP_OOD=1 drops it.
#   trainer/wgpu the GPU backend; its tests run on Mesa lavapipe. GAA_SKIP_WGPU=1 drops it.
features=()
if [ "${GAA_SKIP_OOD:-0}" != 1 ]; then features+=(data/ood); fi
if [ "${GAA_SKIP_WGPU:-0}" != 1 ]; then features+=(trainer/wgpu); fi
feature_args=()
if [ ${#features[@]} -gt 0 ]; then feature_args=(--features "$(IFS=,; echo "${features[*]}")"); fi

if [ "${GAA_SKIP_WGPU:-0}" != 1 ]; then
  # The wgpu tests run on a software Vulkan adapter: without one wgpu cannot start and they fail,
  # so the GPU path never silently goes untested where it is built.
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
fi

step "cargo clippy (workspace, all targets, -D warnings; features: ${features[*]:-none})"
cargo clippy --workspace --all-targets "${feature_args[@]}" -- -D warnings

step "cargo test --workspace (flex, ndarray, and wgpu on lavapipe unless GAA_SKIP_WGPU=1)"
cargo test --workspace "${feature_args[@]}"
