//! The per-epoch record of a run: `metrics.csv` (one row per epoch) and `loss_curve.png` with
//! `loss_curve.svg` (training loss and validation RMSE against the epoch, [`crate::chart`]), all
//! rewritten atomically after every epoch from the history kept in the checkpoint state.

use std::io::Write;
use std::path::Path;

use data::DataError;
use data::io::atomic::write_atomic;
use serde::{Deserialize, Serialize};

use crate::chart::{Figure, LinePanel, PALETTE, Panel, Series, write_figure};
use crate::metrics::Metrics;

/// Validation of one split after an epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValRecord {
    pub split: String,
    /// Object pixels (the paper's numbers).
    pub masked: Metrics,
    /// Images with object pixels that `masked` averages; 0 when the split has none, and then
    /// `masked` is no score (runs of older releases read as 0 here).
    #[serde(default)]
    pub masked_images: usize,
    /// All valid pixels.
    pub all: Metrics,
}

/// One epoch of training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based.
    pub epoch: usize,
    /// Learning rate of the epoch's last step.
    pub lr: f64,
    /// Mean over the epoch's samples of `L`, `L_I` and `L_P`.
    pub loss: f64,
    pub image_loss: f64,
    pub point_loss: f64,
    pub samples: usize,
    pub seconds: f64,
    /// Empty on epochs without validation.
    pub val: Vec<ValRecord>,
    /// The epoch's mean `L_P` had PMP-Net left the cloud where it was (every step at the input
    /// cloud): `point_loss` should fall below it if the point branch learns anything. 0 without
    /// a point branch, or in runs of older releases.
    #[serde(default)]
    pub point_loss_floor: f64,
    /// ACA's mean true in-ball neighbours per pixel at 1/4, 1/2, 1/1 (0 where not fused).
    #[serde(default)]
    pub neighbours: [f64; 3],
    /// GCMF's mean update gate `z` per stage over the epoch's steps (0 where not fused, and in
    /// runs of older releases). With ReZero the decoder feature moves by `α·z` of the update.
    #[serde(default)]
    pub gates: [f64; 3],
    /// The fusion paths' state at the epoch's end.
    #[serde(default)]
    pub fusion: FusionState,
}

/// How far the fusion paths have moved from the identity, one entry per stage that has a
/// fusion layer.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FusionState {
    pub stages: Vec<StageFusionState>,
}

/// One stage's entry of [`FusionState`]; a field is absent where the stage has no such layer.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageFusionState {
    /// 0, 1, 2 for 1/4, 1/2, 1/1.
    pub stage: usize,
    /// Frobenius norm of plain fusion's 1×1 conv weight (0 at an identity start).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plain_conv_norm: Option<f64>,
    /// GCMF's ReZero `α` (`fusion_start = "rezero"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gcmf_alpha: Option<f64>,
    /// The mean of GCMF's update-gate bias (−5 at the gate-bias start, near 0 otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gcmf_gate_bias: Option<f64>,
}

impl FusionState {
    /// Read off `model`'s weights (a few small reads).
    pub fn of(model: &model::GaaTso) -> Self {
        let read = |t: burn::tensor::Tensor<1>| model::host::read_f32(&t)[0] as f64;
        let stages = (0..model.plain.len().min(model.gcmf.len()))
            .filter(|&k| model.plain[k].is_some() || model.gcmf[k].is_some())
            .map(|k| {
                let gcmf = model.gcmf[k].as_ref();
                StageFusionState {
                    stage: k,
                    plain_conv_norm: model.plain[k]
                        .as_ref()
                        .map(|p| read(p.conv.weight.val().powi_scalar(2).sum()).sqrt()),
                    gcmf_alpha: gcmf.and_then(|g| g.rezero.as_ref()).map(|a| read(a.val())),
                    gcmf_gate_bias: gcmf.and_then(|g| g.gru.conv_z.bias.as_ref()).map(|b| read(b.val().mean())),
                }
            })
            .collect();
        Self { stages }
    }

    /// `1/4 plain ‖W‖ 0.120  1/1 GCMF α 0.010`-style text for the epoch line (empty without
    /// fusion).
    pub fn summary(&self) -> String {
        const NAMES: [&str; 3] = ["1/4", "1/2", "1/1"];
        let mut parts = Vec::new();
        for s in &self.stages {
            let name = NAMES.get(s.stage).copied().unwrap_or("?");
            if let Some(n) = s.plain_conv_norm {
                parts.push(format!("{name} plain ‖W‖ {n:.3}"));
            }
            if let Some(a) = s.gcmf_alpha {
                parts.push(format!("{name} GCMF α {a:.3}"));
            } else if let Some(b) = s.gcmf_gate_bias {
                parts.push(format!("{name} GCMF gate bias {b:.2}"));
            }
        }
        parts.join("  ")
    }
}

