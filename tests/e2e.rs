//! End to end through the real binaries, on the quickstart's synthetic scenes at a tiny size:
//! `gaa-train` then `gaa-eval` (the run and its `gaa-export`ed weights) then `gaa-infer`; an interrupted run resumed to the same
//! result as an uninterrupted one; bad configs rejected with the key named.

use std::path::Path;
use std::process::Command;

use data::synthetic::{SceneConfig, generate};

#[path = "../crates/trainer/tests/common/mod.rs"]
mod common;
use common::cli::{ABLATION, EVAL, EXPORT, INFER, TRAIN, ok, run, s, tiny_config, write};
use common::params;

#[test]
fn train_eval_infer_through_the_binaries() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(3));
    let run_dir = dir.path().join("run");
    // Folders of the user's among the checkpoints are not the trainer's to prune, even one named
    // like a checkpoint.
    std::fs::create_dir_all(run_dir.join("checkpoints/my-notes")).unwrap();
    std::fs::create_dir_all(run_dir.join("checkpoints/epoch-0099-keep")).unwrap();
    std::fs::write(run_dir.join("checkpoints/epoch-0099-keep/notes.txt"), "mine").unwrap();
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&run_dir)]);
    assert!(run_dir.join("checkpoints/my-notes").is_dir());
    assert!(run_dir.join("checkpoints/epoch-0099-keep/notes.txt").is_file());
    for f in ["config.toml", "metrics.csv", "loss_curve.png", "checkpoints/last.json", "checkpoints/best.json"] {
        assert!(run_dir.join(f).is_file(), "{f} missing");
    }
    assert!(run_dir.join("checkpoints/epoch-0003/model.bpk").is_file());
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "header + 3 epochs:\n{csv}");
    // Only the last and the best checkpoints are kept.
    let kept = std::fs::read_dir(run_dir.join("checkpoints")).unwrap().filter(|e| {
        let name = e.as_ref().unwrap().file_name().to_string_lossy().into_owned();
        name.starts_with("epoch-") && name != "epoch-0099-keep"
    });
    assert!(kept.count() <= 2);
    // The saved config is the resolved one: every default written out, and it loads.
    let saved = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(saved.contains("adam_epsilon") && saved.contains("r_max"), "{saved}");

    // A run folder is not overwritten without --resume.
    let again = run(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&run_dir)]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));

    // gaa-eval: the trained model against the raw-depth baseline, same code, same images.
    let ev = dir.path().join("eval");
    let preds = dir.path().join("preds");
    let out = ok(
        EVAL,
        &[
            "--checkpoint",
            s(&run_dir),
            "--device",
            "flex",
            "--panels",
            "2",
            "--out",
            s(&ev),
            "--save-predictions",
            s(&preds),
        ],
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("RMSE"));
    assert!(String::from_utf8_lossy(&out.stderr).contains("device: flex (CPU, pure Rust)"));
    for f in ["metrics.json", "per_image.csv", "report.html", "panels/synthetic_s2/0000.png"] {
        assert!(ev.join(f).is_file(), "{f} missing");
    }
    let html = std::fs::read_to_string(ev.join("report.html")).unwrap();
    assert!(html.contains("synthetic/s2") && html.contains("src=\"panels/synthetic_s2/0000.png\""), "{html}");
    // The saved predictions, scored as any method's, give the model's own table.
    for f in ["synthetic/s2/000000.png", "synthetic/s2/000000.npy", "synthetic/s2/000003.npy"] {
        assert!(preds.join(f).is_file(), "{f} missing");
    }
    let rescored = dir.path().join("rescored");
    ok(EVAL, &["--config", s(&cfg), "--predictions", s(&preds), "--panels", "0", "--quiet", "--out", s(&rescored)]);
    let table = |d: &Path| {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("metrics.json")).unwrap()).unwrap();
        (v["splits"][0]["masked"].clone(), v["splits"][0]["all"].clone())
    };
    assert_eq!(table(&ev), table(&rescored), "the saved predictions score differently");
    // --save-predictions into a folder that is not empty is refused (its files untouched)
    // unless --overwrite.
    let before: Vec<_> = std::fs::read_dir(&preds).unwrap().flatten().map(|e| e.file_name()).collect();
    let ev2 = dir.path().join("ev2");
    let model_args = ["--checkpoint", s(&run_dir), "--device", "flex", "--quiet", "--out"];
    let refused = run(EVAL, &[&model_args[..], &[s(&ev2), "--panels", "0", "--save-predictions", s(&preds)]].concat());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("not empty") && stderr.contains("--overwrite"), "{stderr}");
    let after: Vec<_> = std::fs::read_dir(&preds).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(before, after);
    // gaa-export: the same network from the .safetensors file and its config, the same table.
    let weights = dir.path().join("export/model.safetensors");
    std::fs::create_dir_all(weights.parent().unwrap()).unwrap();
    ok(EXPORT, &["--checkpoint", s(&run_dir), "--out", s(&weights), "--quiet"]);
    assert!(weights.with_extension("toml").is_file());
    let refused = run(EXPORT, &["--checkpoint", s(&run_dir), "--out", s(&weights)]);
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("--overwrite"));
    let exported = dir.path().join("exported");
    ok(EVAL, &["--checkpoint", s(&weights), "--device", "flex", "--panels", "0", "--quiet", "--out", s(&exported)]);
    assert_eq!(table(&ev), table(&exported), "the exported weights score differently");
    // A checkpoint whose checksums.json is gone is refused, naming the flag that loads it anyway.
    let unverified = dir.path().join("unverified");
    std::fs::create_dir(&unverified).unwrap();
    for e in std::fs::read_dir(run_dir.join("checkpoints/epoch-0003")).unwrap() {
        let e = e.unwrap();
        if e.file_name() != "checksums.json" {
            std::fs::copy(e.path(), unverified.join(e.file_name())).unwrap();
        }
    }
    let u_weights = dir.path().join("unverified.safetensors");
    let export_u = ["--checkpoint", s(&unverified), "--out", s(&u_weights), "--quiet"];
    let refused = run(EXPORT, &export_u);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("--trust-unverified"), "{stderr}");
    ok(EXPORT, &[&export_u[..], &["--trust-unverified"]].concat());
    assert!(u_weights.is_file());
    // An earlier report is replaced only with --overwrite (and its old panels go with it).
    let raw_args = ["--config", s(&cfg), "--baseline", "raw", "--panels", "0", "--out", s(&ev)];
    let again = run(EVAL, &raw_args);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--overwrite"));
    assert!(ev.join("panels/synthetic_s2/0000.png").is_file(), "a refused run leaves the report as it was");
    let raw = dir.path().join("raw");
    ok(EVAL, &["--config", s(&cfg), "--baseline", "raw", "--panels", "0", "--out", s(&raw)]);
    let (model_rmse, raw_rmse) =
        (common::object_rmse(&ev.join("metrics.json")), common::object_rmse(&raw.join("metrics.json")));
    assert!(model_rmse < raw_rmse, "trained {model_rmse} vs raw {raw_rmse}");
    // metrics.json says what was scored: the checkpoint with its weights' CRC-32 and the run's
    // config hash (run.json's), the exported file with its own, the raw depth with none.
    let json = |p: &Path| serde_json::from_slice::<serde_json::Value>(&std::fs::read(p).unwrap()).unwrap();
    let evaluated = |d: &Path| json(&d.join("metrics.json"))["evaluated"].clone();
    let (e, record) = (evaluated(&ev), json(&run_dir.join("run.json")));
    assert_eq!(e["evaluated"], "checkpoint");
    assert_eq!(e["config_crc32"], record["invocations"][0]["config_crc32"], "the run's config hash");
    let ck = Path::new(e["path"].as_str().unwrap());
    let crc = |p: &Path| infer::checkpoint::manifest::crc32(&std::fs::read(p).unwrap());
    assert_eq!(e["weights_crc32"].as_str(), Some(crc(&ck.join("model.bpk")).as_str()));
    assert!(e["device"].as_str().unwrap().contains("flex") && e["date"].as_str().unwrap().ends_with('Z'), "{e}");
    let x = evaluated(&exported);
    assert_eq!(
        (x["evaluated"].as_str(), x["weights_crc32"].as_str()),
        (Some("exported model"), Some(crc(&weights).as_str()))
    );
    assert_eq!(
        (evaluated(&raw)["evaluated"].as_str(), evaluated(&raw)["weights_crc32"].as_str()),
        (Some("raw depth"), None)
    );
    // gaa-eval --compare: the model (B) against the raw depth (A), paired per image.
    let cmp = dir.path().join("compare");
    let out = ok(EVAL, &["--compare", s(&raw), s(&ev.join("metrics.json")), "--top", "3", "--out", s(&cmp)]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("object RMSE per image, B − A") && stdout.contains("largest differences"), "{stdout}");
    let csv = std::fs::read_to_string(cmp.join("compare.csv")).unwrap();
    let diffs: Vec<f64> = csv.lines().skip(1).map(|l| l.rsplit(',').next().unwrap().parse().unwrap()).collect();
    assert_eq!(diffs.len(), 4, "{csv}");
    assert!(diffs.iter().sum::<f64>() < 0.0, "the model is better than the raw depth: {csv}");
    assert!(std::fs::read_to_string(cmp.join("report.html")).unwrap().contains("raw depth"));
    // RUST_LOG reaches our crates' events; without it there are none of their debug lines.
    let logged = Command::new(EVAL)
        .env("RUST_LOG", "infer=debug")
        .args([
            "--checkpoint",
            s(&run_dir),
            "--device",
            "flex",
            "--panels",
            "0",
            "--out",
            s(&dir.path().join("logged")),
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&logged.stderr);
    assert!(logged.status.success() && stderr.contains("debug infer::checkpoint: loaded "), "{stderr}");
    let quiet = Command::new(EVAL)
        .env_remove("RUST_LOG")
        .args(["--config", s(&cfg), "--baseline", "raw", "--panels", "0", "--out", s(&dir.path().join("q"))])
        .output()
        .unwrap();
    assert!(!String::from_utf8_lossy(&quiet.stderr).contains("debug "), "no debug lines by default");
    let again = run(EVAL, &["--compare", s(&raw), s(&ev), "--out", s(&cmp)]);
    assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("--overwrite"));

    // gaa-infer, folder mode: frames written as a robot would record them.
    let (rgb_dir, depth_dir) = (dir.path().join("rgb"), dir.path().join("depth"));
    std::fs::create_dir_all(&rgb_dir).unwrap();
    std::fs::create_dir_all(&depth_dir).unwrap();
    let scene = SceneConfig { width: 80, height: 60, ..Default::default() };
    for i in 0..2 {
        let f = generate(&scene, 7, i);
        let rgb: Vec<u8> = f.rgb.iter().map(|v| (v * 255.0).round() as u8).collect();
        image::RgbImage::from_raw(80, 60, rgb).unwrap().save(rgb_dir.join(format!("frame{i}.png"))).unwrap();
        data::io::encode::write_depth_png(&depth_dir.join(format!("frame{i}.png")), &f.raw_depth, 80, 60, 0.001)
            .unwrap();
    }
    let k = scene.intrinsics();
    let kstr = format!("{},{},{},{}", k.fx, k.fy, k.cx, k.cy);
    let inf = dir.path().join("infer");
    let infer_args = [
        "--checkpoint",
        s(&run_dir),
        "--rgb",
        s(&rgb_dir),
        "--depth",
        s(&depth_dir),
        "--intrinsics",
        &kstr,
        "--device",
        "flex",
        "--out",
        s(&inf),
    ];
    let out = ok(INFER, &infer_args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("latency per frame") && stderr.contains("over 1 frame(s) after the first"), "{stderr}");
    for i in 0..2 {
        for suffix in ["_depth.png", "_depth.exr", "_depth.npy", "_confidence.png", ".ply", "_panel.png"] {
            assert!(inf.join(format!("frame{i}{suffix}")).is_file(), "frame{i}{suffix} missing");
        }
    }
    let depth = data::io::decode::read_png_depth(&inf.join("frame0_depth.png"), 1e-3).unwrap();
    assert_eq!(depth.size(), (80, 60), "outputs are at the frame's resolution");
    assert!(depth.data.iter().filter(|&&z| z > 0.0).count() > 80 * 60 / 2);
    let ply = std::fs::read(inf.join("frame0.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..200.min(ply.len())]).to_string();
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0"), "{header}");

    // Run again into the same folder: refused (nothing written) unless --overwrite.
    let before = std::fs::read(inf.join("frame0_depth.png")).unwrap();
    let again = run(INFER, &infer_args);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--overwrite"));
    let mut overwrite = infer_args.to_vec();
    overwrite.push("--overwrite");
    ok(INFER, &overwrite);
    assert_eq!(std::fs::read(inf.join("frame0_depth.png")).unwrap(), before, "the same model, the same depth");

    // A wrong --depth-scale (the millimetre PNGs read as decimetres) puts the sensor's depth out
    // of the model's range: a warning says so, even with --quiet.
    let mut scaled = overwrite.clone();
    scaled.extend(["--depth-scale", "0.1", "--quiet"]);
    let out = ok(INFER, &scaled);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("warning: frame0") && stderr.contains("100.0% of the valid raw depth"), "{stderr}");
    assert!(stderr.contains("depth scale"), "{stderr}");

    // A missing depth frame is named.
    std::fs::remove_file(depth_dir.join("frame1.png")).unwrap();
    let bad = run(INFER, &infer_args);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("frame1.png"));
}

