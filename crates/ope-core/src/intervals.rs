//! Confidence intervals and one-sided lower bounds for ρ(πe) from the per-trajectory values
//! of an unbiased estimator, valid for the adaptive data of behavior policy search.
//!
//! An unbiased estimator's estimate is the mean m of its per-trajectory values X_1 … X_N. In
//! behavior policy search the values come in batches: batch j is collected by a behavior
//! policy chosen from the batches before it, so given the past its values are independent with
//! conditional mean ρ. The centred values X_i − ρ, taken in collection order, are then a
//! martingale difference sequence: the terms are not independent, but every method here is
//! valid for such data (the normal and t intervals by the martingale central limit theorem, the
//! bootstrap because it resamples within each batch, the bounded methods because their
//! capital processes are martingales).
//!
//! | method | two-sided interval at level 1 − α | needs | holds |
//! |---|---|---|---|
//! | `normal` | m ± z_{1−α/2} · se | — | as N → ∞ (CLT) |
//! | `t` | m ± t_{1−α/2, N−1} · se | — | as N → ∞; exact for normal data |
//! | `bootstrap` | [m − q*_{1−α/2} · se_b, m − q*_{α/2} · se_b] | a seed | as N → ∞, and to second order for skewed values |
//! | `bernstein` | predictable plug-in empirical Bernstein | bounds [a, b] | for every N |
//! | `betting` | hedged betting capital, tuned for N | bounds [a, b] | for every N |
//! | `betting-cs` | hedged betting capital, anytime-valid | bounds [a, b] | at every N at once |
//!
//! with se = s/√N (s² the sample variance of all values about m), se_b² = (1/N²) Σ_j k_j s_j²
//! (s_j² the sample variance within batch j of k_j values), and q* the quantiles of the
//! studentized bootstrap statistic. A one-sided **lower bound** at level 1 − δ is each method's
//! lower end with α/2 replaced by δ, as in high-confidence off-policy evaluation (Thomas,
//! Theocharous and Ghavamzadeh, AAAI 2015): ρ ≥ the bound with probability at least 1 − δ.
//!
//! The bounded methods need a lower and an upper bound on every value, known before the data
//! is seen: for Monte Carlo the range of the returns (for a gridworld, the smallest and the
//! largest return any path can have). Importance-weighted values have no such bound when the
//! weights are unbounded, as they are for a softmax behavior policy; these methods then do not
//! apply.
//!
//! ```
//! use ope_core::intervals::{BatchedValues, ConfidenceBounds, IntervalMethod, IntervalOptions};
//!
//! let values = BatchedValues::single_batch(vec![1.0, 2.0, 6.0, 7.0]);
//! let bounds = ConfidenceBounds::new(&values, IntervalMethod::T, &IntervalOptions::default())?;
//! let [lo, hi] = bounds.interval(0.95)?;
//! // m = 4, s² = 26/3, se = √(26/12), t(0.975; 3) = 3.182446.
//! let half = 3.182_446 * (26.0f64 / 12.0).sqrt();
//! assert!((lo - (4.0 - half)).abs() < 1e-5 && (hi - (4.0 + half)).abs() < 1e-5);
//! assert!(bounds.lower_bound(0.95)? > lo);
//! # Ok::<(), ope_core::Error>(())
//! ```

use std::cell::OnceCell;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::stats::{Summary, normal_quantile, student_t_quantile};
use crate::{Error, Result};

/// Per-trajectory values grouped by the batch that collected them, in collection order.
///
/// ```
/// use ope_core::intervals::BatchedValues;
/// let mut values = BatchedValues::new();
/// values.push_batch(&[1.0, 2.0]);
/// values.push_batch(&[3.0]);
/// assert_eq!(values.len(), 3);
/// assert_eq!(values.batches().collect::<Vec<_>>(), vec![&[1.0, 2.0][..], &[3.0][..]]);
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BatchedValues {
    values: Vec<f64>,
    /// `ends[j]` is one past the last value of batch j.
    ends: Vec<usize>,
}

impl BatchedValues {
    /// No values.
    pub fn new() -> Self {
        Self::default()
    }

