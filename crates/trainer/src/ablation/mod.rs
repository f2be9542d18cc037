//! The synthetic ablation benchmark (`gaa-ablation`): the rows of the paper's Table 5 (fusion
//! scales) and Table 6 (aggregation), each trained with several seeds on the same synthetic
//! scenes and scored on the same held-out scenes, with the raw sensor depth as a reference row.
//! The report (`docs/results/ablation.md` in the repository) gives mean ± standard deviation per
//! row, the per-seed figures, the learning curves and a chart.
//!
//! Rows are paired (docs/design.md, "Paired rows"): every run of a seed starts from the same
//! image weights ([`model::GaaTsoConfig::init_seeded`]), and the control row
//! `baseline_preheads` has the fused rows' pre-fusion heads and loss terms without the point
//! branch, so `row − control` per seed is the effect of the point branch alone. The oracle row
//! `oracle_cloud` feeds Ours the ground-truth cloud: it bounds what the 3D path can bring.
//!
//! Every run lives in `<out>/<row>/seed<S>/`. A run whose `ablation.json` exists is not trained
//! again, and one that stopped part-way resumes from its last checkpoint (bit for bit, as
//! `gaa-train --resume`), so a benchmark can span several sessions. Each `ablation.json`
//! records the hash of the run's resolved config; a saved run whose config differs from the
//! one asked for is refused, never reused.

pub mod report;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use data::SampleSource;
use data::io::atomic::write_atomic;
use model::aca::Aggregation;
use model::fusion::start::FusionStart;
use model::{GaaTsoConfig, InputCloud, Scale};
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::device::DeviceSpec;
use crate::error::TrainError;
use crate::eval::{EvalOptions, PredictionSource, evaluate_split, open_tests};
use crate::metrics::Metrics;
use crate::predict::Predictor;
use crate::run::history::EpochRecord;
use crate::run::train::{TrainOptions, train};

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
    let control = GaaTsoConfig { pre_heads_everywhere: true, ..with(false, vec![], Aggregation::Aca) };
    let oracle = GaaTsoConfig { input_cloud: InputCloud::GroundTruth, ..with(true, all(), Aggregation::Aca) };
    let gate_bias = |m: &GaaTsoConfig| GaaTsoConfig { fusion_start: FusionStart::GateBias, ..m.clone() };
    let (ours_gate, oracle_gate) = (gate_bias(&with(true, all(), Aggregation::Aca)), gate_bias(&oracle));
    let oracle_open = GaaTsoConfig { fusion_start: FusionStart::Random, ..oracle.clone() };
    vec![
        Row { slug: "baseline", labels: &[("5", "Baseline")], model: with(false, vec![], Aggregation::Aca) },
        Row { slug: CONTROL, labels: &[("5", "Control: Baseline + pre-fusion heads")], model: control },
        Row { slug: "plus_3d", labels: &[("5", "+3D")], model: with(true, vec![], Aggregation::Aca) },
        Row { slug: "gcmf_q", labels: &[("5", "GCMF_1/4")], model: with(true, vec![Quarter], Aggregation::Aca) },
        Row { slug: "gcmf_qh", labels: &[("5", "GCMF_1/2")], model: with(true, vec![Quarter, Half], Aggregation::Aca) },
        Row {
            slug: "ours",
            labels: &[("5", "Ours"), ("6", "ACA"), ("start", "Ours, the config's start")],
            model: with(true, all(), Aggregation::Aca),
        },
        Row { slug: "agg_none", labels: &[("6", "none")], model: with(true, all(), Aggregation::None) },
        Row { slug: "agg_knn", labels: &[("6", "KNN")], model: with(true, all(), Aggregation::Knn) },
        Row { slug: "agg_ball", labels: &[("6", "ball query")], model: with(true, all(), Aggregation::Ball) },
        Row {
            slug: "oracle_cloud",
            labels: &[("5", "Oracle: Ours on the ground-truth cloud"), ("start", "Oracle, the config's start")],
            model: oracle,
        },
        Row { slug: "ours_gate_bias", labels: &[("start", "Ours, update-gate bias start")], model: ours_gate },
        Row { slug: "oracle_gate_bias", labels: &[("start", "Oracle, update-gate bias start")], model: oracle_gate },
        Row { slug: "oracle_open", labels: &[("start", "Oracle, open start (Burn's init)")], model: oracle_open },
    ]
}

