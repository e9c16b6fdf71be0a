//! Summary statistics and the normal and Student-t distributions, written once for every crate.
//!
//! Two ways to compute a sample variance are offered because results depend on both:
//! [`Summary`] makes two passes over a slice (the mean, then Σ(x − mean)²), and
//! [`RunningMoments`] makes one pass (Welford's update) and merges disjoint parts exactly as
//! Chan, Golub and LeVeque do, for data that arrives one value at a time or in parallel chunks.
//! The two agree to rounding, not to the bit.
//!
//! Quantiles and p-values come from `statrs`.

use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

use crate::{Error, Result};

/// The 0.975 quantile of the standard normal distribution, for two-sided 95% intervals:
/// [`normal_quantile`]`(0.975)` to the last digit.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// The sample mean and sample variance of a slice, computed in two passes.
///
/// ```
/// use ope_core::stats::Summary;
/// let summary = Summary::of(&[1.0, 2.0, 6.0]).unwrap();
/// assert_eq!(summary.mean, 3.0);
/// assert_eq!(summary.sample_variance, Some(7.0)); // (4 + 1 + 9) / 2
/// assert_eq!(summary.std_error(), Some((7.0f64 / 3.0).sqrt()));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// The number of values n.
    pub count: usize,
    /// (1/n) Σ x_i.
    pub mean: f64,
    /// s² = Σ (x_i − mean)² / (n − 1); `None` for fewer than two values.
    pub sample_variance: Option<f64>,
}

impl Summary {
    /// The summary of `values`; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let sample_variance = (values.len() >= 2).then(|| {
            let sum_sq: f64 = values.iter().map(|v| (v - mean) * (v - mean)).sum();
            sum_sq / (n - 1.0)
        });
        Some(Self {
            count: values.len(),
            mean,
            sample_variance,
        })
    }

    /// The standard error of the mean, √(s² / n); `None` for fewer than two values.
    pub fn std_error(&self) -> Option<f64> {
        self.sample_variance
            .map(|variance| (variance / self.count as f64).sqrt())
    }
}

/// (1/n) Σ x_i; `None` for an empty slice.
pub fn mean(values: &[f64]) -> Option<f64> {
    Summary::of(values).map(|s| s.mean)
}

/// The unbiased sample variance Σ (x_i − mean)² / (n − 1) (two passes); `None` for fewer than
/// two values.
pub fn sample_variance(values: &[f64]) -> Option<f64> {
    Summary::of(values).and_then(|s| s.sample_variance)
}

/// The standard error of the mean √(s² / n); `None` for fewer than two values.
pub fn std_error(values: &[f64]) -> Option<f64> {
    Summary::of(values).and_then(|s| s.std_error())
}

/// A running count, mean and sum of squared deviations (Welford's one-pass update), for values
/// that arrive one at a time; two sets of moments merge exactly as one
/// (Chan, Golub and LeVeque's pairwise formula), so parallel chunks merged in a fixed order give
/// the same bits whatever thread ran which chunk.
///
/// ```
/// use ope_core::stats::RunningMoments;
/// let mut left = RunningMoments::new();
/// let mut right = RunningMoments::new();
/// [1.0, 2.0].into_iter().for_each(|x| left.push(x));
/// right.push(6.0);
/// let all = left.merge(right);
/// assert_eq!(all.count(), 3);
/// assert_eq!(all.mean(), 3.0);
/// assert_eq!(all.sample_variance(), Some(7.0));
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunningMoments {
    count: u64,
    mean: f64,
    sum_squared_deviations: f64,
}

impl RunningMoments {
    /// No values yet.
    pub const fn new() -> Self {
        Self {
            count: 0,
            mean: 0.0,
            sum_squared_deviations: 0.0,
        }
    }

    /// Adds one value (Welford's update).
    pub fn push(&mut self, value: f64) {
        self.count += 1;
        let delta = value - self.mean;
        self.mean += delta / self.count as f64;
        self.sum_squared_deviations += delta * (value - self.mean);
    }

