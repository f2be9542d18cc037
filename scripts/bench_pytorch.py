"""PyTorch peer benchmark for issue 33 (docs/performance.md, "Against PyTorch").

Times PyTorch's MSG-CHN, the network our image branch reproduces at parity (the model class is
`make_parity_fixtures.py`'s, so the layers are the same ones the parity tests check), on the CPU
with the thread count our Rust benches use, at the two sizes docs/performance.md reports:

  * the synthetic benchmark's training step: 96×64, batch 4, width 16 (configs/ablation_starts.toml),
    forward + backward + Adam on MSG-CHN's multi-scale MSE (its three outputs against the GT);
  * the forward at 320×240, batch 1, width 32 (the image-branch table).

For each case it prints the median time per step, samples/s, the convolutions' GFLOP per forward
(counted from the layers' shapes: 2·C_in·C_out·k²·H_out·W_out per image, transposed
convolutions by their input size) and the rate that gives, beside PyTorch's 1024³ matrix product
rate in the same run: the same columns as `cargo bench -p trainer --bench throughput -- --parts
rows` and `cargo bench -p model --bench image_branch` print for ours.

With `--fused` it also times, at the synthetic benchmark's size, what GAA-TSO adds to MSG-CHN,
written in PyTorch as a researcher would write it from the paper (the parity tests' PMP-Net,
LoFTR layer and ConvGRU; ACA's gate as Eqs. (5)–(7) read, `PI` materialised):

  * PMP-Net, three steps at width 32 on 1,024 points, forward + backward, the samplers' indices
    recorded once and replayed (PMP-Net's own samplers are CUDA kernels; the parity file's are
    Python loops, so timing them would not be fair to PyTorch);
  * one GCMF + ACA stage at each of 1/4, 1/2 and 1/1 (self-attention, the gated aggregation of
    K = 16 neighbours, cross-attention, ConvGRU, ReZero), forward + backward, the neighbours
    drawn once outside the timing;

and sums them with MSG-CHN's step into estimates of the +3D and Ours rows (a lower bound for
PyTorch: no searches, no plain fusion, no confidence heads, no Chamfer loss, no graph joining
the parts).

Run it in the same window as the Rust bench (`scripts/bench_peer.sh` runs both, round by round):

    python scripts/bench_pytorch.py [--threads 2] [--steps 10] [--json out.json]

Needs `torch` (and `safetensors`, imported by make_parity_fixtures.py) from pip; the CPU is
enough. The Rust tests and binaries never run it.
"""

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_parity_fixtures as fixtures  # noqa: E402
from make_parity_fixtures import ConvGru, LoftrLayer, MsgChn, PmpStep  # noqa: E402  (the parity tests' layers)


def conv_gflop(model, depth, rgb):
    """GFLOP of the convolutions of one forward (multiply and add counted as 2)."""
    total = [0]

    def count(module, inputs, output):
        x = inputs[0]
        k = module.kernel_size[0] * module.kernel_size[1]
        c_in, c_out = module.in_channels // module.groups, module.out_channels
        if isinstance(module, nn.ConvTranspose2d):
            sites = x.shape[0] * x.shape[2] * x.shape[3]
        else:
            sites = output.shape[0] * output.shape[2] * output.shape[3]
        total[0] += 2 * c_in * c_out * k * sites

    hooks = [m.register_forward_hook(count) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    with torch.no_grad():
        model(depth, rgb)
    for h in hooks:
        h.remove()
    return total[0] / 1e9


def gemm_gflops(reps=5):
    n = 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * n**3 / statistics.median(times) / 1e9


def inputs(batch, h, w, gen):
    """A raw depth with holes, an RGB image and a GT depth, in the ranges of the synthetic scenes."""
    gt = 0.25 + 0.1 * torch.rand(batch, 1, h, w, generator=gen)
    holes = torch.rand(batch, 1, h, w, generator=gen) < 0.3
    depth = torch.where(holes, torch.zeros_like(gt), gt + 0.005 * torch.randn(batch, 1, h, w, generator=gen))
    rgb = torch.rand(batch, 3, h, w, generator=gen)
    return depth, rgb, gt


def masked_mse(pred, gt):
    valid = (gt > 0).float()
    return ((pred - gt) ** 2 * valid).sum() / valid.sum().clamp_min(1)


def median_seconds(f, steps):
    f()  # warm-up (allocations, oneDNN's primitive cache)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def train_case(width, batch, h, w, steps, gen):
    model = MsgChn(width)
    optim = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-8)
    depth, rgb, gt = inputs(batch, h, w, gen)

    def step():
        optim.zero_grad(set_to_none=True)
        out14, out12, out11 = model(depth, rgb)
        loss = masked_mse(out14, gt) + masked_mse(out12, gt) + masked_mse(out11, gt)
        loss.backward()
        optim.step()

    s = median_seconds(step, steps)
    gflop = conv_gflop(model, depth, rgb)
    params = sum(p.numel() for p in model.parameters())
    return {"case": f"train {w}x{h} batch {batch} width {width}", "seconds": s, "samples_per_s": batch / s,
            "forward_gflop": gflop, "params": params,
            # forward + backward ≈ 3 forwards of convolution arithmetic (input and weight gradients)
            "gflops": 3 * gflop / s}


