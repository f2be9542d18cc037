//! Seeded mutation fuzzing of the decoders on the genuine sample files in `../shared/data/`
//! (EXR, JPEG, PNG, YAML, NPY), of the JSON metadata (ClearGrasp's `*-masks.json`, TransCG's
//! root and scene `metadata.json`) and, with the `ood` feature, of an OOD HDF5 file written by
//! the HDF5 C library: bit flips, byte runs set to extremes, truncations and spliced headers.
//! Every outcome must be `Ok` or an error naming the file, never a panic.
//!
//! `GAA_FUZZ_MUTATIONS` sets the mutations per file: 500 by default (a few seconds in CI);
//! `GAA_FUZZ_MUTATIONS=5000` is the long run.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use data::io::decode::{
    read_exr_depth, read_mask, read_npy_intrinsics, read_png_depth, read_rgb, read_yaml_intrinsics,
};
use rand::SeedableRng;
use rand::rngs::StdRng;

mod common;
use common::mutate::{fuzz, mutate};
use common::{cg_real, shared, transcg, transcg_layout};
use data::datasets::{ClearGraspSynthetic, TrainTest, TransCg, TransCgCamera};

type Reader = fn(&Path) -> Result<(), data::DataError>;

fn mutations_per_file() -> usize {
    std::env::var("GAA_FUZZ_MUTATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(500)
}

#[test]
fn mutated_files_give_ok_or_a_named_error_never_a_panic() {
    let per_file = mutations_per_file();
    let readers: Vec<(std::path::PathBuf, &str, Reader)> = vec![
        (cg_real("000000080-opaque-depth-img.exr"), "exr", |p| read_exr_depth(p).map(drop)),
        (cg_real("000000080-transparent-rgb-img.jpg"), "jpg", |p| read_rgb(p).map(drop)),
        (cg_real("000000080-mask.png"), "png", |p| read_mask(p).map(drop)),
        (cg_real("camera_intrinsics.yaml"), "yaml", |p| read_yaml_intrinsics(p).map(drop)),
        (transcg("scene0/0/depth1.png"), "png", |p| read_png_depth(p, 1e-3).map(drop)),
        (shared().join("transcg-sample/camera_intrinsics/1-camIntrinsics-D435.npy"), "npy", |p| {
            read_npy_intrinsics(p).map(drop)
        }),
    ];
    let dir = tempfile::tempdir().unwrap();
    let (mut ok, mut refused) = (0usize, 0usize);
    for (k, (source, ext, read)) in readers.iter().enumerate() {
        let bytes = std::fs::read(source).unwrap();
        let mut rng = StdRng::seed_from_u64(0xF022 + k as u64);
        for m in 0..per_file {
            let path = dir.path().join(format!("m{k}-{m}.{ext}"));
            std::fs::write(&path, mutate(&bytes, &mut rng)).unwrap();
            match catch_unwind(AssertUnwindSafe(|| read(&path))) {
                Ok(Ok(())) => ok += 1,
                Ok(Err(e)) => {
                    assert!(e.to_string().contains(path.to_str().unwrap()), "the error does not name the file: {e}");
                    refused += 1;
                }
                Err(_) => panic!("{} panicked on mutation {m} of {}", path.display(), source.display()),
            }
            std::fs::remove_file(&path).unwrap();
        }
    }
    eprintln!("{} mutations: {ok} read, {refused} refused with the file named", ok + refused);
    assert_eq!(ok + refused, readers.len() * per_file);
}

/// The JSON metadata the readers take sizes, fields of view and scene lists from.
#[test]
fn mutated_metadata_give_ok_or_a_named_error_never_a_panic() {
    let per_file = mutations_per_file();
    let dir = tempfile::tempdir().unwrap();
    let masks =
        shared().join("cleargrasp-sample/synthetic-val/square-plastic-bottle-val/json-files/000000000-masks.json");
    let target = dir.path().join("000000000-masks.json");
    let read = || ClearGraspSynthetic::read_intrinsics(&target, (960, 540)).map(drop);
    let (mut ok, mut refused) = fuzz(&std::fs::read(&masks).unwrap(), &target, &target, 0x15_0001, per_file, &read);

    let layout = dir.path().join("transcg");
    transcg_layout(&layout);
    let open = || TransCg::open(&layout, TrainTest::Test, &[TransCgCamera::D435]).map(drop);
    for (k, file) in ["metadata.json", "scene0/metadata.json"].iter().enumerate() {
        let target = layout.join(file);
        let original = std::fs::read(&target).unwrap();
        let (a, b) = fuzz(&original, &target, &layout, 0x15_0002 + k as u64, per_file, &open);
        ok += a;
        refused += b;
    }
    eprintln!("{} metadata mutations: {ok} read, {refused} refused with the file named", ok + refused);
    assert_eq!(ok + refused, 3 * per_file);
}

/// An OOD file written by the HDF5 C library (as h5py writes them), mutated: the reader checks
/// the header's sizes before reading, so a bad file is an error, never a huge allocation.
#[cfg(feature = "ood")]
#[test]
fn mutated_hdf5_files_give_ok_or_a_named_error_never_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let original = dir.path().join("original.h5");
    common::write_h5(&original, 8, 6, 1.0);
    let target = dir.path().join("mutated.h5");
    let read = || data::datasets::ood::read_ood_file(&target, "ood/x".into()).map(drop);
    let (ok, refused) =
        fuzz(&std::fs::read(&original).unwrap(), &target, &target, 0x15_0003, mutations_per_file(), &read);
    eprintln!("{} HDF5 mutations: {ok} read, {refused} refused with the file named", ok + refused);
}
