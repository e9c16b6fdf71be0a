//! Figures shared by every subcommand that draws one: the embedded font, the palette, and
//! line charts of one or more series over a common x axis (learning curves).
//!
//! Text is laid out with DejaVu Sans, shipped in `xtask/assets` with its licence, so figures
//! look the same on a fresh machine with no fonts installed (and PNGs can be drawn at all).

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use plotters::prelude::*;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Registers the embedded font as plotters' "sans-serif"; call before drawing any text.
pub(crate) fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!(
            "the embedded font xtask/assets/DejaVuSans.ttf cannot be read"
        ))
    }
}

/// One line of a chart.
pub(crate) struct Series {
    /// The legend entry.
    pub(crate) label: String,
    /// (x, y) points in drawing order; non-finite points are skipped.
    pub(crate) points: Vec<(f64, f64)>,
}

/// A line chart: a title, axis labels and its series.
pub(crate) struct LineChart {
    /// Drawn above the plot.
    pub(crate) title: String,
    /// The x axis's description.
    pub(crate) x_label: String,
    /// The y axis's description.
    pub(crate) y_label: String,
    /// The lines, drawn in order with a fixed palette.
    pub(crate) series: Vec<Series>,
}

/// Colour-blind-safe colours (Okabe and Ito), cycled over the series.
pub(crate) const PALETTE: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
];

/// The range [lo, hi] of the finite values, padded by 5% (and widened if all are equal).
fn padded_range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return None;
    }
    let pad = if hi > lo {
        0.05 * (hi - lo)
    } else {
        0.5 * lo.abs().max(1.0)
    };
    Some((lo - pad, hi + pad))
}

/// Writes `chart` as an 800×500 SVG file at `path`.
pub(crate) fn write_line_chart(path: &Path, chart: &LineChart) -> Result<()> {
    let finite = |s: &Series| -> Vec<(f64, f64)> {
        s.points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect()
    };
    let all: Vec<(f64, f64)> = chart.series.iter().flat_map(finite).collect();
    let (Some(x_range), Some(y_range)) = (
        padded_range(all.iter().map(|p| p.0)),
        padded_range(all.iter().map(|p| p.1)),
    ) else {
        bail!("the chart {:?} has no finite points", chart.title);
    };
    register_font()?;
    let draw = || -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        let root = SVGBackend::new(path, (800, 500)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut plot = ChartBuilder::on(&root)
            .caption(&chart.title, ("sans-serif", 20))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)?;
        plot.configure_mesh()
            .x_desc(&chart.x_label)
            .y_desc(&chart.y_label)
            .draw()?;
        for (i, series) in chart.series.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            plot.draw_series(LineSeries::new(finite(series), colour.stroke_width(2)))?
                .label(&series.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        if chart.series.len() > 1 || !chart.series[0].label.is_empty() {
            plot.configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw()
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("cannot draw {}", path.display()))
}
