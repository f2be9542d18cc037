//! A checkpoint of MSG-CHN's published code for the image branch with `encoder = "msgchn"`
//! (docs/design.md, "Pretrained weights"). MSG-CHN's `network` holds `rgb_encoder`,
//! `depth_encoder1..3` and `depth_decoder1..3`, each block an `nn.Sequential` of convolutions
//! and ReLUs (so its convolutions sit at indices 0 and 2 of `init`, 1 and 3 of the others); its
//! trainer saves `{"net": state_dict, …}`, which the reader looks into.
//!
//! - `rgb_encoder.{init, enc1..enc4}` → `encoder.{init, enc.0..3}`;
//! - `depth_encoder{s}.{init, enc1, enc2}` → `stages.{s-1}.encoder.…`;
//! - `depth_decoder{s}.{dec2, dec1}` (transposed conv, conv) → `stages.{s-1}.decoder.…{up, conv}`;
//! - `depth_decoder{s}.prdct` → `stages.{s-1}.post_head.convs`. MSG-CHN predicts depth only; our
//!   heads predict depth and a confidence logit, so the file sets the depth channel of the last
//!   convolution (channel 0) and the confidence channel keeps its initialisation.
//!
//! GAA-TSO's pre-fusion heads have no counterpart and keep their initialisation.

use std::collections::BTreeMap;

use burn::tensor::TensorData;

use super::{PretrainedSummary, Target, apply_checked, map_keys};
use crate::image::branch::ImageBranch;

/// MSG-CHN's key → module path of [`ImageBranch`] (enum variants skipped).
fn target(key: &str) -> Target {
    let parts: Vec<&str> = key.split('.').collect();
    let [module, block, index, param @ ("weight" | "bias")] = parts[..] else { return Target::Unknown };
    // `init` is `conv, ReLU, conv`; every other block `ReLU, conv, ReLU, conv`.
    let pair = |first: &str, second: &str| match index {
        i if i == first => Some("first"),
        i if i == second => Some("second"),
        _ => None,
    };
    let conv = if block == "init" { pair("0", "2") } else { pair("1", "3") };
    let stage = |prefix: &str| {
        module.strip_prefix(prefix).and_then(|s| s.parse::<usize>().ok()).filter(|s| (1..=3).contains(s)).map(|s| s - 1)
    };
    let path = match (module, stage("depth_encoder"), stage("depth_decoder")) {
        ("rgb_encoder", _, _) => {
            let block = match block {
                "init" => "init".to_string(),
                b => match b.strip_prefix("enc").and_then(|n| n.parse::<usize>().ok()) {
                    Some(n @ 1..=4) => format!("enc.{}", n - 1),
                    _ => return Target::Unknown,
                },
            };
            conv.map(|c| format!("encoder.{block}.{c}"))
        }
        (_, Some(s), _) if matches!(block, "init" | "enc1" | "enc2") => {
            conv.map(|c| format!("stages.{s}.encoder.{block}.{c}"))
        }
        (_, _, Some(s)) => match block {
            "dec2" | "dec1" => conv
                .map(|c| if c == "first" { "up" } else { "conv" })
                .map(|c| format!("stages.{s}.decoder.{block}.{c}")),
            "prdct" => conv.map(|c| format!("stages.{s}.post_head.convs.{c}")),
            _ => None,
        },
        _ => None,
    };
    match path {
        Some(p) => Target::Module(format!("{p}.{param}")),
        None => Target::Unknown,
    }
}

/// Sets `branch` from an MSG-CHN state dict; the error is the message.
pub fn load(
    mut branch: ImageBranch,
    state: BTreeMap<String, TensorData>,
) -> Result<(ImageBranch, PretrainedSummary), String> {
    let mut mapped = map_keys(state, target, "MSG-CHN's network")?;
    let mut depth_only = false;
    for (path, data) in &mut mapped.tensors {
        if let Some(head) = depth_only_head(&branch, path, data) {
            *data = head?;
            depth_only = true;
        }
    }
    let notes = if depth_only {
        vec!["the heads' confidence channel keeps its initialisation (MSG-CHN predicts depth only)".to_string()]
    } else {
        Vec::new()
    };
    let loaded = apply_checked(&mut branch, mapped.tensors, |p| p.contains(".pre_head."), true)?;
    Ok((branch, PretrainedSummary { loaded, skipped: mapped.skipped, notes }))
}