#[test]
fn an_interrupted_run_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(2));
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&a)]);
    // 8 scenes in batches of 4: two steps an epoch, so step 3 stops in the middle of epoch 2.
    let stopped =
        run(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&b), "--stop-after-steps", "3"]);
    assert_eq!(stopped.status.code(), Some(130));
    assert!(String::from_utf8_lossy(&stopped.stderr).contains("--resume"));
    let last = std::fs::read_to_string(b.join("checkpoints/last.json")).unwrap();
    assert!(last.contains("step-0000003"), "{last}");
    ok(TRAIN, &["--resume", "--device", "flex", "--quiet", "--out", s(&b)]);
    // The resumed run started at the saved step (not over from the epoch's start, nor from 0),
    // and steps.csv holds each step once.
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(b.join("run.json")).unwrap()).unwrap();
    let from: Vec<u64> =
        record["invocations"].as_array().unwrap().iter().map(|i| i["from_step"].as_u64().unwrap()).collect();
    assert_eq!(from, [0, 3], "{record}");
    let steps: Vec<String> = std::fs::read_to_string(b.join("steps.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().to_string())
        .collect();
    assert_eq!(steps, ["1", "2", "3", "4"]);
    let weights = |run: &Path| {
        let dir = run.join("checkpoints/epoch-0002");
        let cfg = trainer::checkpoint::load_config(&dir).unwrap();
        params(&trainer::checkpoint::load_model(&dir, cfg.model.init(&burn::tensor::Device::flex())).unwrap())
    };
    let (wa, wb) = (weights(&a), weights(&b));
    assert_eq!(wa.len(), wb.len());
    let differ: Vec<(usize, f32)> =
        wa.iter().zip(&wb).enumerate().filter(|(_, (x, y))| x != y).map(|(i, (x, y))| (i, (x - y).abs())).collect();
    assert!(
        differ.is_empty(),
        "the resumed run's weights differ from the uninterrupted run's at {} of {} values: first {:?}, max {:?}",
        differ.len(),
        wa.len(),
        &differ[..differ.len().min(5)],
        differ.iter().map(|d| d.1).fold(0f32, f32::max)
    );
    let losses = |run: &Path| -> Vec<String> {
        let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
        csv.lines().map(|l| l.split(',').take(6).collect::<Vec<_>>().join(",")).collect()
    };
    assert_eq!(losses(&a), losses(&b));
    // Stopped after an epoch's last step (as a stop during validation saves it): the resumed
    // run validates that epoch and goes on to the same result.
    let c = dir.path().join("c");
    let stopped =
        run(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&c), "--stop-after-steps", "2"]);
    assert_eq!(stopped.status.code(), Some(130));
    assert!(!c.join("checkpoints/epoch-0001").exists(), "stopped before the epoch's validation");
    ok(TRAIN, &["--resume", "--device", "flex", "--quiet", "--out", s(&c)]);
    assert!(weights(&c) == wa, "resumed from an epoch's end, the weights differ");
    assert_eq!(losses(&a), losses(&c));
    // Resuming a finished run with more epochs extends it.
    let cfg3 = write(dir.path(), "tiny3.toml", &tiny_config(3));
    ok(TRAIN, &["--config", s(&cfg3), "--resume", "--device", "flex", "--quiet", "--out", s(&b)]);
    assert!(b.join("checkpoints/epoch-0003/model.bpk").is_file());
    // …but not with another model.
    let other = write(dir.path(), "other.toml", &tiny_config(3).replace("width = 8", "width = 16"));
    let e = run(TRAIN, &["--config", s(&other), "--resume", "--device", "flex", "--quiet", "--out", s(&b)]);
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("[model]"));
}