    /// Independent values of one batch (logged data, one on-policy sample).
    pub fn single_batch(values: Vec<f64>) -> Self {
        let ends = if values.is_empty() {
            Vec::new()
        } else {
            vec![values.len()]
        };
        Self { values, ends }
    }

    /// Appends the values of the next batch (nothing for an empty one).
    pub fn push_batch(&mut self, batch: &[f64]) {
        if batch.is_empty() {
            return;
        }
        self.values.extend_from_slice(batch);
        self.ends.push(self.values.len());
    }

    /// N, the number of values.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// The number of batches.
    pub fn n_batches(&self) -> usize {
        self.ends.len()
    }

    /// Every value, in collection order.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    /// The batches in order.
    pub fn batches(&self) -> impl ExactSizeIterator<Item = &[f64]> + '_ {
        self.ends.iter().enumerate().map(|(j, &end)| {
            let start = if j == 0 { 0 } else { self.ends[j - 1] };
            &self.values[start..end]
        })
    }
}

/// How an interval is computed; see the [module documentation](self) for the formulas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntervalMethod {
    /// m ± z · se, the normal approximation.
    Normal,
    /// m ± t_{N−1} · se, Student's t with N − 1 degrees of freedom.
    T,
    /// The studentized bootstrap (bootstrap-t) resampling within each batch.
    Bootstrap,
    /// The predictable plug-in empirical Bernstein interval of Waudby-Smith and Ramdas
    /// (JRSS-B 2024, Theorem 2) for values in known bounds.
    Bernstein,
    /// The hedged betting interval of Waudby-Smith and Ramdas (JRSS-B 2024, Theorem 3) for
    /// values in known bounds, with bets tuned for the number of values at hand.
    Betting,
    /// The same betting capital with bets that do not depend on the final number of values:
    /// a confidence sequence, valid at every number of values simultaneously, so a run may be
    /// stopped whenever its user likes.
    BettingCs,
}

impl IntervalMethod {
    /// Every method, in the order of the table in the module documentation.
    pub const ALL: [IntervalMethod; 6] = [
        IntervalMethod::Normal,
        IntervalMethod::T,
        IntervalMethod::Bootstrap,
        IntervalMethod::Bernstein,
        IntervalMethod::Betting,
        IntervalMethod::BettingCs,
    ];

    /// The default of the command line and the Python module: the method that covered ρ at
    /// its level on every gridworld experiment at the smallest width, among the methods that
    /// apply to every estimator (SPEC §1.7 gives the measurements).
    pub const DEFAULT: IntervalMethod = IntervalMethod::Bootstrap;

    /// The short name (`"normal"`, `"t"`, `"bootstrap"`, `"bernstein"`, `"betting"`,
    /// `"betting-cs"`).
    pub fn name(self) -> &'static str {
        match self {
            IntervalMethod::Normal => "normal",
            IntervalMethod::T => "t",
            IntervalMethod::Bootstrap => "bootstrap",
            IntervalMethod::Bernstein => "bernstein",
            IntervalMethod::Betting => "betting",
            IntervalMethod::BettingCs => "betting-cs",
        }
    }

    /// The method with this short name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Whether the method needs a known lower and upper bound on every value
    /// ([`IntervalOptions::bounds`]).
    pub fn needs_bounds(self) -> bool {
        matches!(
            self,
            IntervalMethod::Bernstein | IntervalMethod::Betting | IntervalMethod::BettingCs
        )
    }
}

impl std::fmt::Display for IntervalMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What some methods need besides the values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IntervalOptions {
    /// [a, b] with a ≤ every value ≤ b, known before the data was seen: needed by the bounded
    /// methods ([`IntervalMethod::needs_bounds`]), ignored by the others.
    pub bounds: Option<[f64; 2]>,
    /// B, the bootstrap's resamples (default 2000).
    pub bootstrap_resamples: usize,
    /// The bootstrap's seed: resample b draws from `rng_for(seed, &[b])`, so the interval is
    /// the same for any number of threads.
    pub seed: u64,
}

/// The bootstrap's resamples unless configured otherwise: enough for the 2.5% and 97.5%
/// quantiles of the studentized statistic to move by well under its standard error.
pub const DEFAULT_BOOTSTRAP_RESAMPLES: usize = 2000;

