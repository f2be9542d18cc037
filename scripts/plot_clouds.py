#!/usr/bin/env python3
"""Draws one scene's raw and ground-truth point clouds side by side, seen from the side.

Reads a scene of the TransCG layout (what `gaa-synth` writes): `scene{N}/0/depth1.png` (raw) and
`depth1-gt.png` (millimetres, uint16), `depth1-gt-mask.png` (object pixels) and the D435
intrinsics `camera_intrinsics/1-camIntrinsics-D435.npy`. Each cloud is back-projected (Eq. (1) of
the paper) and seen from the side, 15° above the table plane (fitted to the ground truth off the objects):
object points orange, the rest grey-blue, nearer points darker.

    cargo run --release -p trainer --bin gaa-synth -- --out /tmp/v2 --scenes 6 --style v2 \
        --width 192 --height 128 --seed 3
    python3 scripts/plot_clouds.py /tmp/v2 --scene 1 --out docs/results/synthetic_v2_clouds.png

Needs numpy and Pillow (pip).
"""

import argparse
import pathlib

import numpy as np
from PIL import Image, ImageDraw


def cloud(depth_mm, mask, k):
    v, u = np.nonzero(depth_mm > 0)
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    x = (u - k[0, 2]) * z / k[0, 0]
    y = (v - k[1, 2]) * z / k[1, 1]
    return np.stack([x, y, z], axis=1), mask[v, u] > 0


def panel(points, on_object, title, size, view):
    img = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(img)
    w, h = size
    p = points @ view.T
    (x0, y0), (x1, y1) = VIEW_BOX
    scale = min((w - 20) / (x1 - x0), (h - 40) / (y1 - y0))  # the same in x and y
    px = ((p[:, 0] - x0) * scale + (w - (x1 - x0) * scale) / 2).astype(int)
    py = ((p[:, 1] - y0) * scale + (h + 20 - (y1 - y0) * scale) / 2).astype(int)
    near = np.clip((p[:, 2] - p[:, 2].min()) / max(np.ptp(p[:, 2]), 1e-6), 0, 1)
    order = np.argsort(-p[:, 2])  # far first, near drawn over them
    for i in order:
        shade = 1.0 - 0.5 * near[i]
        colour = (230, 120, 30) if on_object[i] else (90, 110, 150)
        c = tuple(int(255 - (255 - ch) * shade) for ch in colour)
        draw.rectangle([px[i] - 1, py[i] - 1, px[i] + 1, py[i] + 1], fill=c)
    draw.text((10, 8), title, fill=(0, 0, 0))
    return img


VIEW_BOX = ((-0.3, -0.25), (0.3, 0.2))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=pathlib.Path, help="a gaa-synth output folder")
    ap.add_argument("--scene", type=int, default=1)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    a = ap.parse_args()
    k = np.load(a.root / "camera_intrinsics" / "1-camIntrinsics-D435.npy")
    d = a.root / f"scene{a.scene}" / "0"
    raw = np.array(Image.open(d / "depth1.png"))
    gt = np.array(Image.open(d / "depth1-gt.png"))
    mask = np.array(Image.open(d / "depth1-gt-mask.png"))
    pts_raw, obj_raw = cloud(raw, mask, k)
    pts_gt, obj_gt = cloud(gt, mask, k)
    # A frame on the table (a plane fitted to the ground truth off the objects): x along the
    # table to the right, y up from it, z away along it; seen from 15° above the table.
    table = pts_gt[~obj_gt]
    centre = table.mean(axis=0)
    up = np.linalg.svd(table - centre, full_matrices=False)[2][2]
    if up[1] > 0:  # towards the camera, which looks down: against the camera's y (image down)
        up = -up
    away = np.array([0.0, 0.0, 1.0]) - up * up[2]
    away /= np.linalg.norm(away)
    right = np.cross(up, away)
    t = np.deg2rad(15.0)
    screen_up = np.cos(t) * up + np.sin(t) * away
    depth = np.cos(t) * away - np.sin(t) * up
    view = np.stack([right, -screen_up, depth])
    global VIEW_BOX
    c = (pts_gt - centre) @ view.T
    c = c[np.abs(c[:, 2]) < 0.5]
    pad = 0.02
    VIEW_BOX = ((c[:, 0].min() - pad, c[:, 1].min() - pad), (c[:, 0].max() + pad, c[:, 1].max() + pad))
    size = (480, 360)
    left = panel(pts_raw - centre, obj_raw, f"raw sensor cloud ({len(pts_raw)} points)", size, view)
    right = panel(pts_gt - centre, obj_gt, f"ground-truth cloud ({len(pts_gt)} points)", size, view)
    out = Image.new("RGB", (size[0] * 2 + 10, size[1]), (255, 255, 255))
    out.paste(left, (0, 0))
    out.paste(right, (size[0] + 10, 0))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    out.save(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
