//! Depth-completion metrics (`docs/datasets.md`, "Evaluation"): RMSE, REL, MAE (metres), δ1.05, δ1.10, δ1.25 (%),
//! per image over a pixel set, then averaged over images, under the reference protocols.
//!
//! | protocol | resolution | pixels | image with no pixel |
//! |---|---|---|---|
//! | `transcg` (TransCG `utils/metrics.py`) | as given (320×240) | mask ∧ GT > 0 | counts, with errors 0 and δ 100% |
//! | `cleargrasp` (ClearGrasp `compute_errors`, LIDF) | nearest to 256×144 | mask ∧ GT > 0 | left out |
//! | `std` (SwinDRNet) | nearest to 224 rows × 126 columns (its `size=[224, 126]`) | mask ∧ GT > 0 | left out |
//!
//! TransCG's empty-image rule is its `safe_mean_without_inf` default with a test batch of one;
//! the other references would produce NaN there, so such images are left out of their means.

pub use data::preprocess::resize_nearest;
use serde::{Deserialize, Serialize};

/// The six numbers of the paper's tables, for one image or averaged.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub rmse: f64,
    pub rel: f64,
    pub mae: f64,
    pub delta_105: f64,
    pub delta_110: f64,
    pub delta_125: f64,
}

impl Metrics {
    pub const HEADER: [&'static str; 6] = ["RMSE", "REL", "MAE", "δ1.05", "δ1.10", "δ1.25"];

    pub fn values(&self) -> [f64; 6] {
        [self.rmse, self.rel, self.mae, self.delta_105, self.delta_110, self.delta_125]
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    #[default]
    Transcg,
    Cleargrasp,
    Std,
}

impl std::str::FromStr for Protocol {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::NAMES
            .iter()
            .position(|&n| n == s)
            .map(|i| [Self::Transcg, Self::Cleargrasp, Self::Std][i])
            .ok_or_else(|| format!("unknown protocol `{s}`; one of {}", Self::NAMES.join(", ")))
    }
}

impl Protocol {
    /// The names a config and `--protocol` use.
    pub const NAMES: [&'static str; 3] = ["transcg", "cleargrasp", "std"];

    /// The evaluation size `(width, height)`, `None` = the size given.
    pub fn size(self) -> Option<(usize, usize)> {
        match self {
            Self::Transcg => None,
            Self::Cleargrasp => Some((256, 144)),
            Self::Std => Some((126, 224)),
        }
    }

    fn counts_empty(self) -> bool {
        self == Self::Transcg
    }
}

/// The δ thresholds of the paper's tables.
const DELTAS: [f32; 3] = [1.05, 1.10, 1.25];

/// Whether `max(p/g, g/p) < t`, computed as TransCG's `_threshold` does in torch: float32
/// throughout, `gt + 1e-8` in the first quotient, the threshold a float32. On millimetre depth
/// many ratios are exactly 1.05, 1.10 or 1.25 in real numbers (420/400), and only this
/// arithmetic decides them as the reference does (0.42f32 / 0.4f32 rounds to 1.05f32, which is
/// not below 1.05f32; in f64 it would count). `p = 0` fails (the ratio is infinite).
fn delta_hit(p: f32, g: f32, t: f32) -> bool {
    if p <= 0.0 {
        return false;
    }
    (p / (g + 1e-8)).max(g / p) < t
}

/// Metrics of one image over the pixels where `select` is true and GT is valid (> 0, finite).
/// `None` when there is no such pixel. A prediction ≤ 0 or non-finite at a selected pixel is
/// an error of `gt` metres for RMSE/MAE/REL and fails every δ threshold.
pub fn image_metrics(pred: &[f32], gt: &[f32], select: &[bool]) -> Option<Metrics> {
    let (mut n, mut se, mut ae, mut rel) = (0usize, 0f64, 0f64, 0f64);
    let mut hits = [0usize; 3];
    for ((&p, &g), &s) in pred.iter().zip(gt).zip(select) {
        if !(s && g.is_finite() && g > 0.0) {
            continue;
        }
        let p = if p.is_finite() && p > 0.0 { p } else { 0.0 };
        for (h, t) in hits.iter_mut().zip(DELTAS) {
            *h += delta_hit(p, g, t) as usize;
        }
        let (p, g) = (p as f64, g as f64);
        let e = (p - g).abs();
        n += 1;
        se += e * e;
        ae += e;
        rel += e / g;
    }
    (n > 0).then(|| {
        let nf = n as f64;
        Metrics {
            rmse: (se / nf).sqrt(),
            rel: rel / nf,
            mae: ae / nf,
            delta_105: 100.0 * hits[0] as f64 / nf,
            delta_110: 100.0 * hits[1] as f64 / nf,
            delta_125: 100.0 * hits[2] as f64 / nf,
        }
    })
}

/// One image's inputs to the metrics at its own resolution.
pub struct EvalImage<'a> {
    pub width: usize,
    pub height: usize,
    pub pred: &'a [f32],
    pub gt: &'a [f32],
    pub mask: &'a [bool],
}

/// Per-image results of one image: on the object mask and on all valid pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageResult {
    pub id: String,
    /// `None`: no masked pixel with valid GT (see the protocol for how it is averaged).
    pub masked: Option<Metrics>,
    pub all: Option<Metrics>,
}

