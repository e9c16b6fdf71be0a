//! Figures of an experiment, as SVG and PNG: MSE against trajectories on log axes with 95%
//! bands, relative MSE to MC (final estimates, and each batch's per-trajectory MSE), the sweeps
//! of the update rules' settings, and the mean estimate against the truth of the unbiasedness
//! checks, with the font and palette of [`crate::plot`].

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;

use bps::{TrustRadius, UpdateConfig};

use super::aggregate::{MethodResults, Results};
use super::config::MethodKind;
use crate::plot::LogAxis;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 600;
/// Black for Monte Carlo, then the shared palette.
fn colour(i: usize) -> RGBColor {
    match i {
        0 => BLACK,
        _ => crate::plot::PALETTE[(i - 1) % crate::plot::PALETTE.len()],
    }
}

/// Draws `$chart(root, $results)` into `<stem>.svg` and `<stem>.png` in `$dir`.
macro_rules! both {
    ($dir:expr, $stem:expr, $chart:ident, $results:expr) => {{
        crate::plot::register_font()?;
        let svg = $dir.join(format!("{}.svg", $stem));
        $chart(
            SVGBackend::new(&svg, (WIDTH, HEIGHT)).into_drawing_area(),
            $results,
        )?;
        let png = $dir.join(format!("{}.png", $stem));
        $chart(
            BitMapBackend::new(&png, (WIDTH, HEIGHT)).into_drawing_area(),
            $results,
        )?;
    }};
}

/// The positive range of `values`, widened a little, for a log axis.
fn log_range(values: impl Iterator<Item = f64>) -> Option<std::ops::Range<f64>> {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for v in values.filter(|v| *v > 0.0 && v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    (hi > 0.0).then(|| {
        if lo == hi {
            lo / 2.0..hi * 2.0
        } else {
            lo / 1.2..hi * 1.2
        }
    })
}

/// A log-log chart with a caption and labelled axes (matplotlib's log ticks:
/// [`crate::plot::LogAxis`]).
type LogChart<'a, DB> = ChartContext<'a, DB, Cartesian2d<LogAxis, LogAxis>>;

/// A chart being drawn, with what its legend must not cover: every data point drawn, in
/// pixels, and the legend's labels.
struct Figure<'a, DB: DrawingBackend> {
    chart: LogChart<'a, DB>,
    drawn: Vec<(i32, i32)>,
    labels: Vec<String>,
}

const LEGEND_FONT: u32 = 14;

fn log_chart<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    caption: String,
    x: (std::ops::Range<f64>, &str),
    y: (std::ops::Range<f64>, &str),
) -> Result<Figure<'a, DB>>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let (x_axis, y_axis) = (LogAxis::new(x.0), LogAxis::new(y.0));
    let (x_ticks, y_ticks) = (x_axis, y_axis);
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d(x_axis, y_axis)
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc(x.1)
        .y_desc(y.1)
        .x_label_formatter(&|v| x_ticks.label(*v))
        .y_label_formatter(&|v| y_ticks.label(*v))
        .label_style(("sans-serif", 16))
        .light_line_style(BLACK.mix(0.06))
        .bold_line_style(BLACK.mix(0.18))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    Ok(Figure {
        chart,
        drawn: Vec::new(),
        labels: Vec::new(),
    })
}

/// Draws the legend where it covers the fewest data points, and writes the figure out.
fn finish<'a, DB: DrawingBackend + 'a>(
    mut figure: Figure<'a, DB>,
    root: &DrawingArea<DB, Shift>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let area = figure.chart.plotting_area();
    let (x_pixels, y_pixels) = area.get_pixel_range();
    let legend = crate::plot::legend_size(figure.labels.iter().map(String::as_str), LEGEND_FONT);
    let position = crate::plot::best_legend_position(
        &figure.drawn,
        legend,
        (
            (x_pixels.start, y_pixels.start),
            (x_pixels.end, y_pixels.end),
        ),
    );
    figure
        .chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", LEGEND_FONT))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// A legend entry: a short line in the series' style.
fn legend_line(style: ShapeStyle) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style)
}

/// Records data points (as a polyline when `line`) that the legend should not cover.
fn record<DB: DrawingBackend>(figure: &mut Figure<'_, DB>, points: &[(f64, f64)], line: bool) {
    let pixels: Vec<(i32, i32)> = points
        .iter()
        .filter(|(x, y)| *x > 0.0 && *y > 0.0 && x.is_finite() && y.is_finite())
        .map(|p| figure.chart.backend_coord(p))
        .collect();
    if line {
        crate::plot::sample_polyline(&pixels, &mut figure.drawn);
    } else {
        figure.drawn.extend(pixels);
    }
}