def forward_case(width, batch, h, w, steps, gen):
    model = MsgChn(width).eval()
    depth, rgb, _ = inputs(batch, h, w, gen)

    def fwd():
        with torch.no_grad():
            model(depth, rgb)

    s = median_seconds(fwd, steps)
    gflop = conv_gflop(model, depth, rgb)
    return {"case": f"forward {w}x{h} batch {batch} width {width}", "seconds": s, "samples_per_s": batch / s,
            "forward_gflop": gflop, "params": sum(p.numel() for p in model.parameters()), "gflops": gflop / s}


@contextlib.contextmanager
def patched(**functions):
    """make_parity_fixtures' module functions of these names replaced inside the block."""
    saved = {name: getattr(fixtures, name) for name in functions}
    for name, f in functions.items():
        setattr(fixtures, name, f)
    try:
        yield
    finally:
        for name, f in saved.items():
            setattr(fixtures, name, f)


class Replay:
    """The samplers of make_parity_fixtures, recorded on one forward and then replayed in call
    order, so that the timed steps run PMP-Net's layers and not the Python samplers."""

    def __init__(self):
        self.recorded, self.at, self.current = [], 0, None

    def record(self, forward):
        fps, ball = fixtures.farthest_point_sample, fixtures.ball_query

        def fps_recorded(pts, m):
            self.recorded.append([fps(pts, m), None])
            return self.recorded[-1][0]

        def ball_recorded(xyz, centres, radius, k):
            self.recorded[-1][1] = ball(xyz, centres, radius, k)
            return self.recorded[-1][1]

        with patched(farthest_point_sample=fps_recorded, ball_query=ball_recorded), torch.no_grad():
            forward()

    def farthest_point_sample(self, pts, m):
        self.current = self.recorded[self.at % len(self.recorded)]
        self.at += 1
        return self.current[0]

    def ball_query(self, xyz, centres, radius, k):
        return self.current[1]


def pmp_case(width, batch, n, steps, gen):
    net = nn.ModuleList([PmpStep(s, width) for s in (1, 2, 3)])
    xyz = (torch.rand(batch, 3, n, generator=gen) - 0.5) * torch.tensor([0.4, 0.3, 0.2])[None, :, None]
    xyz[:, 2] += 0.3
    r = torch.randn(batch, 3, n, generator=gen)

    def forward():
        x, state, moves = xyz, (None, None, None), []
        for step in net:
            x, delta, _, state = step(x, state)
            moves.append(delta)
        return x, moves

    replay = Replay()
    replay.record(forward)
    three_nn = fixtures.three_nn_weights

    def three_nn_weights(dense, sparse):  # as PointNet++'s three_nn: no gradient to the weights
        with torch.no_grad():
            return three_nn(dense, sparse)

    def step():
        net.zero_grad(set_to_none=True)
        x, moves = forward()
        ((x * r).sum() + sum((d * d).sum() for d in moves)).backward()

    samplers = patched(
        farthest_point_sample=replay.farthest_point_sample, ball_query=replay.ball_query, three_nn_weights=three_nn_weights
    )
    with samplers:
        s = median_seconds(step, steps)
    return {"case": f"PMP-Net w{width}, 3 steps, {n} points, batch {batch}", "seconds": s,
            "samples_per_s": batch / s, "params": sum(p.numel() for p in net.parameters())}


