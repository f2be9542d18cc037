//! The PyTorch parity fixtures for the unit tests (docs/weights.md, "Parity with the PyTorch references"): weights with
//! the reference implementations' own names, inputs and outputs, written by
//! `scripts/make_parity_fixtures.py` into `tests/fixtures/parity/`. Each block's test loads its
//! fixture through the same readers as published weights (`image::pretrained`, Burn's store with
//! its PyTorch adapter) and requires the outputs to match to 1e-4.

use std::collections::BTreeMap;
use std::path::PathBuf;

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};

use crate::image::pretrained::read_state_dict;
use crate::weight_check::load_pytorch_named;

/// The tolerance of every comparison: `|got − want| ≤ 1e-4 · max(1, |want|)`.
pub const TOLERANCE: f32 = 1e-4;

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity").join(name)
}

/// Every tensor of the fixture file `name`, by key.
pub fn tensors(name: &str) -> BTreeMap<String, TensorData> {
    read_state_dict(&fixture(name)).unwrap()
}

/// The tensor `key` of `io` on `device`.
pub fn tensor<const D: usize>(io: &BTreeMap<String, TensorData>, key: &str, device: &Device) -> Tensor<D> {
    Tensor::from_data(io[key].clone(), device)
}

/// Sets every tensor of `module` from the PyTorch state dict in the fixture `name`, its keys
/// renamed by the `(regex, replacement)` pairs of `renames`, read as any PyTorch-named file is
/// ([`load_pytorch_named`]): every tensor of the module set and every key of the file used.
pub fn load_pytorch<M: ModuleSnapshot>(module: &mut M, name: &str, renames: &[(&str, &str)]) {
    let mut store = SafetensorsStore::from_file(fixture(name));
    for (from, to) in renames {
        store = store.with_key_remapping(*from, *to);
    }
    load_pytorch_named(module, store).unwrap_or_else(|e| panic!("{name}: {e}"));
}

/// Panics, naming `what` and the worst element, unless `got` equals `want` within
/// [`TOLERANCE`].
pub fn assert_matches<const D: usize>(got: Tensor<D>, want: &TensorData, what: &str) {
    assert_eq!(got.dims().as_slice(), want.shape().as_slice(), "{what}: shape");
    let got = got.into_data().try_to_vec::<f32>().unwrap();
    let want = want.clone().try_into_vec_as::<f32>().unwrap();
    let (mut worst, mut at) = (0f32, 0);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        let e = (g - w).abs() / w.abs().max(1.0);
        if e > worst || e.is_nan() {
            (worst, at) = (e, i);
        }
    }
    eprintln!("{what}: largest relative error {worst:.1e} (element {at} of {})", got.len());
    assert!(
        worst <= TOLERANCE,
        "{what}: element {at} is {} against PyTorch's {} (relative error {worst:e})",
        got[at],
        want[at]
    );
}
