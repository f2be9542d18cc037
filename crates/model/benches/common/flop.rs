//! FLOP models (2 per multiply-add) of the network's components at a given input size, from the
//! modules' own weights: every convolution, transposed convolution and point-wise (1×1)
//! layer, each at the number of output positions the architecture gives it. Element-wise
//! ops, norms, pooling, resampling and the neighbour searches are left out, so a component's
//! GFLOP/s beside the GEMM rate of the same run shows how far it runs from its compute floor.

use burn::nn::conv::{Conv1d, Conv2d, ConvTranspose2d};
use model::image::branch::{ImageBranch, STAGE_FACTORS};
use model::image::encoder::Encoder;
use model::image::msgchn_layers::{ConvPair, UpPair};
use model::image::resnet_encoder::ResNetEncoder;
use model::point::PmpNet;
use model::point::shared_mlp::{GroupMlp, PointMlp};
use model::point::unit::Unit;

fn numel(dims: &[usize]) -> f64 {
    dims.iter().product::<usize>() as f64
}

/// A 2D convolution reading `in_pixels` positions (its stride gives the output's).
pub fn conv(c: &Conv2d, in_pixels: usize) -> f64 {
    let out = in_pixels / (c.stride[0] * c.stride[1]);
    2.0 * out as f64 * numel(&c.weight.val().dims())
}

/// A transposed convolution reading `in_pixels` positions: every input position meets every
/// tap of the kernel.
pub fn conv_transpose(c: &ConvTranspose2d, in_pixels: usize) -> f64 {
    2.0 * in_pixels as f64 * numel(&c.weight.val().dims())
}

/// A 1×1 `Conv1d` over `positions` points.
pub fn point_conv(c: &Conv1d, positions: usize) -> f64 {
    2.0 * positions as f64 * numel(&c.weight.val().dims())
}

fn pair(p: &ConvPair, in_pixels: usize) -> f64 {
    let mid = in_pixels / (p.first.stride[0] * p.first.stride[1]);
    conv(&p.first, in_pixels) + conv(&p.second, mid)
}

fn up_pair(p: &UpPair, in_pixels: usize) -> f64 {
    conv_transpose(&p.up, in_pixels) + conv(&p.conv, 4 * in_pixels)
}

/// The ResNet encoder with its full-resolution pair and its 1×1 taps, on `pixels` input pixels.
pub fn resnet(e: &ResNetEncoder, pixels: usize) -> f64 {
    let mut flop = pair(&e.full_res, pixels) + conv(&e.stem_conv, pixels);
    let stem = pixels / 4;
    let mut taps = vec![stem];
    let mut res = stem / 4; // the max-pool
    for layer in &e.layers {
        for block in layer {
            let out = res / (block.conv1.stride[0] * block.conv1.stride[1]);
            flop += conv(&block.conv1, res) + conv(&block.conv2, out);
            flop += block.downsample.as_ref().map_or(0.0, |d| conv(&d.conv, res));
            res = out;
        }
        taps.push(res);
    }
    flop + e.proj.iter().zip(taps).map(|(p, t)| conv(p, t)).sum::<f64>()
}

/// The image encoder, or `None` for one this model does not cover (MSG-CHN's).
pub fn encoder(e: &Encoder, pixels: usize) -> Option<f64> {
    match e {
        Encoder::ResNet(r) => Some(resnet(r, pixels)),
        Encoder::MsgChn(_) => None,
    }
}

/// The three hourglasses with their heads (pre-fusion heads included where present), on
/// `pixels` input pixels: stage `k` runs at `1/STAGE_FACTORS[k]` of the input.
pub fn hourglasses(branch: &ImageBranch, pixels: usize) -> f64 {
    let mut flop = 0.0;
    for (stage, f) in branch.stages.iter().zip(STAGE_FACTORS) {
        let p = pixels / (f * f);
        let enc = &stage.encoder;
        flop += pair(&enc.init, p) + pair(&enc.enc1, p) + pair(&enc.enc2, p / 4);
        flop += up_pair(&stage.decoder.dec2, p / 16) + up_pair(&stage.decoder.dec1, p / 4);
        flop += stage.pre_head.as_ref().map_or(0.0, |h| pair(&h.convs, p)) + pair(&stage.post_head.convs, p);
    }
    flop
}

fn point_mlp(m: &PointMlp, positions: usize) -> f64 {
    m.convs.iter().map(|c| point_conv(c, positions)).sum()
}

fn group_mlp(m: &GroupMlp, positions: usize) -> f64 {
    m.convs.iter().map(|c| conv(c, positions)).sum()
}

fn unit(u: &Unit, positions: usize) -> f64 {
    u.gates.as_ref().map_or(0.0, |g| g.iter().map(|g| point_conv(&g.conv, positions)).sum())
}

/// PMP-Net's steps on a cloud of `n` points: set abstraction at `npoint × nsample` grouped
/// positions (the last over all of its input), feature propagation and the recurrent units at
/// each level's points, the head at the cloud's.
pub fn pmp(net: &PmpNet, n: usize) -> f64 {
    let mut flop = 0.0;
    for s in &net.steps {
        let l1 = s.sa1.npoint.min(n);
        let l2 = s.sa2.npoint.min(l1);
        flop += group_mlp(&s.sa1.mlp, l1 * s.sa1.nsample) + group_mlp(&s.sa2.mlp, l2 * s.sa2.nsample);
        flop += group_mlp(&s.sa3.mlp, l2);
        flop += point_mlp(&s.fp3.mlp, l2) + point_mlp(&s.fp2.mlp, l1) + point_mlp(&s.fp1.mlp, n);
        flop += unit(&s.unit3, l2) + unit(&s.unit2, l1) + unit(&s.unit1, n);
        flop += point_mlp(&s.head, n) + point_conv(&s.head_out, n);
    }
    flop
}
