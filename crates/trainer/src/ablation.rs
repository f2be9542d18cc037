//! The synthetic ablation benchmark (`gaa-ablation`): the rows of the paper's Table 5 (fusion
//! scales) and Table 6 (aggregation), each trained with several seeds on the same synthetic
//! scenes and scored on the same held-out scenes, with the raw sensor depth as a reference row.
//! The report (`docs/results/ablation.md` in the repository) gives mean ± standard deviation per
//! row, the per-seed figures, the learning curves and a chart.
//!
//! Every run lives in `<out>/<row>/seed<S>/`; a run whose `ablation.json` exists is not trained
//! again, so an interrupted benchmark continues where it stopped.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use data::SampleSource;
use data::io::atomic::write_atomic;
use model::aca::Aggregation;
use model::{GaaTsoConfig, Scale};
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::device::DeviceSpec;
use crate::error::TrainError;
use crate::eval::{EvalOptions, PredictionSource, evaluate_split, open_tests};
use crate::history::EpochRecord;
use crate::metrics::Metrics;
use crate::predict::Predictor;
use crate::train::{TrainOptions, train};

/// One configuration of the benchmark.
#[derive(Clone, Debug)]
pub struct Row {
    /// Folder name of its runs.
    pub slug: &'static str,
    /// The paper's tables the row appears in, with its name there.
    pub labels: &'static [(&'static str, &'static str)],
    pub model: GaaTsoConfig,
}

/// The rows, from the base config's `[model]` (encoder, width, PMP-Net, ACA settings): Table 5 as
/// increments (docs/design.md, "Plain fusion": Baseline; +3D = plain fusion everywhere; GCMF at 1/4
/// with plain fusion at 1/2 and 1/1; GCMF at 1/4 and 1/2 with plain at 1/1; GCMF everywhere),
/// Table 6 with GCMF everywhere and each aggregation. Table 6's ACA row is Table 5's last row:
/// trained once.
pub fn rows(base: &GaaTsoConfig) -> Vec<Row> {
    use Scale::{Full, Half, Quarter};
    let with = |point_branch: bool, scales: Vec<Scale>, agg: Aggregation| {
        let mut m = base.clone();
        m.point_branch = point_branch;
        m.plain_fusion = true;
        m.fusion_scales = scales;
        m.aca.aggregation = agg;
        m
    };
    let all = || vec![Quarter, Half, Full];
    vec![
        Row { slug: "baseline", labels: &[("5", "Baseline")], model: with(false, vec![], Aggregation::Aca) },
        Row { slug: "plus_3d", labels: &[("5", "+3D")], model: with(true, vec![], Aggregation::Aca) },
        Row { slug: "gcmf_q", labels: &[("5", "GCMF_1/4")], model: with(true, vec![Quarter], Aggregation::Aca) },
        Row { slug: "gcmf_qh", labels: &[("5", "GCMF_1/2")], model: with(true, vec![Quarter, Half], Aggregation::Aca) },
        Row { slug: "ours", labels: &[("5", "Ours"), ("6", "ACA")], model: with(true, all(), Aggregation::Aca) },
        Row { slug: "agg_none", labels: &[("6", "none")], model: with(true, all(), Aggregation::None) },
        Row { slug: "agg_knn", labels: &[("6", "KNN")], model: with(true, all(), Aggregation::Knn) },
        Row { slug: "agg_ball", labels: &[("6", "ball query")], model: with(true, all(), Aggregation::Ball) },
    ]
}

/// What one trained run scored, saved as `ablation.json` in its folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    pub row: String,
    pub seed: u64,
    /// Object pixels (TransCG protocol) and all valid pixels, on the test scenes.
    pub masked: Metrics,
    pub all: Metrics,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    pub params: usize,
    pub history: Vec<EpochRecord>,
}

/// How `gaa-ablation` runs.
pub struct AblationOptions {
    pub out: PathBuf,
    pub seeds: Vec<u64>,
    pub device: DeviceSpec,
    /// Only the rows whose slug is listed (empty = all).
    pub only: Vec<String>,
    /// No line per run (errors are still reported).
    pub quiet: bool,
}

/// Trains (or reuses) one run and scores its last checkpoint on the first test split.
fn run_one(
    base: &RunConfig,
    row: &Row,
    seed: u64,
    test: &Arc<dyn SampleSource>,
    opts: &AblationOptions,
) -> Result<RunResult, TrainError> {
    let dir = opts.out.join(row.slug).join(format!("seed{seed}"));
    let done = dir.join("ablation.json");
    if let Ok(text) = std::fs::read_to_string(&done)
        && let Ok(r) = serde_json::from_str::<RunResult>(&text)
    {
        if !opts.quiet {
            eprintln!("{} seed {seed}: done before, reusing {}", row.slug, done.display());
        }
        return Ok(r);
    }
    let mut cfg = base.clone();
    cfg.model = row.model.clone();
    cfg.train.seed = seed;
    let mut topts = TrainOptions::new(dir.clone(), vec![opts.device.clone()]);
    topts.progress = crate::progress::ProgressMode::Quiet;
    topts.resume = dir.join(crate::checkpoint::CONFIG_FILE).exists();
    let t0 = Instant::now();
    let summary = train(&cfg, &topts)?;
    let train_seconds = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let (predictor, _, _) = Predictor::from_checkpoint(&summary.last, opts.device.device()?)?;
    let params = burn::module::Module::num_params(predictor.model());
    let eval_opts = EvalOptions { panels: 2, progress: false, ..EvalOptions::new(cfg.train.protocol) };
    let source = PredictionSource::Model(Box::new(predictor));
    let report = evaluate_split(test.clone(), &cfg.data.preprocess, &source, &eval_opts, &dir.join("eval/panels"))?;
    let result = RunResult {
        row: row.slug.into(),
        seed,
        masked: report.masked,
        all: report.all,
        train_seconds,
        eval_seconds: t1.elapsed().as_secs_f64(),
        params,
        history: summary.history,
    };
    let json = serde_json::to_string_pretty(&result).expect("plain values");
    write_atomic(&done, |w| w.write_all(json.as_bytes()))?;
    Ok(result)
}