    /// The moments of the union of two disjoint sets of values.
    pub fn merge(self, other: Self) -> Self {
        if other.count == 0 {
            return self;
        }
        if self.count == 0 {
            return other;
        }
        let (n_self, n_other) = (self.count as f64, other.count as f64);
        let count = n_self + n_other;
        let delta = other.mean - self.mean;
        Self {
            count: self.count + other.count,
            mean: self.mean + delta * n_other / count,
            sum_squared_deviations: self.sum_squared_deviations
                + other.sum_squared_deviations
                + delta * delta * n_self * n_other / count,
        }
    }

    /// The number of values.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The mean (0 before the first value).
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Σ (x_i − mean)² / (n − 1); `None` for fewer than two values.
    pub fn sample_variance(&self) -> Option<f64> {
        (self.count >= 2).then(|| self.sum_squared_deviations / (self.count - 1) as f64)
    }

    /// √(s² / n); `None` for fewer than two values.
    pub fn std_error(&self) -> Option<f64> {
        self.sample_variance()
            .map(|variance| (variance / self.count as f64).sqrt())
    }
}

/// A number for a message: six significant digits without trailing zeros between 10⁻⁴ and
/// 10⁶ (`93.875`, `0.0125`), four in scientific notation outside (`1.000e300`), so that no
/// value prints as hundreds of digits.
///
/// ```
/// use ope_core::stats::compact;
/// assert_eq!(compact(93.875_201), "93.8752");
/// assert_eq!(compact(1e300), "1.000e300");
/// assert_eq!(compact(-2.5e-7), "-2.500e-7");
/// assert_eq!(compact(8000.0), "8000");
/// assert_eq!(compact(0.0), "0");
/// ```
pub fn compact(x: f64) -> String {
    if !x.is_finite() || x == 0.0 {
        return x.to_string();
    }
    let magnitude = x.abs();
    if !(1e-4..1e6).contains(&magnitude) {
        return format!("{x:.3e}");
    }
    let decimals = (5 - magnitude.log10().floor() as i32).clamp(0, 9) as usize;
    let text = format!("{x:.decimals$}");
    if text.contains('.') {
        text.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        text
    }
}

