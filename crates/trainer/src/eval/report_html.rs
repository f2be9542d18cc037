//! `report.html`, written by `gaa-eval` beside `metrics.json`: the paper's table per split (object
//! pixels and all valid pixels), then every image's row, sorted worst first by object RMSE, with
//! its panel (RGB | raw | GT | prediction | error) where one was drawn. One self-contained file:
//! no network, no framework; the pictures are the report folder's own `panels/` by relative
//! link, and a dozen lines of inline script re-sort a table when a column header is clicked
//! (without script the rows stay worst first).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use data::DataError;
use data::io::atomic::write_atomic;

use super::metrics_file::Provenance;
use super::split_report::SplitReport;
use crate::metrics::Metrics;

pub const REPORT_FILE: &str = "report.html";

/// `&`, `<`, `>`, `"` and `'` escaped for HTML text and attribute values.
pub(super) fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Metres to 4 decimals, percentages to 1; a missing value is a dash.
fn cells(m: Option<Metrics>) -> String {
    match m {
        Some(m) => m
            .values()
            .iter()
            .enumerate()
            .map(|(i, v)| if i < 3 { format!("<td>{v:.4}</td>") } else { format!("<td>{v:.1}</td>") })
            .collect(),
        None => "<td>–</td>".repeat(6),
    }
}

pub(super) const STYLE: &str = "body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;margin:0.5em 0 1.5em}\
th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee;cursor:pointer}td.id{text-align:left}\
img{max-width:640px;image-rendering:pixelated}";

/// What was evaluated, in one line: the source, its weights' checksum, the config's hash, the
/// device, the build and the date (all of it is in `metrics.json`'s `evaluated`).
pub(super) fn describe(p: &Provenance) -> String {
    let mut s = escape(&p.evaluated);
    if let Some(path) = &p.path {
        let _ = write!(s, " <code>{}</code>", escape(path));
    }
    if let Some(c) = &p.weights_crc32 {
        let _ = write!(s, ", weights CRC-32 {c}");
    }
    let _ = write!(s, ", config CRC-32 {}", p.config_crc32);
    if let Some(d) = &p.device {
        let _ = write!(s, ", on {}", escape(d));
    }
    if let Some(g) = &p.git_commit {
        let _ = write!(s, ", build {}", escape(g));
    }
    let _ = write!(s, ", {}", escape(&p.date));
    s
}

/// Re-sorts a table body by the clicked column (numbers numerically, a dash last).
const SCRIPT: &str = "document.querySelectorAll('table.images th').forEach((th,col)=>th.onclick=()=>{\
const body=th.closest('table').tBodies[0];const rows=[...body.rows];const up=th.dataset.up!=='1';th.dataset.up=up?'1':'0';\
const key=r=>{const t=r.cells[col].textContent;const n=parseFloat(t);return isNaN(n)?(up?Infinity:-Infinity):n};\
rows.sort((a,b)=>up?key(a)-key(b):key(b)-key(a));rows.forEach(r=>body.appendChild(r));});";

