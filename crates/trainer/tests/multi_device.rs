//! Data-parallel training over several devices, on the CPU: a flex and an ndarray device
//! together. The split batch gives the same gradients whichever backends hold the shares, and
//! a whole run trains through `train::train`.

use burn::module::Module;
use burn::optim::{MultiGradientsParams, SgdConfig};
use burn::store::ModuleRecord;
use burn::tensor::Device;
use data::DepthBatcher;
use model::GaaTsoConfig;
use model::loss::ImageLossConfig;
use trainer::DeviceSpec;
use trainer::run::step::{StepContext, gradients};

mod common;
use common::{synthetic_samples, trained_params};

/// The two tests run one at a time. Each builds autodiff graphs from two threads at once, and
/// Burn 0.22.1's graph runtime can deadlock when several threads register and run backward
/// passes together (a lock-order inversion between a graph's state and the global graph
/// locator, seen once with both tests running side by side: every thread parked in
/// `burn_autodiff::runtime::graph`). One test at a time halves the threads.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The image-only network with MSG-CHN's encoder: no batch norm, so a batch split over devices
/// must give exactly the gradient of the whole batch on one device.
fn small_model() -> GaaTsoConfig {
    let mut cfg = GaaTsoConfig { point_branch: false, fusion_scales: vec![], ..Default::default() };
    cfg.image.encoder = model::image::EncoderKind::Msgchn;
    cfg.image.width = 8;
    cfg
}

fn one_step(devices: &[Device], start: &ModuleRecord) -> (Vec<f32>, f64) {
    let main = &devices[0];
    let model = small_model().init(main).load_record(start.clone());
    let loss = ImageLossConfig::default();
    let batcher = DepthBatcher::fixed(128, 0);
    let ctx = StepContext { loss: &loss, lambda: 0.01, epoch: 1, batcher: &batcher, seed: 1 };
    // One scene four times: the losses are means over valid pixels, so shares with different
    // pixel counts would weigh pixels differently from the whole batch.
    let batch = vec![synthetic_samples(1).remove(0); 4];
    let (grads, l): (MultiGradientsParams, _) = gradients(&model, batch, devices, &ctx).unwrap();
    // Plain SGD with rate 1: the weights move by exactly the merged gradient.
    let mut optim = SgdConfig::new().init();
    let model = optim.step_multi(1.0, model, grads);
    (trained_params(&model), l.total)
}

#[test]
fn a_batch_split_over_flex_and_ndarray_gives_the_one_device_gradient() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let one = [Device::flex().autodiff()];
    let two_flex = [Device::flex().autodiff(), Device::flex().autodiff()];
    let mixed = [Device::flex().autodiff(), trainer::ndarray_device().autodiff()];
    Device::flex().seed(0x2D1F); // the same weights in every run
    let start = small_model().init(&Device::flex()).into_record(); // the same weights for all
    let before = trained_params(&small_model().init(&one[0]).load_record(start.clone()));
    let (g1, l1) = one_step(&one, &start);
    for (name, devices) in [("flex + flex", &two_flex[..]), ("flex + ndarray", &mixed[..])] {
        let (g, l) = one_step(devices, &start);
        assert!((l - l1).abs() < 1e-4 * l1.abs(), "{name}: loss {l} vs {l1} on one device");
        let (mut diff, mut norm) = (0f64, 0f64);
        for ((x, y), w) in g.iter().zip(&g1).zip(&before) {
            diff += ((x - y) as f64).powi(2);
            norm += ((y - w) as f64).powi(2);
        }
        assert!(norm > 0.0, "the step did nothing");
        let rel = (diff / norm).sqrt();
        assert!(rel < 1e-3, "{name}: the merged gradient differs from one device's by {rel} (relative L2)");
    }
}

#[test]
fn a_run_on_flex_and_ndarray_together() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let text = r#"
[data]
preprocess = { width = 64, height = 48 }
[[data.train]]
kind = "synthetic"
scenes = 4
seed = 1
scene = { width = 64, height = 48 }
[[data.test]]
kind = "synthetic"
scenes = 2
seed = 2
scene = { width = 64, height = 48 }
[model]
image = { encoder = "msgchn", width = 8 }
[train]
epochs = 1
batch_size = 4
num_points = 128
"#;
    let cfg = trainer::config::RunConfig::parse(text).unwrap();
    let devices = vec![DeviceSpec::Flex, DeviceSpec::NdArray];
    let mut opts = trainer::run::train::TrainOptions::new(dir.path().join("run"), devices);
    opts.progress = trainer::run::progress::ProgressMode::Quiet;
    let summary = trainer::run::train::train(&cfg, &opts).unwrap();
    assert_eq!(summary.history.len(), 1);
    assert!(summary.history[0].loss.is_finite());
    assert_eq!(summary.history[0].val.len(), 1);

    // Resumed on one device (a second epoch): accepted, with a note that the batch is no longer
    // split the same way; the run goes on from its checkpoint.
    let two = trainer::config::RunConfig::parse(&text.replace("epochs = 1", "epochs = 2")).unwrap();
    let mut opts = trainer::run::train::TrainOptions::new(dir.path().join("run"), vec![DeviceSpec::Flex]);
    opts.progress = trainer::run::progress::ProgressMode::Quiet;
    opts.resume = true;
    let resumed = trainer::run::train::train(&two, &opts).unwrap();
    assert_eq!(resumed.history.len(), 2);
    assert_eq!(resumed.history[0], summary.history[0], "the first epoch is the checkpoint's");
    assert!(resumed.history[1].loss.is_finite());
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("run/run.json")).unwrap()).unwrap();
    let counts: Vec<usize> =
        record["invocations"].as_array().unwrap().iter().map(|i| i["devices"].as_array().unwrap().len()).collect();
    assert_eq!(counts, [2, 1]);
    let note = trainer::run::train::device_count_note(2, 1).unwrap();
    assert!(note.contains("1 device(s)") && note.contains("last trained on 2"), "{note}");
    assert_eq!(trainer::run::train::device_count_note(1, 1), None);
}
