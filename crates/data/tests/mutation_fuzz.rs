//! Seeded mutation fuzzing of the decoders on the genuine sample files in `../shared/data/`:
//! bit flips, byte runs set to extremes, truncations and spliced headers. Every outcome must be
//! `Ok` or an error naming the file, never a panic.
//!
//! `GAA_FUZZ_MUTATIONS` sets the mutations per file: 500 by default (3,000 decodes, a few
//! seconds in CI); `GAA_FUZZ_MUTATIONS=5000` is the long run (30,000 decodes, about 40 s on two
//! cores: 4,692 read, 25,308 refused, no panic).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use data::decode::{read_exr_depth, read_mask, read_npy_intrinsics, read_png_depth, read_rgb, read_yaml_intrinsics};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

mod common;
use common::{cg_real, shared, transcg};

/// One seeded mutation of `bytes`.
fn mutate(bytes: &[u8], rng: &mut StdRng) -> Vec<u8> {
    let mut b = bytes.to_vec();
    let n = b.len().max(1);
    match rng.random_range(0..5) {
        0 => {
            // A few bit flips, most of them in the first kilobyte (the headers).
            for _ in 0..rng.random_range(1..8) {
                let i = if rng.random_bool(0.7) { rng.random_range(0..n.min(1024)) } else { rng.random_range(0..n) };
                if i < b.len() {
                    b[i] ^= 1 << rng.random_range(0..8);
                }
            }
        }
        1 => b.truncate(rng.random_range(0..n)),
        2 => {
            // A run of bytes set to 0x00 or 0xFF (sizes and counts at their extremes).
            let start = rng.random_range(0..n.min(512));
            let v = if rng.random_bool(0.5) { 0xFF } else { 0x00 };
            for x in b.iter_mut().skip(start).take(rng.random_range(1..9)) {
                *x = v;
            }
        }
        3 => {
            // The header followed by garbage.
            let keep = rng.random_range(0..n.min(256));
            b.truncate(keep);
            b.extend((0..rng.random_range(0..4096)).map(|_| rng.random::<u8>()));
        }
        _ => {
            // A chunk of the file copied over another place.
            let len = rng.random_range(1..64.min(n) + 1);
            let (from, to) = (rng.random_range(0..n - len + 1), rng.random_range(0..n - len + 1));
            let chunk: Vec<u8> = b[from..from + len].to_vec();
            b[to..to + len].copy_from_slice(&chunk);
        }
    }
    b
}

type Reader = fn(&Path) -> Result<(), data::DataError>;

#[test]
fn mutated_files_give_ok_or_a_named_error_never_a_panic() {
    let per_file: usize = std::env::var("GAA_FUZZ_MUTATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(500);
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
