//! `gaa-eval --compare A B`: two evaluations of the same images (two `metrics.json`), paired
//! image by image. Per split: the mean of B − A with its standard deviation and standard error,
//! how many images each one wins, and the images where they differ most. The same rows go to
//! the terminal, to `compare.csv` and to `report.html` ([`super::compare_html`]).
//!
//! Pairing is by split name and image id; images with no value in one of the two (no object
//! pixels, or evaluated in only one) are left out and counted.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;
use std::str::FromStr;

use data::io::atomic::write_atomic;

use super::metrics_file::MetricsFile;
use crate::error::TrainError;
use crate::metrics::{ImageResult, Metrics};

pub const COMPARE_CSV: &str = "compare.csv";

/// Which pixels of an image a compared value is over.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Region {
    /// The object mask (the paper's numbers).
    Object,
    /// Every valid ground-truth pixel.
    All,
}

impl FromStr for Region {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "object" => Ok(Self::Object),
            "all" => Ok(Self::All),
            _ => Err(format!("unknown region `{s}`: object or all")),
        }
    }
}

impl Region {
    pub const NAMES: [&'static str; 2] = ["object", "all"];

    fn of(self, r: &ImageResult) -> Option<Metrics> {
        match self {
            Self::Object => r.masked,
            Self::All => r.all,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Object => "object",
            Self::All => "all-pixel",
        }
    }
}

/// One metric of [`Metrics`], by its position in [`Metrics::values`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Metric(usize);

impl Metric {
    pub const NAMES: [&'static str; 6] = ["rmse", "rel", "mae", "d105", "d110", "d125"];
    pub const RMSE: Metric = Metric(0);

    pub fn header(self) -> &'static str {
        Metrics::HEADER[self.0]
    }

    /// RMSE, REL and MAE are better lower; the δ thresholds higher.
    pub fn lower_is_better(self) -> bool {
        self.0 < 3
    }

    fn value(self, m: &Metrics) -> f64 {
        m.values()[self.0]
    }

    /// Metres or percent.
    pub fn unit(self) -> &'static str {
        if self.0 < 3 { "m" } else { "%" }
    }
}

impl FromStr for Metric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::NAMES
            .iter()
            .position(|n| *n == s)
            .map(Metric)
            .ok_or_else(|| format!("unknown metric `{s}`: one of {}", Self::NAMES.join(", ")))
    }
}

/// One image's value in A and in B.
#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    pub id: String,
    pub a: f64,
    pub b: f64,
}

impl Pair {
    pub fn diff(&self) -> f64 {
        self.b - self.a
    }
}

/// One split's paired comparison.
#[derive(Clone, Debug)]
pub struct SplitComparison {
    pub split: String,
    /// Paired images, the largest |B − A| first.
    pub pairs: Vec<Pair>,
    /// Images of the split in A or B left out (in one only, or without a value in one).
    pub unpaired: usize,
    /// Mean of B − A.
    pub mean: f64,
    /// Sample standard deviation of B − A (0 for one image).
    pub sd: f64,
    /// Images where B is better, where A is better (ties in neither).
    pub b_better: usize,
    pub a_better: usize,
}

impl SplitComparison {
    /// Standard error of the mean difference.
    pub fn se(&self) -> f64 {
        self.sd / (self.pairs.len() as f64).sqrt()
    }
}

/// What is compared.
#[derive(Clone, Copy, Debug)]
pub struct CompareOptions {
    pub metric: Metric,
    pub region: Region,
}

impl CompareOptions {
    /// E.g. `object RMSE`.
    pub fn describe(&self) -> String {
        format!("{} {}", self.region.name(), self.metric.header())
    }
}

