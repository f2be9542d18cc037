"""`gaa-train --tensorboard DIR` read back with TensorBoard's own reader (the `tensorboard` package's
EventAccumulator), across an interrupted and resumed run.

Run by scripts/test.sh in the Python step (GAA_BIN_DIR names the folder of the binaries); it
does not need the gaa_tso module.
"""

import csv
import os
import subprocess
from pathlib import Path

import pytest

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")

BIN = Path(os.environ.get("GAA_BIN_DIR", "target/debug"))

CONFIG = """
[data]
preprocess = { width = 48, height = 32 }
num_workers = 1

[[data.train]]
kind = "synthetic"
scenes = 4
seed = 1
scene = { width = 48, height = 32 }

[[data.test]]
kind = "synthetic"
scenes = 2
seed = 2
scene = { width = 48, height = 32 }

[model]
image = { encoder = "msgchn", width = 8 }
point = { width = 16 }

[train]
epochs = 2
batch_size = 2
num_points = 64
"""


def test_the_event_files_hold_every_step_and_epoch_across_a_resume(tmp_path):
    (tmp_path / "tb.toml").write_text(CONFIG)
    run, board = tmp_path / "run", tmp_path / "board"
    train = [str(BIN / "gaa-train"), "--device", "flex", "--quiet", "--out", str(run), "--tensorboard", str(board)]
    # Stopped after 3 of the 4 steps (2 per epoch), as on Ctrl-C, then resumed.
    first = subprocess.run(train + ["--config", str(tmp_path / "tb.toml"), "--stop-after-steps", "3"])
    assert first.returncode != 0
    subprocess.run(train + ["--resume"], check=True)
    files = sorted(p.name for p in board.iterdir())
    assert len(files) == 2 and all(".tfevents." in f for f in files), files

    acc = event_accumulator.EventAccumulator(str(board))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    for tag in ["loss/total", "loss/image", "loss/point", "train/lr", "train/samples_per_s", "epoch/loss"]:
        assert tag in tags, (tag, tags)
    assert [e.step for e in acc.Scalars("loss/total")] == [1, 2, 3, 4]
    assert [e.value for e in acc.Scalars("train/lr")] == pytest.approx([1e-3] * 4)

    # The epoch scalars are metrics.csv's, at the epochs' last steps.
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    epoch_loss = acc.Scalars("epoch/loss")
    assert [e.step for e in epoch_loss] == [2, 4]
    assert [e.value for e in epoch_loss] == pytest.approx([float(r["loss"]) for r in rows], rel=1e-6)
    rmse = [t for t in tags if t.startswith("val/") and t.endswith("/object_rmse")]
    assert rmse == ["val/synthetic/s2/object_rmse"], tags
    assert all(e.value > 0 for e in acc.Scalars(rmse[0]))
