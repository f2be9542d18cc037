#!/usr/bin/env python3
"""Reference fixtures for the parity tests of the Rust port (README, "Parity with PyTorch").

Builds three blocks of the networks GAA-TSO is made of in PyTorch, written for this project
from their papers' descriptions (not copied from the published repositories), runs each on
fixed, seeded weights and inputs, and writes the weights with the reference's own parameter
names and the inputs and outputs beside them:

  msgchn.pth, msgchn_io.safetensors
      MSG-CHN (Li et al., WACV 2020): an RGB encoder of five conv pairs and three cascaded
      hourglasses at 1/4, 1/2 and 1/1, 32 channels, 64×96 input. The weights are saved the way
      MSG-CHN's trainer saves a checkpoint (`torch.save({"net": state_dict, "epoch": …})`), so
      the test also reads a real `torch.save` file through the importer.
  loftr_layer.safetensors, loftr_layer_io.safetensors
      LoFTR's encoder layer (Sun et al., CVPR 2021) with linear attention (Katharopoulos et al.,
      2020), 32 channels, 4 heads: self-attention, cross-attention, and one query against 16
      keys (GCMF's cross-attention shape).
  conv_gru.safetensors, conv_gru_io.safetensors
      RAFT's convolutional GRU (Teed and Deng, ECCV 2020), hidden 16, input 24 channels.

PMP-Net is not covered: its reference uses CUDA ball-query and farthest-point-sampling
kernels, and PMP-Net's noise and the GPU kernels' tie order cannot be reproduced exactly on
the CPU, so a fixture would test the sampling, not the layers.

Needs `torch` and `safetensors` from pip (the CPU is enough); the Rust tests never run it.
Run from the repository root:  python3 scripts/make_parity_fixtures.py
"""

import os

import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn

OUT = os.path.join("crates", "model", "tests", "fixtures", "parity")


# ---------------------------------------------------------------- MSG-CHN ----------------------
# Every block is an nn.Sequential of 3×3 convolutions (padding 1, with bias) and ReLUs, so the
# parameter names are those of MSG-CHN's published checkpoints: `init` = conv, ReLU, conv; the
# encoder steps = ReLU, conv(stride 2), ReLU, conv; the decoder steps = ReLU, transposed conv
# (stride 2, output padding 1), ReLU, conv; the prediction = ReLU, conv, ReLU, conv(→ 1).


def conv(c_in, c_out, stride=1):
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1)


def conv_pair(c_in, c, stride, pre_relu):
    layers = [nn.ReLU()] if pre_relu else []
    return nn.Sequential(*layers, conv(c_in, c, stride), nn.ReLU(), conv(c, c))


def up_pair(c):
    return nn.Sequential(
        nn.ReLU(), nn.ConvTranspose2d(c, c, 3, stride=2, padding=1, output_padding=1), nn.ReLU(), conv(c, c)
    )


def up2(x):
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class RgbEncoder(nn.Module):
    """Guidance at 1, 1/2, 1/4, 1/8, 1/16 of the input."""

    def __init__(self, c):
        super().__init__()
        self.init = conv_pair(3, c, 1, False)
        for i in range(1, 5):
            setattr(self, f"enc{i}", conv_pair(c, c, 2, True))

    def forward(self, rgb):
        maps = [self.init(rgb)]
        for i in range(1, 5):
            maps.append(getattr(self, f"enc{i}")(maps[-1]))
        return maps


class DepthEncoder(nn.Module):
    """Three scales of the stage input; the previous stage's decoder maps are added (×2)."""

    def __init__(self, c_in, c):
        super().__init__()
        self.init = conv_pair(c_in, c, 1, False)
        self.enc1 = conv_pair(c, c, 2, True)
        self.enc2 = conv_pair(c, c, 2, True)

    def forward(self, x, prev=None):
        p2, p3, p4 = prev if prev is not None else (None, None, None)
        d0 = self.init(x)
        if p4 is not None:
            d0 = d0 + up2(p4)
        d1 = self.enc1(d0)
        if p3 is not None:
            d1 = d1 + up2(p3)
        d2 = self.enc2(d1)
        if p2 is not None:
            d2 = d2 + up2(p2)
        return d0, d1, d2


