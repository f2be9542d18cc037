//! Mutation fuzzing of the files `gaa-train` and `gaa-eval` read besides images: every config
//! of `configs/` (read and validated), and each file of a real checkpoint (the model, optimiser
//! and scheduler records, the loop state, the config copy, the `last.json` pointer). Every
//! outcome is `Ok` or an error naming the file, never a panic.
//!
//! `GAA_FUZZ_MUTATIONS` sets the mutations per file (200 by default; the long run 2000).

use std::path::Path;

use burn::optim::AdamConfig;
use burn::tensor::Device;
use trainer::TrainError;
use trainer::checkpoint::{self, Checkpoints};
use trainer::config::RunConfig;
use trainer::run::schedule::MultiStepLr;

#[path = "../../data/tests/common/mutate.rs"]
mod mutate;
use mutate::fuzz;

mod common;
use common::cli::{TRAIN, ok, s, tiny_config, write};

/// A checkpoint reader under test.
type Reader<'a> = dyn Fn() -> Result<(), TrainError> + 'a;

fn mutations_per_file() -> usize {
    std::env::var("GAA_FUZZ_MUTATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(200)
}

#[test]
fn mutated_configs_give_ok_or_a_named_error_never_a_panic() {
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("config.toml");
    let read = || -> Result<(), TrainError> { Ok(RunConfig::load(&target)?.validate()?) };
    let (mut ok, mut refused, mut files) = (0, 0, 0);
    let mut entries: Vec<_> = std::fs::read_dir(&configs).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for (k, path) in entries.iter().filter(|p| p.extension().is_some_and(|e| e == "toml")).enumerate() {
        let original = std::fs::read(path).unwrap();
        // Every error names the file (validation errors the field too, after the file's name).
        let (a, b) = fuzz(&original, &target, &target, 0xC0F1 + k as u64, mutations_per_file(), &read);
        ok += a;
        refused += b;
        files += 1;
    }
    assert!(files >= 4, "configs/ holds {files} configs");
    eprintln!("{} config mutations of {files} files: {ok} valid, {refused} refused", ok + refused);
}

#[test]
fn mutated_checkpoint_files_give_ok_or_a_named_error_never_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(1));
    let run = dir.path().join("run");
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&run)]);
    let ck = run.join("checkpoints/epoch-0001");
    let config = checkpoint::load_config(&ck).unwrap();
    let model = config.model.init(&Device::flex());
    let per_file = mutations_per_file();

    let load_model = || checkpoint::load_model(&ck, model.clone()).map(drop).map_err(TrainError::from);
    let load_optim = || checkpoint::load_optim(&ck, AdamConfig::new().init()).map(drop);
    let load_scheduler = || checkpoint::load_scheduler(&ck, &mut MultiStepLr::new(1e-3, 0.1, &[2], 2));
    let load_state = || checkpoint::load_state(&ck).map(drop);
    let load_config = || checkpoint::load_config(&ck).map(drop).map_err(TrainError::from);
    let last = || Checkpoints::new(&run).last().map(drop);
    let readers: [(&str, &Reader); 6] = [
        ("epoch-0001/model.bpk", &load_model),
        ("epoch-0001/optim.bpk", &load_optim),
        ("epoch-0001/scheduler.bpk", &load_scheduler),
        ("epoch-0001/state.toml", &load_state),
        ("epoch-0001/config.toml", &load_config),
        ("last.json", &last),
    ];
    // With checksums.json the CRC refuses nearly every mutation before Burn's decoders see it;
    // without it (and --trust-unverified) the decoders themselves get the mutated bytes, so their
    // panics (caught and named) are exercised too.
    let manifest = ck.join("checksums.json");
    let manifest_bytes = std::fs::read(&manifest).unwrap();
    for checked in [true, false] {
        if !checked {
            std::fs::remove_file(&manifest).unwrap();
            checkpoint::set_trust_unverified(true);
        }
        for (k, (file, read)) in readers.iter().enumerate() {
            let target = run.join("checkpoints").join(file);
            let original = std::fs::read(&target).unwrap();
            let seed = 0xC4EC + k as u64 + if checked { 0 } else { 0x100 };
            let (a, b) = fuzz(&original, &target, &target, seed, per_file, *read);
            let with = if checked { "with" } else { "without" };
            eprintln!("{file} ({with} checksums): {per_file} mutations, {a} read, {b} refused with the file named");
            if !checked && file.ends_with(".bpk") && !file.contains("scheduler") {
                assert!(a > 0, "{file}: no mutation got past the decoder, so its refusals test nothing");
            }
        }
    }
    // The originals are back in place and load, checked again.
    std::fs::write(&manifest, manifest_bytes).unwrap();
    checkpoint::set_trust_unverified(false);
    checkpoint::load_model(&ck, model).unwrap();
}