/// `kill -9` after a periodic step checkpoint (`train.checkpoint_every_steps`): `--resume`
/// continues from it to the uninterrupted run's weights, bit for bit.
#[cfg(unix)]
/// `--init-from` starts a new run from a trained network: after one step its parameters are
/// the source's moved by one Adam step (at most about `lr` each; the batch-norm running
/// statistics, a small share of the values, move by their momentum instead), where a run of
/// its own init is far from them; from an exported file too. A config whose `[model]` does not fit is refused,
/// and so is `--init-from` with `--resume`.
#[test]
fn a_new_run_starts_from_a_trained_network_with_init_from() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(1));
    let source = dir.path().join("source");
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&source)]);
    let weights = |dir: &Path| {
        let cfg = trainer::checkpoint::load_config(dir).unwrap();
        params(&trainer::checkpoint::load_model(dir, cfg.model.init(&burn::tensor::Device::flex())).unwrap())
    };
    let trained = weights(&source.join("checkpoints/epoch-0001"));
    let one_step = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        // Another seed than the source's, so a fresh run's own init is another network.
        let fixed = ["--config", s(&cfg), "--set", "train.seed=7", "--device", "flex", "--quiet", "--out", s(&out)];
        let args = [&fixed[..], &["--stop-after-steps", "1"], extra].concat();
        let stopped = run(TRAIN, &args);
        assert_eq!(stopped.status.code(), Some(130), "{}", String::from_utf8_lossy(&stopped.stderr));
        weights(&out.join("checkpoints/step-0000001"))
    };
    let lr = 2e-3; // tiny_config's
    // The share of values within 1.5·lr of the source's (98% measured after one step).
    let near = |w: &[f32]| {
        assert_eq!(w.len(), trained.len());
        w.iter().zip(&trained).filter(|(a, b)| (*a - *b).abs() <= 1.5 * lr).count() as f64 / w.len() as f64
    };
    let fine_tuned = near(&one_step("fine", &["--init-from", s(&source)]));
    assert!(fine_tuned >= 0.95, "{:.1}% of the values near the source's", 100.0 * fine_tuned);
    let fresh = near(&one_step("fresh", &[]));
    assert!(fresh <= 0.5, "a fresh run starts elsewhere, but {:.1}% are near the source's", 100.0 * fresh);
    let weights_file = dir.path().join("model.safetensors");
    ok(EXPORT, &["--checkpoint", s(&source), "--out", s(&weights_file), "--quiet"]);
    let from_file = near(&one_step("file", &["--init-from", s(&weights_file)]));
    assert!(from_file >= 0.95, "{:.1}% of the values near the exported source's", 100.0 * from_file);
    // Another network: refused, naming the source.
    let wider = write(dir.path(), "wide.toml", &tiny_config(1).replace("width = 8 }", "width = 16 }"));
    let out = run(
        TRAIN,
        &[
            "--config",
            s(&wider),
            "--device",
            "flex",
            "--quiet",
            "--out",
            s(&dir.path().join("wide")),
            "--init-from",
            s(&source),
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("does not fit") && err.contains("epoch-0001"), "{err}");
    let both = run(TRAIN, &["--resume", "--out", s(&source), "--init-from", s(&source)]);
    assert_eq!(both.status.code(), Some(2));
}

