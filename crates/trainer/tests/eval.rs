//! `gaa-eval` end to end on synthetic scenes written in the TransCG layout: the raw baseline,
//! a folder of predictions (here the GT itself, so the errors are the millimetre rounding), the
//! files it writes, and its errors.

use std::path::Path;
use std::process::Command;

use data::synthetic::{SceneConfig, WriteOptions, write_transcg};

mod common;

fn dataset(dir: &Path) {
    let cfg = SceneConfig { width: 64, height: 48, ..Default::default() };
    write_transcg(dir, &cfg, &WriteOptions { scenes: 5, seed: 2, preview: false, progress: false }).unwrap();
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
    assert!(raw_out.join("panels/transcg_train/0001.png").exists());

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
    assert!(!ok && stderr.contains("scene3/0/d435.png"), "{stderr}");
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

/// Naming nothing to evaluate is a usage error (exit 2, the three options listed); the protocol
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

    let text = std::fs::read_to_string(&cfg).unwrap() + "\n[train]\nprotocol = \"cleargrasp\"\n";
    let cg = tmp.path().join("cg.toml");
    std::fs::write(&cg, text).unwrap();
    let o = tmp.path().join("cg");
    let (ok, stdout, stderr) =
        run(&["--config", cg.to_str().unwrap(), "--baseline", "raw", "--panels", "0", "--out", o.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("Cleargrasp protocol"), "{stdout}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(o.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(v[0]["protocol"], "cleargrasp");

    // The GT in units of 0.5 mm (a 16-bit PNG of twice the millimetres): right only with the scale.
    let preds = tmp.path().join("preds");
    for scene in 1..=4 {
        let gt = data::decode::read_png_depth(&data.join(format!("scene{scene}/0/depth1-gt.png")), 1e-3).unwrap();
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
