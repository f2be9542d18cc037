//! Records the git commit the binaries are built from (`GAA_GIT_COMMIT`, written into each
//! run's `run.json`), when they are built in a git checkout with `git` available.

use std::path::Path;
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let git = root.join(".git");
    if !git.join("HEAD").is_file() {
        return;
    }
    // A new commit moves the branch HEAD names (a loose ref, or packed-refs).
    println!("cargo:rerun-if-changed={}", git.join("HEAD").display());
    if let Ok(head) = std::fs::read_to_string(git.join("HEAD"))
        && let Some(r) = head.strip_prefix("ref: ")
    {
        let loose = git.join(r.trim());
        if loose.is_file() {
            println!("cargo:rerun-if-changed={}", loose.display());
        }
    }
    if git.join("packed-refs").is_file() {
        println!("cargo:rerun-if-changed={}", git.join("packed-refs").display());
    }
    let out = Command::new("git").arg("-C").arg(&root).args(["rev-parse", "--short=12", "HEAD"]).output();
    if let Ok(out) = out
        && out.status.success()
    {
        let commit = String::from_utf8_lossy(&out.stdout).trim().to_string();
        if !commit.is_empty() {
            println!("cargo:rustc-env=GAA_GIT_COMMIT={commit}");
        }
    }
}
