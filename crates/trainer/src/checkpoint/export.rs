//! Trained weights out to, and back in from, PyTorch's world (docs/weights.md):
//! a `.safetensors` file with PyTorch-style names, and the run's config beside it.
//!
//! Names are the module paths of [`GaaTso`] without Burn's enum variants
//! (`image.encoder.stem_conv.weight`), with PyTorch's conventions where they differ from Burn's:
//! normalisation layers hold `weight`/`bias` (Burn: `gamma`/`beta`) beside `running_mean` and
//! `running_var`, and linear weights are `[out, in]` (Burn: `[in, out]`). Convolution weights
//! are `[out, in, kh, kw]` in both. The file's metadata holds `format = pt`, the package
//! version and the source checkpoint; `<name>.toml` beside it is the run's resolved config,
//! enough to rebuild the network (`gaa-eval --checkpoint model.safetensors` does).

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use data::io::atomic::write_bytes_atomic;

use crate::checkpoint;
use crate::error::TrainError;

/// What [`export`] wrote.
#[derive(Clone, Debug)]
pub struct ExportSummary {
    pub weights: PathBuf,
    pub config: PathBuf,
    /// The checkpoint folder exported.
    pub checkpoint: PathBuf,
    pub tensors: usize,
    pub parameters: usize,
}

pub use infer::exported::{config_beside, is_exported, load_exported};