impl Default for IntervalOptions {
    fn default() -> Self {
        Self {
            bounds: None,
            bootstrap_resamples: DEFAULT_BOOTSTRAP_RESAMPLES,
            seed: 0,
        }
    }
}

/// Which end of an interval.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    Lower,
    Upper,
}

/// The confidence bounds of the mean of some values by one method: two-sided intervals and
/// one-sided bounds at any level. Checks the values once; the bootstrap's resamples are drawn
/// once, at the first bound asked for, and shared by every level.
#[derive(Debug)]
pub struct ConfidenceBounds<'a> {
    values: &'a BatchedValues,
    method: IntervalMethod,
    options: IntervalOptions,
    mean: f64,
    /// s/√N over all values about their mean.
    std_error: f64,
    /// The sorted studentized bootstrap statistics, drawn on first use.
    bootstrap: OnceCell<Vec<f64>>,
}

impl<'a> ConfidenceBounds<'a> {
    /// The bounds of `values` by `method`.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] for fewer than two values, a value that is not finite, a
    /// bounded method without [`IntervalOptions::bounds`], bounds that are not finite with
    /// a < b, a value outside them (named with its index), or fewer than 100 bootstrap
    /// resamples.
    pub fn new(
        values: &'a BatchedValues,
        method: IntervalMethod,
        options: &IntervalOptions,
    ) -> Result<Self> {
        let invalid = |name, reason: String| Err(Error::InvalidParameter { name, reason });
        if values.len() < 2 {
            return invalid(
                "values",
                format!("an interval needs at least 2 values, got {}", values.len()),
            );
        }
        if let Some((index, value)) = values
            .values()
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return invalid("values", format!("value {index} is not finite ({value})"));
        }
        if method.needs_bounds() {
            let Some([a, b]) = options.bounds else {
                return invalid(
                    "bounds",
                    format!(
                        "the {method} interval needs a lower and an upper bound on every value"
                    ),
                );
            };
            if !(a.is_finite() && b.is_finite() && a < b) {
                return invalid(
                    "bounds",
                    format!("need finite bounds with lower < upper, got [{a}, {b}]"),
                );
            }
            if let Some((index, value)) = values
                .values()
                .iter()
                .enumerate()
                .find(|(_, v)| !(a..=b).contains(*v))
            {
                return invalid(
                    "bounds",
                    format!("value {index} is {value}, outside the bounds [{a}, {b}]"),
                );
            }
        }
        if method == IntervalMethod::Bootstrap && options.bootstrap_resamples < 100 {
            return invalid(
                "bootstrap_resamples",
                format!(
                    "need at least 100 resamples for the tail quantiles, got {}",
                    options.bootstrap_resamples
                ),
            );
        }
        let summary = Summary::of(values.values()).expect("at least two values");
        Ok(Self {
            values,
            method,
            options: *options,
            mean: summary.mean,
            std_error: summary.std_error().expect("at least two values"),
            bootstrap: OnceCell::new(),
        })
    }

    /// The method.
    pub fn method(&self) -> IntervalMethod {
        self.method
    }

    /// m, the mean of the values: the estimate.
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// The two-sided interval at `level` (for example 0.95): each end is the one-sided bound
    /// at (1 + level)/2.
    ///
    /// The bootstrap's ends are infinite when more than (1 − level)/2 of its resamples have no
    /// spread and moved the mean that way: the values have too few distinct ones (for example
    /// two trajectories) for the bootstrap to bound the interval.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] unless 0 < level < 1.
    pub fn interval(&self, level: f64) -> Result<[f64; 2]> {
        check_level(level)?;
        let delta = (1.0 - level) / 2.0;
        Ok([
            self.bound(Side::Lower, delta)?,
            self.bound(Side::Upper, delta)?,
        ])
    }

    /// The one-sided lower bound at `level`: ρ is at least this with probability `level`.
    ///
    /// # Errors
    /// As [`ConfidenceBounds::interval`].
    pub fn lower_bound(&self, level: f64) -> Result<f64> {
        check_level(level)?;
        self.bound(Side::Lower, 1.0 - level)
    }

    /// The one-sided upper bound at `level`.
    ///
    /// # Errors
    /// As [`ConfidenceBounds::interval`].
    pub fn upper_bound(&self, level: f64) -> Result<f64> {
        check_level(level)?;
        self.bound(Side::Upper, 1.0 - level)
    }

    /// The one-sided bound on `side` that fails with probability at most `delta`.
    fn bound(&self, side: Side, delta: f64) -> Result<f64> {
        let sign = match side {
            Side::Lower => -1.0,
            Side::Upper => 1.0,
        };
        let n = self.values.len() as f64;
        Ok(match self.method {
            IntervalMethod::Normal => {
                self.mean + sign * normal_quantile(1.0 - delta)? * self.std_error
            }
            IntervalMethod::T => {
                self.mean + sign * student_t_quantile(1.0 - delta, n - 1.0)? * self.std_error
            }
            IntervalMethod::Bootstrap => self.bootstrap_bound(side, delta),
            IntervalMethod::Bernstein => self.scaled(side, delta, empirical_bernstein),
            IntervalMethod::Betting => self.scaled(side, delta, |y, side, delta| {
                betting(y, side, delta, Bets::FixedTime)
            }),
            IntervalMethod::BettingCs => self.scaled(side, delta, |y, side, delta| {
                betting(y, side, delta, Bets::Anytime)
            }),
        })
    }

    /// A bound computed on the values rescaled to [0, 1] by the known bounds, mapped back.
    fn scaled(&self, side: Side, delta: f64, bound: impl Fn(&[f64], Side, f64) -> f64) -> f64 {
        let [a, b] = self.options.bounds.expect("checked in new");
        let width = b - a;
        let y: Vec<f64> = self
            .values
            .values()
            .iter()
            .map(|x| ((x - a) / width).clamp(0.0, 1.0))
            .collect();
        a + width * bound(&y, side, delta).clamp(0.0, 1.0)
    }

    /// The bootstrap-t bound: m − q*_{1−δ} · se_b below, m − q*_δ · se_b above.
    fn bootstrap_bound(&self, side: Side, delta: f64) -> f64 {
        let (mean, std_error) = stratified_mean_and_std_error(self.values.batches());
        if std_error == 0.0 {
            // Every batch is constant: no resample varies either.
            return mean;
        }
        let statistics = self.bootstrap_statistics();
        let q = match side {
            Side::Lower => quantile_sorted(statistics, 1.0 - delta),
            Side::Upper => quantile_sorted(statistics, delta),
        };
        mean - q * std_error
    }

    /// The sorted statistics (m* − m)/se*_b of the resamples: ±∞ for one without spread whose
    /// mean moved, 0 for one that did not.
    fn bootstrap_statistics(&self) -> &Vec<f64> {
        if let Some(statistics) = self.bootstrap.get() {
            return statistics;
        }
        let (mean, _) = stratified_mean_and_std_error(self.values.batches());
        // Each batch's values less its mean: a resample's sums of these and of their squares
        // give its mean and variance without cancellation, and without a division per draw.
        let centred: Vec<(f64, Vec<f64>)> = self
            .values
            .batches()
            .map(|batch| {
                let centre = batch.iter().sum::<f64>() / batch.len() as f64;
                (centre, batch.iter().map(|v| v - centre).collect())
            })
            .collect();
        let resamples = self.options.bootstrap_resamples;
        let seed = self.options.seed;
        let n = self.values.len() as f64;
        let mut statistics: Vec<f64> = (0..resamples as u64)
            .into_par_iter()
            .map(|b| {
                let mut rng = crate::seeding::rng_for(seed, &[b]);
                let (mut total, mut variance_sum) = (0.0, 0.0);
                for (centre, deviations) in &centred {
                    let k = deviations.len();
                    let (mut sum, mut sum_sq) = (0.0, 0.0);
                    for _ in 0..k {
                        let d = deviations[crate::seeding::index_below(&mut rng, k)];
                        sum += d;
                        sum_sq += d * d;
                    }
                    let kf = k as f64;
                    total += kf * centre + sum;
                    if k > 1 {
                        // k s*² = k (Σd² − (Σd)²/k)/(k − 1).
                        variance_sum += kf * ((sum_sq - sum * sum / kf) / (kf - 1.0)).max(0.0);
                    }
                }
                let (difference, std_error) = (total / n - mean, variance_sum.sqrt() / n);
                if std_error > 0.0 {
                    difference / std_error
                } else if difference == 0.0 {
                    0.0
                } else {
                    // A resample without spread that moved the mean: its statistic is infinite,
                    // and it is kept, so that values with too few distinct ones give an
                    // unbounded end rather than a falsely narrow one.
                    f64::INFINITY.copysign(difference)
                }
            })
            .collect();
        statistics.sort_by(f64::total_cmp);
        self.bootstrap.get_or_init(|| statistics)
    }
}