#[test]
fn a_run_killed_with_sigkill_resumes_from_its_step_checkpoint() {
    use std::process::Stdio;
    let dir = tempfile::tempdir().unwrap();
    let text = tiny_config(3).replace("num_points = 128", "num_points = 128\ncheckpoint_every_steps = 1");
    let cfg = write(dir.path(), "tiny.toml", &text);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&a)]);
    let mut child = Command::new(TRAIN)
        .args(["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&b)])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Step 3 is the first step of epoch 2 (two steps an epoch): a checkpoint no epoch end wrote.
    let last = b.join("checkpoints/last.json");
    let start = std::time::Instant::now();
    while !std::fs::read_to_string(&last).is_ok_and(|t| t.contains("step-0000003")) {
        assert!(start.elapsed().as_secs() < 300, "no step checkpoint appeared");
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    ok(TRAIN, &["--resume", "--device", "flex", "--quiet", "--out", s(&b)]);
    let weights = |run: &Path| {
        let dir = run.join("checkpoints/epoch-0003");
        let cfg = trainer::checkpoint::load_config(&dir).unwrap();
        params(&trainer::checkpoint::load_model(&dir, cfg.model.init(&burn::tensor::Device::flex())).unwrap())
    };
    assert!(weights(&a) == weights(&b), "the resumed run's weights differ from the uninterrupted run's");
}

/// SIGTERM (what Slurm, Docker and Kubernetes send) saves a checkpoint like Ctrl-C, exits with
/// 143, and the run resumes from it.
#[cfg(unix)]
#[test]
fn sigterm_saves_a_checkpoint_and_exits_143() {
    use std::process::Stdio;
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(3));
    let out = dir.path().join("run");
    let child = Command::new(TRAIN)
        .args(["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&out)])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The listener is installed before training starts, and training writes the run's config
    // before its first step.
    let start = std::time::Instant::now();
    while !out.join("config.toml").exists() {
        assert!(start.elapsed().as_secs() < 120, "gaa-train never started");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let kill = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(143), "{err}");
    assert!(err.contains("SIGTERM") && err.contains("--resume"), "{err}");
    let last = std::fs::read_to_string(out.join("checkpoints/last.json")).unwrap();
    assert!(last.contains("step-"), "{last}");
    ok(TRAIN, &["--resume", "--device", "flex", "--quiet", "--out", s(&out)]);
    assert!(out.join("checkpoints/epoch-0003/model.bpk").is_file());
}

/// The epoch order and the schedule depend on the training data's listing: `--resume` over a
/// dataset that gained a scene is refused, unless `--allow-changed-data`.
#[test]
fn resuming_on_changed_data_needs_a_flag() {
    use data::synthetic::{WriteOptions, write_transcg};
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("transcg");
    let scene = SceneConfig { width: 64, height: 48, ..Default::default() };
    let scenes = |n| WriteOptions { scenes: n, seed: 1, preview: false };
    write_transcg(&root, &scene, &scenes(5)).unwrap();
    let config = |epochs: usize| {
        format!(
            "[data]\npreprocess = {{ width = 64, height = 48 }}\nnum_workers = 1\n\n\
             [[data.train]]\nkind = \"trans_cg\"\nroot = {root:?}\nsplit = \"train\"\n\n\
             [[data.test]]\nkind = \"trans_cg\"\nroot = {root:?}\nsplit = \"test\"\n\n\
             [model]\nimage = {{ encoder = \"msgchn\", width = 8 }}\n\n\
             [train]\nepochs = {epochs}\nbatch_size = 4\nlr_milestones = [2]\nnum_points = 128\n"
        )
    };
    let (one, two) = (write(dir.path(), "one.toml", &config(1)), write(dir.path(), "two.toml", &config(2)));
    let run_dir = dir.path().join("run");
    ok(TRAIN, &["--config", s(&one), "--device", "flex", "--quiet", "--out", s(&run_dir)]);
    // The same data moved to another folder (a job staging it to a new $TMPDIR): accepted,
    // its fingerprint is the checkpoint's. Resumed into a copy of the run, to go on below.
    let moved = dir.path().join("staged");
    std::fs::rename(&root, &moved).unwrap();
    let moved_cfg = write(dir.path(), "moved.toml", &config(2).replace(&format!("{root:?}"), &format!("{moved:?}")));
    let copy = dir.path().join("copy");
    let cp = Command::new("cp").args(["-r", s(&run_dir), s(&copy)]).status().unwrap();
    assert!(cp.success());
    ok(TRAIN, &["--config", s(&moved_cfg), "--resume", "--device", "flex", "--quiet", "--out", s(&copy)]);
    assert!(copy.join("checkpoints/epoch-0002/model.bpk").is_file());
    let saved = std::fs::read_to_string(copy.join("config.toml")).unwrap();
    let roots: Vec<&str> = saved.lines().filter(|l| l.starts_with("root = ")).collect();
    assert!(roots.len() == 2 && roots.iter().all(|l| l.ends_with("staged\"")), "the new root is recorded:\n{saved}");
    std::fs::rename(&moved, &root).unwrap();
    // The same folder, one scene more.
    std::fs::remove_dir_all(&root).unwrap();
    write_transcg(&root, &scene, &scenes(6)).unwrap();
    let resume = ["--config", s(&two), "--resume", "--device", "flex", "--quiet", "--out", s(&run_dir)];
    let refused = run(TRAIN, &resume);
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("--allow-changed-data") && err.contains("4 samples") && err.contains("5 samples"), "{err}");
    let mut allowed = resume.to_vec();
    allowed.push("--allow-changed-data");
    ok(TRAIN, &allowed);
    assert!(run_dir.join("checkpoints/epoch-0002/model.bpk").is_file());
}

#[test]
fn bad_configs_are_rejected_with_the_key_named() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (tiny_config(2).replace("batch_size = 4", "batch_sise = 4"), "batch_sise"),
        (tiny_config(2).replace("batch_size = 4", "batch_size = 0"), "train.batch_size"),
        (tiny_config(2).replace("lr = 2e-3", "lr = -1.0"), "train.lr"),
        (tiny_config(2).replace("lr_milestones = [2]", "lr_milestones = [3, 2]"), "train.lr_milestones"),
        (tiny_config(2).replace("encoder = \"msgchn\"", "encoder = \"vgg\""), "vgg"),
        (tiny_config(2).replace("scenes = 8", "scenes = 0"), "scenes"),
    ];
    for (i, (text, key)) in cases.iter().enumerate() {
        let cfg = write(dir.path(), &format!("bad{i}.toml"), text);
        let out = run(TRAIN, &["--config", s(&cfg), "--device", "flex", "--out", s(&dir.path().join(format!("r{i}")))]);
        assert!(!out.status.success(), "case {i} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(key), "case {i}: `{key}` not named in: {err}");
    }
    let out = run(TRAIN, &["--config", "/nonexistent/x.toml"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.toml"));
}

/// `gaa-ablation` replaces a report named with `--report` (a committed one under docs/, say) only
/// with `--overwrite`; without `--report` the report goes under `--out`.
#[test]
fn an_ablation_report_is_replaced_only_with_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(1));
    let (out, report) = (dir.path().join("runs"), dir.path().join("committed.md"));
    std::fs::write(&report, "keep").unwrap();
    let args = ["--config", s(&cfg), "--out", s(&out), "--report-only", "--seeds", "0", "--quiet"];
    let named = [&args[..], &["--report", s(&report)]].concat();
    let refused = run(ABLATION, &named);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && stderr.contains("--overwrite") && stderr.contains("committed.md"), "{stderr}");
    assert_eq!(std::fs::read_to_string(&report).unwrap(), "keep");
    ok(ABLATION, &args);
    assert!(out.join("ablation.md").is_file(), "the default report goes under --out");
    assert_eq!(std::fs::read_to_string(&report).unwrap(), "keep");
    ok(ABLATION, &[&named[..], &["--overwrite"]].concat());
    let replaced = std::fs::read_to_string(&report).unwrap();
    assert!(replaced != "keep" && replaced.contains("gaa-ablation"), "the named report was replaced: {replaced}");
}

