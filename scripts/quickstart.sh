#!/usr/bin/env bash
# The quickstart: train GAA-TSO on synthetic scenes (no dataset needed), score it and the raw
# depth on the synthetic test scenes, and complete one frame (alone; with the sensor's depth kept
# where it agrees with the completion, --keep-raw 0.2; and kept outside the objects' mask,
# --keep-raw-outside), scoring each against the frame's ground truth. About 5 minutes on a 2-core
# CPU after the build (the first release build takes about 11). Outputs go to runs/quickstart/.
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
# One frame through gaa-infer, as a robot would send it: 384×256, the training scenes' aspect
# ratio (3:2) at four times their size (the network runs at 96×64 and its output is upsampled).
"$BIN/gaa-synth" --out "$RUN/frames" --scenes 1 --seed 99 --width 384 --height 256 >/dev/null
F="$RUN/frames/scene1/0"
K="$RUN/frames/camera_intrinsics/1-camIntrinsics-D435.npy"
infer() { # OUT [gaa-infer flags]: complete the frame, and file the depth under its sample id
  local out=$1; shift
  "$BIN/gaa-infer" --checkpoint "$RUN" --device "$DEVICE" --rgb "$F/rgb1.png" --depth "$F/depth1.png" \
    --intrinsics "$K" --quiet --overwrite --out "$RUN/$out" "$@"
  mkdir -p "$RUN/frame_predictions/$out/transcg/scene1/0"
  cp "$RUN/$out/rgb1_depth.npy" "$RUN/frame_predictions/$out/transcg/scene1/0/d435.npy"
}
infer infer                                                      # the completion alone
infer infer_keep_raw --keep-raw 0.2                              # sensor depth kept where it agrees
infer infer_keep_raw_outside --keep-raw-outside "$F/depth1-gt-mask.png" # ... or outside the objects
# Score the frame at its own resolution against its ground truth.
printf '[data]\npreprocess = { width = 384, height = 256 }\n[[data.test]]\nkind = "trans_cg"\nroot = "%s"\nsplit = "test"\n' \
  "$(cd "$RUN/frames" && pwd)" >"$RUN/frame.toml"
for what in raw infer infer_keep_raw infer_keep_raw_outside; do
  echo; echo "== the 384×256 frame: $what =="
  if [ "$what" = raw ]; then src=(--baseline raw); else src=(--predictions "$RUN/frame_predictions/$what"); fi
  "$BIN/gaa-eval" --config "$RUN/frame.toml" "${src[@]}" --panels 0 --quiet --overwrite --out "$RUN/frame_eval/$what"
done
echo
echo "pictures: $RUN/eval/panels/  $RUN/eval/report.html  $RUN/infer/rgb1_panel.png"
echo "          $RUN/infer_keep_raw/rgb1_panel.png  $RUN/infer_keep_raw_outside/rgb1_panel.png"
echo "          $RUN/loss_curve.png"
