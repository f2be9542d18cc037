#!/usr/bin/env bash
# Our training step against PyTorch's at the synthetic benchmark's size, in one window
# (docs/performance.md, "Every row at the benchmark's size, and against PyTorch").
#
#   scripts/bench_peer.sh [ROUNDS] [ROWS]   (default 2 rounds, every row; PYTHON=... picks the interpreter)
#
# ROWS (e.g. `baseline`, or `baseline,plus_3d,ours`) times only those rows of ours; with
# `baseline` alone PyTorch runs without --fused, so a round takes about half a minute and many
# short rounds can be alternated, the fairest reading of the Baseline against MSG-CHN.
#
# Each round runs PyTorch's MSG-CHN and its estimate of the fused rows (scripts/bench_pytorch.py
# --fused, 2 threads) and then every row of our benchmark (`cargo bench -p trainer --bench throughput -- --backends flex --parts rows`,
# the bench profile: release optimisations, as the binaries users build), so the ratios are
# read within a round. The VM's speed drifts by ±15–40% between windows: compare rounds, not
# runs on different days. Logs go to target/bench-peer/.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-2}
rows=${2:-}
fused=--fused
rows_flag=()
if [ -n "$rows" ]; then
    rows_flag=(--rows "$rows")
    [ "$rows" = baseline ] && fused=
fi
python=${PYTHON:-python3}
if ! "$python" -c 'import torch, safetensors' 2>/dev/null; then
    echo "bench_peer: $python cannot import torch and safetensors (pip install torch safetensors; set PYTHON=...)" >&2
    exit 2
fi
out=target/bench-peer
mkdir -p "$out"
echo "building the throughput bench (bench profile)…"
cargo bench -p trainer --bench throughput --no-run
for r in $(seq 1 "$rounds"); do
    echo "== round $r of $rounds: PyTorch"
    "$python" scripts/bench_pytorch.py --threads 2 --steps 10 $fused --json "$out/pytorch-$r.json" | tee "$out/pytorch-$r.log"
    echo "== round $r of $rounds: ours"
    cargo bench -p trainer --bench throughput -- --backends flex --parts rows "${rows_flag[@]}" | tee "$out/ours-$r.log"
done
echo "logs in $out/"
