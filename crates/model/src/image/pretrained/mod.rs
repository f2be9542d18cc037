//! Published weights for the image branch (`model.image.pretrained`; docs/design.md,
//! "Pretrained weights"), read from a `.safetensors` file or a `torch.save`d `.pth`/`.pt`:
//!
//! - `encoder = "resnet18" | "resnet34"`: a torchvision ImageNet state dict for the ResNet
//!   encoder ([`torchvision`]);
//! - `encoder = "msgchn"`: a checkpoint of MSG-CHN's published code (its `network`: the RGB
//!   encoder and the three hourglasses with their prediction convs) for the whole image branch
//!   ([`msgchn`]).
//!
//! Each key of the file must land on a tensor of the branch, or be one that the mapping skips by
//! design; each tensor of the published part must come from the file, with its shape. Anything
//! else is an error naming the keys, so a mislabelled or truncated file cannot half-load. The
//! file is read whole into memory: no tensor stays backed by it.

pub mod msgchn;
pub mod torchvision;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use burn::store::{ModuleSnapshot, ModuleStore, PytorchStore, SafetensorsStore, bridge};
use burn::tensor::TensorData;

use super::branch::ImageBranch;
use super::encoder::Encoder;
use crate::GaaTso;
use crate::weight_check::{check_applied, list};

/// A file that could not be read as, or does not fit, the branch's weights.
#[derive(Clone, Debug, PartialEq)]
pub struct PretrainedError {
    pub path: PathBuf,
    pub message: String,
}

impl fmt::Display for PretrainedError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

impl std::error::Error for PretrainedError {}

/// What a load did, for the run's log.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PretrainedSummary {
    /// Tensors of the branch set from the file.
    pub loaded: usize,
    /// Keys of the file that the mapping skips by design.
    pub skipped: usize,
    /// What was adapted on the way (e.g. "the stem's depth channel from the RGB mean").
    pub notes: Vec<String>,
}

/// Where one key of a published state dict goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum Target {
    /// The tensor at this module path.
    Module(String),
    /// Not part of this network by design.
    Skipped,
    /// Not a key of the published network.
    Unknown,
}

/// Tensors renamed to module paths, ready for [`apply_checked`].
pub(crate) struct Mapped {
    pub tensors: Vec<(String, TensorData)>,
    pub skipped: usize,
}

/// Maps every key of `state` with `target`; an unknown key is an error naming it (`what` names
/// the published network in the message).
pub(crate) fn map_keys(
    state: BTreeMap<String, TensorData>,
    target: impl Fn(&str) -> Target,
    what: &str,
) -> Result<Mapped, String> {
    let (mut tensors, mut unknown, mut skipped) = (Vec::new(), Vec::new(), 0);
    for (key, data) in state {
        match target(&key) {
            Target::Skipped => skipped += 1,
            Target::Unknown => unknown.push(key),
            Target::Module(path) => tensors.push((path, as_f32(&key, data)?)),
        }
    }
    if !unknown.is_empty() {
        return Err(format!(
            "{} key(s) that {what} does not have (is it another network or depth?): {}",
            unknown.len(),
            list(&unknown)
        ));
    }
    Ok(Mapped { tensors, skipped })
}

/// Any float or integer tensor as f32 (checkpoints may hold f16, f64).
fn as_f32(key: &str, data: TensorData) -> Result<TensorData, String> {
    let shape = data.shape().to_vec();
    let values: Vec<f32> = data.try_into_vec_as::<f32>().map_err(|e| format!("tensor `{key}` is not numeric: {e}"))?;
    Ok(TensorData::new(values, shape))
}

/// Sets `module`'s tensors from `tensors` (module paths, without enum variants when
/// `skip_enum_variants`) and checks the outcome: no shape mismatch, no tensor left over, and no
/// tensor of the module missing except where `may_keep_init(path)`. Returns how many were set.
pub(crate) fn apply_checked<M: ModuleSnapshot>(
    module: &mut M,
    tensors: Vec<(String, TensorData)>,
    may_keep_init: impl Fn(&str) -> bool,
    skip_enum_variants: bool,
) -> Result<usize, String> {
    let loaded = tensors.len();
    let tensors = tensors.into_iter().map(|(path, data)| bridge::from_data(data, path, None)).collect();
    let result = module.apply(tensors, None, None, skip_enum_variants);
    check_applied(&result, may_keep_init)?;
    Ok(loaded)
}