class AcaGcmfStage(nn.Module):
    """One fused stage as the paper reads: t1 = self-attention over the stage's pixels; the K
    neighbours' features F_pk (the point features projected to C), gated by
    w_k = σ(gate(F_pk, pe(PI_k))), PI_k = [X_p, X_pk, X_p − X_pk, ‖X_p − X_pk‖]; t2 =
    cross-attention of t1 over them; ConvGRU(feature, t2), joined by ReZero."""

    def __init__(self, c, point_c, heads=4):
        super().__init__()
        self.project = nn.Linear(point_c, c)
        self.pe1, self.pe2 = nn.Linear(10, c), nn.Linear(c, c)
        self.gate1, self.gate2 = nn.Linear(2 * c, c), nn.Linear(c, c)
        self.self_attn, self.cross_attn = LoftrLayer(c, heads), LoftrLayer(c, heads)
        self.gru = ConvGru(c, c)
        self.alpha = nn.Parameter(torch.full((1,), 0.1))

    def forward(self, feature, pixels, points, point_features, idx):
        b, c, h, w = feature.shape
        tokens = feature.flatten(2).transpose(1, 2)  # [B, hw, C]
        t1 = self.self_attn(tokens, tokens).reshape(b * h * w, 1, c)
        f = self.project(point_features)[idx]  # [M, K, C]
        xk = points[idx]  # [M, K, 3]
        xp = pixels[:, None, :].expand_as(xk)
        rel = xp - xk
        dist = (rel.pow(2).sum(-1, keepdim=True) + 1e-12).sqrt()
        pe = self.pe2(torch.relu(self.pe1(torch.cat([xp, xk, rel, dist], -1))))
        gate = torch.sigmoid(self.gate2(torch.relu(self.gate1(torch.cat([f, pe], -1)))))
        t2 = self.cross_attn(t1, gate * f).reshape(b, h * w, c).transpose(1, 2).reshape(b, c, h, w)
        return feature + self.alpha * (self.gru(feature, t2) - feature)


def stage_case(c, point_c, batch, h, w, n, k, steps, gen):
    stage = AcaGcmfStage(c, point_c)
    m = batch * h * w
    feature = torch.randn(batch, c, h, w, generator=gen)
    pixels = torch.rand(m, 3, generator=gen)
    points = torch.rand(batch * n, 3, generator=gen)
    point_features = torch.randn(batch * n, point_c, generator=gen)
    image = torch.arange(m) // (h * w)
    idx = image[:, None] * n + torch.randint(0, n, (m, k), generator=gen)  # neighbours in the pixel's own cloud
    r = torch.randn(batch, c, h, w, generator=gen)

    def step():
        stage.zero_grad(set_to_none=True)
        (stage(feature, pixels, points, point_features, idx) * r).sum().backward()

    s = median_seconds(step, steps)
    return {"case": f"GCMF + ACA at {w}x{h}, C {c}, K {k}, batch {batch}", "seconds": s,
            "samples_per_s": batch / s, "params": sum(p.numel() for p in stage.parameters())}


def fused_rows(baseline, steps, gen):
    """The fused parts at the synthetic benchmark's size, and the +3D and Ours estimates."""
    pmp = pmp_case(32, 4, 1024, steps, gen)
    stages = [stage_case(16, 32, 4, 64 // f, 96 // f, 1024, 16, steps, gen) for f in (4, 2, 1)]
    plus3d = baseline["seconds"] + pmp["seconds"]
    ours = plus3d + sum(st["seconds"] for st in stages)
    estimates = [
        {"case": "estimate: +3D (MSG-CHN step + PMP-Net)", "seconds": plus3d, "samples_per_s": 4 / plus3d},
        {"case": "estimate: Ours (+3D + the three stages)", "seconds": ours, "samples_per_s": 4 / ours},
    ]
    return [pmp, *stages], estimates


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2, the dev machine's cores)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per case after one warm-up (default 10)")
    p.add_argument("--json", help="also write the figures to this file")
    p.add_argument("--fused", action="store_true",
                   help="also time PMP-Net and the GCMF + ACA stages at the benchmark's size (about 1 min)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    rows = [
        train_case(16, 4, 64, 96, a.steps, gen),
        forward_case(32, 1, 240, 320, max(3, a.steps // 3), gen),
    ]
    gemm = gemm_gflops()
    print(f"PyTorch {torch.__version__}, {a.threads} threads; GEMM 1024³: {gemm:.1f} GFLOP/s")
    print(f"{'case':<36} {'params':>8} {'ms':>9} {'samples/s':>10} {'conv GFLOP':>11} {'GFLOP/s':>8} {'of GEMM':>8}")
    for r in rows:
        print(f"{r['case']:<36} {r['params']:>8} {1e3 * r['seconds']:>9.1f} {r['samples_per_s']:>10.2f} "
              f"{r['forward_gflop']:>11.3f} {r['gflops']:>8.1f} {100 * r['gflops'] / gemm:>7.0f}%")
    fused = []
    if a.fused:
        parts, estimates = fused_rows(rows[0], a.steps, gen)
        print(f"{'fused part, forward + backward':<48} {'params':>8} {'ms':>9} {'× MSG-CHN step':>15}")
        for r in parts + estimates:
            params = f"{r['params']:>8}" if "params" in r else " " * 8
            print(f"{r['case']:<48} {params} {1e3 * r['seconds']:>9.1f} {r['seconds'] / rows[0]['seconds']:>15.2f}")
        fused = parts + estimates
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"torch": torch.__version__, "threads": a.threads, "gemm_gflops": gemm, "rows": rows,
                       "fused": fused}, f, indent=2)


if __name__ == "__main__":
    main()
