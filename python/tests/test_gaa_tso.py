"""Tests of the gaa_tso Python module against gaa-infer, and of its error handling.

Run by scripts/test.sh after the workspace build: GAA_BIN_DIR names the folder of the binaries
(gaa-train, gaa-infer), PYTHONPATH holds the built module (gaa_tso.abi3.so). A tiny model is
trained once per session on synthetic scenes (a few seconds on flex).
"""

import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

import gaa_tso

BIN = Path(os.environ.get("GAA_BIN_DIR", "target/debug"))
ROOT = Path(__file__).resolve().parents[2]

TINY = """
[data]
preprocess = { width = 64, height = 48 }
num_workers = 1

[[data.train]]
kind = "synthetic"
scenes = 4
seed = 1
scene = { width = 64, height = 48 }

[[data.test]]
kind = "synthetic"
scenes = 2
seed = 2
scene = { width = 64, height = 48 }

[model]
image = { encoder = "msgchn", width = 8 }
point = { width = 32 }

[train]
epochs = 1
batch_size = 4
num_points = 128
"""


def png(path, array):
    """Writes uint8 (H, W, 3) as 8-bit RGB or uint16 (H, W) as 16-bit grey PNG (filter 0)."""
    if array.dtype == np.uint8:
        h, w, _ = array.shape
        colour, depth, rows = 2, 8, array.reshape(h, w * 3)
    else:
        h, w = array.shape
        colour, depth, rows = 0, 16, array.astype(">u2").view(np.uint8).reshape(h, w * 2)
    raw = b"".join(b"\x00" + row.tobytes() for row in rows)

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def frame(h=96, w=128):
    """A table with a box on it, and a hole in the raw depth over the box."""
    y, x = np.mgrid[0:h, 0:w]
    depth = 600.0 + 2.0 * y
    box = (x > w // 3) & (x < 2 * w // 3) & (y > h // 3) & (y < 2 * h // 3)
    depth[box] = 520.0
    raw = depth.copy()
    raw[box & (x % 3 == 0)] = 0.0
    rgb = np.stack([(x * 2) % 256, (y * 2) % 256, np.where(box, 200, 60)], axis=-1).astype(np.uint8)
    k = np.array([[110.0, 0.0, w / 2 - 0.5], [0.0, 110.0, h / 2 - 0.5], [0.0, 0.0, 1.0]])
    return rgb, raw.astype(np.uint16), k


@pytest.fixture(scope="session")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    (tmp / "tiny.toml").write_text(TINY)
    out = tmp / "run"
    subprocess.run([str(BIN / "gaa-train"), "--config", str(tmp / "tiny.toml"), "--device", "flex", "--quiet", "--out", str(out)], check=True)
    return out


@pytest.fixture(scope="session")
def completer(run):
    return gaa_tso.Completer(str(run), device="flex")


def test_the_module_equals_gaa_infer(run, completer, tmp_path):
    rgb, depth, k = frame()
    # The cloud PMP-Net is given is drawn from (seed, frame id): gaa-infer names a frame by its
    # file stem, the module every frame `frame`, so the file is named so too.
    png(tmp_path / "frame.png", rgb)
    png(tmp_path / "frame_raw.png", depth)
    intrinsics = f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}"
    out = tmp_path / "out"
    subprocess.run([str(BIN / "gaa-infer"), "--checkpoint", str(run), "--device", "flex", "--quiet", "--rgb", str(tmp_path / "frame.png"),
                    "--depth", str(tmp_path / "frame_raw.png"), "--intrinsics", intrinsics, "--out", str(out)], check=True)
    want = np.load(out / "frame_depth.npy")
    got, conf = completer.complete(rgb, depth, k, depth_scale=0.001, confidence=True)
    assert got.dtype == np.float32 and got.shape == depth.shape
    assert conf.shape == depth.shape and 0.0 <= conf.min() and conf.max() <= 1.0
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # float32 metres give the same as uint16 millimetres.
    again = completer.complete(rgb, depth.astype(np.float32) * np.float32(0.001), k)
    np.testing.assert_allclose(again, got, rtol=1e-6, atol=1e-6)


