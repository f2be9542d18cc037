//! What a run folder records about how it was made, beside its metrics:
//!
//! - `run.json`: one entry per invocation of `gaa-train` on the folder (the first, then each
//!   `--resume`): package version, git commit of the build when known, command line, hash of the
//!   resolved config, devices, start and end time (UTC, RFC 3339), the step it started from
//!   and how it ended (`running`, `finished`, `interrupted`, `failed: …`). Rewritten atomically
//!   at the start and at the end, so a run killed with `-9` stays `running` with no end.
//! - `steps.csv`: one row per optimiser step (step, epoch, batch, the losses, lr, samples/s).
//!   A resume first drops the rows past its checkpoint, so the file holds each step once: the
//!   steps the resumed run trains again replace those the kill lost.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use data::io::atomic::write_bytes_atomic;
use data::io::decode::file_error;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use infer::checkpoint::manifest::crc32;

pub const RUN_FILE: &str = "run.json";
pub const STEPS_FILE: &str = "steps.csv";
const STEPS_HEADER: &str = "step,epoch,batch,loss,image_loss,point_loss,lr,samples_per_s";

/// One invocation of `gaa-train` on a run folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Invocation {
    pub version: String,
    /// `git describe` of the source the binary was built from, when it was built in a git
    /// checkout.
    #[serde(default)]
    pub git_commit: Option<String>,
    pub command: Vec<String>,
    /// CRC-32 of the resolved `config.toml`.
    pub config_crc32: String,
    pub devices: Vec<String>,
    pub started: String,
    #[serde(default)]
    pub ended: Option<String>,
    /// The optimiser step it started from (0 for a new run).
    pub from_step: u64,
    /// `running`, `finished`, `interrupted` or `failed: <error>`.
    pub state: String,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct RunFile {
    invocations: Vec<Invocation>,
}

fn now() -> String {
    humantime::format_rfc3339_seconds(SystemTime::now()).to_string()
}

/// The `run.json` of one invocation, kept up to date by [`RunRecord::finish`].
pub struct RunRecord {
    path: PathBuf,
    file: RunFile,
}

impl RunRecord {
    /// Appends this invocation (state `running`) to `run/run.json`; an unreadable earlier file
    /// is an error naming it (it is never replaced silently).
    pub fn start(run: &Path, config_toml: &str, devices: Vec<String>, from_step: u64) -> Result<Self, TrainError> {
        let path = run.join(RUN_FILE);
        let mut file = if path.exists() {
            let bytes = std::fs::read(&path).map_err(|e| file_error(&path, e))?;
            serde_json::from_slice(&bytes).map_err(|e| file_error(&path, format!("unreadable run record: {e}")))?
        } else {
            RunFile::default()
        };
        file.invocations.push(Invocation {
            version: env!("CARGO_PKG_VERSION").into(),
            git_commit: option_env!("GAA_GIT_COMMIT").map(str::to_string),
            command: std::env::args().collect(),
            config_crc32: crc32(config_toml.as_bytes()),
            devices,
            started: now(),
            ended: None,
            from_step,
            state: "running".into(),
        });
        let r = Self { path, file };
        r.write()?;
        Ok(r)
    }

    /// The devices of the invocation before this one (the run being resumed), if any.
    pub fn previous_devices(&self) -> Option<&[String]> {
        let n = self.file.invocations.len();
        (n >= 2).then(|| self.file.invocations[n - 2].devices.as_slice())
    }

    fn write(&self) -> Result<(), TrainError> {
        let json = serde_json::to_vec_pretty(&self.file).expect("plain data");
        Ok(write_bytes_atomic(&self.path, &json)?)
    }

    /// Records how the invocation ended.
    pub fn finish<T>(mut self, result: &Result<T, TrainError>) -> Result<(), TrainError> {
        let last = self.file.invocations.last_mut().expect("start pushed one");
        last.ended = Some(now());
        last.state = match result {
            Ok(_) => "finished".into(),
            Err(TrainError::Interrupted(_)) => "interrupted".into(),
            Err(e) => format!("failed: {e}"),
        };
        self.write()
    }
}

