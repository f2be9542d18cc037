//! `gaa-train --tensorboard DIR`: the run's scalars as TensorBoard event files, which
//! TensorBoard (`tensorboard --logdir DIR`), its Python reader and other tools that read them
//! plot with no conversion.
//!
//! An event file (`events.out.tfevents.<unix time>.<host>`) is a sequence of TFRecords, each
//! `length (u64 LE) · masked CRC-32C of length (u32 LE) · data · masked CRC-32C of data`, whose
//! data is a serialised `tensorflow.Event` protobuf: the first one carries `file_version =
//! "brain.Event:2"`, each later one a `Summary` of scalar values at a step. A resumed run writes
//! a new file starting with a `SessionLog` `START` at the step it resumes from, which tells
//! TensorBoard to drop the steps after it from earlier files (the steps a killed run trained past
//! its checkpoint, which the resume trains again).
//!
//! The file is appended to and flushed after each epoch and when the run stops; a run killed
//! mid-write leaves at most a truncated last record, which TensorBoard's reader skips.
//!
//! Written: per optimiser step `loss/total`, `loss/image`, `loss/point` (with a point branch),
//! `train/lr`, `train/samples_per_s`; per epoch `epoch/loss`, `epoch/image_loss`,
//! `epoch/point_loss` and per validated split `val/<split>/object_rmse`, `object_mae`,
//! `object_rel`, `object_delta_1.05`, `object_delta_1.10`, `object_delta_1.25` and `all_rmse`.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use data::io::decode::file_error;
use prost::encoding::{bytes, double, float, int32, int64, string};

use crate::error::TrainError;

/// `tensorflow.Event` field numbers.
const EVENT_WALL_TIME: u32 = 1;
const EVENT_STEP: u32 = 2;
const EVENT_FILE_VERSION: u32 = 3;
const EVENT_SUMMARY: u32 = 5;
const EVENT_SESSION_LOG: u32 = 6;
/// `Summary.value` and `Summary.Value`'s `tag`, `simple_value`.
const SUMMARY_VALUE: u32 = 1;
const VALUE_TAG: u32 = 1;
const VALUE_SIMPLE: u32 = 2;
/// `SessionLog.status` and its `START` value.
const SESSION_STATUS: u32 = 1;
const SESSION_START: i32 = 1;

/// The masked CRC-32C of the TFRecord framing.
fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord around `data`.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

fn wall_time() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// An `Event` at `step` whose body (field `field`, a message or a string) is `body`.
fn event(step: i64, field: u32, body: &[u8]) -> Vec<u8> {
    let mut e = Vec::new();
    double::encode(EVENT_WALL_TIME, &wall_time(), &mut e);
    if step != 0 {
        int64::encode(EVENT_STEP, &step, &mut e);
    }
    bytes::encode(field, &body.to_vec(), &mut e);
    e
}

/// A `Summary` of scalar values.
fn summary<T: AsRef<str>>(values: &[(T, f64)]) -> Vec<u8> {
    let mut s = Vec::new();
    for (tag, v) in values {
        let mut value = Vec::new();
        string::encode(VALUE_TAG, &tag.as_ref().to_string(), &mut value);
        float::encode(VALUE_SIMPLE, &(*v as f32), &mut value);
        bytes::encode(SUMMARY_VALUE, &value, &mut s);
    }
    s
}

/// An open event file of a run.
pub struct EventWriter {
    path: PathBuf,
    file: BufWriter<std::fs::File>,
}