/// Pairs the images of every split that A and B share. A split in one of them only is left
/// out (the caller may say so: [`unshared_splits`]); no shared image at all is an error.
pub fn compare(a: &MetricsFile, b: &MetricsFile, opts: CompareOptions) -> Result<Vec<SplitComparison>, TrainError> {
    let mut out = Vec::new();
    for sa in &a.splits {
        let Some(sb) = b.splits.iter().find(|s| s.split == sa.split) else { continue };
        let value = |r: &ImageResult| opts.region.of(r).map(|m| opts.metric.value(&m)).filter(|v| v.is_finite());
        let in_b: HashMap<&str, &ImageResult> = sb.images.iter().map(|r| (r.id.as_str(), r)).collect();
        let mut pairs: Vec<Pair> = sa
            .images
            .iter()
            .filter_map(|ra| {
                let rb = in_b.get(ra.id.as_str())?;
                Some(Pair { id: ra.id.clone(), a: value(ra)?, b: value(rb)? })
            })
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let n = pairs.len() as f64;
        let mean = pairs.iter().map(Pair::diff).sum::<f64>() / n;
        let sd = if pairs.len() > 1 {
            (pairs.iter().map(|p| (p.diff() - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        let better = |p: &Pair, b_wins: bool| {
            let d = if opts.metric.lower_is_better() { p.a - p.b } else { p.b - p.a };
            if b_wins { d > 0.0 } else { d < 0.0 }
        };
        let b_better = pairs.iter().filter(|p| better(p, true)).count();
        let a_better = pairs.iter().filter(|p| better(p, false)).count();
        let unpaired = sa.images.len() + sb.images.len() - 2 * pairs.len();
        pairs.sort_by(|x, y| y.diff().abs().total_cmp(&x.diff().abs()).then_with(|| x.id.cmp(&y.id)));
        out.push(SplitComparison { split: sa.split.clone(), pairs, unpaired, mean, sd, b_better, a_better });
    }
    if out.is_empty() {
        let names = |f: &MetricsFile| f.splits.iter().map(|s| s.split.clone()).collect::<Vec<_>>();
        return Err(TrainError::Usage(format!(
            "the two evaluations share no image with a {} value (A's splits: {:?}, B's: {:?})",
            opts.describe(),
            names(a),
            names(b)
        )));
    }
    Ok(out)
}

/// The splits evaluated in only one of A and B.
pub fn unshared_splits(a: &MetricsFile, b: &MetricsFile) -> Vec<String> {
    let only = |x: &MetricsFile, y: &MetricsFile| -> Vec<String> {
        x.splits.iter().filter(|s| !y.splits.iter().any(|t| t.split == s.split)).map(|s| s.split.clone()).collect()
    };
    [only(a, b), only(b, a)].concat()
}

/// The terminal summary: one row per split, then the `top` largest differences of each.
pub fn format_comparison(cmp: &[SplitComparison], opts: CompareOptions, top: usize) -> String {
    let unit = opts.metric.unit();
    let mut s = format!(
        "{} per image, B − A ({unit}; {}):\n{:<28} {:>7} {:>11} {:>9} {:>9} {:>9} {:>9}\n",
        opts.describe(),
        if opts.metric.lower_is_better() { "negative: B is better" } else { "positive: B is better" },
        "split",
        "images",
        "mean B−A",
        "sd",
        "SE",
        "B better",
        "A better"
    );
    for c in cmp {
        let _ = writeln!(
            s,
            "{:<28} {:>7} {:>+11.4} {:>9.4} {:>9.4} {:>9} {:>9}",
            c.split,
            c.pairs.len(),
            c.mean,
            c.sd,
            c.se(),
            c.b_better,
            c.a_better
        );
        if c.unpaired > 0 {
            let _ = writeln!(s, "  ({} image(s) of this split not in both, or without a value in one)", c.unpaired);
        }
    }
    for c in cmp.iter().filter(|_| top > 0) {
        let _ = writeln!(
            s,
            "\nlargest differences, {}:\n  {:<40} {:>10} {:>10} {:>10}",
            c.split, "image", "A", "B", "B − A"
        );
        for p in c.pairs.iter().take(top) {
            let _ = writeln!(s, "  {:<40} {:>10.4} {:>10.4} {:>+10.4}", p.id, p.a, p.b, p.diff());
        }
    }
    s
}

/// Writes `out/compare.csv`: split, id, A, B, B − A for every pair (quoted where needed).
pub fn write_csv(out: &Path, cmp: &[SplitComparison], opts: CompareOptions) -> Result<(), TrainError> {
    write_atomic(&out.join(COMPARE_CSV), |w| {
        let mut csv = csv::Writer::from_writer(w);
        let metric = opts.describe().replace(' ', "_");
        csv.write_record(["split", "id", &format!("a_{metric}"), &format!("b_{metric}"), "b_minus_a"])?;
        for c in cmp {
            for p in &c.pairs {
                csv.write_record([&c.split, &p.id, &p.a.to_string(), &p.b.to_string(), &p.diff().to_string()])?;
            }
        }
        csv.flush()
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::SplitReport;
    use crate::eval::metrics_file::Provenance;
    use crate::metrics::Protocol;

    fn file(split: &str, rmse: &[(&str, Option<f64>)]) -> MetricsFile {
        let images = rmse
            .iter()
            .map(|(id, r)| ImageResult {
                id: id.to_string(),
                masked: r.map(|r| Metrics { rmse: r, delta_105: 100.0 - r, ..Default::default() }),
                all: Some(Metrics::default()),
            })
            .collect();
        let report = SplitReport {
            split: split.into(),
            protocol: Protocol::Transcg,
            masked: Metrics::default(),
            masked_images: 0,
            all: Metrics::default(),
            all_images: 0,
            images,
            panels: vec![],
        };
        let evaluated = Provenance::new("raw depth", None, None, None, "", Protocol::Transcg, None).unwrap();
        MetricsFile { evaluated, splits: vec![report] }
    }

    #[test]
    fn pairs_by_id_with_the_paired_mean_and_sd() {
        let a = file("s", &[("x", Some(1.0)), ("y", Some(2.0)), ("z", Some(3.0)), ("only_a", Some(9.0))]);
        let b = file("s", &[("z", Some(2.0)), ("y", Some(2.5)), ("x", Some(0.5)), ("w", None)]);
        let opts = CompareOptions { metric: Metric::RMSE, region: Region::Object };
        let c = &compare(&a, &b, opts).unwrap()[0];
        // B − A: x −0.5, y +0.5, z −1.0 → mean −1/3, sd √(7/12)·… computed directly.
        let d = [-0.5, 0.5, -1.0];
        let mean: f64 = d.iter().sum::<f64>() / 3.0;
        let sd = (d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
        assert!((c.mean - mean).abs() < 1e-12 && (c.sd - sd).abs() < 1e-12, "{c:?}");
        assert_eq!((c.b_better, c.a_better, c.unpaired), (2, 1, 2));
        assert_eq!(c.pairs.iter().map(|p| p.id.as_str()).collect::<Vec<_>>(), ["z", "x", "y"], "largest |B − A| first");
        // δ is better higher: the same pairs, wins the same way round.
        let delta = CompareOptions { metric: "d105".parse().unwrap(), region: Region::Object };
        let c = &compare(&a, &b, delta).unwrap()[0];
        assert_eq!((c.b_better, c.a_better), (2, 1));
        let text = format_comparison(&compare(&a, &b, opts).unwrap(), opts, 2);
        assert!(
            text.contains("object RMSE") && text.contains("-0.3333") && text.contains("largest differences"),
            "{text}"
        );
    }

    #[test]
    fn nothing_shared_is_an_error_naming_the_splits() {
        let opts = CompareOptions { metric: Metric::RMSE, region: Region::Object };
        let e = compare(&file("s1", &[("x", Some(1.0))]), &file("s2", &[("x", Some(1.0))]), opts).unwrap_err();
        assert!(e.to_string().contains("s1") && e.to_string().contains("s2"), "{e}");
        assert_eq!(unshared_splits(&file("s1", &[]), &file("s2", &[])), ["s1", "s2"]);
        assert!("rsme".parse::<Metric>().unwrap_err().contains("rmse"));
    }

    #[test]
    fn the_csv_quotes_ids_with_commas() {
        let dir = tempfile::tempdir().unwrap();
        let opts = CompareOptions { metric: Metric::RMSE, region: Region::Object };
        let c = compare(&file("s", &[("a,b", Some(1.0))]), &file("s", &[("a,b", Some(1.5))]), opts).unwrap();
        write_csv(dir.path(), &c, opts).unwrap();
        let text = std::fs::read_to_string(dir.path().join(COMPARE_CSV)).unwrap();
        assert_eq!(text, "split,id,a_object_RMSE,b_object_RMSE,b_minus_a\ns,\"a,b\",1,1.5,0.5\n");
    }
}
