//! The report of the synthetic ablation benchmark ([`crate::ablation`]): a Markdown page with
//! mean ± standard deviation per row (object pixels and all valid pixels), the per-seed
//! figures, the mean learning curves, and a chart (PNG and SVG) of RMSE and δ1.05 per row with
//! each seed and the spread.

use std::io::Write;
use std::path::Path;

use data::DataError;
use data::io::atomic::write_atomic;

use crate::ablation::{CONTROL, RowResults, RunResult, mean_sd, summarise};
use crate::chart::{BarPanel, BarRow, Figure, Panel, write_figure};
use crate::metrics::Metrics;

/// Everything the page states besides the results.
pub struct ReportContext<'a> {
    pub command: &'a str,
    pub machine: &'a str,
    pub setup: &'a str,
    pub wall_minutes: f64,
    /// The chart's file name, relative to the page.
    pub chart: &'a str,
}

fn cell((m, s): (f64, f64), digits: usize) -> String {
    format!("{m:.digits$} ± {s:.digits$}")
}

fn metrics_row(name: &str, stats: &[(f64, f64); 6]) -> String {
    let c: Vec<String> = stats.iter().enumerate().map(|(i, &v)| cell(v, if i < 3 { 4 } else { 2 })).collect();
    format!("| {name} | {} |\n", c.join(" | "))
}

fn raw_row(m: &Metrics) -> String {
    let v = m.values();
    format!(
        "| raw sensor depth | {:.4} | {:.4} | {:.4} | {:.2} | {:.2} | {:.2} |\n",
        v[0], v[1], v[2], v[3], v[4], v[5]
    )
}

const HEADER: &str =
    "| row | RMSE (m) | REL | MAE (m) | δ1.05 (%) | δ1.10 (%) | δ1.25 (%) |\n|---|---|---|---|---|---|---|\n";

/// The table of one paper table (`"5"` or `"6"`) for one pixel set.
fn table(rows: &RowResults, which: &str, raw: &Metrics, pick: fn(&RunResult) -> Metrics) -> String {
    let mut s = String::from(HEADER);
    s += &raw_row(raw);
    for (row, results) in rows {
        if results.is_empty() {
            continue;
        }
        for (t, name) in row.labels {
            if *t == which {
                s += &metrics_row(name, &summarise(results, pick));
            }
        }
    }
    s
}

/// The decision rule of the paired comparison, fixed before any run (docs/results/ablation_v2.md).
pub const DECISION_RULE: &str = "*3D helps* for a row only if its paired object-RMSE difference \
    (row − control, same seed) is negative on every seed and its mean lies more than 2 sd below \
    zero (sd of the per-seed differences).";

/// Paired differences against the control row ([`CONTROL`]), per seed and as mean ± sd, for
/// object RMSE and δ1.05, with the decision rule's verdict per row. Empty without the control.
pub fn paired(rows: &RowResults) -> String {
    let Some((_, control)) = rows.iter().find(|(r, runs)| r.slug == CONTROL && !runs.is_empty()) else {
        return String::new();
    };
    let mut s = format!(
        "## Paired differences against the control ({CONTROL})\n\nEach row's run minus the control's \
         run of the same seed, on object pixels (negative RMSE and positive δ1.05 favour the row). \
         Decision rule: {DECISION_RULE}\n\n| row | seeds | ΔRMSE per seed (m) | test-set SE per seed (m) | ΔRMSE mean ± sd (m) | \
         Δδ1.05 mean ± sd (points) | 3D helps? |\n|---|---|---|---|---|---|---|\n"
    );
    for (row, runs) in rows {
        if row.slug == CONTROL || runs.is_empty() {
            continue;
        }
        let pairs: Vec<(&RunResult, &RunResult)> =
            runs.iter().filter_map(|r| control.iter().find(|c| c.seed == r.seed).map(|c| (r, c))).collect();
        if pairs.is_empty() {
            continue;
        }
        let d_rmse: Vec<f64> = pairs.iter().map(|(r, c)| r.masked.rmse - c.masked.rmse).collect();
        let se: Vec<String> =
            pairs.iter().map(|(r, c)| paired_bootstrap_se(r, c).map_or("–".into(), |x| format!("{x:.4}"))).collect();
        let d_delta: Vec<f64> = pairs.iter().map(|(r, c)| r.masked.delta_105 - c.masked.delta_105).collect();
        let (m, sd) = mean_sd(&d_rmse);
        let helps = pairs.len() > 1 && d_rmse.iter().all(|&d| d < 0.0) && m < -2.0 * sd;
        let verdict = if pairs.len() < 2 {
            "undecided (one seed)"
        } else if helps {
            "yes"
        } else {
            "no"
        };
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {verdict} |\n",
            row.slug,
            pairs.iter().map(|(r, _)| r.seed.to_string()).collect::<Vec<_>>().join(", "),
            d_rmse.iter().map(|d| format!("{d:+.4}")).collect::<Vec<_>>().join(", "),
            se.join(", "),
            cell((m, sd), 4),
            cell(mean_sd(&d_delta), 2),
        );
    }
    s += "\nThe test set's own standard error of each ΔRMSE (bootstrap over test scenes, 2,000 \
          resamples of the paired per-image differences) should lie well below the differences.\n\n";
    s + &noise_table(rows)
}