fn csv_name(split: &str) -> String {
    split.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// Writes `metrics.csv`: epoch, lr, losses, throughput, the point-branch diagnostics
/// (`L_P`'s zero-move floor, ACA's in-ball neighbours and GCMF's mean update gate at 1/4, 1/2,
/// 1/1; 0 where a run has none), then the six object-pixel metrics of each validation split
/// (empty on epochs without validation).
pub fn write_csv(path: &Path, history: &[EpochRecord]) -> Result<(), DataError> {
    let splits: Vec<String> = history
        .iter()
        .find(|r| !r.val.is_empty())
        .map_or(Vec::new(), |r| r.val.iter().map(|v| v.split.clone()).collect());
    write_atomic(path, |w| {
        write!(w, "epoch,lr,loss,image_loss,point_loss,samples,seconds,samples_per_s,point_loss_floor")?;
        for what in ["aca_neighbours", "gcmf_gate"] {
            for stage in ["q", "h", "f"] {
                write!(w, ",{what}_{stage}")?;
            }
        }
        for s in &splits {
            let s = csv_name(s);
            for m in ["rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25"] {
                write!(w, ",{s}.{m}")?;
            }
        }
        writeln!(w)?;
        for r in history {
            let rate = if r.seconds > 0.0 { r.samples as f64 / r.seconds } else { 0.0 };
            write!(
                w,
                "{},{:e},{},{},{},{},{:.3},{:.3}",
                r.epoch, r.lr, r.loss, r.image_loss, r.point_loss, r.samples, r.seconds, rate
            )?;
            write!(w, ",{}", r.point_loss_floor)?;
            for x in r.neighbours.iter().chain(&r.gates) {
                write!(w, ",{x}")?;
            }
            for s in &splits {
                match r.val.iter().find(|v| &v.split == s) {
                    Some(v) => {
                        for x in v.masked.values() {
                            write!(w, ",{x}")?;
                        }
                    }
                    None => write!(w, ",,,,,,")?,
                }
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

/// Writes `loss_curve.png` and `loss_curve.svg`: the training loss and, when validated, every
/// validation split's object RMSE, per epoch, against epochs 1 to `total_epochs`.
pub fn write_curve(path: &Path, history: &[EpochRecord], total_epochs: usize) -> Result<(), DataError> {
    let n = total_epochs.max(history.last().map_or(1, |r| r.epoch)).max(2) as f64;
    let loss = Series {
        name: String::new(),
        points: history.iter().map(|r| (r.epoch as f64, r.loss)).collect(),
        colour: PALETTE[0],
    };
    let splits: Vec<String> = history
        .iter()
        .find(|r| !r.val.is_empty())
        .map_or(Vec::new(), |r| r.val.iter().map(|v| v.split.clone()).collect());
    let val: Vec<Series> = splits
        .iter()
        .enumerate()
        .map(|(k, split)| Series {
            name: split.clone(),
            points: history
                .iter()
                .filter_map(|r| r.val.iter().find(|v| &v.split == split).map(|v| (r.epoch as f64, v.masked.rmse)))
                .collect(),
            colour: PALETTE[(k + 1) % PALETTE.len()],
        })
        .collect();
    let panel = |title: &str, y_title: &str, series: Vec<Series>| {
        Panel::Lines(LinePanel {
            title: title.into(),
            x_title: "epoch".into(),
            y_title: y_title.into(),
            series,
            x_span: (1.0, n),
            empty_note: "no validation split".into(),
        })
    };
    let figure = Figure {
        panels: vec![
            panel("Training loss", "L = L_I + λ·L_P", vec![loss]),
            panel("Validation, object pixels", "RMSE (m)", val),
        ],
        panel_width: 520,
        height: 340,
    };
    write_figure(path, &figure)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(epoch: usize, val: bool) -> EpochRecord {
        let m = Metrics { rmse: 0.1 / epoch as f64, ..Default::default() };
        EpochRecord {
            epoch,
            lr: 1e-3,
            loss: 1.0 / epoch as f64,
            image_loss: 0.9,
            point_loss: 0.1,
            samples: 8,
            seconds: 2.0,
            val: if val {
                vec![ValRecord { split: "synthetic test".into(), masked: m, masked_images: 1, all: m }]
            } else {
                vec![]
            },
            point_loss_floor: 0.0,
            neighbours: [0.0; 3],
            gates: [0.5, 0.0, 0.25],
            fusion: FusionState::default(),
        }
    }

    #[test]
    fn csv_has_a_row_per_epoch_and_blank_unvalidated_cells() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.csv");
        write_csv(&p, &[record(1, true), record(2, false)]).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0].ends_with("synthetic_test.delta_1.25"), "{}", lines[0]);
        assert!(lines[0].contains(",point_loss_floor,aca_neighbours_q,") && lines[0].contains(",gcmf_gate_f,"));
        assert!(lines[1].starts_with("1,1e-3,1,0.9,0.1,8,2.000,4.000,0,0,0,0,0.5,0,0.25,0.1,"), "{}", lines[1]);
        assert!(lines[2].ends_with(",,,,,,"), "{}", lines[2]);
        let png = dir.path().join("curve.png");
        write_curve(&png, &[record(1, true), record(2, false), record(3, true)], 5).unwrap();
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (1040, 340));
        let svg = std::fs::read_to_string(dir.path().join("curve.svg")).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("epoch") && svg.contains("RMSE (m)"), "axis titles");
        // Ticks on a 1-2-5 step: the loss runs 1/3 to 1, so 0.2 … 1.0 by 0.2 (one decimal).
        let texts: Vec<&str> = svg.lines().collect();
        for tick in ["0.2", "0.4", "1.0"] {
            assert!(texts.contains(&tick), "tick {tick}");
        }
        assert!(!svg.contains("0.33"), "no tick at the data's own values");
    }

    /// Two validation splits: both are drawn, each in its colour.
    #[test]
    fn the_curve_draws_every_validation_split() {
        let dir = tempfile::tempdir().unwrap();
        let two = |epoch| {
            let mut r = record(epoch, true);
            let mut other = r.val[0].clone();
            other.split = "other".into();
            other.masked.rmse *= 3.0;
            r.val.push(other);
            r
        };
        let png = dir.path().join("curve.png");
        write_curve(&png, &[two(1), two(2), two(3)], 3).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        let count = |c: plotters::style::RGBColor| img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
        assert!(count(PALETTE[1]) > 20 && count(PALETTE[2]) > 20, "both splits drawn");
        let svg = std::fs::read_to_string(dir.path().join("curve.svg")).unwrap();
        assert!(svg.contains("synthetic test") && svg.contains("other"), "both splits in the legend");
    }
}
