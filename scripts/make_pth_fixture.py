#!/usr/bin/env python3
"""Writes the `.pth` fixtures of the reader of `model.image.pretrained`, in the zip format of
`torch.save`:

- crates/model/tests/fixtures/torchvision_stem.pth: a few tensors of a torchvision ResNet state
  dict (the stem's BatchNorm, its counter and the classifier's bias);
- crates/model/tests/fixtures/msgchn_style.pth: a training checkpoint as MSG-CHN's trainer
  saves one (`{"net": state_dict, "epoch": N}`), from a model wrapped in `nn.DataParallel`
  (keys prefixed `module.`), holding one tensor.

Needs only the Python standard library: the file is laid out as `torch.save` lays it out (a
pickled OrderedDict whose tensors are rebuilt by `torch._utils._rebuild_tensor_v2` from storages
named by persistent ids, one zip entry per storage), so PyTorch itself is not required to make
it. The test reads it with Burn's PyTorch reader, the one `gaa-train` uses.

Values: tensor t (in key order), element j = t + j / 100, so a test can recognise every value.
"""
import collections
import io
import pickle
import struct
import sys
import types
import zipfile
from pathlib import Path

# Stand-ins named as PyTorch names them, so the pickle refers to `torch._utils._rebuild_tensor_v2`
# and `torch.FloatStorage` / `torch.LongStorage` exactly as a real checkpoint does.
torch = types.ModuleType("torch")
utils = types.ModuleType("torch._utils")


def _rebuild_tensor_v2(*args):
    raise RuntimeError("stand-in: never called when writing")


_rebuild_tensor_v2.__module__ = "torch._utils"
utils._rebuild_tensor_v2 = _rebuild_tensor_v2


class FloatStorage:
    pass


class LongStorage:
    pass


for cls in (FloatStorage, LongStorage):
    cls.__module__ = "torch"
    setattr(torch, cls.__name__, cls)
torch._utils = utils
sys.modules["torch"] = torch
sys.modules["torch._utils"] = utils


class Storage:
    def __init__(self, key, kind, numel):
        self.key, self.kind, self.numel = key, kind, numel


class Tensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, shape

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc)
            acc *= d
        args = (self.storage, 0, tuple(self.shape), tuple(stride), False, collections.OrderedDict())
        return (_rebuild_tensor_v2, args)


class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", obj.kind, obj.key, "cpu", obj.numel)
        return None


def write(out, state, blobs):
    pkl = io.BytesIO()
    Pickler(pkl, protocol=2).dump(state)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", pkl.getvalue())
        z.writestr("archive/byteorder", "little")
        for key, blob in blobs.items():
            z.writestr(f"archive/data/{key}", blob)
        z.writestr("archive/version", "3\n")
    print(f"wrote {out} ({out.stat().st_size} bytes)")


def main():
    fixtures = Path(__file__).resolve().parent.parent / "crates/model/tests/fixtures"
    keys = [
        ("bn1.weight", [64], "f"),
        ("bn1.bias", [64], "f"),
        ("bn1.running_mean", [64], "f"),
        ("bn1.running_var", [64], "f"),
        ("bn1.num_batches_tracked", [], "q"),
        ("fc.bias", [10], "f"),
    ]
    state = collections.OrderedDict()
    blobs = {}
    for t, (name, shape, fmt) in enumerate(keys):
        numel = 1
        for d in shape:
            numel *= d
        key = str(t)
        if fmt == "f":
            blobs[key] = struct.pack(f"<{numel}f", *[t + j / 100 for j in range(numel)])
            storage = Storage(key, FloatStorage, numel)
        else:
            blobs[key] = struct.pack("<q", 7)
            storage = Storage(key, LongStorage, numel)
        state[name] = Tensor(storage, shape)
    write(fixtures / "torchvision_stem.pth", state, blobs)

    net = collections.OrderedDict()
    net["module.depth_decoder1.prdct.3.bias"] = Tensor(Storage("0", FloatStorage, 1), [1])
    checkpoint = {"net": net, "epoch": 28}
    write(fixtures / "msgchn_style.pth", checkpoint, {"0": struct.pack("<f", 0.0)})


if __name__ == "__main__":
    main()