/// For MSG-CHN's one-channel prediction conv at `path` (`stages.{s}.post_head.convs.second.*`),
/// our two-channel tensor with channel 0 from `data` and channel 1 as initialised; `None` for
/// any other tensor (and for a file whose head already has two channels).
fn depth_only_head(branch: &ImageBranch, path: &str, data: &TensorData) -> Option<Result<TensorData, String>> {
    let rest = path.strip_prefix("stages.")?;
    let (stage, param) = rest.split_once(".post_head.convs.second.")?;
    let conv = &branch.stages.get(stage.parse::<usize>().ok()?)?.post_head.convs.second;
    if data.shape().first() != Some(&1) {
        return None;
    }
    let ours = match param {
        "weight" => conv.weight.val().into_data(),
        "bias" => conv.bias.as_ref()?.val().into_data(),
        _ => return None,
    };
    let (ours_shape, file_shape) = (ours.shape().to_vec(), data.shape().to_vec());
    if ours_shape.len() != file_shape.len() || ours_shape[1..] != file_shape[1..] {
        return None; // a shape that does not fit: apply_checked names it
    }
    let read = |d: &TensorData| d.clone().try_into_vec_as::<f32>().map_err(|e| format!("`{path}`: {e}"));
    Some((|| {
        let mut values = read(&ours)?;
        let depth = read(data)?;
        values[..depth.len()].copy_from_slice(&depth);
        Ok(TensorData::new(values, ours_shape))
    })())
}

#[cfg(test)]
mod tests {
    use burn::store::ModuleSnapshot;
    use burn::tensor::{Device, Tensor};

    use super::super::test_files::{f32s, state, write_safetensors};
    use super::*;
    use crate::image::{EncoderKind, ImageBranchConfig};

    /// The keys and shapes of MSG-CHN's `network` (widths 32), from the structure its paper
    /// and code describe: an RGB encoder of five conv pairs, and per stage a depth encoder of
    /// three conv pairs (1 input channel at 1/4, 2 after) and a decoder of two (transposed conv,
    /// conv) pairs and the two prediction convs, every conv with a bias.
    fn msgchn_keys() -> Vec<(String, Vec<usize>)> {
        let mut keys = Vec::new();
        let mut conv = |name: String, c_out: usize, c_in: usize| {
            keys.push((format!("{name}.weight"), vec![c_out, c_in, 3, 3]));
            keys.push((format!("{name}.bias"), vec![c_out]));
        };
        conv("rgb_encoder.init.0".into(), 32, 3);
        conv("rgb_encoder.init.2".into(), 32, 32);
        for e in 1..=4 {
            conv(format!("rgb_encoder.enc{e}.1"), 32, 32);
            conv(format!("rgb_encoder.enc{e}.3"), 32, 32);
        }
        for s in 1..=3 {
            conv(format!("depth_encoder{s}.init.0"), 32, if s == 1 { 1 } else { 2 });
            conv(format!("depth_encoder{s}.init.2"), 32, 32);
            for b in ["enc1", "enc2"] {
                conv(format!("depth_encoder{s}.{b}.1"), 32, 32);
                conv(format!("depth_encoder{s}.{b}.3"), 32, 32);
            }
            for b in ["dec2", "dec1"] {
                conv(format!("depth_decoder{s}.{b}.1"), 32, 32); // ConvTranspose2d: [in, out, 3, 3]
                conv(format!("depth_decoder{s}.{b}.3"), 32, 32);
            }
            conv(format!("depth_decoder{s}.prdct.1"), 32, 32);
            conv(format!("depth_decoder{s}.prdct.3"), 1, 32);
        }
        keys
    }

