//! Running the binaries from the integration tests: their paths, a tiny training config, and
//! helpers that run a command and show its stderr.
#![allow(dead_code)] // each test file uses some of them

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub const TRAIN: &str = env!("CARGO_BIN_EXE_gaa-train");
pub const EVAL: &str = env!("CARGO_BIN_EXE_gaa-eval");
pub const INFER: &str = env!("CARGO_BIN_EXE_gaa-infer");
pub const EXPORT: &str = env!("CARGO_BIN_EXE_gaa-export");
pub const ABLATION: &str = env!("CARGO_BIN_EXE_gaa-ablation");

/// The quickstart recipe shrunk to seconds: 64×48 scenes, a narrow MSG-CHN, 8 training scenes.
pub fn tiny_config(epochs: usize) -> String {
    format!(
        r#"
[data]
preprocess = {{ width = 64, height = 48 }}
num_workers = 2

[[data.train]]
kind = "synthetic"
scenes = 8
seed = 1
scene = {{ width = 64, height = 48 }}

[[data.test]]
kind = "synthetic"
scenes = 4
seed = 2
scene = {{ width = 64, height = 48 }}

[model]
image = {{ encoder = "msgchn", width = 8 }}
point = {{ width = 32 }}

[train]
epochs = {epochs}
batch_size = 4
lr = 2e-3
lr_milestones = [2]
num_points = 128
"#
    )
}

pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

pub fn run(bin: &str, args: &[&str]) -> Output {
    let out = Command::new(bin).args(args).output().unwrap();
    eprintln!("{bin} {args:?}\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

pub fn ok(bin: &str, args: &[&str]) -> Output {
    let out = run(bin, args);
    assert!(out.status.success(), "{bin} {args:?} failed");
    out
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