/// Draws a polyline through `points`, with a legend entry when `label` is given.
fn draw_line<DB: DrawingBackend>(
    figure: &mut Figure<'_, DB>,
    points: impl IntoIterator<Item = (f64, f64)>,
    style: ShapeStyle,
    label: Option<&str>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let points: Vec<(f64, f64)> = points.into_iter().collect();
    record(figure, &points, true);
    let series = figure
        .chart
        .draw_series(LineSeries::new(points, style))
        .map_err(|e| anyhow!("{e}"))?;
    if let Some(label) = label {
        series.label(label).legend(legend_line(style));
        figure.labels.push(label.to_owned());
    }
    Ok(())
}

fn mse_chart<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, results: &Results) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let methods: Vec<_> = results
        .method_order
        .iter()
        .map(|k| (k, &results.methods[k]))
        .collect();
    let x_range = log_range(
        methods
            .iter()
            .flat_map(|(_, m)| m.n_trajectories.iter().map(|&n| n as f64)),
    )
    .ok_or_else(|| anyhow!("no trajectories"))?;
    let y_range = log_range(methods.iter().flat_map(|(_, m)| {
        m.mse
            .iter()
            .copied()
            .chain(m.mse_ci95.iter().flat_map(|ci| [ci[0], ci[1]]))
    }))
    .unwrap_or(1e-3..1.0);
    let caption = format!("{}: MSE of the estimate", results.experiment);
    let mut figure = log_chart(
        &root,
        caption,
        (x_range, "trajectories"),
        (y_range, "mean squared error"),
    )?;
    for (i, (key, m)) in methods.iter().enumerate() {
        let colour = colour(i);
        // The 95% band: upper edge forwards, lower edge backwards (positive values only).
        let mut band: Vec<(f64, f64)> = m
            .n_trajectories
            .iter()
            .zip(&m.mse_ci95)
            .map(|(&n, ci)| (n as f64, ci[1]))
            .collect();
        band.extend(
            m.n_trajectories
                .iter()
                .zip(&m.mse_ci95)
                .rev()
                .map(|(&n, ci)| (n as f64, ci[0].max(y_lower(&m.mse)))),
        );
        record(&mut figure, &band, true);
        figure
            .chart
            .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.15))))
            .map_err(|e| anyhow!("{e}"))?;
        draw_line(
            &mut figure,
            m.n_trajectories
                .iter()
                .zip(&m.mse)
                .map(|(&n, &y)| (n as f64, y)),
            colour.stroke_width(2),
            Some(key.as_str()),
        )?;
    }
    finish(figure, &root)
}

/// A floor for band edges on a log axis: a tenth of the smallest positive MSE.
fn y_lower(mse: &[f64]) -> f64 {
    mse.iter()
        .copied()
        .filter(|v| *v > 0.0)
        .fold(f64::INFINITY, f64::min)
        / 10.0
}

/// A ratio to MC against trajectories, one line per method other than MC.
#[derive(Clone, Copy)]
struct RatioChart {
    /// After the experiment's name in the caption.
    caption: &'static str,
    /// The y axis's description.
    y_label: &'static str,
    /// The ratio at each iteration (`None` where there is none).
    series: fn(&MethodResults) -> &[Option<f64>],
}

/// The final estimates' MSE relative to MC's at each iteration.
const RELATIVE_MSE: RatioChart = RatioChart {
    caption: "MSE relative to Monte Carlo",
    y_label: "MSE / MSE of MC",
    series: |m| &m.relative_mse,
};

/// Each batch's MSE per trajectory relative to MC's at each iteration (paired trials): how the
/// behavior policy's own MSE moved.
const BATCH_MSE: RatioChart = RatioChart {
    caption: "each batch's MSE per trajectory / MC's",
    y_label: "batch MSE / MC",
    series: |m| &m.relative_batch_mse,
};

fn ratio_chart<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    (results, ratio): (&Results, RatioChart),
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let methods: Vec<_> = results
        .method_order
        .iter()
        .filter(|k| *k != "mc")
        .map(|k| (k, &results.methods[k]))
        .collect();
    let x_range = log_range(
        methods
            .iter()
            .flat_map(|(_, m)| m.n_trajectories.iter().map(|&n| n as f64)),
    )
    .ok_or_else(|| anyhow!("no trajectories"))?;
    let y_range = log_range(
        methods
            .iter()
            .flat_map(|(_, m)| (ratio.series)(m).iter().flatten().copied())
            .chain([0.5, 2.0]),
    )
    .unwrap_or(0.1..10.0);
    let caption = format!("{}: {}", results.experiment, ratio.caption);
    let mut figure = log_chart(
        &root,
        caption,
        (x_range.clone(), "trajectories"),
        (y_range, ratio.y_label),
    )?;
    draw_line(
        &mut figure,
        [(x_range.start, 1.0), (x_range.end, 1.0)],
        BLACK.stroke_width(1),
        None,
    )?;
    for (i, (key, m)) in methods.iter().enumerate() {
        draw_line(
            &mut figure,
            m.n_trajectories
                .iter()
                .zip((ratio.series)(m))
                .filter_map(|(&n, r)| r.map(|r| (n as f64, r))),
            colour(i + 1).stroke_width(2),
            Some(key.as_str()),
        )?;
    }
    finish(figure, &root)
}

