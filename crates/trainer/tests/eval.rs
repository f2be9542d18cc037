//! `gaa-eval` end to end on synthetic scenes written in the TransCG layout: the raw baseline,
//! a folder of predictions (here the GT itself, so the errors are the millimetre rounding), the
//! files it writes, and its errors.

use std::path::Path;
use std::process::Command;

use data::synthetic::{SceneConfig, WriteOptions, write_transcg};

mod common;

fn dataset(dir: &Path) {
    let cfg = SceneConfig { width: 64, height: 48, ..Default::default() };
    write_transcg(dir, &cfg, &WriteOptions { scenes: 5, seed: 2, preview: false }).unwrap();
}

fn config(dir: &Path, data: &Path) -> std::path::PathBuf {
    let text = format!(
        "[data]\npreprocess = {{ width = 64, height = 48 }}\n\n[[data.test]]\nkind = \"trans_cg\"\nroot = {:?}\nsplit = \"train\"\ncameras = [\"d435\"]\n",
        data.display().to_string()
    );
    let path = dir.join("eval.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gaa-eval")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// The panels drawn for the split `transcg/train` (gaa-eval draws the worst images').
fn panels(out: &std::path::Path) -> usize {
    std::fs::read_dir(out.join("panels/transcg_train"))
        .map_or(0, |d| d.flatten().filter(|e| e.path().extension().is_some_and(|x| x == "png")).count())
}

#[test]
fn raw_baseline_and_a_prediction_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config(tmp.path(), &data);
    let cfg = cfg.to_str().unwrap();

    let raw_out = tmp.path().join("raw");
    let (ok, stdout, stderr) =
        run(&["--config", cfg, "--baseline", "raw", "--out", raw_out.to_str().unwrap(), "--panels", "2"]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("RMSE") && stdout.contains("transcg/train"), "{stdout}");
    let raw_rmse = common::object_rmse(&raw_out.join("metrics.json"));
    assert!(raw_rmse > 0.005, "the raw depth is wrong on the objects: {raw_rmse}");
    let csv = std::fs::read_to_string(raw_out.join("per_image.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4 * 2, "header + 4 images × 2 regions");
    assert_eq!(panels(&raw_out), 2, "the two worst images' panels");

    // Predictions = the GT PNGs, named after the sample ids.
    let preds = tmp.path().join("preds");
    for scene in 1..=4 {
        let dst = preds.join(format!("transcg/scene{scene}/0/d435.png"));
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(data.join(format!("scene{scene}/0/depth1-gt.png")), &dst).unwrap();
    }
    let out = tmp.path().join("gt");
    let (ok, _, stderr) =
        run(&["--config", cfg, "--predictions", preds.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(common::object_rmse(&out.join("metrics.json")) < 1e-6, "GT scored against itself");

    // A missing prediction names the file (over the earlier report, which needs --overwrite).
    std::fs::remove_file(preds.join("transcg/scene3/0/d435.png")).unwrap();
    let (ok, _, stderr) = run(&[
        "--config",
        cfg,
        "--predictions",
        preds.to_str().unwrap(),
        "--overwrite",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("scene3/0/d435: no prediction") && stderr.contains("d435.png"), "{stderr}");
}

/// A prediction of another size than the frame's and the evaluated one is refused, naming both
/// sizes, unless `--resize-predictions`; an empty `.npy` prediction is an error naming the file
/// (it was a panic, exit 101); an overwrite whose config does not load leaves the old report.
#[test]
fn predictions_of_the_wrong_size_or_empty_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config(tmp.path(), &data);
    let cfg = cfg.to_str().unwrap();
    let preds = tmp.path().join("preds");
    for scene in 1..=4 {
        let dst = preds.join(format!("transcg/scene{scene}/0/d435.png"));
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        data::io::encode::write_depth_png(&dst, &vec![0.5; 32 * 24], 32, 24, 0.001).unwrap();
    }
    let out = tmp.path().join("out");
    let args = ["--config", cfg, "--predictions", preds.to_str().unwrap(), "--out", out.to_str().unwrap()];
    let (ok, _, stderr) = run(&args);
    assert!(!ok && stderr.contains("scene1/0/d435.png") && stderr.contains("32×24"), "{stderr}");
    assert!(stderr.contains("64×48") && stderr.contains("--resize-predictions"), "{stderr}");
    assert!(!out.join("metrics.json").exists());
    let (ok, _, stderr) = run(&[&args[..], &["--resize-predictions", "--panels", "1"]].concat());
    assert!(ok, "{stderr}");
    assert_eq!(panels(&out), 1);

    // An empty NumPy prediction beside the PNG (.npy is read first).
    let npy = preds.join("transcg/scene2/0/d435.npy");
    data::io::encode::write_depth_npy(&npy, &[], 64, 0).unwrap();
    let over = [&args[..], &["--resize-predictions", "--overwrite"]].concat();
    let out_run = Command::new(env!("CARGO_BIN_EXE_gaa-eval")).args(&over).output().unwrap();
    let stderr = String::from_utf8_lossy(&out_run.stderr);
    assert_eq!(out_run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("scene2/0/d435.npy") && stderr.contains("empty"), "{stderr}");
    // The failed overwrite left the earlier report whole.
    assert!(panels(&out) == 1 && out.join("metrics.json").is_file());

    // An overwrite with a config that does not load leaves it too.
    let bad = tmp.path().join("typo.toml");
    std::fs::write(&bad, "[data]\npreprocess = { widht = 64 }\n").unwrap();
    let (ok, _, stderr) =
        run(&["--config", bad.to_str().unwrap(), "--baseline", "raw", "--overwrite", "--out", out.to_str().unwrap()]);
    assert!(!ok && stderr.contains("widht"), "{stderr}");
    assert!(panels(&out) == 1 && out.join("metrics.json").is_file());
}

#[test]
fn a_bad_config_key_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("bad.toml");
    std::fs::write(&cfg, "[data]\npreprocess = { widht = 64 }\n").unwrap();
    let (ok, _, stderr) =
        run(&["--config", cfg.to_str().unwrap(), "--baseline", "raw", "--out", tmp.path().to_str().unwrap()]);
    assert!(!ok && stderr.contains("widht") && stderr.contains("bad.toml"), "{stderr}");
}

/// Naming nothing to evaluate, or an unknown device, is a usage error (exit 2, the accepted options
/// listed); every binary has --quiet; the protocol
/// defaults to the config's `train.protocol`; `--depth-scale` reads PNG predictions in other units.
#[test]
fn usage_protocol_from_the_config_and_depth_scale() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config(tmp.path(), &data);
    let out = Command::new(env!("CARGO_BIN_EXE_gaa-eval"))
        .args(["--config", cfg.to_str().unwrap(), "--out", "x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--checkpoint") && err.contains("--predictions") && err.contains("--baseline"), "{err}");
    // Every binary's help lists the device names; an unknown one is a usage error naming them.
    let bins = [env!("CARGO_BIN_EXE_gaa-eval"), env!("CARGO_BIN_EXE_gaa-train"), env!("CARGO_BIN_EXE_gaa-infer")];
    for bin in bins.into_iter().chain([env!("CARGO_BIN_EXE_gaa-ablation")]) {
        let help = Command::new(bin).arg("--help").output().unwrap();
        let help = String::from_utf8_lossy(&help.stdout);
        assert!(help.contains("wgpu-cpu") && help.contains("ndarray"), "{bin}: {help}");
    }
    for bin in bins.into_iter().chain([
        env!("CARGO_BIN_EXE_gaa-ablation"),
        env!("CARGO_BIN_EXE_gaa-synth"),
        env!("CARGO_BIN_EXE_gaa-export"),
    ]) {
        let help = Command::new(bin).arg("--help").output().unwrap();
        assert!(String::from_utf8_lossy(&help.stdout).contains("--quiet"), "{bin} has no --quiet");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_gaa-eval"))
        .args(["--config", cfg.to_str().unwrap(), "--checkpoint", "c", "--device", "tpu", "--out", "x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("`tpu`") && err.contains("wgpu-cpu"), "{err}");
    // A known device whose backend this build lacks names the feature that adds it.
    let out = Command::new(env!("CARGO_BIN_EXE_gaa-eval"))
        .args(["--config", cfg.to_str().unwrap(), "--checkpoint", "c", "--device", "cuda", "--out", "x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--features trainer/cuda"), "{err}");

    let text = std::fs::read_to_string(&cfg).unwrap() + "\n[train]\nprotocol = \"cleargrasp\"\n";
    let cg = tmp.path().join("cg.toml");
    std::fs::write(&cg, text).unwrap();
    let o = tmp.path().join("cg");
    let (ok, stdout, stderr) =
        run(&["--config", cg.to_str().unwrap(), "--baseline", "raw", "--panels", "0", "--out", o.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("Cleargrasp protocol"), "{stdout}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(o.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(v["splits"][0]["protocol"], "cleargrasp");
    assert_eq!(v["evaluated"]["evaluated"], "raw depth");

    // The GT in units of 0.5 mm (a 16-bit PNG of twice the millimetres): right only with the scale.
    let preds = tmp.path().join("preds");
    for scene in 1..=4 {
        let gt = data::io::decode::read_png_depth(&data.join(format!("scene{scene}/0/depth1-gt.png")), 1e-3).unwrap();
        let half_mm: Vec<u16> = gt.data.iter().map(|z| (z * 2000.0).round() as u16).collect();
        let dst = preds.join(format!("transcg/scene{scene}/0/d435.png"));
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(64, 48, half_mm).unwrap().save(&dst).unwrap();
    }
    let score = |scale: &str, name: &str| {
        let o = tmp.path().join(name);
        let args = [
            "--config",
            cfg.to_str().unwrap(),
            "--predictions",
            preds.to_str().unwrap(),
            "--depth-scale",
            scale,
            "--panels",
            "0",
            "--out",
            o.to_str().unwrap(),
        ];
        let (ok, _, stderr) = run(&args);
        assert!(ok, "{stderr}");
        common::object_rmse(&o.join("metrics.json"))
    };
    assert!(score("0.0005", "right") < 1e-6);
    assert!(score("0.001", "wrong") > 0.1);
}

/// The Chromium (or Chrome) binary of this machine: `GAA_CHROMIUM`, else the usual names on PATH.
fn chromium() -> Option<String> {
    if let Ok(path) = std::env::var("GAA_CHROMIUM") {
        return Some(path);
    }
    ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .map(String::from)
        .find(|name| Command::new(name).arg("--version").output().is_ok_and(|o| o.status.success()))
}

/// Opens a page in headless Chromium and returns the DOM after its scripts ran.
fn dump_dom(browser: &str, page: &Path) -> String {
    let out = Command::new(browser)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files"])
        .args(["--virtual-time-budget=10000", "--dump-dom"])
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(out.status.success(), "{browser}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into()
}

/// What the probe page reads out of `report.html` once the browser has loaded it and its images.
const PROBE: &str = r#"<!DOCTYPE html><html><body><pre id="out">not loaded</pre>
<iframe id="f" src="report.html" width="1400" height="900"></iframe>
<script>
document.getElementById('f').onload = () => {
  const d = document.getElementById('f').contentDocument;
  const t = d.querySelector('table.images');
  const rmse = () => [...t.tBodies[0].rows].map(r => r.cells[2].textContent);
  const imgs = [...d.querySelectorAll('table.images img')];
  const r = {
    summary_rows: d.querySelectorAll('table.summary tbody tr').length,
    table_height: t.getBoundingClientRect().height,
    rows: t.tBodies[0].rows.length,
    images: imgs.length,
    decoded: imgs.filter(i => i.complete && i.naturalWidth > 0 && i.getBoundingClientRect().width > 0).length,
    before: rmse(),
  };
  t.tHead.rows[0].cells[2].click();
  r.after_click = rmse();
  document.getElementById('out').textContent = JSON.stringify(r);
};
</script></body></html>"#;

/// `report.html` in a real browser: the tables render, every panel image decodes and is laid
/// out, the rows come worst first and a click on a column header sorts them the other way.
/// Skipped, with a message, where no Chromium is installed (`.ci/run` installs Debian's).
#[test]
fn the_html_report_renders_in_a_headless_browser() {
    let Some(browser) = chromium() else {
        eprintln!("skipped: no Chromium (install Debian's `chromium`, or set GAA_CHROMIUM)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config(tmp.path(), &data);
    let out = tmp.path().join("raw");
    let (ok, _, stderr) =
        run(&["--config", cfg.to_str().unwrap(), "--baseline", "raw", "--out", out.to_str().unwrap(), "--panels", "3"]);
    assert!(ok, "{stderr}");
    std::fs::write(out.join("probe.html"), PROBE).unwrap();
    let dom = dump_dom(&browser, &out.join("probe.html"));
    let json = dom.split("<pre id=\"out\">").nth(1).and_then(|t| t.split("</pre>").next()).unwrap_or("");
    let r: serde_json::Value =
        serde_json::from_str(&json.replace("&amp;", "&")).unwrap_or_else(|e| panic!("{e}: the probe said {json:?}"));
    assert_eq!(r["summary_rows"], 2, "object and all-valid rows: {r}");
    assert_eq!(r["rows"], 4, "one row per image: {r}");
    assert!(r["table_height"].as_f64().unwrap() > 100.0, "the table is laid out: {r}");
    assert_eq!((r["images"].as_u64(), r["decoded"].as_u64()), (Some(3), Some(3)), "panels decode: {r}");
    let values = |k: &str| -> Vec<f64> {
        r[k].as_array().unwrap().iter().filter_map(|v| v.as_str().unwrap().parse::<f64>().ok()).collect()
    };
    let (before, after) = (values("before"), values("after_click"));
    assert!(before.windows(2).all(|w| w[0] >= w[1]), "worst first: {before:?}");
    assert!(after.windows(2).all(|w| w[0] <= w[1]) && after != before, "click sorts ascending: {after:?}");
}