/// Evaluates one image under `protocol`.
pub fn evaluate_image(protocol: Protocol, id: String, img: &EvalImage) -> ImageResult {
    let own = (img.width, img.height);
    let (pred, gt, mask) = match protocol.size() {
        Some(size) if size != own => (
            resize_nearest(img.pred, own, size),
            resize_nearest(img.gt, own, size),
            resize_nearest(img.mask, own, size),
        ),
        _ => (img.pred.to_vec(), img.gt.to_vec(), img.mask.to_vec()),
    };
    let everywhere = vec![true; gt.len()];
    ImageResult { id, masked: image_metrics(&pred, &gt, &mask), all: image_metrics(&pred, &gt, &everywhere) }
}

/// The mean over images, with the protocol's rule for images without pixels; also the number
/// of images averaged.
pub fn average(protocol: Protocol, per_image: impl IntoIterator<Item = Option<Metrics>>) -> (Metrics, usize) {
    let mut sum = [0f64; 6];
    let mut n = 0;
    for m in per_image {
        let m = match m {
            Some(m) => m,
            None if protocol.counts_empty() => {
                Metrics { delta_105: 100.0, delta_110: 100.0, delta_125: 100.0, ..Default::default() }
            }
            None => continue,
        };
        for (s, v) in sum.iter_mut().zip(m.values()) {
            *s += v;
        }
        n += 1;
    }
    if n == 0 {
        return (Metrics::default(), 0);
    }
    let v = sum.map(|s| s / n as f64);
    (Metrics { rmse: v[0], rel: v[1], mae: v[2], delta_105: v[3], delta_110: v[4], delta_125: v[5] }, n)
}

