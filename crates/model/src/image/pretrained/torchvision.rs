//! torchvision ImageNet weights for the ResNet encoder (docs/design.md, "Pretrained weights"):
//! a ResNet-18 or ResNet-34 state dict mapped onto [`ResNetEncoder`].
//!
//! - torchvision's stem convolution takes RGB, ours RGB-D (`cat(normalised RGB, raw depth)`):
//!   its fourth input channel starts as the mean of the three RGB kernels.
//! - `layer4` and `fc` are not part of the encoder (the taps end at layer3), and BatchNorm's
//!   `num_batches_tracked` counters are not parameters: those keys are skipped, and counted.
//! - The encoder's own additions (the full-resolution block `full_res`, the 1×1 projections
//!   `proj`) keep their initialisation.

use std::collections::BTreeMap;

use burn::tensor::TensorData;

use super::{PretrainedSummary, Target, apply_checked, map_keys};
use crate::image::resnet_encoder::{RESNET18_BLOCKS, ResNetEncoder};

/// A BatchNorm parameter's name in Burn (`gamma`/`beta` for PyTorch's `weight`/`bias`).
fn norm_param(name: &str) -> Option<&'static str> {
    match name {
        "weight" => Some("gamma"),
        "bias" => Some("beta"),
        "running_mean" => Some("running_mean"),
        "running_var" => Some("running_var"),
        _ => None,
    }
}

/// The torchvision key → encoder path map, for a ResNet with `blocks` BasicBlocks in
/// layer1..layer3.
fn target(key: &str, blocks: [usize; 3]) -> Target {
    if key.ends_with(".num_batches_tracked") || key.starts_with("layer4.") || key.starts_with("fc.") {
        return Target::Skipped;
    }
    if key == "conv1.weight" {
        return Target::Module("stem_conv.weight".into());
    }
    if let Some(p) = key.strip_prefix("bn1.").and_then(norm_param) {
        return Target::Module(format!("stem_bn.{p}"));
    }
    let parts: Vec<&str> = key.split('.').collect();
    let layer = parts.first().and_then(|l| l.strip_prefix("layer")).and_then(|l| l.parse::<usize>().ok());
    let block = parts.get(1).and_then(|b| b.parse::<usize>().ok());
    let (Some(layer @ 1..=3), Some(block)) = (layer, block) else { return Target::Unknown };
    if block >= blocks[layer - 1] {
        return Target::Unknown;
    }
    let inner = match &parts[2..] {
        [conv @ ("conv1" | "conv2"), "weight"] => format!("{conv}.weight"),
        [bn @ ("bn1" | "bn2"), p] => match norm_param(p) {
            Some(p) => format!("{bn}.{p}"),
            None => return Target::Unknown,
        },
        ["downsample", "0", "weight"] => "downsample.conv.weight".into(),
        ["downsample", "1", p] => match norm_param(p) {
            Some(p) => format!("downsample.bn.{p}"),
            None => return Target::Unknown,
        },
        _ => return Target::Unknown,
    };
    Target::Module(format!("layers.{}.{block}.{inner}", layer - 1))
}

/// Sets `encoder`'s ResNet tensors from a torchvision state dict; the error is the message.
pub fn load(
    mut encoder: ResNetEncoder,
    state: BTreeMap<String, TensorData>,
) -> Result<(ResNetEncoder, PretrainedSummary), String> {
    let blocks = [encoder.layers[0].len(), encoder.layers[1].len(), encoder.layers[2].len()];
    let name = if blocks == RESNET18_BLOCKS { "a torchvision ResNet-18" } else { "a torchvision ResNet-34" };
    let mut mapped = map_keys(state, |k| target(k, blocks), name)?;
    let mut notes = Vec::new();
    for (path, data) in &mut mapped.tensors {
        let shape = data.shape().to_vec();
        if path == "stem_conv.weight" && shape.len() == 4 && shape[1] == 3 {
            *data = with_mean_channel(&data.clone().try_into_vec_as::<f32>().map_err(|e| e.to_string())?, &shape);
            notes.push("the stem's depth channel from the RGB mean".to_string());
        }
    }
    let own = |p: &str| p.starts_with("full_res.") || p.starts_with("proj.");
    let loaded = apply_checked(&mut encoder, mapped.tensors, own, false)?;
    Ok((encoder, PretrainedSummary { loaded, skipped: mapped.skipped, notes }))
}