/// The runs of each row, in row order, one entry per seed.
pub type RowResults = Vec<(Row, Vec<RunResult>)>;

/// What the benchmark measured: every row's runs and the raw depth's scores.
pub struct AblationResults {
    pub rows: RowResults,
    /// The raw sensor depth on object pixels and on all valid pixels.
    pub raw_masked: Metrics,
    pub raw_all: Metrics,
}

/// The split every row is scored on: the config's first test split.
pub fn test_split(base: &RunConfig) -> Result<Arc<dyn SampleSource>, TrainError> {
    Ok(open_tests(&base.data.test)?.remove(0))
}

/// Scores the raw sensor depth on `test` (the reference row).
pub fn score_raw(base: &RunConfig, test: Arc<dyn SampleSource>, out: &Path) -> Result<(Metrics, Metrics), TrainError> {
    let opts = EvalOptions { panels: 0, progress: false, ..EvalOptions::new(base.train.protocol) };
    let raw = evaluate_split(test, &base.data.preprocess, &PredictionSource::Raw, &opts, &out.join("raw/panels"))?;
    Ok((raw.masked, raw.all))
}

/// The whole benchmark: every row × seed, then the raw-depth row.
pub fn run(base: &RunConfig, opts: &AblationOptions) -> Result<AblationResults, TrainError> {
    let test = test_split(base)?;
    let mut out = Vec::new();
    let selected: Vec<Row> = rows(&base.model)
        .into_iter()
        .filter(|r| opts.only.is_empty() || opts.only.iter().any(|o| o == r.slug))
        .collect();
    let total = selected.len() * opts.seeds.len();
    let started = Instant::now();
    for (i, row) in selected.into_iter().enumerate() {
        let mut results = Vec::new();
        for (j, &seed) in opts.seeds.iter().enumerate() {
            let n = i * opts.seeds.len() + j + 1;
            let minutes = started.elapsed().as_secs_f64() / 60.0;
            if !opts.quiet {
                eprintln!("[{n}/{total}] {} seed {seed} ({minutes:.0} min elapsed)", row.slug);
            }
            let r = run_one(base, &row, seed, &test, opts)?;
            if !opts.quiet {
                let m = &r.masked;
                eprintln!(
                    "[{n}/{total}] {} seed {seed}: object RMSE {:.4}, δ1.05 {:.2} ({:.0} s training)",
                    row.slug, m.rmse, m.delta_105, r.train_seconds
                );
            }
            results.push(r);
        }
        out.push((row, results));
    }
    let (raw_masked, raw_all) = score_raw(base, test, &opts.out)?;
    Ok(AblationResults { rows: out, raw_masked, raw_all })
}

/// Mean and sample standard deviation (0 for a single value).
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// Per metric, mean and sd over the runs of one row.
pub fn summarise(results: &[RunResult], pick: fn(&RunResult) -> Metrics) -> [(f64, f64); 6] {
    std::array::from_fn(|m| mean_sd(&results.iter().map(|r| pick(r).values()[m]).collect::<Vec<_>>()))
}

/// Reads back the saved results of a finished benchmark (for re-writing the report).
pub fn load_saved(out: &Path, base: &GaaTsoConfig, seeds: &[u64]) -> RowResults {
    rows(base)
        .into_iter()
        .map(|row| {
            let results = seeds
                .iter()
                .filter_map(|s| {
                    let p = out.join(row.slug).join(format!("seed{s}")).join("ablation.json");
                    serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()
                })
                .collect();
            (row, results)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_the_papers_increments() {
        let rows = rows(&GaaTsoConfig::default());
        assert_eq!(rows.len(), 8);
        for r in &rows {
            r.model.validate().unwrap_or_else(|e| panic!("{}: {e}", r.slug));
        }
        assert!(!rows[0].model.point_branch);
        assert!(rows[1].model.point_branch && rows[1].model.fusion_scales.is_empty() && rows[1].model.plain_fusion);
        assert_eq!(rows[3].model.fusion_scales, vec![Scale::Quarter, Scale::Half]);
        assert_eq!(rows[5].model.aca.aggregation, Aggregation::None);
        assert!(!rows[6].model.aca.is_gated() && rows[4].model.aca.is_gated(), "knn ungated, ACA gated");
    }

    #[test]
    fn mean_and_sample_sd() {
        let (m, s) = mean_sd(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
        assert_eq!(mean_sd(&[4.0]), (4.0, 0.0));
    }
}