/// Writes the model of `checkpoint` (a checkpoint or run folder, [`checkpoint::resolve`]) to
/// `out` (`.safetensors`) and its config to [`config_beside`]`(out)`, each atomically. Existing
/// files are an error unless `overwrite`.
pub fn export(checkpoint_path: &Path, out: &Path, overwrite: bool) -> Result<ExportSummary, TrainError> {
    if !out.extension().is_some_and(|e| e.eq_ignore_ascii_case("safetensors")) {
        return Err(TrainError::Usage(format!("--out {}: the file name must end in .safetensors", out.display())));
    }
    let config_out = config_beside(out);
    for p in [out, config_out.as_path()] {
        if p.exists() && !overwrite {
            return Err(TrainError::Usage(format!("{} exists: pass --overwrite to replace it", p.display())));
        }
    }
    let dir = checkpoint::resolve(checkpoint_path)?;
    let cfg = checkpoint::load_config(&dir)?;
    let device = Device::flex();
    let model = checkpoint::load_model(&dir, cfg.model.init(&device))?;
    let tensors = model.collect(None, None, true).len();
    let parameters = model.num_params();
    let mut store = SafetensorsStore::from_bytes(None)
        .with_to_adapter(BurnToPyTorchAdapter)
        .skip_enum_variants(true)
        .metadata("gaa_tso_version", env!("CARGO_PKG_VERSION"))
        .metadata("gaa_tso_checkpoint", dir.display().to_string());
    model.save_into(&mut store).map_err(|e| TrainError::checkpoint(out, format!("cannot encode the weights: {e}")))?;
    let bytes =
        store.get_bytes().map_err(|e| TrainError::checkpoint(out, format!("cannot encode the weights: {e}")))?;
    write_bytes_atomic(out, &bytes)?;
    write_bytes_atomic(&config_out, cfg.to_toml().as_bytes())?;
    Ok(ExportSummary { weights: out.to_path_buf(), config: config_out, checkpoint: dir, tensors, parameters })
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};
    use geom::Intrinsics;

    use model::GaaTso;

    use super::*;
    use crate::config::RunConfig;

    /// A tiny full model (every block type: ResNet encoder with BatchNorm, PMP-Net, ACA's
    /// linear layers, GCMF's LayerNorms and ConvGRU) saved as a checkpoint.
    fn tiny_checkpoint(dir: &Path) -> (RunConfig, GaaTso) {
        let text = "[data]\n[model.image]\nwidth = 8\n[model.gcmf]\nheads = 2\n[model.point]\nwidth = 16\n";
        let cfg = RunConfig::parse(text).unwrap();
        let device = Device::flex();
        let model = cfg.model.init(&device);
        let ck = dir.join("ck");
        std::fs::create_dir_all(&ck).unwrap();
        std::fs::write(ck.join(checkpoint::MODEL_FILE), &*model.clone().into_record().into_bytes().unwrap()).unwrap();
        std::fs::write(ck.join(checkpoint::CONFIG_FILE), cfg.to_toml()).unwrap();
        checkpoint::write_manifest(&ck, &[checkpoint::MODEL_FILE, checkpoint::CONFIG_FILE]);
        (cfg, model)
    }

    #[test]
    fn an_export_loads_back_to_the_same_network_and_uses_pytorch_names() {
        let dir = tempfile::tempdir().unwrap();
        let (cfg, model) = tiny_checkpoint(dir.path());
        let out = dir.path().join("model.safetensors");
        let summary = export(&dir.path().join("ck"), &out, false).unwrap();
        assert_eq!(summary.parameters, model.num_params());
        assert!(config_beside(&out).is_file());

        // PyTorch conventions in the file itself.
        let bytes = std::fs::read(&out).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let names: Vec<String> = file.names().into_iter().map(|n| n.to_string()).collect();
        assert_eq!(names.len(), summary.tensors);
        for want in
            ["image.encoder.stem_bn.weight", "image.encoder.stem_bn.running_var", "image.encoder.stem_conv.weight"]
        {
            assert!(names.iter().any(|n| n == want), "{want} not among {:?}", &names[..8]);
        }
        assert!(!names.iter().any(|n| n.ends_with(".gamma") || n.ends_with(".beta")), "Burn names left");
        let pe1 = names.iter().find(|n| n.ends_with("aca.2.gate.pe1.weight")).expect("the 1/1 stage's pe1");
        assert_eq!(file.tensor(pe1).unwrap().shape(), &[8, 10], "linear weights are [out, in]");
        let stem = file.tensor("image.encoder.stem_conv.weight").unwrap();
        assert_eq!(stem.shape(), &[64, 4, 7, 7]);

        // Back in: the same outputs on the same inputs.
        let device = Device::flex();
        device.seed(0xF68C); // the same draws in every run
        let (cfg2, loaded) = load_exported(&out, &device).unwrap();
        assert_eq!(cfg2.model, cfg.model);
        let (b, h, w, n) = (1, 32, 48, 64);
        let rgb = Tensor::<4>::random([b, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let depth = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.5, 1.0), &device);
        let points = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-0.3, 1.0), &device);
        let cams = vec![Intrinsics { fx: 40.0, fy: 40.0, cx: 24.0, cy: 16.0 }];
        let run = |m: &GaaTso| {
            let out = m.forward(rgb.clone(), depth.clone(), points.clone(), &cams, false);
            out.image.depth().into_data().try_to_vec::<f32>().unwrap()
        };
        assert_eq!(run(&model), run(&loaded));

        // Overwrites are refused; a missing config is named.
        let e = export(&dir.path().join("ck"), &out, false).unwrap_err().to_string();
        assert!(e.contains("--overwrite"), "{e}");
        std::fs::remove_file(config_beside(&out)).unwrap();
        let e = load_exported(&out, &device).unwrap_err().to_string();
        assert!(e.contains("model.toml") && e.contains("missing"), "{e}");
    }

    #[test]
    fn an_export_into_another_network_names_the_tensors() {
        let dir = tempfile::tempdir().unwrap();
        let (mut cfg, _) = tiny_checkpoint(dir.path());
        let out = dir.path().join("m.safetensors");
        export(&dir.path().join("ck"), &out, false).unwrap();
        cfg.model.image.width = 16;
        std::fs::write(config_beside(&out), cfg.to_toml()).unwrap();
        let e = load_exported(&out, &Device::flex()).unwrap_err().to_string();
        assert!(e.contains("do not fit"), "{e}");
    }
}
