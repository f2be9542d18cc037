//! Fault injection through the real `gaa-train`: `kill -9` at seeded random moments (one of them
//! while a checkpoint is being written), SIGTERM and Ctrl-C during validation, and a full disk
//! during a checkpoint write. After every fault each checkpoint on disk loads, and resuming ends
//! at the uninterrupted run's weights, bit for bit.
//!
//! Unix only: the faults are signals and a file-size limit (`ulimit -f`).
#![cfg(unix)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use trainer::checkpoint;

#[path = "../crates/trainer/tests/common/mod.rs"]
mod common;
use common::cli::{TRAIN, ok, run, s, tiny_config, write};
use common::params;

/// The weights of checkpoint `name` of a run.
fn weights(run: &Path, name: &str) -> Vec<f32> {
    let dir = run.join("checkpoints").join(name);
    let cfg = checkpoint::load_config(&dir).unwrap();
    params(&checkpoint::load_model(&dir, cfg.model.init(&Device::flex())).unwrap())
}

/// Every checkpoint folder of `run` (not the hidden staging folders, which are incomplete by
/// design and removed by the next save) loads completely, and `last.json` names one of them.
/// Returns the checkpoint `last.json` names, if any.
fn all_checkpoints_load(run: &Path) -> Option<String> {
    let root = run.join("checkpoints");
    let Ok(entries) = std::fs::read_dir(&root) else { return None };
    for e in entries {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || !root.join(&name).is_dir() {
            continue;
        }
        let dir = root.join(&name);
        let cfg = checkpoint::load_config(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        checkpoint::load_model(&dir, cfg.model.init(&Device::flex())).unwrap_or_else(|e| panic!("{name}: {e}"));
        checkpoint::load_state(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let last = checkpoint::Checkpoints::new(run).last().expect("last.json readable")?;
    assert!(last.is_dir(), "last.json names a missing checkpoint {}", last.display());
    Some(last.file_name().unwrap().to_string_lossy().into_owned())
}

fn spawn_train(args: &[&str]) -> Child {
    Command::new(TRAIN).args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap()
}

/// `gaa-train --config cfg --out out` on flex with its stderr piped and not `--quiet`, so that
/// its plain log lines say where the run is.
fn spawn_train_logged(cfg: &Path, out: &Path) -> Child {
    Command::new(TRAIN)
        .args(["--config", s(cfg), "--device", "flex", "--out", s(out)])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Whether a checkpoint of `run` is being written (its staging folder exists).
fn writing(run: &Path) -> bool {
    std::fs::read_dir(run.join("checkpoints"))
        .map(|d| d.flatten().any(|e| e.file_name().to_string_lossy().starts_with(".writing-")))
        .unwrap_or(false)
}

/// The checkpoint `last.json` of `run` names now (its raw text).
fn pointer(run: &Path) -> String {
    std::fs::read_to_string(run.join("checkpoints/last.json")).unwrap_or_default()
}

/// SIGKILL at seeded random moments with a step checkpoint after every step, `--resume` after
/// each: the first kill while a checkpoint is being written, each later one at a random point
/// of the step after the next checkpoint. No checkpoint is ever unreadable and the final weights
/// equal the uninterrupted run's.
///
/// `GAA_FAULT_KILLS` sets the number of kills: 3 by default (CI); the run has six steps, so up
/// to about 6 make sense.
#[test]
fn sigkill_at_random_moments_never_leaves_an_unreadable_checkpoint() {
    let kills: usize = std::env::var("GAA_FAULT_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let dir = tempfile::tempdir().unwrap();
    let text = tiny_config(3).replace("num_points = 128", "num_points = 128\ncheckpoint_every_steps = 1");
    let cfg = write(dir.path(), "tiny.toml", &text);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let t0 = Instant::now();
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&a)]);
    // An upper bound of one step's time (the whole run includes the start-up).
    let step = t0.elapsed() / 6;

    let mut rng = StdRng::seed_from_u64(0x9111);
    let (mut killed, mut during_write) = (0, 0);
    let mut finished = false;
    for k in 0..kills {
        let args: Vec<&str> = if all_checkpoints_load(&b).is_some() {
            vec!["--resume", "--device", "flex", "--quiet", "--out", s(&b)]
        } else {
            vec!["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&b)]
        };
        let before = pointer(&b);
        let mut child = spawn_train(&args);
        let start = Instant::now();
        let running = |child: &mut Child| child.try_wait().unwrap().is_none();
        if k == 0 {
            // While a checkpoint is being written (its staging folder exists).
            while !writing(&b) && running(&mut child) {
                assert!(start.elapsed() < Duration::from_secs(300), "no checkpoint was written");
            }
        } else {
            // After the next checkpoint, at a random point of the following step.
            while pointer(&b) == before && running(&mut child) {
                assert!(start.elapsed() < Duration::from_secs(300), "no checkpoint was written");
                std::thread::sleep(Duration::from_millis(1));
            }
            let until = Instant::now() + step.mul_f64(rng.random_range(0.0..1.0));
            while Instant::now() < until && running(&mut child) {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        if let Some(status) = child.try_wait().unwrap() {
            assert!(status.success(), "gaa-train failed before its kill");
            finished = true;
            break;
        }
        let in_write = writing(&b);
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        killed += 1;
        during_write += usize::from(in_write && writing(&b));
        let last = all_checkpoints_load(&b);
        eprintln!("kill {k}: last checkpoint {last:?}, staging folder left: {}", writing(&b));
    }
    eprintln!("{killed} kills, {during_write} of them during a checkpoint write");
    assert!(killed >= kills.min(2), "the run finished before it could be killed twice");
    assert!(during_write >= 1, "no kill landed during a checkpoint write");
    if !finished {
        ok(TRAIN, &["--resume", "--device", "flex", "--quiet", "--out", s(&b)]);
    }
    assert!(!writing(&b), "a finished run leaves no staging folder");
    assert_eq!(all_checkpoints_load(&b).as_deref(), Some("epoch-0003"));
    assert!(weights(&a, "epoch-0003") == weights(&b, "epoch-0003"), "the weights differ from the uninterrupted run's");
}

/// The tiny config with a test split large enough for validation to take a few seconds.
fn long_validation_config(epochs: usize) -> String {
    tiny_config(epochs).replace("scenes = 4\nseed = 2", "scenes = 16\nseed = 2")
}

/// A stop signal sent as soon as `gaa-train` says it is validating saves the epoch's steps as a
/// step checkpoint and exits 130 (SIGINT) or 143 (SIGTERM); `--resume` of the SIGTERM run
/// validates that epoch again and goes on to the uninterrupted run's result.
#[test]
fn sigterm_and_ctrl_c_during_validation_save_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &long_validation_config(2));
    let a = dir.path().join("a");
    ok(TRAIN, &["--config", s(&cfg), "--device", "flex", "--quiet", "--out", s(&a)]);
    // metrics.csv without its timing columns (seconds, samples/s).
    let metrics = |run: &Path| -> Vec<String> {
        let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
        csv.lines()
            .map(|l| {
                l.split(',')
                    .enumerate()
                    .filter(|(i, _)| !(6..8).contains(i))
                    .map(|(_, v)| v)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect()
    };
    for (signal, code) in [("INT", 130), ("TERM", 143)] {
        let out = dir.path().join(signal);
        // The plain log lines say when validation starts.
        let mut child = spawn_train_logged(&cfg, &out);
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let mut log = String::new();
        for line in lines.by_ref() {
            let line = line.unwrap();
            log += &line;
            log += "\n";
            if line.contains("validating on") {
                let sent = Command::new("kill").args([&format!("-{signal}"), &child.id().to_string()]).status();
                assert!(sent.unwrap().success());
                break;
            }
        }
        log.extend(lines.map(|l| l.unwrap() + "\n"));
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(code), "SIG{signal}:\n{log}");
        assert!(log.contains("epoch 1/2: validating on"), "{log}");
        assert!(log.contains("--resume"), "{log}");
        // Stopped inside epoch 1's validation: its two steps are saved, its epoch is not.
        let last = std::fs::read_to_string(out.join("checkpoints/last.json")).unwrap();
        assert!(last.contains("step-0000002"), "SIG{signal}: {last}\n{log}");
        assert!(!out.join("checkpoints/epoch-0001").exists());
        if signal == "INT" {
            continue; // the same stop as SIGTERM's; the resume is checked on the SIGTERM run
        }
        ok(TRAIN, &["--resume", "--device", "flex", "--quiet", "--out", s(&out)]);
        assert_eq!(metrics(&a), metrics(&out), "SIG{signal}: the resumed run's metrics differ");
        assert!(weights(&a, "epoch-0002") == weights(&out, "epoch-0002"), "SIG{signal}: the weights differ");
    }
}

/// A second Ctrl-C exits at once, without a checkpoint. The first is sent as soon as `gaa-train`
/// prints its device line (before the model is built), so it asks for a checkpoint after the
/// first step; the second is sent as soon as the first is acknowledged, long before that step
/// ends.
#[test]
fn a_second_ctrl_c_exits_at_once_without_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write(dir.path(), "tiny.toml", &tiny_config(2));
    let out = dir.path().join("r");
    let mut child = spawn_train_logged(&cfg, &out);
    let pid = child.id().to_string();
    let interrupt = || assert!(Command::new("kill").args(["-INT", &pid]).status().unwrap().success());
    let mut log = String::new();
    let mut sent = 0;
    for line in BufReader::new(child.stderr.take().unwrap()).lines() {
        let line = line.unwrap();
        log += &line;
        log += "\n";
        if sent == 0 && line.starts_with("device:") {
            interrupt();
            sent = 1;
        } else if sent == 1 && line.contains("again to quit now") {
            interrupt();
            sent = 2;
        }
    }
    let status = child.wait().unwrap();
    assert_eq!(sent, 2, "{log}");
    assert_eq!(status.code(), Some(130), "{log}");
    assert!(log.contains("second interrupt: exiting without a checkpoint"), "{log}");
    assert!(!out.join("checkpoints/last.json").exists(), "a checkpoint was written:\n{log}");
}

/// `gaa-train` under a file-size limit (`ulimit -f`, what a full disk looks like to a writer:
/// the write fails): the checkpoint write fails with an error naming the file, the previous
/// checkpoint stays complete and named by `last.json`, no staging folder is left, and a resume
/// with room reaches the uninterrupted run's weights.
#[test]
fn a_full_disk_during_a_checkpoint_write_keeps_the_previous_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg1, cfg2) = (write(dir.path(), "one.toml", &tiny_config(1)), write(dir.path(), "two.toml", &tiny_config(2)));
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(TRAIN, &["--config", s(&cfg2), "--device", "flex", "--quiet", "--out", s(&a)]);
    ok(TRAIN, &["--config", s(&cfg1), "--device", "flex", "--quiet", "--out", s(&b)]);
    let model_bytes = std::fs::metadata(b.join("checkpoints/epoch-0001/model.bpk")).unwrap().len();
    // A limit the run's small files fit in and the model's record does not (`ulimit -f` counts
    // 512-byte blocks in POSIX shells). SIGXFSZ is ignored, so the write fails with EFBIG.
    let blocks = (model_bytes / 2 / 512).max(1);
    assert!(blocks * 512 > 64 * 1024, "the model record ({model_bytes} bytes) is too small for this test");
    let script = format!("trap '' XFSZ; ulimit -f {blocks}; exec \"$0\" \"$@\"");
    let full = Command::new("sh")
        .args(["-c", &script, TRAIN, "--config", s(&cfg2), "--resume", "--device", "flex", "--quiet", "--out", s(&b)])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&full.stderr);
    eprintln!("{err}");
    assert!(!full.status.success(), "the write beyond the limit succeeded");
    assert_ne!(full.status.code(), None, "killed by a signal instead of a clean error: {err}");
    assert!(err.contains(".bpk") && err.to_lowercase().contains("file too large"), "{err}");
    assert_eq!(all_checkpoints_load(&b).as_deref(), Some("epoch-0001"));
    assert!(!writing(&b), "a failed write leaves its staging folder");
    assert!(!b.join("checkpoints/epoch-0002").exists());
    let resumed = run(TRAIN, &["--config", s(&cfg2), "--resume", "--device", "flex", "--quiet", "--out", s(&b)]);
    assert!(resumed.status.success());
    assert!(weights(&a, "epoch-0002") == weights(&b, "epoch-0002"), "the weights differ from the uninterrupted run's");
}
