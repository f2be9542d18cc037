"""Complete RGB-D frames with a trained GAA-TSO model and write each completed point cloud.

Frames come from an Intel RealSense camera through pyrealsense2 when it is installed and no
--folder is given, or from a folder of NumPy files otherwise:

    NAME_rgb.npy    uint8 (H, W, 3)
    NAME_depth.npy  uint16 (H, W), in units of --depth-scale metres (0.001: millimetres)
    K.npy           the 3×3 camera matrix at that resolution

Each frame's cloud is written as OUT/NAME.ply (binary, camera frame, metres, with colours):
what a grasp planner reads. Example:

    python examples/python/realsense_loop.py --checkpoint runs/transcg --out clouds/
    python examples/python/realsense_loop.py --checkpoint runs/transcg --folder frames/ --out clouds/
"""

import argparse
import struct
from pathlib import Path

import numpy as np

import gaa_tso


def write_ply(path, points, colours):
    """Binary little-endian PLY: float x y z, uchar red green blue."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rows = np.empty(len(points), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    rows["xyz"], rows["rgb"] = points, colours
    tmp = path.with_suffix(".ply.partial")
    tmp.write_bytes(header.encode() + rows.tobytes())
    tmp.replace(path)


def folder_frames(folder):
    k = np.load(folder / "K.npy")
    for rgb_path in sorted(folder.glob("*_rgb.npy")):
        name = rgb_path.name[: -len("_rgb.npy")]
        yield name, np.load(rgb_path), np.load(folder / f"{name}_depth.npy"), k


def realsense_frames(count):
    import pyrealsense2 as rs

    pipeline = rs.pipeline()
    config = rs.config()
    config.enable_stream(rs.stream.depth, 640, 480, rs.format.z16, 30)
    config.enable_stream(rs.stream.color, 640, 480, rs.format.rgb8, 30)
    profile = pipeline.start(config)
    align = rs.align(rs.stream.color)
    intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
    k = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1]])
    try:
        for i in range(count):
            frames = align.process(pipeline.wait_for_frames())
            rgb = np.asanyarray(frames.get_color_frame().get_data())
            depth = np.asanyarray(frames.get_depth_frame().get_data())
            yield f"{i:06d}", rgb, depth, k
    finally:
        pipeline.stop()


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a run folder, a checkpoint folder or an exported .safetensors")
    p.add_argument("--device", default="auto")
    p.add_argument("--folder", type=Path, help="read frames from this folder instead of a RealSense camera")
    p.add_argument("--frames", type=int, default=100, help="frames to take from the camera")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per unit of the raw depth")
    p.add_argument("--keep-raw", type=float, default=None, help="keep the sensor's depth within this many metres")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()

    completer = gaa_tso.Completer(a.checkpoint, device=a.device)
    print(completer)
    a.out.mkdir(parents=True, exist_ok=True)
    frames = folder_frames(a.folder) if a.folder else realsense_frames(a.frames)
    for name, rgb, depth, k in frames:
        completed = completer.complete(rgb, depth, k, depth_scale=a.depth_scale, keep_raw=a.keep_raw)
        points = completer.point_cloud(completed, k)
        colours = rgb.reshape(-1, 3)[(completed > 0).reshape(-1)]
        write_ply(a.out / f"{name}.ply", points, colours)
        print(f"{name}: {len(points)} points")


if __name__ == "__main__":
    main()
