//! The charts the binaries draw (a run's `loss_curve`, the ablation benchmark's chart), with
//! `plotters`: panels side by side ([`Figure`]), line panels of series against epochs
//! ([`lines`]) and horizontal bar panels of rows with their spread ([`bars`]), ticks on 1-2-5
//! steps ([`ticks`]), axis titles and legends. Each figure is written as PNG and as SVG beside
//! it. The text is DejaVu Sans from `assets/fonts/` (built in, so no system font is needed; the
//! SVG names the generic `sans-serif`).

pub mod bars;
pub mod lines;
pub mod ticks;

use std::io::Write as _;
use std::path::Path;
use std::sync::Once;

use data::DataError;
use data::io::atomic::write_atomic;
use data::io::decode::file_error;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::{FontDesc, FontFamily, FontStyle};

pub use bars::{BarPanel, BarRow};
pub use lines::{LinePanel, Series};

const FONT: &[u8] = include_bytes!("../../../../assets/fonts/DejaVuSans-subset.ttf");

/// Registers the built-in font as plotters' `sans-serif` (once per process).
fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_err() {
            // The font is part of the binary; a build whose copy is not a font fails its tests.
            tracing::warn!("the built-in chart font does not load: charts will have no text");
        }
    });
}

/// The text style of a chart at `size` pixels.
pub(crate) fn font(size: u32) -> TextStyle<'static> {
    FontDesc::new(FontFamily::SansSerif, size as f64, FontStyle::Normal).into()
}

/// Draws the legend of `chart`'s labelled series, boxed in the upper right corner (both panel
/// kinds use it).
pub(crate) fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(190, 190, 190))
        .label_font(font(13))
        .draw()
        .map_err(|e| e.to_string())
}

/// The 10 colours series and rows take in order (Tableau 10, distinct in print and for the
/// common colour-vision deficiencies).
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// One panel of a figure.
pub enum Panel {
    Lines(LinePanel),
    Bars(BarPanel),
}

/// Panels side by side, each `panel_width` × `height` pixels.
pub struct Figure {
    pub panels: Vec<Panel>,
    pub panel_width: u32,
    pub height: u32,
}

impl Figure {
    pub fn size(&self) -> (u32, u32) {
        (self.panel_width * self.panels.len().max(1) as u32, self.height)
    }

    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, plotters::coord::Shift>) -> Result<(), String> {
        let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
        root.fill(&WHITE).map_err(err)?;
        let areas = root.split_evenly((1, self.panels.len().max(1)));
        for (area, panel) in areas.iter().zip(&self.panels) {
            match panel {
                Panel::Lines(p) => lines::draw(area, p)?,
                Panel::Bars(p) => bars::draw(area, p)?,
            }
        }
        root.present().map_err(err)
    }
}

/// Writes `figure` to `png` and, beside it, to the same name with `.svg` (both atomically).
pub fn write_figure(png: &Path, figure: &Figure) -> Result<(), DataError> {
    register_font();
    let (w, h) = figure.size();
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    figure.draw(BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area()).map_err(|e| file_error(png, e))?;
    let img = image::RgbImage::from_raw(w, h, rgb).expect("w·h·3 bytes");
    write_atomic(png, |f| img.write_to(f, image::ImageFormat::Png).map_err(std::io::Error::other))?;
    let svg_path = png.with_extension("svg");
    let mut svg = String::new();
    figure.draw(SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area()).map_err(|e| file_error(&svg_path, e))?;
    write_atomic(&svg_path, |f| f.write_all(svg.as_bytes()))
}
