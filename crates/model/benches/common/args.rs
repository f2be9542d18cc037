//! The flags of every custom benchmark of the workspace (`full_model`, `image_branch`, the
//! trainer's `throughput`), one set with one meaning, given after `--`:
//!
//! ```text
//! cargo bench -p model --bench full_model -- --backends flex --parts forward,train --batch 4
//! ```
//!
//! A bench reads the flags it has a use for and says so in its `--help`; `criterion` benches
//! (`geom`'s, `data`'s) take criterion's own flags instead.

// Each bench uses the flags it has a use for.
#![allow(dead_code)]

use clap::Parser;

#[derive(Parser, Debug, Clone)]
#[command(about = "Benchmark flags shared by the workspace's custom benches")]
pub struct BenchArgs {
    /// Backends to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "flex,ndarray")]
    pub backends: Vec<String>,
    /// Sections of the bench to run, comma-separated (each bench lists its own; default: all).
    #[arg(long, value_delimiter = ',')]
    pub parts: Vec<String>,
    /// Images per batch (the bench's default when not given).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Timed steps or runs per case (the bench's default when not given).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Skip the untimed warm-up run before the timed ones.
    #[arg(long)]
    pub no_warmup: bool,
    /// One run of the smallest case only.
    #[arg(long)]
    pub quick: bool,
    /// Plain autodiff in training steps (gradient checkpointing is on by default, as in
    /// `gaa-train`).
    #[arg(long)]
    pub no_checkpointing: bool,
    /// GCMF pixels per cross-attention chunk (`model.gcmf.chunk_pixels`).
    #[arg(long)]
    pub chunk: Option<usize>,
    /// MiB of chunk activations a training step's forward may keep per GCMF stage
    /// (`model.gcmf.kept_activations_mib`; 0 recomputes every chunk).
    #[arg(long)]
    pub kept_mib: Option<usize>,
    /// Rows of the benchmark to time in the throughput bench's `rows` part, by slug,
    /// comma-separated (default: all; the Baseline is always timed, first).
    #[arg(long, value_delimiter = ',')]
    pub rows: Vec<String>,
    /// Passed by `cargo bench` to every bench binary; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

impl BenchArgs {
    /// The flags of this run; `--help` prints them, a wrong one is a usage error.
    pub fn get() -> Self {
        Self::parse()
    }

    /// Whether `--backends` names `name`.
    pub fn backend(&self, name: &str) -> bool {
        self.backends.iter().any(|b| b.trim() == name)
    }

    /// Whether row `slug` of the benchmark is timed (`--rows`; all by default).
    pub fn row(&self, slug: &str) -> bool {
        self.rows.is_empty() || self.rows.iter().any(|r| r.trim() == slug)
    }

    /// Whether section `name` runs: `--parts` names it, or no `--parts` was given and the section
    /// runs by default.
    pub fn part(&self, name: &str, by_default: bool) -> bool {
        if self.parts.is_empty() { by_default } else { self.parts.iter().any(|p| p.trim() == name) }
    }
}