/// Which rule family a sweep figure shows, and how to read its parameter off a method.
#[derive(Clone, Copy)]
enum Sweep {
    /// sgd: α.
    StepSize,
    /// natural with a fixed radius: δ.
    KlRadius,
    /// natural with the automatic radius: κ.
    Kappa,
}

impl Sweep {
    /// The swept parameter of `kind`, if it belongs to this family.
    fn parameter(self, kind: &MethodKind) -> Option<f64> {
        let MethodKind::Bpg { update } = kind else {
            return None;
        };
        match (self, update) {
            (Sweep::StepSize, UpdateConfig::Sgd(sgd)) => Some(sgd.step_size),
            (Sweep::KlRadius, UpdateConfig::Natural(n)) => match n.radius {
                TrustRadius::Fixed { kl } => Some(kl),
                TrustRadius::Automatic { .. } => None,
            },
            (Sweep::Kappa, UpdateConfig::Natural(n)) => match n.radius {
                TrustRadius::Automatic { kappa } => Some(kappa),
                TrustRadius::Fixed { .. } => None,
            },
            _ => None,
        }
    }

    fn describe(self) -> (&'static str, &'static str) {
        match self {
            Sweep::StepSize => ("sgd", "step size α"),
            Sweep::KlRadius => (
                "natural, fixed radius",
                "trust-region radius δ (KL per state)",
            ),
            Sweep::Kappa => (
                "natural, automatic radius",
                "κ (share of the variance per step)",
            ),
        }
    }
}

/// The per-trajectory MSE relative to MC of one rule family against its parameter, with 95%
/// intervals; collapsed settings (flagged by the diagnostics) drawn apart.
fn sweep_chart<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    (results, sweep): (&Results, Sweep),
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let points: Vec<(f64, f64, [f64; 2], bool)> = results
        .config
        .methods
        .iter()
        .filter_map(|method| {
            let x = sweep.parameter(&method.kind)?;
            let m = &results.methods[&method.key];
            let ratio = m.relative_per_trajectory_mse?;
            let ci = m.relative_per_trajectory_mse_ci95.unwrap_or([ratio, ratio]);
            Some((x, ratio, ci, m.unreliable_trials == 0))
        })
        .collect();
    let (name, x_label) = sweep.describe();
    let x_range = log_range(points.iter().map(|p| p.0)).unwrap_or(1e-3..1.0);
    let y_range = log_range(
        points
            .iter()
            .flat_map(|p| [p.1, p.2[0], p.2[1]])
            .chain([0.5, 1.5]),
    )
    .unwrap_or(0.1..10.0);
    let caption = format!("{}: {name}", results.experiment);
    let mut figure = log_chart(
        &root,
        caption,
        (x_range.clone(), x_label),
        (y_range.clone(), "per-trajectory MSE / MC"),
    )?;
    draw_line(
        &mut figure,
        [(x_range.start, 1.0), (x_range.end, 1.0)],
        BLACK.stroke_width(1),
        Some("MC"),
    )?;
    let blue = colour(1);
    draw_line(
        &mut figure,
        points.iter().filter(|p| p.3).map(|p| (p.0, p.1)),
        blue.stroke_width(2),
        Some("BPG"),
    )?;
    let bars: Vec<(f64, f64)> = points
        .iter()
        .flat_map(|p| {
            [
                (p.0, p.2[0].max(y_range.start)),
                (p.0, p.1),
                (p.0, p.2[1].min(y_range.end)),
            ]
        })
        .collect();
    record(&mut figure, &bars, false);
    figure
        .chart
        .draw_series(points.iter().map(|p| {
            ErrorBar::new_vertical(
                p.0,
                p.2[0].max(y_range.start),
                p.1,
                p.2[1].min(y_range.end),
                blue.filled(),
                8,
            )
        }))
        .map_err(|e| anyhow!("{e}"))?;
    let red = colour(2);
    figure.labels.push("collapsed".into());
    figure
        .chart
        .draw_series(
            points
                .iter()
                .filter(|p| !p.3)
                .map(|p| Cross::new((p.0, p.1.min(y_range.end)), 8, red.stroke_width(2))),
        )
        .map_err(|e| anyhow!("{e}"))?
        .label("collapsed")
        .legend(move |(x, y)| Cross::new((x + 10, y), 6, red.stroke_width(2)));
    finish(figure, &root)
}

