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

/// A logarithmic axis with matplotlib's ticks: labelled major ticks at the powers of ten
/// (`10³`, `10⁻²`) and unlabelled minor grid lines at 2–9 × 10ᵏ. A range that holds fewer than
/// two powers of ten labels its 1, 2 and 5 × 10ᵏ (or every m × 10ᵏ) as plain numbers instead
/// (`0.5`, `2`), never as `5000.0`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LogAxis {
    lo: f64,
    hi: f64,
}

impl LogAxis {
    /// The axis over `range` (positive).
    pub(crate) fn new(range: std::ops::Range<f64>) -> Self {
        let (lo, hi) = (range.start.min(range.end), range.start.max(range.end));
        Self { lo, hi }
    }

    /// m × 10ᵏ for the given mantissas within the range, in increasing order.
    fn ticks(&self, mantissas: &[f64]) -> Vec<f64> {
        let first = self.lo.log10().floor() as i32;
        let last = self.hi.log10().ceil() as i32;
        let mut ticks = Vec::new();
        for k in first..=last {
            for &m in mantissas {
                let value = m * 10f64.powi(k);
                // Within the range up to rounding of the range's own ends.
                if value >= self.lo * (1.0 - 1e-12) && value <= self.hi * (1.0 + 1e-12) {
                    ticks.push(value);
                }
            }
        }
        ticks
    }

    /// The labelled ticks: the powers of ten when two or more are in range (every second or
    /// third one past 8), else the first of 1, 2, 5 × 10ᵏ, then 1, 2, 3, 5 × 10ᵏ, that gives
    /// four ticks, else every m × 10ᵏ.
    fn labelled(&self) -> (Vec<f64>, bool) {
        let decades = self.ticks(&[1.0]);
        if decades.len() >= 2 {
            let step = decades.len().div_ceil(8);
            return (decades.into_iter().step_by(step).collect(), true);
        }
        let all: Vec<f64> = (1..10).map(f64::from).collect();
        let sets: [&[f64]; 3] = [&[1.0, 2.0, 5.0], &[1.0, 2.0, 3.0, 5.0], &all];
        let ticks = sets
            .iter()
            .map(|mantissas| self.ticks(mantissas))
            .find(|ticks| ticks.len() >= 4)
            .unwrap_or_else(|| self.ticks(&all));
        (ticks, false)
    }

    /// The label of a tick: `10ᵏ` on an axis of decades, the plain number otherwise.
    pub(crate) fn label(&self, value: f64) -> String {
        let (_, decades) = self.labelled();
        if decades {
            power_of_ten(value.log10().round() as i32)
        } else {
            ope_core::stats::compact(value)
        }
    }
}

/// `10³`, `10⁻²`, `1` for 10⁰ and `10` for 10¹ (as matplotlib writes them).
fn power_of_ten(k: i32) -> String {
    const SUPERSCRIPTS: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let mut text = String::from("10");
    if k < 0 {
        text.push('⁻');
    }
    for digit in k.unsigned_abs().to_string().bytes() {
        text.push(SUPERSCRIPTS[usize::from(digit - b'0')]);
    }
    text
}

