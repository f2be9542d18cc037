//! Seeded mutations of a file's bytes for the fuzz tests (the data crate's decoders, and through
//! `#[path]` the trainer's config and checkpoint readers): bit flips, truncations, byte runs set
//! to extremes, headers followed by garbage, chunks copied over other places.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

/// One seeded mutation of `bytes`.
pub fn mutate(bytes: &[u8], rng: &mut StdRng) -> Vec<u8> {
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

/// Writes `per_file` seeded mutations of `original` to `target`, one at a time, and runs `read`
/// on each: it must return `Ok` or an error naming a file under `named` (the target itself, or the
/// dataset root when the file names others, as a scene list does). Returns (read, refused).
pub fn fuzz<E: std::fmt::Display>(
    original: &[u8],
    target: &Path,
    named: &Path,
    seed: u64,
    per_file: usize,
    read: &dyn Fn() -> Result<(), E>,
) -> (usize, usize) {
    let mut rng = StdRng::seed_from_u64(seed);
    let (mut ok, mut refused) = (0, 0);
    for m in 0..per_file {
        std::fs::write(target, mutate(original, &mut rng)).unwrap();
        match catch_unwind(AssertUnwindSafe(read)) {
            Ok(Ok(())) => ok += 1,
            Ok(Err(e)) => {
                assert!(
                    e.to_string().contains(named.to_str().unwrap()),
                    "the error names no file under {}: {e}",
                    named.display()
                );
                refused += 1;
            }
            Err(_) => panic!("{} panicked on mutation {m}", target.display()),
        }
    }
    std::fs::write(target, original).unwrap();
    (ok, refused)
}