impl EventWriter {
    /// Creates a new event file under `dir` (made if missing); `from_step` > 0 marks a resume.
    pub fn create(dir: &Path, from_step: u64) -> Result<Self, TrainError> {
        std::fs::create_dir_all(dir).map_err(|e| file_error(dir, format!("cannot create the folder: {e}")))?;
        let host = hostname();
        let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
        // Two files of one second and host (a resume right after a start) get a counter.
        let mut path = dir.join(format!("events.out.tfevents.{secs}.{host}"));
        let mut n = 1;
        while path.exists() {
            path = dir.join(format!("events.out.tfevents.{secs}.{host}.{n}"));
            n += 1;
        }
        let file =
            std::fs::OpenOptions::new().create_new(true).write(true).open(&path).map_err(|e| file_error(&path, e))?;
        let mut w = Self { path, file: BufWriter::new(file) };
        w.write_event(&event(0, EVENT_FILE_VERSION, b"brain.Event:2"))?;
        if from_step > 0 {
            let mut log = Vec::new();
            int32::encode(SESSION_STATUS, &SESSION_START, &mut log);
            w.write_event(&event(from_step as i64, EVENT_SESSION_LOG, &log))?;
        }
        w.flush()?;
        Ok(w)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_event(&mut self, e: &[u8]) -> Result<(), TrainError> {
        self.file.write_all(&record(e)).map_err(|e| file_error(&self.path, e).into())
    }

    /// Scalar values at optimiser step `step` (non-finite values are written as they are:
    /// TensorBoard shows them as gaps).
    pub fn scalars<T: AsRef<str>>(&mut self, step: u64, values: &[(T, f64)]) -> Result<(), TrainError> {
        self.write_event(&event(step as i64, EVENT_SUMMARY, &summary(values)))
    }

    /// Pushes what was written to the file.
    pub fn flush(&mut self) -> Result<(), TrainError> {
        self.file.flush().map_err(|e| file_error(&self.path, e).into())
    }
}

/// This machine's name for the file name (TensorBoard's convention), `localhost` where unknown.
fn hostname() -> String {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::env::var("COMPUTERNAME").ok())
        .unwrap_or_default();
    let clean: String = name.trim().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_').collect();
    if clean.is_empty() { "localhost".into() } else { clean }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The records of an event file, each checked against its two CRCs.
    fn records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len_bytes = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            assert_eq!(u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()), masked_crc(len_bytes));
            let data = &bytes[at + 12..at + 12 + len];
            assert_eq!(u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap()), masked_crc(data));
            out.push(data.to_vec());
            at += 16 + len;
        }
        out
    }

    #[test]
    fn the_crc_is_castagnolis_masked_as_tensorflow_does() {
        // CRC-32C of "123456789" is e3069283 (the standard check value).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8));
    }

    #[test]
    fn an_event_file_is_framed_records_of_the_version_then_summaries() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), 0).unwrap();
        w.scalars(3, &[("loss/total", 0.5)]).unwrap();
        w.flush().unwrap();
        let name = w.path().file_name().unwrap().to_string_lossy().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let rs = records(&std::fs::read(w.path()).unwrap());
        assert_eq!(rs.len(), 2);
        assert!(rs[0].ends_with(b"brain.Event:2"));
        // wall_time (tag 1, fixed64) · step 3 (tag 2 varint) · summary (tag 5) · value (tag 1) ·
        // tag "loss/total" (tag 1) · simple_value 0.5 (tag 2, fixed32).
        let e = &rs[1];
        assert_eq!(e[0], 0x09);
        assert_eq!(&e[9..11], &[0x10, 3]);
        let mut tail = vec![0x2a, 19, 0x0a, 17, 0x0a, 10];
        tail.extend_from_slice(b"loss/total");
        tail.push(0x15);
        tail.extend_from_slice(&0.5f32.to_le_bytes());
        assert_eq!(&e[11..], &tail[..]);
        // A resume: a second file that starts with a SessionLog START at its step.
        let w2 = EventWriter::create(dir.path(), 7).unwrap();
        assert_ne!(w.path(), w2.path());
        let rs = records(&std::fs::read(w2.path()).unwrap());
        assert_eq!(&rs[1][9..], &[0x10, 7, 0x32, 2, 0x08, 1]);
    }
}
