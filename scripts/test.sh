#!/usr/bin/env bash
# The project's test command (README, "Tests"; CONTRIBUTING.md). CI runs exactly this through .ci/run.
#
#   1. formatting and clippy (warnings are errors; clippy runs inside the test build);
#   2. every test of the workspace on the CPU backends (flex, ndarray);
#   3. within step 2, the GPU code path (`trainer/wgpu`) on a software Vulkan adapter (Mesa
#      lavapipe, Debian package `mesa-vulkan-drivers`);
#   4. with GAA_CUDA_CHECK=1 (or GAA_FULL=1), a type check, with clippy's lints, of the CUDA
#      backend (`trainer/cuda`), which cannot be built here (docs/devices.md, "CUDA").
#
# GAA_SKIP_WGPU=1 leaves the GPU backend out of the build (and its tests out of the run).
# The long suites are opt-in, so that a cold run on a new 2-core machine stays under an hour:
#   GAA_CUDA_CHECK=1      step 4: 6-12 min cold on 2 cores, because Burn's crates are checked
#                         again with the CUDA feature set;
#   GAA_WGPU_ALL_ROWS=1   every Table 5 row on wgpu instead of Ours and one drawn row (about
#                         5 min more with lavapipe's shader cache cold);
#   GAA_FULL=1            both.
# The build includes the OOD reader (`data/ood`), which needs `libhdf5-dev` and `pkg-config`.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

if [ "${GAA_FULL:-0}" = 1 ]; then
  export GAA_CUDA_CHECK=1 GAA_WGPU_ALL_ROWS=1
fi

step "cargo fmt --check"
cargo fmt --all -- --check

# One feature set for every build, so Burn is compiled once (a second feature set would rebuild
# the whole Burn stack, ~20 min cold on 2 cores):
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

# Clippy lints our crates while they are compiled for the tests: clippy-driver as the workspace
# wrapper, with the arguments `cargo clippy -- -D warnings` would give it (what `cargo clippy`
# itself does, but in a build instead of a check). The dependencies are then compiled once, for
# the tests, instead of a second time in check mode for clippy (~8 min of a cold run on 2 cores).
clippy_driver=$(rustup which clippy-driver 2>/dev/null || command -v clippy-driver)
export RUSTC_WORKSPACE_WRAPPER="$clippy_driver"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"

step "build every target with clippy's lints (workspace, all targets, -D warnings; features: ${features[*]:-none})"
cargo test --workspace --all-targets --no-run "${feature_args[@]}"

step "every test of the workspace (flex, ndarray, and wgpu on lavapipe unless GAA_SKIP_WGPU=1)"
# cargo-nextest runs each test in its own process, two at a time across all the test binaries:
# the wgpu tests, which lavapipe runs mostly on one core (and slower still when two of them
# share one device inside one process), overlap with the CPU tests instead of running after
# them. Without nextest, plain `cargo test` runs the same tests one binary after another.
if cargo nextest --version >/dev/null 2>&1 && [ "${GAA_NO_NEXTEST:-0}" != 1 ]; then
  cargo nextest run --workspace "${feature_args[@]}" --no-fail-fast
  cargo test --workspace --doc "${feature_args[@]}"
else
  cargo test --workspace "${feature_args[@]}"
fi

if [ "${GAA_SKIP_PYTHON:-0}" != 1 ]; then
  step "the Python module (gaa_tso, built above with the workspace) under pytest"
  target=${CARGO_TARGET_DIR:-target}
  venv="$target/python-venv"
  if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
  fi
  # tensorboard: its reader checks gaa-train --tensorboard's event files (test_tensorboard.py).
  "$venv/bin/pip" install -q --disable-pip-version-check numpy pytest tensorboard
  # The test build above compiles the module's crate only as its unit-test harness: build the
  # library itself (the cdylib Python imports). `--all-targets` keeps the dev-dependencies in
  # the feature resolution, so Burn's crates resolve to the test build's features and only the
  # cdylib is new (`--lib` alone resolves them differently and rebuilds the whole Burn stack).
  cargo build --workspace --all-targets "${feature_args[@]}"
  module=$(mktemp -d)
  cp "$target/debug/libgaa_tso.so" "$module/gaa_tso.abi3.so"
  GAA_BIN_DIR="$target/debug" PYTHONPATH="$module" "$venv/bin/python" -m pytest -q python/tests
  rm -rf "$module"
fi

if [ "${GAA_WHEEL_CHECK:-0}" = 1 ]; then
  step "pip install ./python (maturin builds the release wheel) and the Python tests against it"
  target=${CARGO_TARGET_DIR:-target}
  wheel_venv=$(mktemp -d)/venv
  python3 -m venv "$wheel_venv"
  "$wheel_venv/bin/pip" install -q --disable-pip-version-check ./python numpy pytest tensorboard
  # No PYTHONPATH: the tests import the installed wheel.
  GAA_BIN_DIR="$target/debug" "$wheel_venv/bin/python" -m pytest -q python/tests
  rm -rf "$(dirname "$wheel_venv")"
fi

if [ "${GAA_CUDA_CHECK:-0}" = 1 ] && [ "${GAA_SKIP_CUDA_CHECK:-0}" != 1 ]; then
  step "cargo check of the CUDA backend (features: trainer/cuda; type check and clippy only, no build)"
  # Burn 0.22.1's CUDA stack needs a prebuilt LLVM, which two build scripts (tracel-llvm-bundler's
  # and cubecl-llvm's) download and compile against; that download fails on a machine that reaches
  # the package registries only. Both skip their native setup when DOCS_RS is set (as they do on
  # docs.rs). A check generates no code and links nothing, so it needs no LLVM: with DOCS_RS set it
  # type-checks our CUDA code (trainer::device, model::recompute) against Burn's CUDA backend.
  # DOCS_RS is read by no other build script of this build; it is set for this command only.
  DOCS_RS=1 cargo check --workspace --all-targets --features trainer/cuda
fi
