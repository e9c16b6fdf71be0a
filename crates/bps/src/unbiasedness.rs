//! The unbiasedness check of SPEC §7.5 (the paper's Appendix B): over many independent trials,
//! the mean of the running estimate at every iteration should agree with ρ(πe).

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
        return Err(Error::InvalidConfig {
            name: "trials",
            reason: format!("need at least two trials, got {}", estimates.len()),
        });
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
    for i in 0..n_iterations {
        let mean = estimates.iter().map(|e| e[i]).sum::<f64>() / m;
        let variance = estimates.iter().map(|e| (e[i] - mean).powi(2)).sum::<f64>() / (m - 1.0);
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

/// P(|T| ≥ |t|) for Student's t with `degrees_of_freedom` (the normal when infinite).
pub fn two_sided_t_p_value(t: f64, degrees_of_freedom: f64) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    if t.is_nan() || degrees_of_freedom.is_nan() {
        return f64::NAN;
    }
    if t.is_infinite() {
        return 0.0;
    }
    match StudentsT::new(0.0, 1.0, degrees_of_freedom) {
        Ok(distribution) if degrees_of_freedom.is_finite() => 2.0 * distribution.cdf(-t.abs()),
        _ => two_sided_p_value(t),
    }
}

/// P(|Z| ≥ |z|) for a standard normal Z: erfc(|z|/√2).
pub fn two_sided_p_value(z: f64) -> f64 {
    if z.is_nan() {
        return f64::NAN;
    }
    erfc(z.abs() / std::f64::consts::SQRT_2)
}

/// The complementary error function, by the Chebyshev fit of Numerical Recipes (`erfcc`):
/// relative error below 1.2e-7 everywhere, ample for p-values.
pub fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let value = t * poly.exp();
    if x >= 0.0 { value } else { 2.0 - value }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erfc_matches_tabulated_values() {
        // Abramowitz & Stegun, Table 7.1: erfc(0.5) = 0.4795001222, erfc(1) = 0.1572992071,
        // erfc(2) = 0.004677734981.
        for (x, expected) in [
            (0.0, 1.0),
            (0.5, 0.479_500_122_2),
            (1.0, 0.157_299_207_1),
            (2.0, 0.004_677_734_981),
        ] {
            assert!((erfc(x) - expected).abs() <= 1.2e-7 * expected, "erfc({x})");
            assert!((erfc(-x) - (2.0 - expected)).abs() < 1e-6);
        }
        // z = 1.959964 is the two-sided 5% point.
        assert!((two_sided_p_value(1.959_964) - 0.05).abs() < 1e-6);
        // Student's t: the two-sided 5% points for 4 and 19 degrees of freedom are 2.776445
        // and 2.093024 (standard tables); for 1 degree of freedom P(|T| > 1) = 1/2 exactly
        // (the Cauchy distribution).
        assert!((two_sided_t_p_value(2.776_445, 4.0) - 0.05).abs() < 1e-6);
        assert!((two_sided_t_p_value(2.093_024, 19.0) - 0.05).abs() < 1e-6);
        assert!((two_sided_t_p_value(1.0, 1.0) - 0.5).abs() < 1e-12);
        assert_eq!(two_sided_t_p_value(f64::INFINITY, 5.0), 0.0);
    }
}