fn check_level(level: f64) -> Result<()> {
    if level > 0.0 && level < 1.0 {
        Ok(())
    } else {
        Err(Error::InvalidParameter {
            name: "level",
            reason: format!("must lie strictly between 0 and 1, got {level}"),
        })
    }
}

/// m and se_b = √(Σ_j k_j s_j²)/N: the standard error that matches resampling within batches
/// (a batch of one value contributes no variance).
fn stratified_mean_and_std_error<'b>(batches: impl Iterator<Item = &'b [f64]>) -> (f64, f64) {
    let (mut total, mut variance_sum, mut n) = (0.0, 0.0, 0usize);
    for batch in batches {
        let summary = Summary::of(batch).expect("batches are not empty");
        let k = batch.len() as f64;
        total += k * summary.mean;
        variance_sum += k * summary.sample_variance.unwrap_or(0.0);
        n += batch.len();
    }
    let n = n as f64;
    (total / n, variance_sum.sqrt() / n)
}

/// Linear interpolation between order statistics of a sorted sample; between a finite and an
/// infinite one, the one on the side of the tail (q above or below 1/2).
pub(crate) fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let position = q * (sorted.len() - 1) as f64;
    let lower = position.floor() as usize;
    let upper = position.ceil() as usize;
    let fraction = position - lower as f64;
    let (a, b) = (sorted[lower], sorted[upper]);
    if fraction == 0.0 || a == b {
        a
    } else if a.is_finite() && b.is_finite() {
        a + fraction * (b - a)
    } else if q > 0.5 {
        b
    } else {
        a
    }
}