class DepthDecoder(nn.Module):
    """Guidance added at three scales, decoded to the stage resolution, one depth channel out."""

    def __init__(self, c):
        super().__init__()
        self.dec2 = up_pair(c)
        self.dec1 = up_pair(c)
        self.prdct = nn.Sequential(nn.ReLU(), conv(c, c), nn.ReLU(), conv(c, 1))

    def forward(self, d, g):
        x2 = d[2] + g[2]
        x3 = self.dec2(x2)
        x4 = self.dec1(d[1] + g[1] + x3)
        return x2, x3, x4, self.prdct(x4 + d[0] + g[0])


def masked_pool(depth, f):
    valid = (depth > 0).float()
    return F.avg_pool2d(depth, f, f) / (F.avg_pool2d(valid, f, f) + 1e-4)


class MsgChn(nn.Module):
    def __init__(self, c=32):
        super().__init__()
        self.rgb_encoder = RgbEncoder(c)
        for s in (1, 2, 3):
            setattr(self, f"depth_encoder{s}", DepthEncoder(1 if s == 1 else 2, c))
            setattr(self, f"depth_decoder{s}", DepthDecoder(c))

    def forward(self, depth, rgb):
        g = self.rgb_encoder(rgb)
        # 1/4: the pooled raw depth alone.
        e = self.depth_encoder1(masked_pool(depth, 4))
        dec14 = self.depth_decoder1(e, g[2:5])
        # 1/2: pooled raw depth and the up-sampled 1/4 prediction; residual on the latter.
        base12 = up2(dec14[3])
        e = self.depth_encoder2(torch.cat([masked_pool(depth, 2), base12], 1), dec14[:3])
        dec12 = self.depth_decoder2(e, g[1:4])
        # 1/1: raw depth and the up-sampled 1/2 prediction.
        base11 = up2(dec12[3] + base12)
        e = self.depth_encoder3(torch.cat([depth, base11], 1), dec12[:3])
        dec11 = self.depth_decoder3(e, g[0:3])
        out14 = F.interpolate(dec14[3], scale_factor=4, mode="bilinear", align_corners=True)
        return out14, base11, dec11[3] + base11


# ---------------------------------------------------------------- LoFTR layer ------------------


def elu_plus_one(x):
    return F.elu(x) + 1


class LinearAttention(nn.Module):
    """softmax-free attention: φ(q)·(Σ φ(k) vᵀ) / (φ(q)·Σ φ(k) + ε), per head, φ = elu + 1."""

    def forward(self, q, k, v):  # [N, L, H, D], [N, S, H, D], [N, S, H, D]
        q, k = elu_plus_one(q), elu_plus_one(k)
        kv = torch.einsum("nshd,nshe->nhde", k, v)
        z = 1.0 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + 1e-6)
        return torch.einsum("nlhd,nhde,nlh->nlhe", q, kv, z)


class LoftrLayer(nn.Module):
    """x + LN2(MLP([x, LN1(merge(attention(Wq x, Wk s, Wv s)))])), no biases in the linears."""

    def __init__(self, c, heads):
        super().__init__()
        self.heads, self.dim = heads, c // heads
        self.q_proj = nn.Linear(c, c, bias=False)
        self.k_proj = nn.Linear(c, c, bias=False)
        self.v_proj = nn.Linear(c, c, bias=False)
        self.attention = LinearAttention()
        self.merge = nn.Linear(c, c, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * c, 2 * c, bias=False), nn.ReLU(), nn.Linear(2 * c, c, bias=False))
        self.norm1 = nn.LayerNorm(c)
        self.norm2 = nn.LayerNorm(c)

    def forward(self, x, source):
        n = x.shape[0]
        split = lambda t: t.reshape(n, -1, self.heads, self.dim)  # noqa: E731
        m = self.attention(split(self.q_proj(x)), split(self.k_proj(source)), split(self.v_proj(source)))
        m = self.norm1(self.merge(m.reshape(n, -1, self.heads * self.dim)))
        return x + self.norm2(self.mlp(torch.cat([x, m], dim=2)))