/// One row of `steps.csv`.
pub struct StepRow {
    pub step: u64,
    pub epoch: usize,
    pub batch: usize,
    pub loss: f64,
    pub image_loss: f64,
    pub point_loss: f64,
    pub lr: f64,
    pub samples_per_second: f64,
}

/// `steps.csv`, appended to after every step.
pub struct StepLog {
    path: PathBuf,
    file: std::fs::File,
}

impl StepLog {
    /// Opens `run/steps.csv` for appending, first dropping the rows past `from_step` (steps a
    /// killed run trained after its last checkpoint, which the resume trains again).
    pub fn open(run: &Path, from_step: u64) -> Result<Self, TrainError> {
        let path = run.join(STEPS_FILE);
        let err = |e: std::io::Error| TrainError::from(file_error(&path, e));
        let mut kept = vec![STEPS_HEADER.to_string()];
        if path.exists() {
            let f = std::fs::File::open(&path).map_err(err)?;
            for line in BufReader::new(f).lines().skip(1) {
                let line = line.map_err(err)?;
                let step = line.split(',').next().and_then(|s| s.parse::<u64>().ok());
                if step.is_some_and(|s| s <= from_step) {
                    kept.push(line);
                }
            }
        }
        write_bytes_atomic(&path, (kept.join("\n") + "\n").as_bytes())?;
        let file = std::fs::OpenOptions::new().append(true).open(&path).map_err(err)?;
        Ok(Self { path, file })
    }

    pub fn append(&mut self, r: &StepRow) -> Result<(), TrainError> {
        writeln!(
            self.file,
            "{},{},{},{},{},{},{},{:.3}",
            r.step, r.epoch, r.batch, r.loss, r.image_loss, r.point_loss, r.lr, r.samples_per_second
        )
        .map_err(|e| TrainError::from(file_error(&self.path, e)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invocations_accumulate_and_end_with_their_state() {
        let dir = tempfile::tempdir().unwrap();
        let r = RunRecord::start(dir.path(), "a = 1\n", vec!["flex".into()], 0).unwrap();
        let running: RunFile = serde_json::from_slice(&std::fs::read(dir.path().join(RUN_FILE)).unwrap()).unwrap();
        assert_eq!(running.invocations[0].state, "running");
        assert_eq!(running.invocations[0].ended, None);
        r.finish(&Err::<(), _>(TrainError::Interrupted("x".into()))).unwrap();
        let r = RunRecord::start(dir.path(), "a = 1\n", vec!["flex".into()], 7).unwrap();
        r.finish(&Ok(())).unwrap();
        let f: RunFile = serde_json::from_slice(&std::fs::read(dir.path().join(RUN_FILE)).unwrap()).unwrap();
        let states: Vec<&str> = f.invocations.iter().map(|i| i.state.as_str()).collect();
        assert_eq!(states, ["interrupted", "finished"]);
        assert_eq!(f.invocations[1].from_step, 7);
        assert_eq!(f.invocations[0].config_crc32, f.invocations[1].config_crc32);
        assert!(f.invocations[1].started.ends_with('Z') && f.invocations[1].ended.is_some());
        std::fs::write(dir.path().join(RUN_FILE), b"{").unwrap();
        let e = RunRecord::start(dir.path(), "", vec![], 0).err().unwrap().to_string();
        assert!(e.contains("run.json"), "{e}");
    }

    #[test]
    fn a_resume_drops_the_rows_past_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let row = |step| StepRow {
            step,
            epoch: 1,
            batch: step as usize,
            loss: 1.0,
            image_loss: 0.5,
            point_loss: 0.5,
            lr: 1e-3,
            samples_per_second: 2.0,
        };
        let mut log = StepLog::open(dir.path(), 0).unwrap();
        for s in 1..=5 {
            log.append(&row(s)).unwrap();
        }
        drop(log);
        let mut log = StepLog::open(dir.path(), 3).unwrap();
        log.append(&row(4)).unwrap();
        let text = std::fs::read_to_string(dir.path().join(STEPS_FILE)).unwrap();
        let steps: Vec<&str> = text.lines().map(|l| l.split(',').next().unwrap()).collect();
        assert_eq!(steps, ["step", "1", "2", "3", "4"]);
    }
}