    fn branch(pre_heads: bool, device: &Device) -> ImageBranch {
        let cfg = ImageBranchConfig { encoder: EncoderKind::Msgchn, width: 32, pretrained: None };
        cfg.init([pre_heads; 3], device)
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn every_key_maps_to_a_tensor_of_the_branch() {
        let device = Device::flex();
        let paths: Vec<String> = branch(false, &device).collect(None, None, true).into_iter().map(|t| t.name).collect();
        let keys = msgchn_keys();
        assert_eq!(keys.len(), paths.len(), "one tensor of ours per key of MSG-CHN's");
        for (key, _) in keys {
            let Target::Module(p) = target(&key) else { panic!("{key} is not mapped") };
            assert!(paths.contains(&p), "{key} → {p} is not a path of the branch");
        }
        assert_eq!(target("depth_encoder4.init.0.weight"), Target::Unknown);
        assert_eq!(target("rgb_encoder.enc1.2.weight"), Target::Unknown, "index 2 of enc1 is a ReLU");
    }

    #[test]
    fn a_msgchn_checkpoint_loads_the_depth_channel_of_the_heads() {
        let device = Device::flex();
        let st = state(&msgchn_keys());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("msgchn.safetensors");
        write_safetensors(&path, &st);
        let b = branch(true, &device);
        let conf_before = values(b.stages[2].post_head.convs.second.weight.val())[288..].to_vec();
        let pre_before = values(b.stages[0].pre_head.as_ref().unwrap().convs.first.weight.val());
        let image = ImageBranchConfig { encoder: EncoderKind::Msgchn, width: 32, pretrained: None };
        let cfg = crate::GaaTsoConfig { image, ..Default::default() };
        let mut model = cfg.init(&device);
        model.image = b;
        let (model, summary) = super::super::load_into_model(model, &path).unwrap();
        assert_eq!((summary.loaded, summary.skipped), (92, 0));
        assert_eq!(summary.notes.len(), 1);
        let b = &model.image;
        let crate::image::encoder::Encoder::MsgChn(enc) = &b.encoder else { panic!("MSG-CHN's encoder") };
        assert_eq!(values(enc.enc[3].second.bias.as_ref().unwrap().val()), f32s(&st["rgb_encoder.enc4.3.bias"]));
        assert_eq!(values(b.stages[1].decoder.dec2.up.weight.val()), f32s(&st["depth_decoder2.dec2.1.weight"]));
        assert_eq!(values(b.stages[0].encoder.init.first.weight.val()), f32s(&st["depth_encoder1.init.0.weight"]));
        let head = values(b.stages[2].post_head.convs.second.weight.val());
        assert_eq!(head[..288], f32s(&st["depth_decoder3.prdct.3.weight"])[..], "depth channel from the file");
        assert_eq!(head[288..], conf_before[..], "confidence channel as initialised");
        let bias = values(b.stages[2].post_head.convs.second.bias.as_ref().unwrap().val());
        assert_eq!(bias[0], f32s(&st["depth_decoder3.prdct.3.bias"])[0]);
        let pre_after = values(b.stages[0].pre_head.as_ref().unwrap().convs.first.weight.val());
        assert_eq!(pre_after, pre_before, "GAA-TSO's pre-fusion heads keep their init");
    }

    /// Parity with MSG-CHN built in PyTorch (`scripts/make_parity_fixtures.py`): its checkpoint,
    /// `torch.save`d the way MSG-CHN's trainer saves one, goes through the importer, and the
    /// cascade's three depth outputs at 64×96 (`output_d14`, `output_d12`, `output_d11`) match.
    #[test]
    fn the_cascade_equals_msgchn_in_pytorch() {
        use crate::parity_fixtures::{assert_matches, fixture, tensor, tensors};
        let device = Device::flex();
        let state = super::super::read_state_dict(&fixture("msgchn.pth")).unwrap();
        let (b, summary) = load(branch(false, &device), state).unwrap();
        assert_eq!((summary.loaded, summary.skipped), (92, 0));
        let io = tensors("msgchn_io.safetensors");
        let out = b.forward(tensor(&io, "rgb", &device), tensor(&io, "depth", &device), crate::ops::Policy::Host);
        assert_matches(out.stages[0].post.depth_full.clone(), &io["out_d14"], "the 1/4 stage, up-sampled");
        assert_matches(out.stages[1].post.depth_full.clone(), &io["out_d12"], "the 1/2 stage, up-sampled");
        assert_matches(out.depth(), &io["out_d11"], "the 1/1 stage");
    }

    #[test]
    fn a_checkpoint_of_another_shape_is_named() {
        let device = Device::flex();
        let mut keys = msgchn_keys();
        keys.retain(|(k, _)| !k.starts_with("depth_decoder3.dec1.3"));
        let e = load(branch(false, &device), state(&keys)).unwrap_err();
        assert!(e.contains("not in the file") && e.contains("stages.2.decoder.dec1.conv"), "{e}");
        let mut st = state(&msgchn_keys());
        st.insert("depth_decoder1.extra.1.weight".into(), TensorData::new(vec![0f32; 4], [2, 2]));
        let e = load(branch(false, &device), st).unwrap_err();
        assert!(e.contains("`depth_decoder1.extra.1.weight`") && e.contains("MSG-CHN"), "{e}");
        // Width 16 against a width-32 checkpoint.
        let narrow = ImageBranchConfig { encoder: EncoderKind::Msgchn, width: 16, pretrained: None };
        let e = load(narrow.init([false; 3], &device), state(&msgchn_keys())).unwrap_err();
        assert!(e.contains("do not fit"), "{e}");
    }
}