/// The slug of the paired control row: the fused rows' image branch and loss terms, no point
/// branch.
pub const CONTROL: &str = "baseline_preheads";

/// A stable hash of a run's resolved config (FNV-1a over its TOML), recorded in `ablation.json`.
pub fn config_hash(cfg: &RunConfig) -> String {
    fnv_hex(&cfg.to_toml())
}

fn fnv_hex(text: &str) -> String {
    format!("{:016x}", data::seed::hash_str(text))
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
    /// [`config_hash`] of the run's config (absent in results written before it was recorded).
    #[serde(default)]
    pub config_hash: Option<String>,
    /// The same checkpoint scored with PMP-Net's noise on at evaluation, as in training
    /// (rows with a noisy point branch only).
    #[serde(default)]
    pub pmp_noise_at_eval: Option<NoisyEval>,
    /// Each test image's object RMSE (images with object pixels), by sample id: what the
    /// report's bootstrap over test scenes resamples.
    #[serde(default)]
    pub image_rmse: Vec<(String, f64)>,
    /// The images `masked`'s mean was taken over: under the TransCG protocol those without
    /// object pixels too, as RMSE 0 (0: not recorded, in results of an older release).
    #[serde(default)]
    pub masked_images: usize,
}

/// A run's scores with PMP-Net's noise on at evaluation.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NoisyEval {
    pub masked: Metrics,
    pub all: Metrics,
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
    /// Stop each run as on Ctrl-C after this many steps (tests of the resumed benchmark).
    pub stop_after_steps: Option<u64>,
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
    let cfg = row_config(base, row, seed);
    let hash = config_hash(&cfg);
    if let Some(r) = saved_result(&done, &hash)? {
        if !opts.quiet {
            eprintln!("{} seed {seed}: done before, reusing {}", row.slug, done.display());
        }
        return Ok(r);
    }
    let mut topts = TrainOptions::new(dir.clone(), vec![opts.device.clone()]);
    topts.progress = crate::run::progress::ProgressMode::Quiet;
    topts.stop_after_steps = opts.stop_after_steps;
    // A run cut short resumes from its last checkpoint, if it was started with this config.
    let started = dir.join(crate::checkpoint::CONFIG_FILE);
    if let Ok(text) = std::fs::read_to_string(&started) {
        if fnv_hex(&text) != hash {
            return Err(TrainError::Usage(format!(
                "{}: this run was started with another config than the one asked for (config hash {} \
                 against {hash}); it is not resumed. Give another --out, or delete {} to train it again",
                started.display(),
                fnv_hex(&text),
                dir.display()
            )));
        }
        topts.resume = crate::checkpoint::Checkpoints::new(&dir).last()?.is_some();
    }
    let t0 = Instant::now();
    let summary = train(&cfg, &topts)?;
    let train_seconds = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let (predictor, _, _) = Predictor::from_checkpoint(&summary.last, opts.device.device()?)?;
    let params = burn::module::Module::num_params(predictor.model());
    let noisy = predictor.model().point.as_ref().is_some_and(|p| p.noise);
    let eval_opts = EvalOptions { panels: 2, progress: false, ..EvalOptions::new(cfg.train.protocol) };
    let source = PredictionSource::Model(Box::new(predictor));
    let report = evaluate_split(test.clone(), &cfg.data.preprocess, &source, &eval_opts, &dir.join("eval/panels"))?;
    // The same checkpoint with PMP-Net's noise drawn at evaluation, as in training.
    let with_noise = match noisy {
        false => None,
        true => {
            let (predictor, _, _) = Predictor::from_checkpoint(&summary.last, opts.device.device()?)?;
            let source = PredictionSource::Model(Box::new(predictor.with_pmp_noise(true)));
            let opts = EvalOptions { panels: 0, progress: false, ..EvalOptions::new(cfg.train.protocol) };
            let r = evaluate_split(test.clone(), &cfg.data.preprocess, &source, &opts, &dir.join("eval_noise/panels"))?;
            Some(NoisyEval { masked: r.masked, all: r.all })
        }
    };
    let result = RunResult {
        row: row.slug.into(),
        seed,
        masked: report.masked,
        all: report.all,
        train_seconds,
        eval_seconds: t1.elapsed().as_secs_f64(),
        params,
        history: summary.history,
        config_hash: Some(hash),
        pmp_noise_at_eval: with_noise,
        image_rmse: report.images.iter().filter_map(|i| i.masked.map(|m| (i.id.clone(), m.rmse))).collect(),
        masked_images: report.masked_images,
    };
    let json = serde_json::to_string_pretty(&result).expect("plain values");
    write_atomic(&done, |w| w.write_all(json.as_bytes()))?;
    Ok(result)
}