#[test]
fn a_non_finite_loss_stops_training_naming_the_epoch_and_batch() {
    let dir = tempfile::tempdir().unwrap();
    // Adam's first step moves every weight by about lr: 1e30 overflows the next forward.
    let cfg = write(dir.path(), "blowup.toml", &tiny_config(2).replace("lr = 2e-3", "lr = 1e30"));
    let out = run(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&dir.path().join("r"))]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("non-finite") && err.contains("epoch 1, batch 2"), "{err}");
    assert!(err.contains("no epoch finished"), "no checkpoint was written yet: {err}");
}

/// Gradients that go non-finite under a finite loss (injected at step 3, the first of epoch 2)
/// stop training before the optimiser writes them into the weights, naming the step and the
/// last checkpoint, which still holds finite weights.
#[test]
fn non_finite_gradients_under_a_finite_loss_stop_training() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(2));
    let run_dir = dir.path().join("r");
    let out = Command::new(TRAIN)
        .args(["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&run_dir)])
        .env(trainer::run::step::FAULT_NAN_GRADIENT_ENV, "3")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("non-finite gradients (with a finite loss") && err.contains("epoch 2, batch 1"), "{err}");
    assert!(err.contains("epoch-0001"), "the last checkpoint is named: {err}");
    let dir1 = run_dir.join("checkpoints/epoch-0001");
    let cfg1 = trainer::checkpoint::load_config(&dir1).unwrap();
    let w = params(&trainer::checkpoint::load_model(&dir1, cfg1.model.init(&burn::tensor::Device::flex())).unwrap());
    assert!(w.iter().all(|v| v.is_finite()));
}

