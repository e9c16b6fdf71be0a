//! `bps estimate`: off-policy estimates from logged trajectories in JSON Lines, the format of
//! [`ope_data`] (one trajectory per line:
//! `{"steps": [{"state": s, "action": a, "reward": r, "behavior_prob": p, "target_prob": q}, ...]}`).
//! MC reads only rewards; the importance-sampling estimators also the probabilities; DR and WDR
//! also `v_hat` and `q_hat`.

use std::path::PathBuf;

use anyhow::Result;
use ope_core::{Estimate, Estimator};
use ope_data::LoggedData;

use crate::args::EstimatorArg;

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
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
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
    n_trajectories: usize,
}

/// The estimate of `estimator` from `data` with discount `gamma` in [0, 1].
pub fn estimate(data: &LoggedData, estimator: Estimator, gamma: f64) -> Result<Estimate> {
    check_gamma(gamma)?;
    Ok(data.estimate(estimator, gamma)?)
}

/// Refuses a discount outside [0, 1] (before any data is read).
pub fn check_gamma(gamma: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&gamma) {
        anyhow::bail!("--gamma must lie in [0, 1], got {gamma}");
    }
    Ok(())
}

/// The `--json` output of an estimate: one JSON object with the keys estimator, estimate,
/// std_error, ci95 and n_trajectories, in that order (the Python module returns the same).
pub fn to_json(estimate: &Estimate) -> Result<String> {
    let output = JsonOutput {
        estimator: estimate.estimator.name(),
        estimate: estimate.value,
        std_error: estimate.std_error,
        ci95: estimate.ci95,
        n_trajectories: estimate.n_trajectories,
    };
    Ok(serde_json::to_string(&output)?)
}

/// Runs `bps estimate`.
pub fn run(args: &Args) -> Result<()> {
    let estimator = Estimator::from(args.estimator);
    check_gamma(args.gamma)?;
    let data = LoggedData::load(&args.data)?;
    let estimate = estimate(&data, estimator, args.gamma)?;
    if args.json {
        crate::outln!("{}", to_json(&estimate)?)?;
    } else {
        let n = estimate.n_trajectories;
        crate::outln!(
            "{} estimate over {n} {}: {}",
            estimator.name().to_uppercase(),
            if n == 1 { "trajectory" } else { "trajectories" },
            crate::output::six(estimate.value)
        )?;
        match (estimate.std_error, estimate.ci95) {
            (Some(se), Some([lo, hi])) => {
                use crate::output::six;
                crate::outln!(
                    "standard error {}, 95% interval [{}, {}]",
                    six(se),
                    six(lo),
                    six(hi)
                )?
            }
            _ if !estimator.is_unbiased() => {
                crate::outln!("(self-normalised: biased, so no standard error is given)")?
            }
            _ => crate::outln!("(one trajectory: no standard error)")?,
        }
    }
    Ok(())
}
