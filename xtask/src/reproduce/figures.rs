//! Figures of an experiment, as SVG and PNG: MSE against trajectories on log axes with 95%
//! bands, relative MSE to MC, and the step-size sweep, with the font and palette of
//! [`crate::plot`].

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::combinators::LogCoord;
use plotters::prelude::*;

use super::aggregate::Results;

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

/// A log-log chart with a caption and labelled axes.
type LogChart<'a, DB> = ChartContext<'a, DB, Cartesian2d<LogCoord<f64>, LogCoord<f64>>>;

fn log_chart<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    caption: String,
    x: (std::ops::Range<f64>, &str),
    y: (std::ops::Range<f64>, &str),
) -> Result<LogChart<'a, DB>>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(75)
        .build_cartesian_2d(x.0.log_scale(), y.0.log_scale())
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc(x.1)
        .y_desc(y.1)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    Ok(chart)
}

/// Draws the legend and writes the figure out.
fn finish<'a, DB: DrawingBackend + 'a>(
    mut chart: LogChart<'a, DB>,
    root: &DrawingArea<DB, Shift>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// A legend entry: a short line in the series' style.
fn legend_line(style: ShapeStyle) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style)
}

/// Draws a polyline through `points`, with a legend entry when `label` is given.
fn draw_line<DB: DrawingBackend>(
    chart: &mut LogChart<'_, DB>,
    points: impl IntoIterator<Item = (f64, f64)>,
    style: ShapeStyle,
    label: Option<&str>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let series = chart
        .draw_series(LineSeries::new(points, style))
        .map_err(|e| anyhow!("{e}"))?;
    if let Some(label) = label {
        series.label(label).legend(legend_line(style));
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
    let mut chart = log_chart(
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
        chart
            .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.15))))
            .map_err(|e| anyhow!("{e}"))?;
        draw_line(
            &mut chart,
            m.n_trajectories
                .iter()
                .zip(&m.mse)
                .map(|(&n, &y)| (n as f64, y)),
            colour.stroke_width(2),
            Some(key.as_str()),
        )?;
    }
    finish(chart, &root)
}

/// A floor for band edges on a log axis: a tenth of the smallest positive MSE.
fn y_lower(mse: &[f64]) -> f64 {
    mse.iter()
        .copied()
        .filter(|v| *v > 0.0)
        .fold(f64::INFINITY, f64::min)
        / 10.0
}

fn relative_chart<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, results: &Results) -> Result<()>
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
            .flat_map(|(_, m)| m.relative_mse.iter().flatten().copied())
            .chain([0.5, 2.0]),
    )
    .unwrap_or(0.1..10.0);
    let caption = format!("{}: MSE relative to Monte Carlo", results.experiment);
    let mut chart = log_chart(
        &root,
        caption,
        (x_range.clone(), "trajectories"),
        (y_range, "MSE / MSE of MC"),
    )?;
    draw_line(
        &mut chart,
        [(x_range.start, 1.0), (x_range.end, 1.0)],
        BLACK.stroke_width(1),
        None,
    )?;
    for (i, (key, m)) in methods.iter().enumerate() {
        let colour = colour(i + 1);
        draw_line(
            &mut chart,
            m.n_trajectories
                .iter()
                .zip(&m.relative_mse)
                .filter_map(|(&n, r)| r.map(|r| (n as f64, r))),
            colour.stroke_width(2),
            Some(key.as_str()),
        )?;
    }
    finish(chart, &root)
}

fn step_size_chart<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    results: &Results,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let points: Vec<(f64, f64, [f64; 2])> = results
        .method_order
        .iter()
        .filter_map(|k| {
            let alpha: f64 = k.strip_prefix("bpg@")?.parse().ok()?;
            let m = &results.methods[k];
            Some((alpha, *m.mse.last()?, *m.mse_ci95.last()?))
        })
        .collect();
    let mc = results
        .methods
        .get("mc")
        .and_then(|m| m.mse.last().copied());
    let x_range = log_range(points.iter().map(|p| p.0)).ok_or_else(|| anyhow!("no step sizes"))?;
    let y_range =
        log_range(points.iter().flat_map(|p| [p.1, p.2[0], p.2[1]]).chain(mc)).unwrap_or(1e-3..1.0);
    let caption = format!("{}: final MSE of BPG against α", results.experiment);
    let mut chart = log_chart(
        &root,
        caption,
        (x_range.clone(), "step size α"),
        (y_range, "final mean squared error"),
    )?;
    if let Some(mc) = mc {
        draw_line(
            &mut chart,
            [(x_range.start, mc), (x_range.end, mc)],
            BLACK.stroke_width(1),
            Some("MC"),
        )?;
    }
    let blue = colour(1);
    draw_line(
        &mut chart,
        points.iter().map(|p| (p.0, p.1)),
        blue.stroke_width(2),
        Some("BPG"),
    )?;
    let floor = y_lower(&points.iter().map(|p| p.1).collect::<Vec<_>>());
    chart
        .draw_series(
            points.iter().map(|p| {
                ErrorBar::new_vertical(p.0, p.2[0].max(floor), p.1, p.2[1], blue.filled(), 8)
            }),
        )
        .map_err(|e| anyhow!("{e}"))?;
    finish(chart, &root)
}

/// Draws the figures of one experiment into `dir`.
pub(crate) fn draw(dir: &Path, results: &Results) -> Result<()> {
    use super::config::Purpose;
    match results.config.purpose {
        Purpose::Comparison => {
            both!(dir, "mse", mse_chart, results);
            if results.methods.contains_key("mc") {
                both!(dir, "relative_mse", relative_chart, results);
            }
        }
        Purpose::StepSize => both!(dir, "step_size", step_size_chart, results),
        Purpose::Unbiasedness => {}
    }
    Ok(())
}