/// The GPU path end to end: `gaa-train --device wgpu-cpu` trains an epoch and writes a
/// checkpoint that `gaa-eval` scores the same on flex as on wgpu-cpu. The image network, so that
/// lavapipe trains it in about a minute (the whole network's forward on wgpu is checked in
/// `wgpu_network.rs`). Distances to 1e-3 relative; a δ may move by one pixel in a hundred (a ratio on a
/// threshold can land either side), so δ to 1 percentage point.
#[cfg(feature = "wgpu")]
#[test]
fn a_run_trained_on_wgpu_scores_the_same_on_flex() {
    let dir = tempfile::tempdir().unwrap();
    let text = tiny_config(1)
        .replace("scenes = 8", "scenes = 4")
        .replace("scenes = 4\nseed = 2", "scenes = 2\nseed = 2")
        .replace("[model]\n", "[model]\npoint_branch = false\nfusion_scales = []\n");
    let cfg = write(dir.path(), "tiny.toml", &text);
    let run_dir = dir.path().join("run");
    ok(TRAIN, &["--config", s(&cfg), "--device", "wgpu-cpu", "--quiet", "--out", s(&run_dir)]);
    assert!(run_dir.join("checkpoints/epoch-0001/model.bpk").is_file());
    let score = |device: &str| {
        let ev = dir.path().join(format!("eval-{device}"));
        ok(EVAL, &["--checkpoint", s(&run_dir), "--device", device, "--panels", "0", "--out", s(&ev)]);
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(ev.join("metrics.json")).unwrap()).unwrap();
        v["splits"][0].clone()
    };
    let (flex, gpu) = (score("flex"), score("wgpu-cpu"));
    for part in ["masked", "all"] {
        for key in ["rmse", "rel", "mae", "delta_105", "delta_110", "delta_125"] {
            let (a, b) = (flex[part][key].as_f64().unwrap(), gpu[part][key].as_f64().unwrap());
            let tol = if key.starts_with("delta") { 1.0 } else { 1e-3 * a.abs().max(1e-6) };
            assert!((a - b).abs() <= tol, "{part}.{key}: flex {a}, wgpu-cpu {b}");
        }
    }
}