/// Every tensor of a state dict file, by key, in memory. `.safetensors` through Burn's
/// safetensors reader, `.pth`/`.pt` through its PyTorch reader. A training checkpoint that holds
/// its state dict under `net` (MSG-CHN's trainer), `state_dict` or `model` is looked into, and a
/// `module.` prefix (a model saved from `nn.DataParallel`) is dropped.
pub fn read_state_dict(path: &Path) -> Result<BTreeMap<String, TensorData>, PretrainedError> {
    let err = |message: String| PretrainedError { path: path.to_path_buf(), message };
    if !path.is_file() {
        return Err(err("no such file".into()));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let tensors = match ext.as_str() {
        "safetensors" => {
            let mut store = SafetensorsStore::from_file(path);
            store.get_all_tensors().map_err(|e| err(format!("not a readable safetensors file: {e}")))?.clone()
        }
        "pth" | "pt" => {
            let read = |key: Option<&str>| {
                let mut store = PytorchStore::from_file(path).map_indices_contiguous(false);
                if let Some(key) = key {
                    store = store.with_top_level_key(key);
                }
                store.get_all_tensors().cloned().map_err(|e| err(format!("not a readable PyTorch file: {e}")))
            };
            let nested = ["net", "state_dict", "model"];
            match read(None) {
                Ok(top) => match nested.iter().find(|k| top.keys().any(|key| key.starts_with(&format!("{k}.")))) {
                    Some(k) => read(Some(k))?,
                    None => top,
                },
                // A checkpoint whose other entries (optimiser, scheduler) the reader cannot take.
                Err(e) => nested.iter().find_map(|k| read(Some(k)).ok().filter(|t| !t.is_empty())).ok_or(e)?,
            }
        }
        _ => return Err(err(format!("unknown weight file type `.{ext}`: expected .safetensors, .pth or .pt"))),
    };
    let mut out = BTreeMap::new();
    for (key, tensor) in tensors {
        let data = bridge::into_data(tensor).map_err(|e| err(format!("tensor `{key}` cannot be read: {e}")))?;
        let key = key.strip_prefix("module.").map(str::to_string).unwrap_or(key);
        out.insert(key, data);
    }
    Ok(out)
}

/// The image branch of `model` from the file at `path`: torchvision weights for a ResNet
/// encoder, an MSG-CHN checkpoint for `encoder = "msgchn"`.
pub fn load_into_model(model: GaaTso, path: &Path) -> Result<(GaaTso, PretrainedSummary), PretrainedError> {
    let state = read_state_dict(path)?;
    let err = |message: String| PretrainedError { path: path.to_path_buf(), message };
    let GaaTso { image, point, aca, gcmf, plain, input_cloud } = model;
    let (image, summary) = match image {
        ImageBranch { encoder: Encoder::ResNet(e), stages } => {
            let (e, s) = torchvision::load(e, state).map_err(err)?;
            (ImageBranch { encoder: Encoder::ResNet(e), stages }, s)
        }
        branch @ ImageBranch { encoder: Encoder::MsgChn(_), .. } => msgchn::load(branch, state).map_err(err)?,
    };
    Ok((GaaTso { image, point, aca, gcmf, plain, input_cloud }, summary))
}

#[cfg(test)]
pub(crate) mod test_files {
    //! State dicts for the tests: values that identify their key and position, written to
    //! `.safetensors` files with the `safetensors` crate.

    use std::collections::BTreeMap;
    use std::path::Path;

    use burn::tensor::TensorData;

    /// Value `t + (j mod 97) / 100` for element `j` of the `t`-th key; counters (`[]` shapes
    /// named `num_batches_tracked`) are int64 7.
    pub fn state(keys: &[(String, Vec<usize>)]) -> BTreeMap<String, TensorData> {
        keys.iter()
            .enumerate()
            .map(|(i, (k, shape))| {
                if k.ends_with("num_batches_tracked") {
                    return (k.clone(), TensorData::new(vec![7i64], Vec::<usize>::new()));
                }
                let n: usize = shape.iter().product();
                let v: Vec<f32> = (0..n).map(|j| i as f32 + (j % 97) as f32 / 100.0).collect();
                (k.clone(), TensorData::new(v, shape.clone()))
            })
            .collect()
    }

    pub fn write_safetensors(path: &Path, state: &BTreeMap<String, TensorData>) {
        use safetensors::Dtype;
        let owned: Vec<(String, Vec<u8>, Vec<usize>, Dtype)> = state
            .iter()
            .map(|(k, d)| {
                let dtype = if k.ends_with("num_batches_tracked") { Dtype::I64 } else { Dtype::F32 };
                (k.clone(), d.as_bytes().to_vec(), d.shape().to_vec(), dtype)
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView)> = owned
            .iter()
            .map(|(k, b, s, d)| (k.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::tensor::serialize_to_file(views, None, path).unwrap();
    }

    pub fn f32s(data: &TensorData) -> Vec<f32> {
        data.clone().try_into_vec_as::<f32>().unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unreadable_files_are_errors_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        for (name, bytes) in [("w.safetensors", &b"\x08\0\0\0\0\0\0\0{\"a\":1}"[..]), ("w.pth", b"PK\x03\x04junk")] {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            let e = read_state_dict(&p).unwrap_err();
            assert_eq!(e.path, p);
        }
        let e = read_state_dict(&dir.path().join("none.pth")).unwrap_err();
        assert!(e.message.contains("no such file"), "{e}");
        let p = dir.path().join("w.ckpt");
        std::fs::write(&p, b"x").unwrap();
        assert!(read_state_dict(&p).unwrap_err().message.contains("unknown weight file type"));
    }

    /// A `torch.save` zip (written by `scripts/make_pth_fixture.py`) reads with its values, its
    /// state dict found under the checkpoint's `net` entry and the `module.` prefix dropped.
    #[test]
    fn a_pth_file_reads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torchvision_stem.pth");
        let st = read_state_dict(&path).unwrap();
        let keys: Vec<&str> = st.keys().map(|k| k.as_str()).collect();
        assert_eq!(
            keys,
            ["bn1.bias", "bn1.num_batches_tracked", "bn1.running_mean", "bn1.running_var", "bn1.weight", "fc.bias"]
        );
        let v = test_files::f32s(&st["bn1.running_var"]);
        assert_eq!(v.len(), 64);
        assert!((v[5] - 3.05).abs() < 1e-6, "tensor 3, element 5: {}", v[5]);
        let nested = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/msgchn_style.pth");
        let st = read_state_dict(&nested).unwrap();
        assert_eq!(st.keys().collect::<Vec<_>>(), ["depth_decoder1.prdct.3.bias"]);
        assert_eq!(test_files::f32s(&st["depth_decoder1.prdct.3.bias"]), [0.0]);
    }
}