# ---------------------------------------------------------------- RAFT ConvGRU -----------------


class ConvGru(nn.Module):
    """z, r = σ(conv([h, x])); q = tanh(conv([r·h, x])); h' = (1 − z)·h + z·q."""

    def __init__(self, hidden, inp):
        super().__init__()
        self.convz = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inp, hidden, 3, padding=1)

    def forward(self, h, x):
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q


# ---------------------------------------------------------------- fixtures ---------------------


def randomise(module, gen):
    """PyTorch's default initialisation, then every bias and norm parameter moved off its default
    so that each one matters to the outputs."""
    for name, p in module.named_parameters():
        if name.endswith("bias") or "norm" in name:
            with torch.no_grad():
                p.add_(0.1 * torch.randn(p.shape, generator=gen))


def contiguous(tensors):
    return {k: v.detach().contiguous() for k, v in tensors.items()}


def msgchn(gen):
    net = MsgChn(32)
    # He-normal weights keep the activations at about unit scale through the cascade, so the
    # three outputs vary by O(1) over the image and a wrong tap or skip shows far above 1e-4.
    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu", generator=gen)
    randomise(net, gen)
    rgb = torch.rand(1, 3, 64, 96, generator=gen)
    depth = 0.4 + 1.1 * torch.rand(1, 1, 64, 96, generator=gen)
    depth[torch.rand(1, 1, 64, 96, generator=gen) < 0.3] = 0.0  # holes, as a sensor's
    depth[:, :, 8:24, 16:40] = 0.0  # and one block empty at 1/4
    with torch.no_grad():
        out14, out12, out11 = net(depth, rgb)
    torch.save({"net": net.state_dict(), "epoch": 0}, os.path.join(OUT, "msgchn.pth"))
    io = {"rgb": rgb, "depth": depth, "out_d14": out14, "out_d12": out12, "out_d11": out11}
    save_file(contiguous(io), os.path.join(OUT, "msgchn_io.safetensors"))


def loftr(gen):
    layer = LoftrLayer(32, 4)
    randomise(layer, gen)
    x = torch.randn(2, 50, 32, generator=gen)
    source = torch.randn(2, 37, 32, generator=gen)
    x1 = torch.randn(64, 1, 32, generator=gen)
    source1 = torch.randn(64, 16, 32, generator=gen)
    with torch.no_grad():
        io = {
            "x": x,
            "source": source,
            "self_out": layer(x, x),
            "cross_out": layer(x, source),
            "x1": x1,
            "source1": source1,
            "single_out": layer(x1, source1),
        }
    save_file(contiguous(layer.state_dict()), os.path.join(OUT, "loftr_layer.safetensors"))
    save_file(contiguous(io), os.path.join(OUT, "loftr_layer_io.safetensors"))


def gru(gen):
    cell = ConvGru(16, 24)
    randomise(cell, gen)
    h = torch.tanh(torch.randn(2, 16, 12, 20, generator=gen))
    x = torch.randn(2, 24, 12, 20, generator=gen)
    with torch.no_grad():
        out = cell(h, x)
    save_file(contiguous(cell.state_dict()), os.path.join(OUT, "conv_gru.safetensors"))
    save_file(contiguous({"h": h, "x": x, "out": out}), os.path.join(OUT, "conv_gru_io.safetensors"))


def main():
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    os.makedirs(OUT, exist_ok=True)
    for i, make in enumerate((msgchn, loftr, gru)):
        torch.manual_seed(1000 + i)
        make(torch.Generator().manual_seed(2000 + i))
    for name in sorted(os.listdir(OUT)):
        print(f"{os.path.join(OUT, name)}: {os.path.getsize(os.path.join(OUT, name)):,} bytes")


if __name__ == "__main__":
    main()