/// The Wilson score interval at `level` for a proportion of `successes` in `trials`: the
/// values p for which |successes − trials·p| ≤ z √(trials·p(1 − p)), z the normal quantile at
/// (1 + level)/2. Unlike p̂ ± z √(p̂(1 − p̂)/n) it stays inside [0, 1] and does not collapse to
/// a point at p̂ = 0 or 1, which matters for a coverage near 1.
///
/// ```
/// use ope_core::stats::wilson_interval;
/// // 19 of 20 at 95%: centre (19 + z²/2)/(20 + z²) and half-width
/// // z √(19·1/20 + z²/4)/(20 + z²) with z = 1.959964: [0.7639, 0.9911].
/// let [lo, hi] = wilson_interval(19, 20, 0.95)?;
/// assert!((lo - 0.7639).abs() < 1e-4 && (hi - 0.9911).abs() < 1e-4);
/// assert_eq!(wilson_interval(0, 10, 0.95)?[0], 0.0);
/// # Ok::<(), ope_core::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidParameter`] for no trials, more successes than trials, or a level outside
/// (0, 1).
pub fn wilson_interval(successes: usize, trials: usize, level: f64) -> Result<[f64; 2]> {
    if trials == 0 || successes > trials {
        return Err(Error::InvalidParameter {
            name: "trials",
            reason: format!(
                "need 0 ≤ successes ≤ trials and trials > 0, got {successes} of {trials}"
            ),
        });
    }
    let z = normal_quantile(0.5 + level / 2.0)?;
    let (n, p) = (trials as f64, successes as f64 / trials as f64);
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    // At p̂ = 0 (1) the lower (upper) end is exactly 0 (1); rounding would leave 1e-17.
    let lower = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let upper = if successes == trials {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    Ok([lower, upper])
}

/// P(X ≤ `successes`) for X ~ Binomial(`trials`, `p`): the exact one-sided test of a coverage.
/// A coverage of k in n trials is significantly below a nominal level p at 2.5% (the lower side
/// of a two-sided 5% test) when `binomial_cdf(k, n, p) < 0.025`; unlike the Wilson interval's
/// upper end this never flags more often than its level says (17 of 20 at 0.95 has
/// P = 0.0755, not significant, although its Wilson interval ends at 0.948).
///
/// Summed in log space from the pmf's recurrence, so n in the millions does not underflow.
///
/// ```
/// use ope_core::stats::binomial_cdf;
/// // P(X ≤ 3) for X ~ Binomial(10, 1/2) = (1 + 10 + 45 + 120) / 1024 = 0.171875.
/// assert!((binomial_cdf(3, 10, 0.5)? - 0.171875).abs() < 1e-14);
/// # Ok::<(), ope_core::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidParameter`] for more successes than trials or `p` outside [0, 1].
pub fn binomial_cdf(successes: usize, trials: usize, p: f64) -> Result<f64> {
    if successes > trials || !(0.0..=1.0).contains(&p) {
        return Err(Error::InvalidParameter {
            name: "binomial_cdf",
            reason: format!(
                "need 0 ≤ successes ≤ trials and p in [0, 1], got {successes} of {trials} at p = {p}"
            ),
        });
    }
    if successes == trials || p == 0.0 {
        return Ok(1.0);
    }
    if p == 1.0 {
        return Ok(0.0);
    }
    // ln pmf(i + 1) = ln pmf(i) + ln((n − i)/(i + 1)) + ln(p/(1 − p)), from ln pmf(0) = n ln(1 − p).
    let n = trials as f64;
    let log_odds = p.ln() - (-p).ln_1p();
    let mut log_pmf = n * (-p).ln_1p();
    let mut log_terms = Vec::with_capacity(successes + 1);
    for i in 0..=successes {
        log_terms.push(log_pmf);
        let i = i as f64;
        log_pmf += ((n - i) / (i + 1.0)).ln() + log_odds;
    }
    let largest = log_terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let sum: f64 = log_terms.iter().map(|t| (t - largest).exp()).sum();
    Ok((largest + sum.ln()).exp().min(1.0))
}

/// The Pareto k̂ of importance weights given by their logarithms: the shape of a generalized
/// Pareto distribution fitted to the largest weights, as in Pareto smoothed importance sampling
/// (Vehtari, Simpson, Gelman, Yao and Gabry, *Pareto Smoothed Importance Sampling*, JMLR 2024).
///
/// k̂ estimates how heavy the right tail of the weights is: weights with a tail like x^(−1/k)
/// have finite moments of order below 1/k. **Thresholds** (Vehtari et al.): k̂ ≤ 0.5, the
/// weights have a finite variance and the central limit theorem behind a normal or bootstrap
/// interval applies; 0.5 < k̂ ≤ 0.7, the variance is likely infinite, so plain importance
/// sampling converges slowly and its interval can be far too narrow; k̂ > 0.7 (more precisely
/// above min(1 − 1/log₁₀ S, 0.7) for S weights), estimates are unreliable.
///
/// The procedure is the paper's: the M = ⌈min(S/5, 3√S)⌉ largest weights, their excesses over
/// the (M + 1)-th largest, and the shape fitted by the method of Zhang and Stephens
/// (*Technometrics* 2009) with its weakly informative prior, k̂ ← (M k̂ + 10 · 0.5)/(M + 10),
/// as the R package loo does. `None` when there are fewer than 25 weights (M < 5) or the
/// largest M + 1 weights are all equal (no tail to fit; on-policy data, whose weights are all 1).
///
/// ```
/// use ope_core::stats::pareto_k_hat;
/// // Weights u^(−0.8) for u evenly spread in (0, 1): a Pareto tail with k = 0.8.
/// let n = 10_000;
/// let log_weights: Vec<f64> = (0..n).map(|i| -0.8 * ((i as f64 + 0.5) / n as f64).ln()).collect();
/// let k = pareto_k_hat(&log_weights).unwrap();
/// assert!((k - 0.8).abs() < 0.05, "{k}");
/// assert_eq!(pareto_k_hat(&[0.0; 100]), None);
/// ```
pub fn pareto_k_hat(log_weights: &[f64]) -> Option<f64> {
    let s = log_weights.len() as f64;
    let tail = (0.2 * s).min(3.0 * s.sqrt()).ceil() as usize;
    if tail < 5 || tail >= log_weights.len() {
        return None;
    }
    let mut sorted: Vec<f64> = log_weights.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let largest = sorted[0];
    if !largest.is_finite() {
        return None;
    }
    let cutoff = libm::exp(sorted[tail] - largest);
    // The M largest weights' excesses over the cutoff, smallest first; the largest is divided
    // out so that no weight overflows.
    let excesses: Vec<f64> = sorted[..tail]
        .iter()
        .rev()
        .map(|&l| (libm::exp(l - largest) - cutoff).max(0.0))
        .collect();
    if excesses[tail - 1] <= 0.0 {
        return None;
    }
    let k = generalized_pareto_shape(&excesses);
    let n = tail as f64;
    k.is_finite().then(|| (n * k + 10.0 * 0.5) / (n + 10.0))
}

/// The shape k of a generalized Pareto distribution fitted to nonnegative `x`, sorted
/// ascending with a positive largest value, by Zhang and Stephens' posterior mean of
/// θ = −k/σ over a grid of m = 30 + ⌊√n⌋ points with their prior of scale 3, then
/// k = mean(ln(1 − θ̂ x_i)).
fn generalized_pareto_shape(x: &[f64]) -> f64 {
    let n = x.len();
    let prior = 3.0;
    let m = 30 + (n as f64).sqrt().floor() as usize;
    // The first quartile, x_(⌊n/4 + 1/2⌋); ties at the cutoff can make it 0, and the smallest
    // positive excess then takes its place as the grid's scale.
    let quartile = x[((n as f64) / 4.0 + 0.5).floor() as usize - 1];
    let scale = if quartile > 0.0 {
        quartile
    } else {
        x.iter()
            .copied()
            .find(|&v| v > 0.0)
            .expect("the largest is positive")
    };
    let largest = x[n - 1];
    let thetas: Vec<f64> = (1..=m)
        .map(|j| 1.0 / largest + (1.0 - (m as f64 / (j as f64 - 0.5)).sqrt()) / (prior * scale))
        .collect();
    // The profile log-likelihood n (ln(a/k) − k − 1) with a = −θ, k = mean(ln(1 + a x)).
    let log_likelihood: Vec<f64> = thetas
        .iter()
        .map(|&theta| {
            let a = -theta;
            let k = x.iter().map(|&v| libm::log1p(a * v)).sum::<f64>() / n as f64;
            n as f64 * (libm::log(a / k) - k - 1.0)
        })
        .collect();
    let top = log_likelihood
        .iter()
        .copied()
        .filter(|l| l.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    let (mut total, mut weighted) = (0.0, 0.0);
    for (&theta, &l) in thetas.iter().zip(&log_likelihood) {
        if l.is_finite() {
            let w = libm::exp(l - top);
            total += w;
            weighted += w * theta;
        }
    }
    let theta = weighted / total;
    x.iter().map(|&v| libm::log1p(-theta * v)).sum::<f64>() / n as f64
}

fn check_probability(p: f64) -> Result<()> {
    if p > 0.0 && p < 1.0 {
        Ok(())
    } else {
        Err(Error::InvalidParameter {
            name: "probability",
            reason: format!("a quantile needs a probability strictly between 0 and 1, got {p}"),
        })
    }
}

/// The p-quantile of the standard normal distribution, Φ⁻¹(p).
///
/// ```
/// use ope_core::stats::{Z_95, normal_quantile};
/// assert!((normal_quantile(0.975)? - Z_95).abs() < 1e-12);
/// # Ok::<(), ope_core::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidParameter`] unless 0 < p < 1.
pub fn normal_quantile(p: f64) -> Result<f64> {
    check_probability(p)?;
    Ok(standard_normal().inverse_cdf(p))
}

/// The p-quantile of Student's t distribution with `degrees_of_freedom` ν (the normal's when ν
/// is infinite): the multiplier of a standard error in a t interval, for example
/// `student_t_quantile(0.975, 9.0)` = 2.262… for 10 values.
///
/// ```
/// use ope_core::stats::student_t_quantile;
/// // Standard tables: t(0.975; 9) = 2.262157.
/// assert!((student_t_quantile(0.975, 9.0)? - 2.262_157).abs() < 1e-6);
/// # Ok::<(), ope_core::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidParameter`] unless 0 < p < 1 and ν > 0.
pub fn student_t_quantile(p: f64, degrees_of_freedom: f64) -> Result<f64> {
    check_probability(p)?;
    if degrees_of_freedom.is_infinite() && degrees_of_freedom > 0.0 {
        return normal_quantile(p);
    }
    Ok(students_t(degrees_of_freedom)?.inverse_cdf(p))
}

/// P(|Z| ≥ |z|) for a standard normal Z; NaN for a NaN z.
pub fn two_sided_normal_p_value(z: f64) -> f64 {
    if z.is_nan() {
        return f64::NAN;
    }
    2.0 * standard_normal().cdf(-z.abs())
}

/// P(|T| ≥ |t|) for Student's t with `degrees_of_freedom` (the normal when infinite); NaN when
/// either is NaN or ν ≤ 0.
pub fn two_sided_t_p_value(t: f64, degrees_of_freedom: f64) -> f64 {
    if t.is_nan() || degrees_of_freedom.is_nan() || degrees_of_freedom <= 0.0 {
        return f64::NAN;
    }
    if t.is_infinite() {
        return 0.0;
    }
    if degrees_of_freedom.is_infinite() {
        return two_sided_normal_p_value(t);
    }
    match students_t(degrees_of_freedom) {
        Ok(distribution) => 2.0 * distribution.cdf(-t.abs()),
        Err(_) => f64::NAN,
    }
}

fn standard_normal() -> Normal {
    Normal::standard()
}

fn students_t(degrees_of_freedom: f64) -> Result<StudentsT> {
    StudentsT::new(0.0, 1.0, degrees_of_freedom).map_err(|error| Error::InvalidParameter {
        name: "degrees_of_freedom",
        reason: format!("must be positive, got {degrees_of_freedom} ({error})"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_binomial_cdf_matches_exact_rational_sums() {
        // Σ_{i ≤ k} C(n, i) pⁱ (1 − p)ⁿ⁻ⁱ in exact rationals (Python's fractions), rounded.
        for (k, n, p, exact) in [
            (17, 20, 0.95, 0.07548367378849634),
            (16, 20, 0.95, 0.01590152601976356),
            (276, 300, 0.95, 0.0168440744170063),
            (277, 300, 0.95, 0.029182858472293068),
            (278, 300, 0.95, 0.04857871686135896),
        ] {
            let cdf = binomial_cdf(k, n, p).unwrap();
            assert!(
                (cdf / exact - 1.0).abs() < 1e-10,
                "{k}/{n}: {cdf} vs {exact}"
            );
        }
        assert_eq!(binomial_cdf(20, 20, 0.95).unwrap(), 1.0);
        assert_eq!(binomial_cdf(0, 20, 1.0).unwrap(), 0.0);
        assert_eq!(binomial_cdf(0, 20, 0.0).unwrap(), 1.0);
        // 0.95^{10^6} underflows f64; its log does not.
        let large = binomial_cdf(950_000, 1_000_000, 0.95).unwrap();
        assert!((large - 0.5).abs() < 0.01, "{large}");
        assert!(binomial_cdf(3, 2, 0.5).is_err());
        assert!(binomial_cdf(1, 2, 1.5).is_err());
        assert!(binomial_cdf(1, 2, f64::NAN).is_err());
    }

    #[test]
    fn p_values_and_quantiles_match_tabulated_values() {
        // z = 1.959964 is the two-sided 5% point of the normal.
        assert!((two_sided_normal_p_value(1.959_964) - 0.05).abs() < 1e-6);
        assert!((two_sided_t_p_value(1.959_964, f64::INFINITY) - 0.05).abs() < 1e-6);
        // Student's t: the two-sided 5% points for 4 and 19 degrees of freedom are 2.776445
        // and 2.093024 (standard tables); for 1 degree of freedom P(|T| > 1) = 1/2 exactly
        // (the Cauchy distribution).
        assert!((two_sided_t_p_value(2.776_445, 4.0) - 0.05).abs() < 1e-6);
        assert!((two_sided_t_p_value(2.093_024, 19.0) - 0.05).abs() < 1e-6);
        assert!((two_sided_t_p_value(1.0, 1.0) - 0.5).abs() < 1e-12);
        assert_eq!(two_sided_t_p_value(f64::INFINITY, 5.0), 0.0);
        assert!(two_sided_t_p_value(1.0, 0.0).is_nan());
        assert!((student_t_quantile(0.975, 4.0).unwrap() - 2.776_445).abs() < 1e-6);
        assert!((student_t_quantile(0.025, 19.0).unwrap() + 2.093_024).abs() < 1e-6);
        assert_eq!(
            student_t_quantile(0.975, f64::INFINITY).unwrap(),
            normal_quantile(0.975).unwrap()
        );
        assert!((normal_quantile(0.975).unwrap() - Z_95).abs() < 1e-12);
        for p in [0.0, 1.0, f64::NAN, -0.5] {
            assert!(normal_quantile(p).is_err(), "{p}");
            assert!(student_t_quantile(p, 3.0).is_err(), "{p}");
        }
        assert!(student_t_quantile(0.5, -1.0).is_err());
    }

    #[test]
    fn one_pass_and_two_pass_moments_agree_with_the_hand_computation() {
        // 1, 2, 6, 7: mean 4, Σ(x − 4)² = 9 + 4 + 4 + 9 = 26, s² = 26/3, SE = √(26/12).
        let values = [1.0, 2.0, 6.0, 7.0];
        let summary = Summary::of(&values).unwrap();
        assert_eq!(summary.mean, 4.0);
        assert_eq!(summary.sample_variance, Some(26.0 / 3.0));
        assert_eq!(summary.std_error(), Some((26.0f64 / 3.0 / 4.0).sqrt()));
        let mut first = RunningMoments::new();
        let mut second = RunningMoments::new();
        values[..1].iter().for_each(|&x| first.push(x));
        values[1..].iter().for_each(|&x| second.push(x));
        let merged = first.merge(second);
        assert_eq!(merged.count(), 4);
        assert!((merged.mean() - 4.0).abs() < 1e-15);
        assert!((merged.sample_variance().unwrap() - 26.0 / 3.0).abs() < 1e-14);
        assert_eq!(merged.merge(RunningMoments::new()), merged);
        assert_eq!(RunningMoments::new().merge(merged), merged);
        // Too few values have no variance, and no values no mean.
        assert_eq!(mean(&[]), None);
        assert_eq!(sample_variance(&[3.0]), None);
        assert_eq!(std_error(&[3.0]), None);
        assert_eq!(RunningMoments::new().std_error(), None);
    }
}
