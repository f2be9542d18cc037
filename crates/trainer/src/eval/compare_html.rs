//! `report.html` of `gaa-eval --compare A B` ([`super::compare`]): what A and B are (their
//! provenance), the paired summary per split, and every paired image, the largest difference
//! first. Self-contained like the evaluation report ([`super::report_html`]).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use data::DataError;
use data::io::atomic::write_atomic;

use super::compare::{COMPARE_CSV, CompareOptions, SplitComparison};
use super::metrics_file::Provenance;
use super::report_html::{REPORT_FILE, STYLE, describe, escape};

/// One evaluation's item in the list of what is compared.
fn line(label: &str, source: &str, p: &Provenance) -> String {
    format!("<li><b>{label}</b> ({}): {}</li>", escape(source), describe(p))
}

/// Writes `out/report.html` for a comparison of `a` (from `a_source`) with `b`.
pub fn write_compare_report(
    out: &Path,
    (a_source, a): (&str, &Provenance),
    (b_source, b): (&str, &Provenance),
    cmp: &[SplitComparison],
    opts: CompareOptions,
) -> Result<(), DataError> {
    let what = escape(&opts.describe());
    let unit = opts.metric.unit();
    let better = if opts.metric.lower_is_better() { "negative" } else { "positive" };
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>GAA-TSO comparison</title>\
         <style>{STYLE}</style></head><body>\n<h1>Comparison: {what}, B − A</h1>\n<ul>{}{}</ul>\n\
         <p>Paired by image id; {unit}; a {better} difference means B is better. Every pair: \
         <a href=\"{COMPARE_CSV}\">{COMPARE_CSV}</a>.</p>\n\
         <table class=\"summary\"><thead><tr><th>split</th><th>images</th><th>mean B − A</th><th>sd</th><th>SE</th>\
         <th>B better</th><th>A better</th><th>left out</th></tr></thead><tbody>\n",
        line("A", a_source, a),
        line("B", b_source, b),
    );
    for c in cmp {
        let _ = writeln!(
            h,
            "<tr><td class=\"id\">{}</td><td>{}</td><td>{:+.4}</td><td>{:.4}</td><td>{:.4}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&c.split),
            c.pairs.len(),
            c.mean,
            c.sd,
            c.se(),
            c.b_better,
            c.a_better,
            c.unpaired
        );
    }
    h.push_str("</tbody></table>\n");
    for c in cmp {
        let _ = writeln!(
            h,
            "<h2>{}</h2>\n<table class=\"images\"><thead><tr><th>image</th><th>A</th><th>B</th><th>B − A</th></tr></thead><tbody>",
            escape(&c.split)
        );
        for p in &c.pairs {
            let _ = writeln!(
                h,
                "<tr><td class=\"id\">{}</td><td>{:.4}</td><td>{:.4}</td><td>{:+.4}</td></tr>",
                escape(&p.id),
                p.a,
                p.b,
                p.diff()
            );
        }
        h.push_str("</tbody></table>\n");
    }
    h.push_str("</body></html>\n");
    write_atomic(&out.join(REPORT_FILE), |w| w.write_all(h.as_bytes()))
}