/// The config one run of `row` trains with.
pub fn row_config(base: &RunConfig, row: &Row, seed: u64) -> RunConfig {
    let mut cfg = base.clone();
    cfg.model = row.model.clone();
    cfg.train.seed = seed;
    cfg
}

/// The saved result at `path` if there is one, refused when it was trained with another config
/// than the one whose hash is `hash`. A run folder that holds checkpoints but no result is
/// resumed by the caller (its own config check refuses a changed config there).
fn saved_result(path: &Path, hash: &str) -> Result<Option<RunResult>, TrainError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(TrainError::Usage(format!("{}: {e}", path.display()))),
    };
    let r: RunResult = serde_json::from_str(&text).map_err(|e| {
        TrainError::Usage(format!("{}: not a result of gaa-ablation ({e}); move it away", path.display()))
    })?;
    match r.config_hash.as_deref() {
        Some(h) if h == hash => Ok(Some(r)),
        found => Err(TrainError::Usage(format!(
            "{}: this run was trained with {} than the one asked for (config hash {hash}); its result \
             is not reused. Give another --out, or delete its folder to train it again",
            path.display(),
            match found {
                Some(h) => format!("another config (hash {h})"),
                None => "a config whose hash was not recorded (an older release), possibly another".into(),
            }
        ))),
    }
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
        assert_eq!(rows.len(), 13);
        for r in &rows {
            r.model.validate().unwrap_or_else(|e| panic!("{}: {e}", r.slug));
        }
        let by = |slug: &str| &rows.iter().find(|r| r.slug == slug).unwrap().model;
        assert!(!by("baseline").point_branch && !by("baseline").pre_heads_everywhere);
        let control = by(CONTROL);
        assert!(!control.point_branch && control.pre_heads_everywhere);
        let plus = by("plus_3d");
        assert!(plus.point_branch && plus.fusion_scales.is_empty() && plus.plain_fusion);
        assert_eq!(by("gcmf_qh").fusion_scales, vec![Scale::Quarter, Scale::Half]);
        assert_eq!(by("agg_none").aca.aggregation, Aggregation::None);
        assert!(!by("agg_knn").aca.is_gated() && by("ours").aca.is_gated(), "knn ungated, ACA gated");
        let oracle = by("oracle_cloud");
        assert_eq!(oracle.input_cloud, InputCloud::GroundTruth);
        assert_eq!(GaaTsoConfig { input_cloud: InputCloud::Raw, ..oracle.clone() }, *by("ours"), "Ours but the cloud");
        // The start rows: Ours and the oracle with the update-gate bias start, nothing else changed.
        for (gate, plain) in [("ours_gate_bias", "ours"), ("oracle_gate_bias", "oracle_cloud")] {
            assert_eq!(by(gate).fusion_start, FusionStart::GateBias);
            assert_eq!(GaaTsoConfig { fusion_start: by(plain).fusion_start, ..by(gate).clone() }, *by(plain));
        }
        assert_eq!(by("oracle_open").fusion_start, FusionStart::Random);
        let open = GaaTsoConfig { fusion_start: by("oracle_cloud").fusion_start, ..by("oracle_open").clone() };
        assert_eq!(open, *by("oracle_cloud"), "the open oracle is the oracle but its start");
    }

    /// The control's image branch holds exactly the fused rows' modules (pre-fusion heads at
    /// every stage), so their `L_I` has the same terms.
    #[test]
    fn the_control_has_the_fused_rows_heads() {
        let device = burn::tensor::Device::flex();
        let rows = rows(&GaaTsoConfig {
            image: model::image::ImageBranchConfig { width: 8, ..Default::default() },
            ..Default::default()
        });
        let heads = |slug: &str| {
            let m = rows.iter().find(|r| r.slug == slug).unwrap().model.init(&device);
            m.image.stages.iter().map(|s| s.pre_head.is_some()).collect::<Vec<_>>()
        };
        assert_eq!(heads(CONTROL), [true; 3]);
        assert_eq!(heads(CONTROL), heads("ours"));
        assert_eq!(heads(CONTROL), heads("plus_3d"));
        assert_eq!(heads("baseline"), [false; 3]);
    }

    #[test]
    fn a_saved_result_of_another_config_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ablation.json");
        assert!(saved_result(&path, "abc").unwrap().is_none(), "nothing saved: train");
        let r = RunResult {
            row: "ours".into(),
            seed: 0,
            masked: Metrics::default(),
            all: Metrics::default(),
            train_seconds: 1.0,
            eval_seconds: 1.0,
            params: 3,
            history: vec![],
            config_hash: Some("abc".into()),
            pmp_noise_at_eval: None,
            image_rmse: vec![],
            masked_images: 0,
        };
        std::fs::write(&path, serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(saved_result(&path, "abc").unwrap().unwrap().params, 3);
        let e = saved_result(&path, "abd").unwrap_err().to_string();
        assert!(e.contains("ablation.json") && e.contains("another config (hash abc)") && e.contains("--out"), "{e}");
        let old = serde_json::to_string(&RunResult { config_hash: None, ..r }).unwrap();
        std::fs::write(&path, old).unwrap();
        let e = saved_result(&path, "abc").unwrap_err().to_string();
        assert!(e.contains("not recorded"), "{e}");
        let base = RunConfig::parse("[data]\n").unwrap();
        let rs = rows(&base.model);
        assert_ne!(config_hash(&row_config(&base, &rs[0], 0)), config_hash(&row_config(&base, &rs[0], 1)));
        assert_ne!(config_hash(&row_config(&base, &rs[0], 0)), config_hash(&row_config(&base, &rs[1], 0)));
        assert_eq!(config_hash(&row_config(&base, &rs[0], 0)), config_hash(&row_config(&base, &rs[0], 0)));
    }

    #[test]
    fn mean_and_sample_sd() {
        let (m, s) = mean_sd(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
        assert_eq!(mean_sd(&[4.0]), (4.0, 0.0));
    }

    fn tiny() -> RunConfig {
        let scene = "scene = { width = 48, height = 32 }";
        RunConfig::parse(&format!(
            "[data]\npreprocess = {{ width = 48, height = 32 }}\nnum_workers = 1\n\
             [[data.train]]\nkind = \"synthetic\"\nscenes = 4\nseed = 1\n{scene}\n\
             [[data.test]]\nkind = \"synthetic\"\nscenes = 2\nseed = 2\n{scene}\n\
             [model]\nimage = {{ encoder = \"msgchn\", width = 8 }}\n\
             [train]\nepochs = 2\nbatch_size = 2\nnum_points = 64\nval_every = 2\n"
        ))
        .unwrap()
    }

    fn options(out: &Path, stop: Option<u64>) -> AblationOptions {
        AblationOptions {
            out: out.to_path_buf(),
            seeds: vec![3],
            device: DeviceSpec::Flex,
            only: vec!["baseline".into()],
            quiet: true,
            stop_after_steps: stop,
        }
    }

    /// A benchmark cut short mid-run continues from the run's checkpoint to exactly the result
    /// of an uninterrupted one; a changed config is then refused, mid-run or finished.
    #[test]
    fn a_benchmark_cut_short_resumes_to_the_uninterrupted_result() {
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let cfg = tiny();
        let whole = run(&cfg, &options(a.path(), None)).unwrap().rows.remove(0).1.remove(0);
        assert!(run(&cfg, &options(b.path(), Some(3))).is_err(), "stopped after 3 of 4 steps");
        assert!(!b.path().join("baseline/seed3/ablation.json").exists());
        let mut changed = cfg.clone();
        changed.train.lr *= 2.0;
        let e = run(&changed, &options(b.path(), None)).err().unwrap().to_string();
        assert!(e.contains("started with another config"), "{e}");
        let resumed = run(&cfg, &options(b.path(), None)).unwrap().rows.remove(0).1.remove(0);
        assert_eq!(whole.masked, resumed.masked);
        assert_eq!(whole.all, resumed.all);
        let losses =
            |r: &RunResult| r.history.iter().map(|h| (h.loss.to_bits(), h.image_loss.to_bits())).collect::<Vec<_>>();
        assert_eq!(losses(&whole), losses(&resumed));
        assert_eq!(whole.config_hash, resumed.config_hash);
        let e = run(&changed, &options(b.path(), None)).err().unwrap().to_string();
        assert!(e.contains("another config (hash"), "{e}");
    }
}
