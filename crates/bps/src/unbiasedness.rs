//! The unbiasedness check of SPEC §7.5 (the paper's Appendix B): over many independent trials,
//! the mean of the running estimate at every iteration should agree with ρ(πe).

use ope_core::stats::{Summary, two_sided_t_p_value};
use serde::{Deserialize, Serialize};

use crate::executor::RunReport;
use crate::{Error, Result};

/// The test at one iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationTest {
    /// The iteration.
    pub iteration: usize,
    /// Counted trajectories per trial by then.
    pub n_trajectories: usize,
    /// The mean over trials of the running estimate.
    pub mean_estimate: f64,
    /// Its standard error over trials, combined with the truth's: √(s²/M + se_truth²).
    pub std_error: f64,
    /// t = (mean − truth) / std_error.
    pub statistic: f64,
    /// The degrees of freedom of t: M − 1 for an exact truth; with a Monte Carlo truth, the
    /// Welch–Satterthwaite value (s²/M + se²)² / ((s²/M)²/(M − 1)), the truth's own degrees of
    /// freedom being effectively infinite.
    pub degrees_of_freedom: f64,
    /// The two-sided p-value of t under Student's t with those degrees of freedom (with M in
    /// the tens a normal approximation would reject too often).
    pub p_value: f64,
}

/// The result of the check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnbiasednessCheck {
    /// The truth tested against.
    pub truth: f64,
    /// Its standard error (0 for an exact value).
    pub truth_std_error: f64,
    /// The number of trials M.
    pub n_trials: usize,
    /// The family-wise confidence level asked for, e.g. 0.99.
    pub confidence_level: f64,
    /// One test per iteration that every trial completed.
    pub iterations: Vec<IterationTest>,
    /// The smallest p-value.
    pub min_p_value: f64,
    /// Whether every iteration passes at the Bonferroni-corrected level
    /// (p > (1 − confidence_level) / number of iterations).
    pub passed: bool,
}

/// Tests, at every iteration all `reports` reached, whether the mean running estimate over the
/// trials equals `truth`, with a family-wise confidence level `confidence_level` over the
/// iterations (Bonferroni). The trials must be independent (distinct seeds).
///
/// # Errors
/// Fewer than two reports, or a confidence level outside (0, 1).
pub fn check_unbiasedness(
    reports: &[RunReport],
    truth: f64,
    truth_std_error: f64,
    confidence_level: f64,
) -> Result<UnbiasednessCheck> {
    let estimates: Vec<Vec<f64>> = reports
        .iter()
        .map(|r| r.records.iter().map(|rec| rec.estimate).collect())
        .collect();
    let n_trajectories: Vec<usize> = reports
        .first()
        .map(|r| r.records.iter().map(|rec| rec.n_trajectories).collect())
        .unwrap_or_default();
    check_estimates(
        &estimates,
        &n_trajectories,
        truth,
        truth_std_error,
        confidence_level,
    )
}

/// [`check_unbiasedness`] on the running estimates alone: `estimates[trial][iteration]`, with
/// `n_trajectories[iteration]` counted trajectories per trial at each iteration. Iterations
/// beyond the shortest trial are not tested.
///
/// # Errors
/// Fewer than two trials, or a confidence level outside (0, 1).
pub fn check_estimates(
    estimates: &[Vec<f64>],
    n_trajectories: &[usize],
    truth: f64,
    truth_std_error: f64,
    confidence_level: f64,
) -> Result<UnbiasednessCheck> {
    if estimates.len() < 2 {
        return Err(too_few_trials(estimates.len()));
    }
    if !(confidence_level > 0.0 && confidence_level < 1.0) {
        return Err(Error::InvalidConfig {
            name: "confidence_level",
            reason: format!("must lie strictly between 0 and 1, got {confidence_level}"),
        });
    }
    let n_iterations = estimates
        .iter()
        .map(Vec::len)
        .min()
        .unwrap_or(0)
        .min(n_trajectories.len());
    let m = estimates.len() as f64;
    let mut iterations = Vec::with_capacity(n_iterations);
    let mut column = Vec::with_capacity(estimates.len());
    for i in 0..n_iterations {
        column.clear();
        column.extend(estimates.iter().map(|e| e[i]));
        let (mean, variance) = match Summary::of(&column) {
            Some(Summary {
                mean,
                sample_variance: Some(variance),
                ..
            }) => (mean, variance),
            _ => return Err(too_few_trials(column.len())),
        };
        let (sampling, truth_variance) = (variance / m, truth_std_error * truth_std_error);
        let std_error = (sampling + truth_variance).sqrt();
        let statistic = if std_error > 0.0 {
            (mean - truth) / std_error
        } else if mean == truth {
            0.0
        } else {
            f64::INFINITY
        };
        let degrees_of_freedom = if sampling > 0.0 {
            (sampling + truth_variance).powi(2) / (sampling * sampling / (m - 1.0))
        } else {
            f64::INFINITY
        };
        iterations.push(IterationTest {
            iteration: i,
            n_trajectories: n_trajectories[i],
            mean_estimate: mean,
            std_error,
            statistic,
            degrees_of_freedom,
            p_value: two_sided_t_p_value(statistic, degrees_of_freedom),
        });
    }
    let min_p_value = iterations.iter().map(|t| t.p_value).fold(1.0, f64::min);
    let threshold = (1.0 - confidence_level) / n_iterations.max(1) as f64;
    Ok(UnbiasednessCheck {
        truth,
        truth_std_error,
        n_trials: estimates.len(),
        confidence_level,
        passed: iterations.iter().all(|t| t.p_value > threshold),
        min_p_value,
        iterations,
    })
}

fn too_few_trials(n_trials: usize) -> Error {
    Error::InvalidConfig {
        name: "trials",
        reason: format!("need at least two trials, got {n_trials}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_estimate_off_the_truth_by_two_standard_errors_has_a_small_p_value() {
        // Trials 1, 2, 3 against the truth 0: mean 2, s² = 1, standard error 1/√3, t = 2√3
        // with 2 degrees of freedom: P(|T| ≥ t) = 1 − t/√(t² + 2) = 1 − √(12/14) = 0.074180.
        let estimates = vec![vec![1.0], vec![2.0], vec![3.0]];
        let check = check_estimates(&estimates, &[10], 0.0, 0.0, 0.95).unwrap();
        let test = &check.iterations[0];
        assert!((test.mean_estimate - 2.0).abs() < 1e-15);
        assert!((test.std_error - (1.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert!((test.degrees_of_freedom - 2.0).abs() < 1e-12);
        assert!((test.p_value - (1.0 - (12.0f64 / 14.0).sqrt())).abs() < 1e-9);
        assert!(check.passed, "0.074 > 0.05");
        assert!(check_estimates(&estimates[..1], &[10], 0.0, 0.0, 0.95).is_err());
    }
}
