//! A line panel: series of (x, y) points (epochs and a loss or a metric), each a line with a dot
//! per point, in a legend when named; ticks on 1-2-5 steps; non-finite values left out.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{draw_legend, font, ticks};

/// One line.
pub struct Series {
    /// In the legend; a lone series may leave it empty.
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub colour: RGBColor,
}

/// A panel of lines against a shared x range.
pub struct LinePanel {
    pub title: String,
    pub x_title: String,
    pub y_title: String,
    pub series: Vec<Series>,
    /// The x axis spans at least this (e.g. epochs 1 to the run's last, before it got there).
    pub x_span: (f64, f64),
    /// Shown in the middle of a panel with no finite point.
    pub empty_note: String,
}

pub(super) fn draw<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &LinePanel) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let finite: Vec<(f64, f64)> = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let (ylo, yhi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(_, y)| (a.min(y), b.max(y)));
    let (xlo, xhi) = finite.iter().fold(p.x_span, |(a, b), &(x, _)| (a.min(x), b.max(x)));
    let (yt, ystep) = ticks::nice(ylo, yhi, 5);
    let (xt, xstep) = ticks::nice(xlo, xhi.max(xlo + 1.0), 6);
    let (y0, y1) = (yt[0], *yt.last().expect("two ticks at least"));
    let (x0, x1) = (xt[0], *xt.last().expect("ticks"));
    // Both axes end on ticks of the 1-2-5 step `ticks::nice` chose; asked for as many labels
    // as that gives, plotters' own 1-2-5 key points are the same ticks.
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, font(17))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_labels(xt.len())
        .y_labels(yt.len())
        .x_desc(&p.x_title)
        .y_desc(&p.y_title)
        .label_style(font(13))
        .axis_desc_style(font(14))
        .x_label_formatter(&|v| ticks::label(*v, xstep))
        .y_label_formatter(&|v| ticks::label(*v, ystep))
        .bold_line_style(RGBColor(228, 228, 228))
        .light_line_style(TRANSPARENT)
        .draw()
        .map_err(err)?;
    if finite.is_empty() {
        let (w, h) = area.dim_in_pixel();
        let style = font(14).pos(plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Center,
        ));
        area.draw_text(&p.empty_note, &style, ((w / 2) as i32, (h / 2) as i32)).map_err(err)?;
        return Ok(());
    }
    for s in &p.series {
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        let colour = s.colour;
        let line = chart.draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2))).map_err(err)?;
        if !s.name.is_empty() {
            line.label(s.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
        }
        chart.draw_series(pts.iter().map(|&xy| Circle::new(xy, 3, colour.filled()))).map_err(err)?;
    }
    if p.series.iter().any(|s| !s.name.is_empty()) {
        draw_legend(&mut chart)?;
    }
    Ok(())
}
