//! `bps estimate`: off-policy estimates from logged trajectories in JSON Lines, the format of
//! [`ope_data`] (one trajectory per line:
//! `{"steps": [{"state": s, "action": a, "reward": r, "behavior_prob": p, "target_prob": q}, ...]}`).
//! MC reads only rewards; the importance-sampling estimators also the probabilities; DR and WDR
//! also `v_hat` and `q_hat`. The unbiased estimators' interval is computed by `--ci` from the
//! per-trajectory values, which are taken to be independent (one batch).

use std::path::PathBuf;

use anyhow::{Result, bail};
use ope_core::intervals::{BatchedValues, ConfidenceBounds, IntervalOptions};
use ope_core::{Estimate, Estimator};
use ope_data::LoggedData;

use crate::args::{EstimatorArg, parse_seed};
use crate::intervals::{IntervalFlags, Intervals, LowerBound};

/// Flags of `bps estimate`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct Args {
    /// Logged trajectories, one JSON object per line (see the README or `cargo doc -p ope-data`).
    #[arg(long)]
    data: PathBuf,
    /// The estimator.
    #[arg(long, value_enum)]
    estimator: EstimatorArg,
    /// Discount γ in [0, 1].
    #[arg(long, default_value_t = 1.0)]
    gamma: f64,
    /// How the interval is computed, and a lower bound.
    #[command(flatten)]
    intervals: IntervalFlags,
    /// LO,HI: bounds on every per-trajectory value of the estimator, known before the data was
    /// seen (for mc, the smallest and largest return possible), for --ci bernstein, betting
    /// and betting-cs.
    #[arg(long, value_parser = parse_range, allow_hyphen_values = true)]
    value_range: Option<[f64; 2]>,
    /// The bootstrap's seed: the same seed gives the same interval.
    #[arg(long, default_value_t = 0, value_parser = parse_seed)]
    seed: u64,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// `LO,HI`: two finite numbers with LO < HI.
fn parse_range(text: &str) -> Result<[f64; 2], String> {
    let bad =
        || format!("expected LO,HI with finite numbers LO < HI, such as -550,101, got {text:?}");
    let (lo, hi) = text.split_once(',').ok_or_else(bad)?;
    let (lo, hi): (f64, f64) = (
        lo.trim().parse().map_err(|_| bad())?,
        hi.trim().parse().map_err(|_| bad())?,
    );
    if !(lo.is_finite() && hi.is_finite() && lo < hi) {
        return Err(bad());
    }
    Ok([lo, hi])
}

/// How `bps estimate` computes its interval: the flags, the bounds on the values and the
/// bootstrap's seed (the Python module's `ci`, `lower_bound`, `value_range` and `seed`).
#[derive(Debug, Clone, Copy, Default)]
pub struct IntervalSpec {
    /// `--ci` and `--lower-bound`.
    pub flags: IntervalFlags,
    /// `--value-range`.
    pub value_range: Option<[f64; 2]>,
    /// `--seed`.
    pub seed: u64,
}

/// The `--json` output, fields in the documented order. `std_error` and `ci95` are `null` only
/// where they do not apply (self-normalised estimators, a single trajectory); one that overflows
/// is an error instead.
#[derive(serde::Serialize)]
struct JsonOutput {
    estimator: &'static str,
    estimate: f64,
    std_error: Option<f64>,
    ci95: Option<[f64; 2]>,
    ci_method: Option<&'static str>,
    lower_bound: Option<LowerBound>,
    n_trajectories: usize,
}

/// The estimate of `estimator` from `data` with discount `gamma` in [0, 1].
pub fn estimate(data: &LoggedData, estimator: Estimator, gamma: f64) -> Result<Estimate> {
    check_gamma(gamma)?;
    Ok(data.estimate(estimator, gamma)?)
}

