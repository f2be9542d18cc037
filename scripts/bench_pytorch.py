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

Run it in the same window as the Rust bench (`scripts/bench_peer.sh` runs both, round by round):

    python scripts/bench_pytorch.py [--threads 2] [--steps 10] [--json out.json]

Needs `torch` (and `safetensors`, imported by make_parity_fixtures.py) from pip; the CPU is
enough. The Rust tests and binaries never run it.
"""

import argparse
import json
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_parity_fixtures import MsgChn  # noqa: E402  (the parity tests' MSG-CHN)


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


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2, the dev machine's cores)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per case after one warm-up (default 10)")
    p.add_argument("--json", help="also write the figures to this file")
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
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"torch": torch.__version__, "threads": a.threads, "gemm_gflops": gemm, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