/// The paper's table layout: one row per split.
pub fn format_table(rows: &[(String, Metrics)]) -> String {
    let name_w = rows.iter().map(|(n, _)| n.chars().count()).max().unwrap_or(5).max(5);
    let mut out = format!("{:<name_w$}", "split");
    for h in Metrics::HEADER {
        out += &format!(" {h:>8}");
    }
    out.push('\n');
    for (name, m) in rows {
        out += &format!(
            "{name:<name_w$} {:>8.4} {:>8.4} {:>8.4} {:>8.2} {:>8.2} {:>8.2}\n",
            m.rmse, m.rel, m.mae, m.delta_105, m.delta_110, m.delta_125
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_image() {
        // GT 1.0 m everywhere valid; predictions 1.02 (ratio 1.02), 1.2 (1.2), 0.5 (2.0); the
        // fourth pixel has no GT and the fifth is outside the mask.
        let pred = [1.02, 1.2, 0.5, 3.0, 9.0];
        let gt = [1.0, 1.0, 1.0, 0.0, 1.0];
        let mask = [true, true, true, true, false];
        let m = image_metrics(&pred, &gt, &mask).unwrap();
        let errs = [0.02f64, 0.2, 0.5];
        let mse = errs.iter().map(|e| e * e).sum::<f64>() / 3.0;
        assert!((m.rmse - mse.sqrt()).abs() < 1e-6);
        assert!((m.mae - 0.72 / 3.0).abs() < 1e-6);
        assert!((m.rel - 0.72 / 3.0).abs() < 1e-6, "GT is 1 m, so REL = MAE");
        assert!((m.delta_105 - 100.0 / 3.0).abs() < 1e-9);
        assert!((m.delta_110 - 100.0 / 3.0).abs() < 1e-9);
        assert!((m.delta_125 - 200.0 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn a_missing_prediction_fails_every_threshold() {
        let m = image_metrics(&[0.0, f32::NAN], &[0.8, 0.8], &[true, true]).unwrap();
        assert!((m.mae - 0.8).abs() < 1e-6 && m.delta_125 == 0.0);
    }

    #[test]
    fn an_empty_mask_never_gives_nan() {
        let e = evaluate_image(
            Protocol::Transcg,
            "e".into(),
            &EvalImage { width: 2, height: 1, pred: &[1.0, 1.0], gt: &[1.0, 0.0], mask: &[false, true] },
        );
        assert_eq!(e.masked, None);
        assert!(e.all.is_some());
        let good = Metrics { rmse: 0.1, rel: 0.1, mae: 0.1, delta_105: 50.0, delta_110: 60.0, delta_125: 80.0 };
        // TransCG: the empty image counts as error 0, δ 100%.
        let (t, n) = average(Protocol::Transcg, [Some(good), None]);
        assert_eq!(n, 2);
        assert!((t.rmse - 0.05).abs() < 1e-12 && (t.delta_105 - 75.0).abs() < 1e-12);
        // ClearGrasp and STD leave it out.
        let (c, n) = average(Protocol::Cleargrasp, [Some(good), None]);
        assert_eq!((c, n), (good, 1));
        let (s, n) = average(Protocol::Std, [None]);
        assert_eq!(n, 0);
        assert!(s.values().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn protocols_resize_with_nearest() {
        // 512×288 with the left half one depth and the right half another: at 256×144 the
        // halves stay exact, so a prediction equal to GT scores 0.
        let (w, h) = (512, 288);
        let gt: Vec<f32> = (0..w * h).map(|i| if i % w < w / 2 { 0.5 } else { 1.0 }).collect();
        let r = evaluate_image(
            Protocol::Cleargrasp,
            "x".into(),
            &EvalImage { width: w, height: h, pred: &gt, gt: &gt, mask: &vec![true; w * h] },
        );
        assert_eq!(r.masked.unwrap().rmse, 0.0);
        assert_eq!(resize_nearest(&[1, 2, 3, 4], (4, 1), (2, 1)), vec![1, 3], "OpenCV's rule");
        assert_eq!(Protocol::Std.size(), Some((126, 224)));
    }

    #[test]
    fn the_table_has_the_paper_columns() {
        let t = format_table(&[("transcg/test".into(), Metrics { rmse: 0.012, ..Default::default() })]);
        assert!(t.starts_with("split") && t.contains("δ1.05") && t.contains("0.0120"), "{t}");
    }

    /// Exact ties on millimetre depth are decided by float32 arithmetic, as TransCG's torch code
    /// does (values checked with NumPy float32): 420/400 and 315/300 are not below 1.05, 341/310
    /// is below 1.10, and in f64 all three would count.
    #[test]
    fn delta_ties_follow_the_references_float32_arithmetic() {
        assert!(!delta_hit(0.42, 0.4, 1.05));
        assert!(!delta_hit(0.4, 0.42, 1.05), "both directions");
        assert!(!delta_hit(0.315, 0.3, 1.05));
        assert!(delta_hit(0.341, 0.31, 1.10));
        let (p, g) = std::hint::black_box((0.42f32 as f64, 0.4f32 as f64));
        assert!(p / g < 1.05, "f64 arithmetic on the same values would count it");
        assert!(delta_hit(0.4, 0.4, 1.05) && !delta_hit(0.0, 0.4, 1.25));
        let m = image_metrics(&[0.42, 0.4, 0.341, 0.5], &[0.4, 0.4, 0.31, 0.7], &[true; 4]).unwrap();
        assert_eq!((m.delta_105, m.delta_110, m.delta_125), (25.0, 75.0, 75.0));
    }
}