/// The mean estimate over trials at every iteration with its 95% interval (Student's t, the
/// check's own), against the truth.
fn unbiasedness_chart<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    results: &Results,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let check = results
        .unbiasedness
        .as_ref()
        .ok_or_else(|| anyhow!("no unbiasedness check"))?;
    let truth = results.truth.value;
    // Half-widths of the 95% interval: t quantiles for each iteration's degrees of freedom.
    let bars: Vec<(f64, f64, f64)> = check
        .iterations
        .iter()
        .map(|t| {
            let quantile = ope_core::stats::student_t_quantile(0.975, t.degrees_of_freedom)?;
            Ok((
                t.n_trajectories as f64,
                t.mean_estimate,
                quantile * t.std_error,
            ))
        })
        .collect::<Result<_, ope_core::Error>>()?;
    let (x_lo, x_hi) = bars.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), b| {
        (lo.min(b.0), hi.max(b.0))
    });
    let (y_lo, y_hi) = bars.iter().fold((truth, truth), |(lo, hi), b| {
        (lo.min(b.1 - b.2), hi.max(b.1 + b.2))
    });
    let pad = 0.1 * (y_hi - y_lo).max(1e-9);
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{}: mean estimate over trials", results.experiment),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d(
            (x_lo * 0.8)..(x_hi * 1.05 + 1.0),
            (y_lo - pad)..(y_hi + pad),
        )
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("trajectories")
        .y_desc("estimate")
        .x_label_formatter(&crate::plot::linear_label)
        .y_label_formatter(&crate::plot::linear_label)
        .label_style(("sans-serif", 16))
        .light_line_style(BLACK.mix(0.06))
        .bold_line_style(BLACK.mix(0.18))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    let mut drawn = Vec::new();
    let truth_line = [(x_lo * 0.8, truth), (x_hi * 1.05 + 1.0, truth)];
    let pixels: Vec<(i32, i32)> = truth_line.iter().map(|p| chart.backend_coord(p)).collect();
    crate::plot::sample_polyline(&pixels, &mut drawn);
    for &(x, y, h) in &bars {
        let pixels: Vec<(i32, i32)> = [(x, y - h), (x, y + h)]
            .iter()
            .map(|p| chart.backend_coord(p))
            .collect();
        crate::plot::sample_polyline(&pixels, &mut drawn);
    }
    chart
        .draw_series(LineSeries::new(
            [(x_lo * 0.8, truth), (x_hi * 1.05 + 1.0, truth)],
            BLACK.stroke_width(1),
        ))
        .map_err(|e| anyhow!("{e}"))?
        .label("ρ(πe)")
        .legend(legend_line(BLACK.stroke_width(1)));
    let blue = colour(1);
    chart
        .draw_series(
            bars.iter()
                .map(|&(x, y, h)| ErrorBar::new_vertical(x, y - h, y, y + h, blue.filled(), 8)),
        )
        .map_err(|e| anyhow!("{e}"))?
        .label("mean estimate, 95% interval")
        .legend(legend_line(blue.stroke_width(2)));
    let (x_pixels, y_pixels) = chart.plotting_area().get_pixel_range();
    let legend = crate::plot::legend_size(
        ["ρ(πe)", "mean estimate, 95% interval"].into_iter(),
        LEGEND_FONT,
    );
    let position = crate::plot::best_legend_position(
        &drawn,
        legend,
        (
            (x_pixels.start, y_pixels.start),
            (x_pixels.end, y_pixels.end),
        ),
    );
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", LEGEND_FONT))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Draws the figures of one experiment into `dir`.
pub(crate) fn draw(dir: &Path, results: &Results) -> Result<()> {
    use super::config::Purpose;
    match results.config.purpose {
        Purpose::Comparison => {
            both!(dir, "mse", mse_chart, results);
            if results.methods.contains_key("mc") {
                both!(dir, "relative_mse", ratio_chart, (results, RELATIVE_MSE));
                both!(dir, "batch_mse", ratio_chart, (results, BATCH_MSE));
            }
        }
        Purpose::StepSize => {
            both!(dir, "step_size", sweep_chart, (results, Sweep::StepSize));
            both!(dir, "kl_radius", sweep_chart, (results, Sweep::KlRadius));
            both!(dir, "kappa", sweep_chart, (results, Sweep::Kappa));
        }
        Purpose::Unbiasedness => both!(dir, "unbiasedness", unbiasedness_chart, results),
    }
    Ok(())
}