/// `[out, 3, kh, kw]` RGB kernels → `[out, 4, kh, kw]` with the fourth (depth) channel the mean
/// of the three.
fn with_mean_channel(values: &[f32], shape: &[usize]) -> TensorData {
    let (out, plane) = (shape[0], shape[2] * shape[3]);
    let mut v = Vec::with_capacity(out * 4 * plane);
    for o in 0..out {
        let rgb = &values[o * 3 * plane..(o + 1) * 3 * plane];
        v.extend_from_slice(rgb);
        v.extend((0..plane).map(|i| (rgb[i] + rgb[plane + i] + rgb[2 * plane + i]) / 3.0));
    }
    TensorData::new(v, [out, 4, shape[2], shape[3]])
}

#[cfg(test)]
mod tests {
    use burn::store::ModuleSnapshot;
    use burn::tensor::{Device, Tensor};

    use super::super::test_files::{f32s, state, write_safetensors};
    use super::*;
    use crate::image::resnet_encoder::RESNET34_BLOCKS;

    /// A torchvision ResNet state dict's keys and shapes (layer4 and fc included), from the
    /// architecture's description: stem 7×7 conv + BN, BasicBlocks with a 1×1 downsample where
    /// the stride or width changes, layer4 at 512 channels, fc 512 → 1000.
    fn torchvision_keys(blocks: [usize; 4]) -> Vec<(String, Vec<usize>)> {
        let mut keys = vec![("conv1.weight".to_string(), vec![64, 3, 7, 7])];
        let bn = |keys: &mut Vec<(String, Vec<usize>)>, prefix: &str, c: usize| {
            for p in ["weight", "bias", "running_mean", "running_var"] {
                keys.push((format!("{prefix}.{p}"), vec![c]));
            }
            keys.push((format!("{prefix}.num_batches_tracked"), vec![]));
        };
        bn(&mut keys, "bn1", 64);
        let mut c_in = 64;
        for (l, &n) in blocks.iter().enumerate() {
            let c = 64 << l;
            for b in 0..n {
                let (cin, p) = (if b == 0 { c_in } else { c }, format!("layer{}.{b}", l + 1));
                keys.push((format!("{p}.conv1.weight"), vec![c, cin, 3, 3]));
                bn(&mut keys, &format!("{p}.bn1"), c);
                keys.push((format!("{p}.conv2.weight"), vec![c, c, 3, 3]));
                bn(&mut keys, &format!("{p}.bn2"), c);
                if b == 0 && l > 0 {
                    keys.push((format!("{p}.downsample.0.weight"), vec![c, cin, 1, 1]));
                    bn(&mut keys, &format!("{p}.downsample.1"), c);
                }
            }
            c_in = c;
        }
        keys.push(("fc.weight".into(), vec![1000, 512]));
        keys.push(("fc.bias".into(), vec![1000]));
        keys
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn every_mapped_path_is_a_tensor_of_the_encoder() {
        let device = Device::flex();
        for (blocks, tv) in [(RESNET18_BLOCKS, [2, 2, 2, 2]), (RESNET34_BLOCKS, [3, 4, 6, 3])] {
            let encoder = ResNetEncoder::new(4, 8, blocks, &device);
            let paths: Vec<String> = encoder.collect(None, None, false).into_iter().map(|t| t.name).collect();
            for (key, _) in torchvision_keys(tv) {
                if let Target::Module(p) = target(&key, blocks) {
                    assert!(paths.contains(&p), "{key} → {p} is not an encoder path");
                }
            }
        }
    }

    #[test]
    fn a_torchvision_resnet18_loads_with_the_depth_channel_from_the_rgb_mean() {
        let device = Device::flex();
        let keys = torchvision_keys([2, 2, 2, 2]);
        assert_eq!(keys.len(), 122, "torchvision's resnet18 state dict has 122 entries");
        let st = state(&keys);
        let (stem, ds) = (f32s(&st["conv1.weight"]), f32s(&st["layer2.0.downsample.0.weight"]));
        let (bn_var, gamma) = (f32s(&st["layer3.1.bn2.running_var"]), f32s(&st["bn1.weight"]));
        let encoder = ResNetEncoder::new(4, 8, RESNET18_BLOCKS, &device);
        let full_res_before = values(encoder.full_res.first.weight.val());
        let (enc, summary) = load(encoder, st).unwrap();
        // 1 stem conv + 4 stem BN + 2 blocks × 3 layers × 10 + 2 downsamples × 5.
        assert_eq!(summary.loaded, 1 + 4 + 60 + 10);
        // layer4 (2 blocks × 10 + a downsample's 5), fc (2), the 20 BatchNorms' counters.
        assert_eq!(summary.skipped, 25 + 2 + 20);
        assert_eq!(summary.notes, ["the stem's depth channel from the RGB mean"]);
        let got = values(enc.stem_conv.weight.val());
        assert_eq!(got.len(), 64 * 4 * 49);
        for o in [0, 17, 63] {
            for i in [0, 20, 48] {
                let rgb: Vec<f32> = (0..3).map(|c| stem[(o * 3 + c) * 49 + i]).collect();
                for (c, &v) in rgb.iter().enumerate() {
                    assert_eq!(got[(o * 4 + c) * 49 + i], v);
                }
                let mean = (rgb[0] + rgb[1] + rgb[2]) / 3.0;
                assert!((got[(o * 4 + 3) * 49 + i] - mean).abs() < 1e-6);
            }
        }
        let downsample = enc.layers[1][0].downsample.as_ref().unwrap();
        assert_eq!(values(downsample.conv.weight.val()), ds);
        assert_eq!(values(enc.layers[2][1].bn2.running_var.value()), bn_var);
        assert_eq!(values(enc.stem_bn.gamma.val()), gamma);
        assert_eq!(values(enc.full_res.first.weight.val()), full_res_before, "our own blocks keep their init");
    }

    #[test]
    fn keys_that_do_not_fit_are_named() {
        let device = Device::flex();
        let enc = || ResNetEncoder::new(4, 8, RESNET18_BLOCKS, &device);
        // A ResNet-34 file into a ResNet-18 encoder: layer1.2 has no place.
        let e = load(enc(), state(&torchvision_keys([3, 4, 6, 3]))).unwrap_err();
        assert!(e.contains("`layer1.2.bn1.bias`") && e.contains("ResNet-18"), "{e}");
        // A ResNet-18 file into a ResNet-34 encoder: its third blocks are missing.
        let e34 = ResNetEncoder::new(4, 8, RESNET34_BLOCKS, &device);
        let e = load(e34, state(&torchvision_keys([2, 2, 2, 2]))).unwrap_err();
        assert!(e.contains("not in the file") && e.contains("layers.0.2."), "{e}");
        // A stray key.
        let mut st = state(&torchvision_keys([2, 2, 2, 2]));
        st.insert("head.weight".into(), TensorData::new(vec![0f32; 4], [2, 2]));
        let e = load(enc(), st).unwrap_err();
        assert!(e.contains("`head.weight`"), "{e}");
        // A wrong shape.
        let mut st = state(&torchvision_keys([2, 2, 2, 2]));
        st.insert("layer1.0.conv1.weight".into(), TensorData::new(vec![0f32; 64 * 64], [64, 64, 1, 1]));
        let e = load(enc(), st).unwrap_err();
        assert!(e.contains("layers.0.0.conv1.weight"), "{e}");
    }

    /// A whole ResNet-18 state dict as a `.safetensors` file, as torchvision's weights are
    /// often converted, loads through the file path and the model-level entry point.
    #[test]
    fn a_safetensors_file_loads_into_the_model() {
        let st = state(&torchvision_keys([2, 2, 2, 2]));
        let want = f32s(&st["layer1.1.conv2.weight"]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("resnet18.safetensors");
        write_safetensors(&path, &st);
        let device = Device::flex();
        let mut cfg = crate::GaaTsoConfig::default();
        cfg.image.width = 8;
        cfg.gcmf.heads = 2;
        let (model, summary) = super::super::load_into_model(cfg.init(&device), &path).unwrap();
        assert_eq!(summary.loaded, 75);
        let crate::image::encoder::Encoder::ResNet(enc) = &model.image.encoder else { panic!("a ResNet") };
        assert_eq!(values(enc.layers[0][1].conv2.weight.val()), want);
        // An incomplete `.pth` (the stem's BatchNorm only) is refused, naming what is missing.
        let pth = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torchvision_stem.pth");
        let e = super::super::load_into_model(cfg.init(&device), &pth).unwrap_err();
        // 75 encoder tensors, of which the file holds the stem BatchNorm's 4.
        assert!(e.message.contains("71 tensor(s) of the network not in the file: `layers.0.0.bn1.beta`"), "{e}");
    }
}
