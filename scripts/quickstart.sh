#!/usr/bin/env bash
# The quickstart: train GAA-TSO on synthetic scenes (no dataset needed), score it and the raw
# depth on the synthetic test scenes, and complete one frame (alone, and with the sensor's depth
# kept where it agrees with the completion: --keep-raw 0.2). About 5 minutes on a 2-core CPU after
# the build (the first release build takes about 12). Outputs go to runs/quickstart/.
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${RUN:-runs/quickstart}
DEVICE=${DEVICE:-flex}
cargo build --release -p trainer --bins
BIN=target/release
if [ -e "$RUN/checkpoints/last.json" ]; then
  "$BIN/gaa-train" --config configs/quickstart.toml --device "$DEVICE" --out "$RUN" --resume
else
  "$BIN/gaa-train" --config configs/quickstart.toml --device "$DEVICE" --out "$RUN"
fi
echo; echo "== raw sensor depth (the baseline) =="
"$BIN/gaa-eval" --config configs/quickstart.toml --baseline raw --panels 0 --overwrite --out "$RUN/eval_raw"
echo; echo "== GAA-TSO =="
"$BIN/gaa-eval" --checkpoint "$RUN" --device "$DEVICE" --panels 4 --overwrite --out "$RUN/eval"
# One frame through gaa-infer, as a robot would send it.
"$BIN/gaa-synth" --out "$RUN/frames" --scenes 1 --seed 99 --width 320 --height 240 >/dev/null
F="$RUN/frames/scene1/0"
"$BIN/gaa-infer" --checkpoint "$RUN" --device "$DEVICE" --rgb "$F/rgb1.png" --depth "$F/depth1.png" \
  --intrinsics "$RUN/frames/camera_intrinsics/1-camIntrinsics-D435.npy" --overwrite --out "$RUN/infer"
"$BIN/gaa-infer" --checkpoint "$RUN" --device "$DEVICE" --rgb "$F/rgb1.png" --depth "$F/depth1.png" \
  --intrinsics "$RUN/frames/camera_intrinsics/1-camIntrinsics-D435.npy" --keep-raw 0.2 --quiet --overwrite \
  --out "$RUN/infer_keep_raw"
echo
echo "pictures: $RUN/eval/panels/  $RUN/eval/report.html  $RUN/infer/rgb1_panel.png"
echo "          $RUN/infer_keep_raw/rgb1_panel.png  $RUN/loss_curve.png"
