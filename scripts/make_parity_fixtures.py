#!/usr/bin/env python3
"""Reference fixtures for the parity tests of the Rust port (docs/weights.md, "Parity with the PyTorch references").

Builds four blocks of the networks GAA-TSO is made of in PyTorch, written for this project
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

  pmp_net.safetensors, pmp_net_io.safetensors
      PMP-Net (Wen et al., CVPR 2021) at width 32: three point-moving steps on two clouds of
      640 points, noise off, BatchNorm in evaluation mode, under PMP-Net's checkpoint names. The
      samplers (farthest point sampling, the first-K ball query, three nearest neighbours) are
      written here in float32 with the semantics of PointNet++'s CUDA kernels; step 1's sampled
      indices are saved, and each step's input (points and recurrent states) beside its
      outputs, so that the Rust test can run every step from PyTorch's input.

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


# ---------------------------------------------------------------- PMP-Net ----------------------
# PMP-Net (Wen et al., CVPR 2021) as GAA-TSO's point branch runs it: three point-moving steps,
# each a PointNet++ encoder-decoder (two set abstractions with farthest point sampling and a
# ball query, one over all points, three feature propagations by inverse-distance interpolation
# of the three nearest), a recurrent unit per level carrying features to the next step, and a
# displacement head, tanh(...) / 10^(step - 1). The noise is off (zero initial states, zero head
# noise), as at evaluation. Every channel count is the paper's scaled by `width / 128`.
#
# The samplers are written here with the semantics of PointNet++'s CUDA kernels, in float32 with
# the kernels' arithmetic order (dx*dx + dy*dy + dz*dz): farthest point sampling from index 0,
# skipping points within 1e-3 (squared norm) of the origin; a ball query taking the first K
# points in index order strictly inside the radius, the first repeated; three nearest
# neighbours with weights 1 / max(d, 1e-10), normalised, a missing neighbour at infinity. The
# module and parameter names are those of PMP-Net's checkpoints (`step_1.sa_module_1.mlp_conv.0
# .conv.weight`, `unit_2.conv_z.bn.running_var`, ...); the head's last layer has no norm here, so
# nothing unused is saved.


def sq_dists(a, b):
    """[M, 3], [N, 3] -> [M, N] squared distances, summed as the kernels sum them."""
    d = [a[:, None, i] - b[None, :, i] for i in range(3)]
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


def farthest_point_sample(xyz, m):
    """xyz [N, 3] -> [m] indices."""
    skip = sq_dists(xyz, torch.zeros(1, 3))[:, 0] <= 1e-3
    running = torch.full((xyz.shape[0],), 1e10)
    chosen = [0]
    for _ in range(1, m):
        running = torch.minimum(running, sq_dists(xyz, xyz[chosen[-1]][None])[:, 0])
        chosen.append(int(torch.argmax(torch.where(skip, torch.tensor(-1.0), running))))  # first max
    return torch.tensor(chosen)


def ball_query(xyz, centres, radius, k):
    """The first k points of xyz within radius of each centre, in index order, the first repeated
    -> [S, k] indices (every centre is a point of xyz here, so no ball is empty)."""
    r2 = torch.tensor(radius, dtype=torch.float32) ** 2
    inside = sq_dists(centres, xyz) < r2
    rows = []
    for row in inside:
        hits = torch.nonzero(row)[:k, 0].tolist()
        rows.append(hits + [hits[0]] * (k - len(hits)))
    return torch.tensor(rows)


def three_nn_weights(dense, sparse):
    """dense [N, 3], sparse [M, 3] -> indices [N, 3], weights [N, 3]."""
    d2 = sq_dists(dense, sparse)
    if d2.shape[1] < 3:
        d2 = torch.cat([d2, torch.full((d2.shape[0], 3 - d2.shape[1]), float("inf"))], 1)
    d2, idx = torch.topk(d2, 3, dim=1, largest=False, sorted=True)
    idx[torch.isinf(d2)] = 0
    recip = 1.0 / torch.clamp_min(torch.sqrt(d2), 1e-10)
    return idx, recip / recip.sum(1, keepdim=True)


class ConvNorm(nn.Module):
    """A 1x1 convolution, BatchNorm, then the activation (PMP-Net's `Conv1d`/`Conv2d` blocks)."""

    def __init__(self, c_in, c_out, dims, act=torch.relu):
        super().__init__()
        self.conv = (nn.Conv1d if dims == 1 else nn.Conv2d)(c_in, c_out, 1)
        self.bn = (nn.BatchNorm1d if dims == 1 else nn.BatchNorm2d)(c_out)
        self.act = act

    def forward(self, x):
        return self.act(self.bn(self.conv(x)))


def conv_stack(c_in, channels, dims):
    layers = []
    for c in channels:
        layers.append(ConvNorm(c_in, c, dims))
        c_in = c
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    def __init__(self, npoint, radius, nsample, c_in, channels):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp_conv = conv_stack(c_in + 3, channels, 2)

    def forward(self, xyz, feat, record=None):  # [B, 3, N], [B, C, N]
        if self.npoint is None:  # one group of every point, its centre at the origin
            x = torch.cat([xyz, feat], 1).unsqueeze(2)  # [B, 3 + C, 1, N]
            return torch.zeros(xyz.shape[0], 3, 1), self.mlp_conv(x).max(3)[0]
        centres, groups = [], []
        for b in range(xyz.shape[0]):
            pts = xyz[b].T.contiguous()
            fps = farthest_point_sample(pts, min(self.npoint, pts.shape[0]))
            idx = ball_query(pts, pts[fps], self.radius, self.nsample)
            if record is not None:
                record.append((fps, idx))
            centres.append(xyz[b][:, fps])  # [3, S]
            groups.append(torch.cat([xyz[b][:, idx] - xyz[b][:, fps][:, :, None], feat[b][:, idx]], 0))
        new_xyz, grouped = torch.stack(centres), torch.stack(groups)  # [B, 3, S], [B, 3 + C, S, K]
        return new_xyz, self.mlp_conv(grouped).max(3)[0]


class FeaturePropagation(nn.Module):
    def __init__(self, c_sparse, c_dense, channels):
        super().__init__()
        self.mlp_conv = conv_stack(c_sparse + c_dense, channels, 1)

    def forward(self, dense_xyz, sparse_xyz, dense, sparse):
        rows = []
        for b in range(dense.shape[0]):
            idx, w = three_nn_weights(dense_xyz[b].T, sparse_xyz[b].T)
            rows.append(sum(sparse[b][:, idx[:, j]] * w[None, :, j] for j in range(3)))  # [C2, N]
        return self.mlp_conv(torch.cat([torch.stack(rows), dense], 1))


class Unit(nn.Module):
    """Identity at step 1; then z, r = sigma(BN(conv([x, s]))), h^ = relu(BN(conv([x, r s]))),
    h = (1 - z) x + z h^, which is also the new state."""

    def __init__(self, step, c):
        super().__init__()
        self.step = step
        if step > 1:
            self.conv_z = ConvNorm(2 * c, c, 1, torch.sigmoid)
            self.conv_r = ConvNorm(2 * c, c, 1, torch.sigmoid)
            self.conv_h = ConvNorm(2 * c, c, 1, torch.relu)

    def forward(self, x, s):
        if self.step == 1:
            return x
        z, r = self.conv_z(torch.cat([x, s], 1)), self.conv_r(torch.cat([x, s], 1))
        return (1 - z) * x + z * self.conv_h(torch.cat([x, r * s], 1))


class PmpStep(nn.Module):
    def __init__(self, step, width):
        super().__init__()
        c = lambda n: n * width // 128  # noqa: E731
        self.step, self.noise = step, c(32)
        self.sa_module_1 = SetAbstraction(512, 0.2, 32, 3, [c(64), c(64), c(128)])
        self.sa_module_2 = SetAbstraction(128, 0.4, 32, c(128), [c(128), c(128), c(256)])
        self.sa_module_3 = SetAbstraction(None, None, None, c(256), [c(256), c(512), c(1024)])
        self.fp_module_3 = FeaturePropagation(c(1024), c(256), [c(256), c(256)])
        self.fp_module_2 = FeaturePropagation(c(256), c(128), [c(256), c(128)])
        self.fp_module_1 = FeaturePropagation(c(128), 6, [c(128), c(128), c(128)])
        self.unit_3, self.unit_2, self.unit_1 = Unit(step, c(256)), Unit(step, c(128)), Unit(step, c(128))
        self.mlp_conv = nn.Sequential(
            ConvNorm(width + self.noise, c(128), 1), ConvNorm(c(128), c(64), 1), nn.Conv1d(c(64), 3, 1)
        )

    def forward(self, xyz, state, record=None):  # [B, 3, N]; state: the three levels
        l1_xyz, l1 = self.sa_module_1(xyz, xyz, record)
        l2_xyz, l2 = self.sa_module_2(l1_xyz, l1)
        l3_xyz, l3 = self.sa_module_3(l2_xyz, l2)
        l2 = self.unit_3(self.fp_module_3(l2_xyz, l3_xyz, l2, l3), state[2])
        l1 = self.unit_2(self.fp_module_2(l1_xyz, l2_xyz, l1, l2), state[1])
        l0 = self.unit_1(self.fp_module_1(xyz, l1_xyz, torch.cat([xyz, xyz], 1), l1), state[0])
        zero_noise = torch.zeros(xyz.shape[0], self.noise, xyz.shape[2])
        delta = torch.tanh(self.mlp_conv(torch.cat([l0, zero_noise], 1))) / 10 ** (self.step - 1)
        return xyz + delta, delta, l0, (l0, l1, l2)


# ---------------------------------------------------------------- fixtures ---------------------


def randomise(module, gen):
    """PyTorch's default initialisation, then every bias and norm parameter moved off its default
    so that each one matters to the outputs."""
    for name, p in module.named_parameters():
        if name.endswith("bias") or "norm" in name or ".bn." in name:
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


def pmp_net(gen):
    width, n = 32, 640
    steps = nn.ModuleDict({f"step_{k}": PmpStep(k, width) for k in (1, 2, 3)})
    # He-normal weights for the ReLU layers keep the features at about unit scale through the
    # twenty layers of a step (PyTorch's default shrinks them tenfold), so an error shows in
    # every output; the heads keep the default, so that tanh is not saturated.
    for m in steps.modules():
        if isinstance(m, ConvNorm):
            nn.init.kaiming_normal_(m.conv.weight, nonlinearity="relu", generator=gen)
    randomise(steps, gen)
    # Running statistics off their defaults too (the norms run in evaluation mode).
    for m in steps.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=gen))
            m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=gen))
    steps.eval()
    # Two clouds at a depth camera's scale (metres, in front of it); batch element 1 has a point at
    # the origin (a zero-depth pixel), which farthest point sampling must skip.
    xyz = torch.stack([torch.rand(n, generator=gen) * 0.8 - 0.4 for _ in range(2 * 2)]).reshape(2, 2, n)
    z = 0.6 + 0.6 * torch.rand(2, 1, n, generator=gen)
    points = torch.cat([xyz, z], 1)  # [B, 3, N]
    points[1, :, 7] = 0.0
    io = {"points": points.transpose(1, 2)}
    record = []
    with torch.no_grad():
        c = lambda k: k * width // 128  # noqa: E731
        state = (torch.zeros(2, width, n), torch.zeros(2, c(128), 512), torch.zeros(2, c(256), 128))
        p = points
        for k in (1, 2, 3):
            p, delta, feat, state = steps[f"step_{k}"](p, state, record if k == 1 else None)
            io[f"step{k}_points"] = p.transpose(1, 2)
            io[f"step{k}_head"] = delta.transpose(1, 2) * 10 ** (k - 1)  # tanh(...), before the scale
            io[f"step{k}_features"] = feat  # also the next step's state at level 0
            if k < 3:
                io[f"step{k}_state_l1"], io[f"step{k}_state_l2"] = state[1], state[2]
    io["step1_fps"] = torch.stack([f for f, _ in record])
    io["step1_ball"] = torch.stack([i for _, i in record])
    weights = {k: v for k, v in steps.state_dict().items() if not k.endswith("num_batches_tracked")}
    save_file(contiguous(weights), os.path.join(OUT, "pmp_net.safetensors"))
    save_file(contiguous(io), os.path.join(OUT, "pmp_net_io.safetensors"))


def main():
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    os.makedirs(OUT, exist_ok=True)
    for i, make in enumerate((msgchn, loftr, gru, pmp_net)):
        torch.manual_seed(1000 + i)
        make(torch.Generator().manual_seed(2000 + i))
    for name in sorted(os.listdir(OUT)):
        print(f"{os.path.join(OUT, name)}: {os.path.getsize(os.path.join(OUT, name)):,} bytes")


if __name__ == "__main__":
    main()