/// The bootstrap standard error over test images of a run's mean object RMSE minus its
/// control's (images both scored, paired by id; `None` with fewer than 2). Where the mean was
/// taken over more images than have object pixels (the TransCG protocol counts those as 0 in
/// both runs, [`RunResult::masked_images`]), they enter as differences of 0, so that the SE is
/// of the very difference the report prints.
pub fn paired_bootstrap_se(run: &RunResult, control: &RunResult) -> Option<f64> {
    use rand::{RngExt, SeedableRng};
    let mut diffs: Vec<f64> = run
        .image_rmse
        .iter()
        .filter_map(|(id, r)| control.image_rmse.iter().find(|(c, _)| c == id).map(|(_, c)| r - c))
        .collect();
    if diffs.len() < 2 {
        return None;
    }
    if run.masked_images == control.masked_images && run.masked_images > diffs.len() {
        diffs.resize(run.masked_images, 0.0);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(0xB007);
    let means: Vec<f64> = (0..2000)
        .map(|_| (0..diffs.len()).map(|_| diffs[rng.random_range(0..diffs.len())]).sum::<f64>() / diffs.len() as f64)
        .collect();
    Some(mean_sd(&means).1)
}

/// Object RMSE with PMP-Net's noise off (the default) and on at evaluation, per row with a
/// noisy point branch.
fn noise_table(rows: &RowResults) -> String {
    let mut s = String::new();
    for (row, runs) in rows {
        let pairs: Vec<(f64, f64)> =
            runs.iter().filter_map(|r| r.pmp_noise_at_eval.as_ref().map(|n| (r.masked.rmse, n.masked.rmse))).collect();
        if pairs.is_empty() {
            continue;
        }
        if s.is_empty() {
            s += "PMP-Net's noise at evaluation (object RMSE, mean ± sd over seeds; training always draws it):\n\n\
                  | row | noise off (reported) | noise on, as in training |\n|---|---|---|\n";
        }
        let off: Vec<f64> = pairs.iter().map(|p| p.0).collect();
        let on: Vec<f64> = pairs.iter().map(|p| p.1).collect();
        s += &format!("| {} | {} | {} |\n", row.slug, cell(mean_sd(&off), 4), cell(mean_sd(&on), 4));
    }
    if !s.is_empty() {
        s += "\n";
    }
    s
}

/// The page: the tables, per-seed figures and learning curves, with the context.
pub fn markdown(rows: &RowResults, raw: (&Metrics, &Metrics), ctx: &ReportContext) -> String {
    let mut s = String::new();
    s += "# Ablations on synthetic scenes: the paper's Tables 5 and 6\n\n";
    s += "Written by `gaa-ablation`; every figure below comes from the runs it lists. Mean ± sample \
          standard deviation over the seeds of each row; object pixels use the TransCG protocol \
          (per image, then averaged), as the paper's tables.\n\n";
    s += &format!(
        "- Command: `{}`\n- Machine: {}\n- Wall time: {:.1} min\n- Setup: {}\n\n",
        ctx.command, ctx.machine, ctx.wall_minutes, ctx.setup
    );
    s +=
        &format!("![RMSE and δ1.05 per row, each seed a dot, the bar the mean, the whisker ± 1 sd]({})\n\n", ctx.chart);
    for (which, title) in [
        ("5", "Table 5: where the point branch enters"),
        ("6", "Table 6: how a pixel gathers 3D features"),
        ("start", "Fusion starts: the config's (`fusion_start`) against the update-gate bias"),
    ] {
        if !rows.iter().any(|(r, runs)| !runs.is_empty() && r.labels.iter().any(|(t, _)| *t == which)) {
            continue;
        }
        s += &format!("## {title}\n\nObject pixels:\n\n{}\n", table(rows, which, raw.0, |r| r.masked));
        s += &format!("All valid pixels:\n\n{}\n", table(rows, which, raw.1, |r| r.all));
    }
    s += &paired(rows);
    s += "## Per seed (object pixels)\n\n| row | seed | RMSE | REL | MAE | δ1.05 | δ1.10 | δ1.25 | params | training (s) |\n|---|---|---|---|---|---|---|---|---|---|\n";
    for (row, results) in rows {
        for r in results {
            let v = r.masked.values();
            s += &format!(
                "| {} | {} | {:.4} | {:.4} | {:.4} | {:.2} | {:.2} | {:.2} | {} | {:.0} |\n",
                row.slug, r.seed, v[0], v[1], v[2], v[3], v[4], v[5], r.params, r.train_seconds
            );
        }
    }
    s += "\n## Learning curves\n\nMean over seeds of the training loss `L` per epoch, and of the validation \
          object RMSE (m) where validated:\n\n";
    let epochs = rows.iter().flat_map(|(_, rs)| rs.iter().map(|r| r.history.len())).max().unwrap_or(0);
    s += &format!(
        "| row | {} |\n|---|{}\n",
        (1..=epochs).map(|e| format!("epoch {e}")).collect::<Vec<_>>().join(" | "),
        "---|".repeat(epochs)
    );
    for (row, results) in rows {
        if results.is_empty() {
            continue;
        }
        let cells: Vec<String> = (0..epochs)
            .map(|e| {
                let loss: Vec<f64> = results.iter().filter_map(|r| r.history.get(e).map(|h| h.loss)).collect();
                let val: Vec<f64> = results
                    .iter()
                    .filter_map(|r| r.history.get(e).and_then(|h| h.val.first()).map(|v| v.masked.rmse))
                    .collect();
                let l = mean_sd(&loss).0;
                if val.is_empty() { format!("{l:.4}") } else { format!("{l:.4} / {:.4}", mean_sd(&val).0) }
            })
            .collect();
        s += &format!("| {} | {} |\n", row.slug, cells.join(" | "));
    }
    s
}

/// The chart (PNG, and SVG beside it): object RMSE (m) and δ1.05 (%), one bar per row at its
/// mean with ± 1 sd and a dot per seed, the raw depth as a dashed line.
pub fn chart(path: &Path, rows: &RowResults, raw: &Metrics) -> Result<(), DataError> {
    let bars = |pick: fn(&RunResult) -> f64| -> Vec<BarRow> {
        rows.iter()
            .map(|(r, rs)| {
                let values: Vec<f64> = rs.iter().map(pick).collect();
                let (mean, sd) = if values.is_empty() { (f64::NAN, 0.0) } else { mean_sd(&values) };
                BarRow { name: r.slug.to_string(), values, mean, sd }
            })
            .collect()
    };
    let panel = |title: &str, x_title: &str, rows: Vec<BarRow>, raw: f64| {
        Panel::Bars(BarPanel {
            title: title.into(),
            x_title: x_title.into(),
            rows,
            reference: Some(("raw depth".into(), raw)),
        })
    };
    let figure = Figure {
        panels: vec![
            panel("Object RMSE, lower is better", "RMSE (m)", bars(|r| r.masked.rmse), raw.rmse),
            panel("Object δ1.05, higher is better", "δ1.05 (%)", bars(|r| r.masked.delta_105), raw.delta_105),
        ],
        panel_width: 560,
        height: (120 + 34 * rows.len() as u32).max(260),
    };
    write_figure(path, &figure)
}

/// Writes the page and the chart beside it.
pub fn write(
    page: &Path,
    chart_name: &str,
    rows: &RowResults,
    raw: (&Metrics, &Metrics),
    ctx: &ReportContext,
) -> Result<(), DataError> {
    let dir = page.parent().unwrap_or(Path::new("."));
    chart(&dir.join(chart_name), rows, raw.0)?;
    let text = markdown(rows, raw, ctx);
    write_atomic(page, |w| w.write_all(text.as_bytes()))
}

#[cfg(test)]
mod tests {
    use model::GaaTsoConfig;

    use super::*;
    use crate::ablation::rows;

    fn result(row: &str, seed: u64, rmse: f64) -> RunResult {
        let m = Metrics { rmse, delta_105: 100.0 * (1.0 - rmse), ..Default::default() };
        RunResult {
            row: row.into(),
            seed,
            masked: m,
            all: m,
            train_seconds: 1.0,
            eval_seconds: 1.0,
            params: 10,
            history: vec![],
            config_hash: None,
            pmp_noise_at_eval: None,
            image_rmse: (0..8).map(|i| (format!("s{i}"), rmse + 0.001 * i as f64)).collect(),
            masked_images: 8,
        }
    }

    #[test]
    fn the_page_has_mean_and_spread_per_row_and_the_raw_row() {
        let rs: RowResults = rows(&GaaTsoConfig::default())
            .into_iter()
            .enumerate()
            .map(|(i, r)| {
                let slug = r.slug;
                (r, vec![result(slug, 0, 0.1 + i as f64 * 0.01), result(slug, 1, 0.12 + i as f64 * 0.01)])
            })
            .collect();
        let raw = Metrics { rmse: 0.5, ..Default::default() };
        let ctx = ReportContext {
            command: "gaa-ablation",
            machine: "test",
            setup: "tiny",
            wall_minutes: 1.0,
            chart: "c.png",
        };
        let page = markdown(&rs, (&raw, &raw), &ctx);
        assert!(page.contains("| Baseline | 0.1100 ± 0.0141 |"), "{page}");
        assert!(page.contains("| ACA | 0.1600 ± 0.0141 |"), "Table 6's ACA row is Table 5's Ours");
        // Every row is 0.01 m per index above the control (index 1) on both seeds: sd 0, so the
        // baseline (index 0, 0.01 below) is judged to help and Ours (4 above) not.
        // Per-image differences are constant, so the bootstrap's SE is 0.
        assert!(page.contains("| baseline | 0, 1 | -0.0100, -0.0100 | 0.0000, 0.0000 | -0.0100 ± 0.0000 |"), "{page}");
        assert!(
            page.contains("| ours | 0, 1 | +0.0400, +0.0400 | 0.0000, 0.0000 | 0.0400 ± 0.0000 | -4.00 ± 0.00 | no |"),
            "{page}"
        );
        assert!(page.lines().any(|l| l.starts_with("| baseline |") && l.ends_with("| yes |")), "{page}");
        assert!(page.contains("| raw sensor depth | 0.5000 |"));
        let dir = tempfile::tempdir().unwrap();
        write(&dir.path().join("a.md"), "c.png", &rs, (&raw, &raw), &ctx).unwrap();
        let img = image::open(dir.path().join("c.png")).unwrap();
        assert_eq!((img.width(), img.height()), (1120, (120 + 34 * rs.len() as u32).max(260)));
        let svg = std::fs::read_to_string(dir.path().join("c.svg")).unwrap();
        for text in ["RMSE (m)", "δ1.05 (%)", "raw depth", "one seed", "baseline_preheads", "oracle_cloud"] {
            assert!(svg.lines().any(|l| l == text), "{text} missing from the chart");
        }
    }

    /// Per-image differences of 0 and 0.2 m in equal numbers: sd 0.1 m, so over 400 images the
    /// mean's standard error is 0.005 m; images without a partner are left out.
    #[test]
    fn the_bootstrap_se_is_sd_over_root_n() {
        let mut run = result("ours", 0, 0.1);
        let mut control = result(CONTROL, 0, 0.1);
        run.image_rmse = (0..401).map(|i| (format!("s{i}"), if i % 2 == 0 { 0.2 } else { 0.0 })).collect();
        control.image_rmse = (1..401).map(|i| (format!("s{i}"), 0.0)).collect();
        let se = paired_bootstrap_se(&run, &control).unwrap();
        assert!((se - 0.005).abs() < 0.0006, "{se}");
        // 400 scored images in a mean over 800 (the other 400 without object pixels count 0 in
        // both runs): 200 differences of 0.2 m among 800, sd 0.2·√(¼·¾) ≈ 0.0866, SE ≈ 0.0031.
        (run.masked_images, control.masked_images) = (800, 800);
        let padded = paired_bootstrap_se(&run, &control).unwrap();
        assert!((padded - 0.00306).abs() < 0.0004, "{padded}");
        control.image_rmse.truncate(1);
        assert!(paired_bootstrap_se(&run, &control).is_none());
    }
}