def test_keep_raw_keeps_the_sensors_depth(completer):
    rgb, depth, k = frame()
    metres = depth.astype(np.float32) * np.float32(0.001)
    done = completer.complete(rgb, depth, k, keep_raw=10.0)
    valid = depth > 0
    np.testing.assert_allclose(done[valid], metres[valid], rtol=1e-6)
    outside = np.zeros(depth.shape, dtype=bool)
    outside[:10] = True
    kept = completer.complete(rgb, depth, k, keep_raw_outside=outside)
    np.testing.assert_allclose(kept[~outside & valid], metres[~outside & valid], rtol=1e-6)


def test_batches_and_point_clouds(completer):
    rgb, depth, k = frame()
    small = frame(48, 64)
    out = completer.complete_batch([(rgb, depth, k), small])
    assert [o.shape for o in out] == [depth.shape, small[1].shape]
    np.testing.assert_allclose(out[0], completer.complete(rgb, depth, k), rtol=1e-5, atol=1e-6)
    cloud = completer.point_cloud(out[0], k)
    assert cloud.dtype == np.float32 and cloud.shape == (int((out[0] > 0).sum()), 3)
    assert completer.input_size == (64, 48)
    assert "flex" in completer.device


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda r, d, k: (r.astype(np.float64), d, k), "rgb must be uint8"),
        (lambda r, d, k: (r[..., :2], d, k), "rgb must have shape"),
        (lambda r, d, k: ([[1, 2, 3]], d, k), "rgb must be a NumPy array"),
        (lambda r, d, k: (r, d[:-1], k), "depth must have the RGB frame's shape"),
        (lambda r, d, k: (r, d.astype(np.int32), k), "depth must be uint16"),
        (lambda r, d, k: (r, d, k[:2]), "K must be a 3×3"),
        (lambda r, d, k: (r, d, k + np.eye(3) * 0 + np.array([[0, 1.0, 0], [0, 0, 0], [0, 0, 0]])), "K must be [[fx"),
        (lambda r, d, k: (r, d, k * np.array([[4.0, 1, 4.0], [1, 4.0, 4.0], [1, 1, 1]])), "intrinsics"),
    ],
)
def test_bad_input_raises_value_error(completer, change, message):
    rgb, depth, k = change(*frame())
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        completer.complete(rgb, depth, k)


def test_bad_options_and_files(run, completer):
    rgb, depth, k = frame()
    with pytest.raises(ValueError, match="keep_raw"):
        completer.complete(rgb, depth, k, keep_raw=-1.0)
    with pytest.raises(ValueError, match="depth_scale"):
        completer.complete(rgb, depth, k, depth_scale=0.0)
    with pytest.raises(OSError, match="neither a checkpoint folder"):
        gaa_tso.Completer(str(run / "missing"), device="flex")
    with pytest.raises(ValueError, match="unknown device"):
        gaa_tso.Completer(str(run), device="tpu")


def test_the_realsense_example_runs_on_a_folder(run, tmp_path):
    rgb, depth, k = frame()
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        np.save(frames / f"{i:04d}_rgb.npy", rgb)
        np.save(frames / f"{i:04d}_depth.npy", depth)
    np.save(frames / "K.npy", k)
    out = tmp_path / "clouds"
    example = ROOT / "examples/python/realsense_loop.py"
    subprocess.run([sys.executable, str(example), "--checkpoint", str(run), "--device", "flex", "--folder", str(frames), "--out", str(out)], check=True)
    written = sorted(p.name for p in out.iterdir())
    assert written == ["0000.ply", "0001.ply"], written
    header = (out / "0000.ply").read_bytes().split(b"end_header\n")[0].decode()
    assert "element vertex" in header and "property float x" in header