impl plotters::coord::ranged1d::Ranged for LogAxis {
    type FormatOption = plotters::coord::ranged1d::NoDefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let (lo, hi) = (self.lo.ln(), self.hi.ln());
        if hi == lo {
            return (limit.1 - limit.0) / 2;
        }
        let share = (value.ln() - lo) / (hi - lo);
        limit.0 + (f64::from(limit.1 - limit.0) * share + 1e-3).floor() as i32
    }

    fn key_points<Hint: plotters::coord::ranged1d::KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            let all: Vec<f64> = (1..10).map(f64::from).collect();
            self.ticks(&all)
        } else {
            self.labelled().0
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

impl plotters::coord::ranged1d::ValueFormatter<f64> for LogAxis {
    fn format(value: &f64) -> String {
        ope_core::stats::compact(*value)
    }

    fn format_ext(&self, value: &f64) -> String {
        self.label(*value)
    }
}

/// A number on a linear axis: `2000`, `0.25`, not `2000.0`.
pub(crate) fn linear_label(value: &f64) -> String {
    if *value == 0.0 {
        return "0".into();
    }
    ope_core::stats::compact(*value)
}

/// Where a chart's legend covers the fewest data points: matplotlib's `loc="best"`. `points`
/// are the drawn data in pixels (lines sampled along their segments), `legend` the legend
/// box's size, `area` the plotting area's corners.
pub(crate) fn best_legend_position(
    points: &[(i32, i32)],
    legend: (i32, i32),
    area: ((i32, i32), (i32, i32)),
) -> SeriesLabelPosition {
    use SeriesLabelPosition::*;
    let ((left, top), (right, bottom)) = area;
    let margin = 10;
    let (w, h) = legend;
    let candidates = [
        (UpperRight, (right - margin - w, top + margin)),
        (UpperLeft, (left + margin, top + margin)),
        (LowerLeft, (left + margin, bottom - margin - h)),
        (LowerRight, (right - margin - w, bottom - margin - h)),
        (MiddleRight, (right - margin - w, (top + bottom - h) / 2)),
        (MiddleLeft, (left + margin, (top + bottom - h) / 2)),
        (LowerMiddle, ((left + right - w) / 2, bottom - margin - h)),
        (UpperMiddle, ((left + right - w) / 2, top + margin)),
    ];
    let covered = |(x, y): (i32, i32)| {
        points
            .iter()
            .filter(|&&(px, py)| px >= x && px <= x + w && py >= y && py <= y + h)
            .count()
    };
    candidates
        .into_iter()
        .min_by_key(|&(_, corner)| covered(corner))
        .map_or(UpperRight, |(position, _)| position)
}

/// The points of a polyline in pixels, with 16 samples along each segment, for
/// [`best_legend_position`].
pub(crate) fn sample_polyline(pixels: &[(i32, i32)], out: &mut Vec<(i32, i32)>) {
    out.extend(pixels.first());
    for pair in pixels.windows(2) {
        let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
        for i in 1..=16 {
            let t = f64::from(i) / 16.0;
            out.push((
                x0 + (t * f64::from(x1 - x0)).round() as i32,
                y0 + (t * f64::from(y1 - y0)).round() as i32,
            ));
        }
    }
}

/// The size in pixels of a legend of `labels` in a `font_size` font: plotters draws each
/// entry as a 20-pixel line, a gap and the label, one row per entry, with a 5-pixel margin.
pub(crate) fn legend_size<'a>(labels: impl Iterator<Item = &'a str>, font_size: u32) -> (i32, i32) {
    let mut rows = 0;
    let mut widest = 0;
    for label in labels {
        rows += 1;
        widest = widest.max(label.chars().count());
    }
    let row = font_size as i32 + 6;
    // DejaVu Sans averages about 0.6 em per character.
    let width = 20 + 15 + (0.62 * font_size as f64 * widest as f64).ceil() as i32 + 20;
    (width, rows * row + 10)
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
            .x_label_formatter(&linear_label)
            .y_label_formatter(&linear_label)
            .light_line_style(BLACK.mix(0.06))
            .bold_line_style(BLACK.mix(0.18))
            .draw()?;
        let mut drawn = Vec::new();
        for (i, series) in chart.series.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let pixels: Vec<(i32, i32)> = finite(series)
                .iter()
                .map(|p| plot.backend_coord(p))
                .collect();
            sample_polyline(&pixels, &mut drawn);
            plot.draw_series(LineSeries::new(finite(series), colour.stroke_width(2)))?
                .label(&series.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        if chart.series.len() > 1 || !chart.series[0].label.is_empty() {
            let (x_pixels, y_pixels) = plot.plotting_area().get_pixel_range();
            let legend = legend_size(chart.series.iter().map(|s| s.label.as_str()), 12);
            let position = best_legend_position(
                &drawn,
                legend,
                (
                    (x_pixels.start, y_pixels.start),
                    (x_pixels.end, y_pixels.end),
                ),
            );
            plot.configure_series_labels()
                .position(position)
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

#[cfg(test)]
mod tests {
    use plotters::coord::ranged1d::{BoldPoints, LightPoints, Ranged};

    use super::*;

    #[test]
    fn log_axes_label_powers_of_ten_and_leave_minor_ticks_unlabelled() {
        // 90 to 12 000: the major ticks are 10², 10³, 10⁴; the grid's lines are at every
        // m × 10ᵏ in range, 90, 100–900, 1000–9000 and 10 000 (1 + 9 + 9 + 1), unlabelled.
        let axis = LogAxis::new(90.0..12_000.0);
        assert_eq!(axis.key_points(BoldPoints(10)), [100.0, 1000.0, 10_000.0]);
        let labels: Vec<String> = axis
            .key_points(BoldPoints(10))
            .iter()
            .map(|&v| axis.label(v))
            .collect();
        assert_eq!(labels, ["10²", "10³", "10⁴"]);
        assert_eq!(
            axis.key_points(LightPoints::new(10, 100)).len(),
            1 + 9 + 9 + 1
        );
        assert_eq!(LogAxis::new(1e-5..2e-2).label(1e-3), "10⁻³");
        // Fifteen decades: every second power is labelled.
        assert_eq!(LogAxis::new(1e-7..1e7).key_points(BoldPoints(10)).len(), 8);
    }

    #[test]
    fn a_log_axis_within_a_decade_labels_plain_numbers_without_a_trailing_zero() {
        // 0.21 to 2.4 holds one power of ten: 1, 2, 5 × 10ᵏ give 0.5, 1, 2 (three), so
        // 1, 2, 3, 5 × 10ᵏ give four.
        let axis = LogAxis::new(0.21..2.4);
        let ticks = axis.key_points(BoldPoints(10));
        assert_eq!(ticks.len(), 4);
        let labels: Vec<String> = ticks.iter().map(|&v| axis.label(v)).collect();
        assert_eq!(labels, ["0.3", "0.5", "1", "2"]);
        // 5000 to 9000: no power of ten and no 1, 2, 3 or 5 × 10ᵏ but 5000: every m × 10³.
        let axis = LogAxis::new(5000.0..9000.0);
        let labels: Vec<String> = axis
            .key_points(BoldPoints(10))
            .iter()
            .map(|&v| axis.label(v))
            .collect();
        assert_eq!(labels, ["5000", "6000", "7000", "8000", "9000"]);
        assert_eq!(linear_label(&2000.0), "2000");
        assert_eq!(linear_label(&0.25), "0.25");
        assert_eq!(linear_label(&-0.0), "0");
    }

    #[test]
    fn the_legend_goes_where_it_covers_the_fewest_points() {
        // A plot of 800 × 500 pixels whose data fill the upper half: the legend (100 × 60)
        // goes to the lower left, the first corner that covers nothing after two covered.
        let points: Vec<(i32, i32)> = (0..800)
            .step_by(5)
            .flat_map(|x| (0..250).step_by(5).map(move |y| (x, y)))
            .collect();
        let position = best_legend_position(&points, (100, 60), ((0, 0), (800, 500)));
        assert!(matches!(position, SeriesLabelPosition::LowerLeft));
        let mut sampled = Vec::new();
        sample_polyline(&[(0, 0), (16, 32)], &mut sampled);
        assert_eq!(sampled.len(), 17);
        assert_eq!(sampled[8], (8, 16));
    }
}