/// Writes `out/report.html` for `reports` of what `evaluated` names; the images of
/// [`SplitReport::panels`] were drawn under `out/panels/<split>/NNNN.png`.
pub fn write_report(out: &Path, evaluated: &Provenance, reports: &[SplitReport]) -> Result<(), DataError> {
    let mut h = String::new();
    let head: String = Metrics::HEADER.iter().map(|c| format!("<th>{c}</th>")).collect();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>GAA-TSO evaluation</title>\
         <style>{STYLE}</style></head><body>\n<h1>Evaluation</h1>\n<p>Files: <a href=\"metrics.json\">metrics.json</a>, \
         <a href=\"per_image.csv\">per_image.csv</a>. RMSE, REL, MAE in metres; δ in %. Object pixels are the paper's \
         numbers.</p>\n<p>Evaluated: {}</p>\n",
        describe(evaluated)
    );
    for r in reports {
        let split = escape(&r.split);
        let _ = write!(
            h,
            "<h2>{split}</h2>\n<p>protocol {:?}: {} images with object pixels, {} with valid depth</p>\n\
             <table class=\"summary\"><thead><tr><th>pixels</th>{head}</tr></thead><tbody>\
             <tr><td class=\"id\">object</td>{}</tr><tr><td class=\"id\">all valid</td>{}</tr></tbody></table>\n",
            r.protocol,
            r.masked_images,
            r.all_images,
            cells(Some(r.masked)),
            cells(Some(r.all)),
        );
        // Worst first: the largest object RMSE, images without object pixels last.
        let mut order: Vec<usize> = (0..r.images.len()).collect();
        let rmse = |i: usize| r.images[i].masked.map_or(f64::NEG_INFINITY, |m| m.rmse);
        order.sort_by(|&a, &b| rmse(b).total_cmp(&rmse(a)).then(a.cmp(&b)));
        let _ = writeln!(
            h,
            "<table class=\"images\"><thead><tr><th>#</th><th>image</th>{}{}<th>panel</th></tr></thead><tbody>",
            Metrics::HEADER.iter().map(|c| format!("<th>object {c}</th>")).collect::<String>(),
            ["RMSE", "MAE"].iter().map(|c| format!("<th>all {c}</th>")).collect::<String>(),
        );
        for i in order {
            let img = &r.images[i];
            let all: String = match img.all {
                Some(m) => format!("<td>{:.4}</td><td>{:.4}</td>", m.rmse, m.mae),
                None => "<td>–</td><td>–</td>".into(),
            };
            let panel = if r.panels.contains(&i) {
                let src = format!("panels/{}/{i:04}.png", r.split.replace('/', "_"));
                format!("<a href=\"{0}\"><img src=\"{0}\" alt=\"panel of {1}\"></a>", escape(&src), escape(&img.id))
            } else {
                String::new()
            };
            let _ = writeln!(
                h,
                "<tr><td>{i}</td><td class=\"id\">{}</td>{}{all}<td>{panel}</td></tr>",
                escape(&img.id),
                cells(img.masked)
            );
        }
        h.push_str("</tbody></table>\n");
    }
    let _ = write!(h, "<script>{SCRIPT}</script>\n</body></html>\n");
    write_atomic(&out.join(REPORT_FILE), |w| w.write_all(h.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{ImageResult, Protocol};

    fn m(rmse: f64) -> Metrics {
        Metrics { rmse, mae: rmse / 2.0, ..Default::default() }
    }

    #[test]
    fn rows_are_worst_first_escaped_and_link_their_panels() {
        let dir = tempfile::tempdir().unwrap();
        let images = vec![
            ImageResult { id: "a/<0>".into(), masked: Some(m(0.1)), all: Some(m(0.05)) },
            ImageResult { id: "a/1".into(), masked: None, all: Some(m(0.02)) },
            ImageResult { id: "a/2".into(), masked: Some(m(0.3)), all: Some(m(0.1)) },
        ];
        let r = SplitReport {
            split: "synthetic/s2".into(),
            protocol: Protocol::Transcg,
            masked: m(0.2),
            masked_images: 2,
            all: m(0.06),
            all_images: 3,
            images,
            panels: vec![0],
        };
        let evaluated = Provenance::new("raw depth", None, None, None, "", Protocol::Transcg, None).unwrap();
        write_report(dir.path(), &evaluated, &[r]).unwrap();
        let html = std::fs::read_to_string(dir.path().join(REPORT_FILE)).unwrap();
        let (worst, middle, empty) =
            (html.find(">a/2<").unwrap(), html.find(">a/&lt;0&gt;<").unwrap(), html.find(">a/1<").unwrap());
        assert!(worst < middle && middle < empty, "worst first, no score last");
        assert!(html.contains("<img src=\"panels/synthetic_s2/0000.png\""), "the first image's panel");
        assert_eq!(html.matches("<img ").count(), 1, "only the drawn panels");
        assert!(html.contains("href=\"metrics.json\"") && !html.contains("http"), "self-contained");
        assert!(html.contains("<td>0.2000</td>"), "the split's object RMSE");
        assert!(html.contains("Evaluated: raw depth, config CRC-32 00000000"), "what was evaluated");
    }
}