/// With stderr going to a file (nohup, Slurm, `2>log`), `gaa-train` writes plain lines: one
/// every `--log-every` steps with loss, lr, samples/s and ETA, one per validation and per epoch,
/// and the resume line. `--set` overrides a config value (checked like the file, recorded in the
/// run's config); `run.json` has an entry per invocation and `steps.csv` a row per step.
#[test]
fn logs_overrides_and_the_run_record() {
    let dir = tempfile::tempdir().unwrap();
    let two = write(dir.path(), "two.toml", &tiny_config(2));
    let out = dir.path().join("run");
    let log_path = dir.path().join("train.log");
    let train_logged = |args: &[&str]| {
        let log = std::fs::File::create(&log_path).unwrap();
        let status = Command::new(TRAIN).args(args).stderr(log).stdout(std::process::Stdio::null()).status().unwrap();
        let text = std::fs::read_to_string(&log_path).unwrap();
        (status, text)
    };
    let (status, log) = train_logged(&["--config", s(&two), "--set", "train.lr=-1", "--out", s(&out)]);
    assert!(!status.success() && log.contains("train.lr"), "{log}");
    let (status, log) = train_logged(&[
        "--config",
        s(&two),
        "--device",
        "flex",
        "--out",
        s(&out),
        "--log-every",
        "1",
        "--set",
        "train.epochs=1",
    ]);
    assert!(status.success(), "{log}");
    for want in [
        "device: flex (CPU, pure Rust)",
        "epoch 1/1  batch 1/2  step 1  loss ",
        "epoch 1/1  batch 2/2  step 2  loss ",
        " samples/s  eta 0:",
        "epoch 1/1: validating on synthetic/s2",
        "epoch 1/1  loss ",
        "last checkpoint: ",
    ] {
        assert!(log.contains(want), "`{want}` missing from the log:\n{log}");
    }
    let saved = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(saved.contains("epochs = 1\n"), "the override is recorded: {saved}");

    // Resumed with the saved config and an override of what a resume may change.
    let (status, log) = train_logged(&[
        "--resume",
        "--set",
        "train.epochs=2",
        "--device",
        "flex",
        "--out",
        s(&out),
        "--log-every",
        "2",
    ]);
    assert!(status.success(), "{log}");
    assert!(log.contains(&format!("resuming {} at epoch 2, batch 0 (step 2)", out.display())), "{log}");
    assert!(log.contains("epoch 2/2  batch 2/2  step 4  loss ") && !log.contains("step 3  loss"), "{log}");
    assert!(log.contains("epoch 2/2  loss "), "{log}");

    let steps = std::fs::read_to_string(out.join("steps.csv")).unwrap();
    let col: Vec<&str> = steps.lines().map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(col, ["step", "1", "2", "3", "4"], "{steps}");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
    let inv = run["invocations"].as_array().unwrap();
    assert_eq!(inv.len(), 2, "{run}");
    assert_eq!((inv[0]["state"].as_str(), inv[1]["state"].as_str()), (Some("finished"), Some("finished")));
    assert_eq!((inv[0]["from_step"].as_u64(), inv[1]["from_step"].as_u64()), (Some(0), Some(2)));
    assert_eq!(inv[0]["version"], env!("CARGO_PKG_VERSION"));
    assert!(inv[1]["command"].as_array().unwrap().iter().any(|a| a == "--resume"));
    for epoch in [1, 2] {
        let first = out.join(format!("val_panels/epoch-{epoch:04}/synthetic_s2/0000.png"));
        assert!(first.is_file(), "{} missing", first.display());
    }
    assert_eq!(inv[1]["devices"][0], "flex (CPU, pure Rust)");
}