/// The estimate and its intervals by `spec`: `None` for a self-normalised estimator (which has
/// no per-trajectory values) or a single trajectory, unless the flags ask for one, which is
/// then an error.
pub fn estimate_with_intervals(
    data: &LoggedData,
    estimator: Estimator,
    gamma: f64,
    spec: &IntervalSpec,
) -> Result<(Estimate, Option<Intervals>)> {
    spec.flags.check()?;
    let method = spec.flags.method();
    if method.needs_bounds() && spec.value_range.is_none() {
        bail!(
            "--ci {method} needs --value-range LO,HI: bounds on every per-trajectory value, \
             known before the data was seen (for mc, the smallest and largest possible return)"
        );
    }
    let estimate = estimate(data, estimator, gamma)?;
    let asked = spec.flags.ci.is_some() || spec.flags.lower_bound.is_some();
    if !estimator.is_unbiased() {
        if asked {
            bail!(
                "{} is self-normalised: it has no per-trajectory values, so --ci and \
                 --lower-bound do not apply (use is, pdis or dr)",
                estimator.name()
            );
        }
        return Ok((estimate, None));
    }
    if data.len() < 2 {
        if asked {
            bail!(
                "an interval needs at least 2 trajectories, got {}",
                data.len()
            );
        }
        return Ok((estimate, None));
    }
    let values = estimator.per_trajectory_values(&data.off_policy_data(estimator, gamma)?)?;
    if let Some([lo, hi]) = spec.value_range {
        if let Some(j) = values.iter().position(|v| !(lo..=hi).contains(v)) {
            bail!(
                "the {} value of the trajectory on line {} is {}, outside --value-range {lo},{hi}",
                estimator.name().to_uppercase(),
                data.line(j),
                values[j]
            );
        }
    }
    let values = BatchedValues::single_batch(values);
    let options = IntervalOptions {
        bounds: spec.value_range,
        seed: spec.seed,
        ..IntervalOptions::default()
    };
    let intervals = Intervals::by_flags(&spec.flags, |method| {
        let bounds = ConfidenceBounds::new(&values, method, &options)?;
        Intervals::of(&bounds, spec.flags.lower_bound)
    })?;
    Ok((estimate, Some(intervals)))
}

/// Refuses a discount outside [0, 1] (before any data is read).
pub fn check_gamma(gamma: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&gamma) {
        anyhow::bail!("--gamma must lie in [0, 1], got {gamma}");
    }
    Ok(())
}

/// The `--json` output of an estimate: one JSON object with the keys estimator, estimate,
/// std_error, ci95, ci_method, lower_bound and n_trajectories, in that order (the Python module
/// returns the same).
pub fn to_json(estimate: &Estimate, intervals: Option<&Intervals>) -> Result<String> {
    let output = JsonOutput {
        estimator: estimate.estimator.name(),
        estimate: estimate.value,
        std_error: estimate.std_error,
        ci95: intervals.map(|i| i.ci95),
        ci_method: intervals.map(|i| i.method.name()),
        lower_bound: intervals.and_then(|i| i.lower_bound),
        n_trajectories: estimate.n_trajectories,
    };
    Ok(serde_json::to_string(&output)?)
}

/// Why the t interval stands in for the default bootstrap, or nothing.
pub fn fallback_note(intervals: &Intervals) -> &'static str {
    if intervals.fell_back {
        ": too few distinct values for the bootstrap"
    } else {
        ""
    }
}

/// Runs `bps estimate`.
pub fn run(args: &Args) -> Result<()> {
    let estimator = Estimator::from(args.estimator);
    check_gamma(args.gamma)?;
    let spec = IntervalSpec {
        flags: args.intervals,
        value_range: args.value_range,
        seed: args.seed,
    };
    spec.flags.check()?;
    let data = LoggedData::load(&args.data)?;
    let (estimate, intervals) = estimate_with_intervals(&data, estimator, args.gamma, &spec)?;
    if args.json {
        crate::outln!("{}", to_json(&estimate, intervals.as_ref())?)?;
    } else {
        let n = estimate.n_trajectories;
        crate::outln!(
            "{} estimate over {n} {}: {}",
            estimator.name().to_uppercase(),
            if n == 1 { "trajectory" } else { "trajectories" },
            crate::output::six(estimate.value)
        )?;
        match (estimate.std_error, intervals) {
            (Some(se), Some(intervals)) => {
                use crate::output::six;
                let [lo, hi] = intervals.ci95;
                crate::outln!(
                    "standard error {}, 95% interval [{}, {}] ({}{})",
                    six(se),
                    six(lo),
                    six(hi),
                    intervals.method,
                    fallback_note(&intervals)
                )?;
                if let Some(bound) = intervals.lower_bound {
                    crate::outln!(
                        "one-sided lower bound at {}: {} ({})",
                        bound.level,
                        six(bound.value),
                        intervals.method
                    )?;
                }
            }
            _ if !estimator.is_unbiased() => {
                crate::outln!("(self-normalised: biased, so no standard error is given)")?
            }
            _ => crate::outln!("(one trajectory: no standard error)")?,
        }
    }
    Ok(())
}
