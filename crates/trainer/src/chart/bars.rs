//! A horizontal bar panel: one row per ablation row (its name on the left, so long names fit),
//! a bar at the mean of its values, a whisker of ± 1 sd, a dot per value (per seed), and an
//! optional reference (the raw depth) as a dashed line in the legend.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{PALETTE, draw_legend, font, ticks};

/// One row: its name, values (one per seed) and their mean and standard deviation.
pub struct BarRow {
    pub name: String,
    pub values: Vec<f64>,
    pub mean: f64,
    pub sd: f64,
}

/// A panel of rows, the first at the top.
pub struct BarPanel {
    pub title: String,
    pub x_title: String,
    pub rows: Vec<BarRow>,
    /// A vertical dashed line and its legend entry.
    pub reference: Option<(String, f64)>,
}

pub(super) fn draw<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &BarPanel) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let n = p.rows.len().max(1);
    let values: Vec<f64> = p.rows.iter().flat_map(|r| r.values.iter().copied()).filter(|v| v.is_finite()).collect();
    let top = values.iter().copied().chain(p.reference.iter().map(|r| r.1)).fold(0.0f64, f64::max);
    // Room on the right of the largest value for the legend.
    let (xt, xstep) = ticks::nice(0.0, if top > 0.0 { top * 1.45 } else { 1.0 }, 5);
    let x1 = *xt.last().expect("ticks");
    // Row i (from the top) is centred at n − 1 − i, on the integers of a −0.5..n−0.5 axis,
    // where plotters puts its n labels.
    let centre = |i: usize| (n - 1 - i) as f64;
    let names: Vec<String> = p.rows.iter().map(|r| r.name.clone()).collect();
    let widest = names.iter().map(|s| s.chars().count()).max().unwrap_or(4) as u32;
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, font(17))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(16 + 8 * widest)
        .build_cartesian_2d(0.0..x1, -0.5..n as f64 - 0.5)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_labels(xt.len())
        .y_labels(n)
        .x_desc(&p.x_title)
        .label_style(font(13))
        .axis_desc_style(font(14))
        .x_label_formatter(&|v| ticks::label(*v, xstep))
        .y_label_formatter(&|v| {
            let i = n as f64 - 1.0 - v;
            let on_row = (i - i.round()).abs() < 1e-6 && i >= -1e-6;
            if on_row { names.get(i.round() as usize).cloned().unwrap_or_default() } else { String::new() }
        })
        .bold_line_style(RGBColor(228, 228, 228))
        .light_line_style(TRANSPARENT)
        .disable_y_mesh()
        .draw()
        .map_err(err)?;
    let bar = RGBColor(150, 185, 225);
    let dot = PALETTE[3];
    for (i, r) in p.rows.iter().enumerate() {
        let v: Vec<f64> = r.values.iter().copied().filter(|v| v.is_finite()).collect();
        if v.is_empty() {
            continue;
        }
        let (m, sd) = (r.mean, if r.sd.is_finite() { r.sd } else { 0.0 });
        let y = centre(i);
        chart.draw_series([Rectangle::new([(0.0, y - 0.3), (m, y + 0.3)], bar.filled())]).map_err(err)?;
        let (lo, hi) = ((m - sd).max(0.0), m + sd);
        let whisker = [
            PathElement::new(vec![(lo, y), (hi, y)], BLACK.stroke_width(1)),
            PathElement::new(vec![(lo, y - 0.12), (lo, y + 0.12)], BLACK.stroke_width(1)),
            PathElement::new(vec![(hi, y - 0.12), (hi, y + 0.12)], BLACK.stroke_width(1)),
        ];
        chart.draw_series(whisker).map_err(err)?;
        // The seeds' dots just above the whisker, so that they do not hide it.
        chart.draw_series(v.iter().map(|&x| Circle::new((x, y + 0.18), 3, dot.filled()))).map_err(err)?;
    }
    let mut legend = false;
    if let Some((label, x)) = &p.reference
        && x.is_finite()
    {
        let grey = RGBColor(90, 90, 90);
        chart
            .draw_series(DashedLineSeries::new(vec![(*x, -0.5), (*x, n as f64 - 0.5)], 6, 4, grey.stroke_width(2)))
            .map_err(err)?
            .label(label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], grey.stroke_width(2)));
        legend = true;
    }
    if !values.is_empty() {
        // Legend entries only: series with nothing to draw.
        chart
            .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
            .map_err(err)?
            .label("one seed")
            .legend(move |(x, y)| Circle::new((x + 10, y), 3, dot.filled()));
        chart
            .draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())
            .map_err(err)?
            .label("mean ± 1 sd")
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], bar.filled()));
        legend = true;
    }
    if legend {
        draw_legend(&mut chart)?;
    }
    Ok(())
}