/// The largest bet, c in λ ∧ c: Waudby-Smith and Ramdas recommend 1/2 or 3/4.
const MAX_BET: f64 = 0.5;

/// The predictable mean and variance estimates of Waudby-Smith and Ramdas before each value:
/// μ̂_t = (1/2 + Σ_{i≤t} y_i)/(t + 1), σ̂²_t = (1/4 + Σ_{i≤t} (y_i − μ̂_i)²)/(t + 1), for
/// t = 0 … N − 1 (the estimates *before* value t + 1).
fn predictable_estimates(y: &[f64]) -> Vec<(f64, f64)> {
    let (mut sum, mut sum_sq) = (0.0, 0.0);
    let mut before = Vec::with_capacity(y.len());
    let mut previous = (0.5, 0.25);
    for (i, &yi) in y.iter().enumerate() {
        before.push(previous);
        let t = (i + 1) as f64;
        sum += yi;
        let mu = (0.5 + sum) / (t + 1.0);
        sum_sq += (yi - mu) * (yi - mu);
        previous = (mu, (0.25 + sum_sq) / (t + 1.0));
    }
    before
}

/// The one-sided predictable plug-in empirical Bernstein bound for values y in [0, 1] with
/// common conditional mean μ (Waudby-Smith and Ramdas, Theorem 2, with the bets
/// λ_i = √(2 ln(1/δ) / (N σ̂²_{i−1})) ∧ 1/2 tuned for N values):
///
/// Σ λ_i y_i / Σ λ_i ∓ (ln(1/δ) + Σ v_i ψ_E(λ_i)) / Σ λ_i, v_i = 4 (y_i − μ̂_{i−1})²,
/// ψ_E(λ) = (−ln(1 − λ) − λ)/4.
fn empirical_bernstein(y: &[f64], side: Side, delta: f64) -> f64 {
    let n = y.len() as f64;
    let log_level = (1.0 / delta).ln();
    let (mut sum_lambda, mut sum_lambda_y, mut penalty) = (0.0, 0.0, 0.0);
    for (&yi, (mu, variance)) in y.iter().zip(predictable_estimates(y)) {
        let lambda = (2.0 * log_level / (n * variance)).sqrt().min(MAX_BET);
        sum_lambda += lambda;
        sum_lambda_y += lambda * yi;
        let v = 4.0 * (yi - mu) * (yi - mu);
        penalty += v * (-(-lambda).ln_1p() - lambda) / 4.0;
    }
    let centre = sum_lambda_y / sum_lambda;
    let half = (log_level + penalty) / sum_lambda;
    match side {
        Side::Lower => centre - half,
        Side::Upper => centre + half,
    }
}

/// How the betting intervals size their bets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bets {
    /// λ̇_i = √(2 ln(1/δ) / (N σ̂²_{i−1})): the narrowest interval at N values.
    FixedTime,
    /// λ̇_i = √(2 ln(1/δ) / (σ̂²_{i−1} i ln(1 + i))): independent of N, so the interval is
    /// valid at every N at once.
    Anytime,
}

/// ln K(m) = Σ ln(1 ± λ_i(m)(y_i − m)), the log-capital of betting that the mean exceeds m
/// (`Lower`, λ_i(m) = λ̇_i ∧ c/m) or falls short of it (`Upper`, λ̇_i ∧ c/(1 − m)).
fn log_capital(y: &[f64], bets: &[f64], side: Side, m: f64) -> f64 {
    let (sign, cap) = match side {
        Side::Lower => (1.0, MAX_BET / m),
        Side::Upper => (-1.0, MAX_BET / (1.0 - m)),
    };
    y.iter()
        .zip(bets)
        .map(|(&yi, &bet)| (sign * bet.min(cap) * (yi - m)).ln_1p())
        .sum()
}

/// The one-sided hedged-capital bound for values y in [0, 1] with common conditional mean μ
/// (Waudby-Smith and Ramdas, Theorem 3): the lower bound is the smallest m whose capital
/// K⁺(m) = Π (1 + λ_i(m)(y_i − m)) stays below 1/δ. K⁺ is a nonnegative martingale when
/// μ = m, so by Ville's inequality it ever reaches 1/δ with probability at most δ. Each factor
/// decreases in m, so the bound is found by bisection; the upper bound is the same with
/// 1 − λ_i(m)(y_i − m).
fn betting(y: &[f64], side: Side, delta: f64, sizing: Bets) -> f64 {
    let n = y.len() as f64;
    let log_level = (1.0 / delta).ln();
    let bets: Vec<f64> = predictable_estimates(y)
        .into_iter()
        .enumerate()
        .map(|(i, (_, variance))| {
            let scale = match sizing {
                Bets::FixedTime => n,
                Bets::Anytime => {
                    let t = (i + 1) as f64;
                    t * t.ln_1p()
                }
            };
            (2.0 * log_level / (variance * scale)).sqrt()
        })
        .collect();
    // Rejected means m: log K(m) ≥ ln(1/δ). Below, rejection holds for small m; above, for
    // large m. Bisect between a rejected and an accepted end (or return the end of [0, 1]).
    let rejected = |m: f64| log_capital(y, &bets, side, m) >= log_level;
    let (mut inside, mut outside) = match side {
        Side::Lower => (1.0 - f64::EPSILON, f64::MIN_POSITIVE),
        Side::Upper => (f64::MIN_POSITIVE, 1.0 - f64::EPSILON),
    };
    if !rejected(outside) {
        return match side {
            Side::Lower => 0.0,
            Side::Upper => 1.0,
        };
    }
    if rejected(inside) {
        return inside;
    }
    // Bisection to 10⁻¹² of the unit interval: far below any width the data can resolve.
    while (inside - outside).abs() > 1e-12 {
        let middle = 0.5 * (inside + outside);
        if middle == inside || middle == outside {
            break;
        }
        if rejected(middle) {
            outside = middle;
        } else {
            inside = middle;
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds(values: &BatchedValues, method: IntervalMethod) -> ConfidenceBounds<'_> {
        let options = IntervalOptions {
            bounds: Some([0.0, 1.0]),
            ..IntervalOptions::default()
        };
        ConfidenceBounds::new(values, method, &options).unwrap()
    }

    #[test]
    fn normal_and_t_match_the_hand_computation() {
        // 1, 2, 6: m = 3, s² = 7, se = √(7/3); z(0.975) = 1.959964, t(0.975; 2) = 4.302653,
        // z(0.95) = 1.644854 (standard tables).
        let values = BatchedValues::single_batch(vec![1.0, 2.0, 6.0]);
        let options = IntervalOptions::default();
        let se = (7.0f64 / 3.0).sqrt();
        let normal = ConfidenceBounds::new(&values, IntervalMethod::Normal, &options).unwrap();
        let [lo, hi] = normal.interval(0.95).unwrap();
        assert!((lo - (3.0 - 1.959_964 * se)).abs() < 1e-5);
        assert!((hi - (3.0 + 1.959_964 * se)).abs() < 1e-5);
        assert!((normal.lower_bound(0.95).unwrap() - (3.0 - 1.644_854 * se)).abs() < 1e-5);
        let t = ConfidenceBounds::new(&values, IntervalMethod::T, &options).unwrap();
        let [lo, hi] = t.interval(0.95).unwrap();
        assert!((lo - (3.0 - 4.302_653 * se)).abs() < 1e-5);
        assert!((hi - (3.0 + 4.302_653 * se)).abs() < 1e-5);
    }

    #[test]
    fn the_stratified_standard_error_matches_the_hand_computation() {
        // Batches (0, 2) and (1, 1, 4): s² = 2 and 3, so Σ k_j s_j² = 2·2 + 3·3 = 13,
        // se_b = √13 / 5; m = 8/5.
        let (mean, se) =
            stratified_mean_and_std_error([&[0.0, 2.0][..], &[1.0, 1.0, 4.0]].into_iter());
        assert!((mean - 1.6).abs() < 1e-15);
        assert!((se - 13f64.sqrt() / 5.0).abs() < 1e-15);
    }

    #[test]
    fn predictable_estimates_match_the_hand_computation() {
        // y = (1, 0): before y₁, (1/2, 1/4); μ̂₁ = (1/2 + 1)/2 = 3/4,
        // σ̂²₁ = (1/4 + (1 − 3/4)²)/2 = 5/32.
        let estimates = predictable_estimates(&[1.0, 0.0]);
        assert_eq!(estimates, vec![(0.5, 0.25), (0.75, 5.0 / 32.0)]);
    }

    #[test]
    fn the_betting_bound_is_where_the_capital_reaches_one_over_delta() {
        // y = (0.9, 0.8, 1.0, 0.7) at δ = 0.1: with λ̇ fixed by the predictable variances, the
        // lower bound L solves ln K⁺(L) = ln 10, computed here by hand from its definition.
        let y = [0.9, 0.8, 1.0, 0.7];
        let lower = betting(&y, Side::Lower, 0.1, Bets::FixedTime);
        let bets: Vec<f64> = predictable_estimates(&y)
            .iter()
            .map(|&(_, v)| (2.0 * 10f64.ln() / (4.0 * v)).sqrt())
            .collect();
        let capital = |m: f64| -> f64 {
            y.iter()
                .zip(&bets)
                .map(|(yi, b)| (1.0 + b.min(0.5 / m) * (yi - m)).ln())
                .sum()
        };
        assert!((capital(lower) - 10f64.ln()).abs() < 1e-9, "{lower}");
        assert!(lower > 0.0 && lower < 0.85);
        let upper = betting(&y, Side::Upper, 0.1, Bets::FixedTime);
        assert!(upper > 0.85 && upper <= 1.0);
    }

    #[test]
    fn the_empirical_bernstein_bound_matches_the_hand_computation() {
        // y = (1, 0), δ = 0.5, N = 2: λ₁ = √(2 ln 2 / (2 · 1/4)) ∧ 1/2 = 1/2,
        // λ₂ = √(2 ln 2 / (2 · 5/32)) ∧ 1/2 = 1/2; centre (1/2 · 1 + 1/2 · 0)/1 = 1/2;
        // v₁ = 4 (1 − 1/2)² = 1, v₂ = 4 (0 − 3/4)² = 9/4; ψ_E(1/2) = (ln 2 − 1/2)/4;
        // half-width ln 2 + (1 + 9/4) ψ_E(1/2).
        let psi = (2f64.ln() - 0.5) / 4.0;
        let half = 2f64.ln() + 3.25 * psi;
        let lower = empirical_bernstein(&[1.0, 0.0], Side::Lower, 0.5);
        let upper = empirical_bernstein(&[1.0, 0.0], Side::Upper, 0.5);
        assert!((lower - (0.5 - half)).abs() < 1e-14);
        assert!((upper - (0.5 + half)).abs() < 1e-14);
    }

    #[test]
    fn bad_input_is_refused_naming_the_problem() {
        let options = IntervalOptions::default();
        let one = BatchedValues::single_batch(vec![1.0]);
        let error = ConfidenceBounds::new(&one, IntervalMethod::Normal, &options).unwrap_err();
        assert!(
            error.to_string().contains("at least 2 values, got 1"),
            "{error}"
        );
        let nan = BatchedValues::single_batch(vec![1.0, f64::NAN]);
        let error = ConfidenceBounds::new(&nan, IntervalMethod::Normal, &options).unwrap_err();
        assert!(
            error.to_string().contains("value 1 is not finite"),
            "{error}"
        );
        let values = BatchedValues::single_batch(vec![0.5, 2.0]);
        let error = ConfidenceBounds::new(&values, IntervalMethod::Betting, &options).unwrap_err();
        assert!(
            error
                .to_string()
                .contains("needs a lower and an upper bound"),
            "{error}"
        );
        let error = bounds_error(&values, [0.0, 1.0]);
        assert!(
            error.contains("value 1 is 2, outside the bounds [0, 1]"),
            "{error}"
        );
        let error = bounds_error(&values, [1.0, 1.0]);
        assert!(error.contains("lower < upper"), "{error}");
        let few = IntervalOptions {
            bootstrap_resamples: 10,
            ..options
        };
        let error = ConfidenceBounds::new(&values, IntervalMethod::Bootstrap, &few).unwrap_err();
        assert!(
            error
                .to_string()
                .contains("at least 100 resamples for the tail quantiles, got 10"),
            "{error}"
        );
        let normal = ConfidenceBounds::new(&values, IntervalMethod::Normal, &options).unwrap();
        for level in [0.0, 1.0, f64::NAN] {
            assert!(normal.interval(level).is_err());
            assert!(normal.lower_bound(level).is_err());
        }
    }

    fn bounds_error(values: &BatchedValues, bounds: [f64; 2]) -> String {
        let options = IntervalOptions {
            bounds: Some(bounds),
            ..IntervalOptions::default()
        };
        ConfidenceBounds::new(values, IntervalMethod::Bernstein, &options)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn too_few_distinct_values_leave_the_bootstrap_unbounded() {
        // Two values: a quarter of the resamples repeat the smaller one (t* = −∞), a quarter
        // the larger (t* = +∞), so the 2.5% and 97.5% quantiles are infinite.
        let values = BatchedValues::single_batch(vec![1.0, 3.0]);
        let bootstrap = bounds(&values, IntervalMethod::Bootstrap);
        assert_eq!(
            bootstrap.interval(0.95).unwrap(),
            [f64::NEG_INFINITY, f64::INFINITY]
        );
        // Quantiles between a finite and an infinite order statistic take the tail's.
        assert_eq!(quantile_sorted(&[0.0, f64::INFINITY], 0.9), f64::INFINITY);
        assert_eq!(
            quantile_sorted(&[f64::NEG_INFINITY, 0.0], 0.1),
            f64::NEG_INFINITY
        );
        assert_eq!(quantile_sorted(&[0.0, 1.0, f64::INFINITY], 0.25), 0.5); // position 0.5
    }

    #[test]
    fn constant_values_give_a_point() {
        let values = BatchedValues::single_batch(vec![0.25; 10]);
        for method in IntervalMethod::ALL {
            let [lo, hi] = bounds(&values, method).interval(0.95).unwrap();
            assert!(lo <= 0.25 && 0.25 <= hi, "{method}: [{lo}, {hi}]");
            if !method.needs_bounds() {
                assert_eq!([lo, hi], [0.25, 0.25], "{method}");
            }
        }
    }
}
