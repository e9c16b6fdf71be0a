//! Whether a run's answer can be trusted: the importance weights of every batch, and the signs
//! that a behavior policy has *collapsed*.
//!
//! A collapsing behavior policy does not trip any numerical check: its importance weights go
//! to 0 on almost every trajectory, the estimates follow them, the batch's uncentered variance
//! falls, and the naive interval shrinks around a wrong value, while E\[OPE²\] (which the
//! samples no longer see) is huge. [`Diagnostics`] looks for exactly that, after every run:
//!
//! - **weight collapse**: a batch's effective sample size (Σw)²/Σw² far below its size, or one
//!   trajectory carrying most of the batch's weight;
//! - **variance collapse**: a batch's uncentered variance (1/k)Σ OPE² far below the square of
//!   the first batch's mean, or, in a tenth of the batches, significantly below the square of
//!   a lower confidence bound on |ρ|. For an unbiased estimator E\[OPE²\] ≥ ρ², so such a batch
//!   has missed trajectories that carry the value — even when its weights are all equal, as
//!   when the behavior policy has collapsed onto πe's most likely path;
//! - **large steps**: an update whose sample KL exceeds a bound;
//! - **refused steps** and batches dropped for overflow, which are reported, not hidden.
//!
//! A run with any of the first three is not [`reliable`](Diagnostics::reliable). The thresholds
//! are [`CollapseCriteria`], with defaults set far from what healthy runs reach (SPEC §3).

use ope_core::OffPolicyData;
use ope_core::stats::RunningMoments;
use ope_core::stats::compact;
use serde::{Deserialize, Serialize};

use crate::executor::{IterationRecord, Termination};
use crate::method::Update;

/// The importance weights w_j = Π_t πe/πb of one batch, summarised.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WeightSummary {
    /// (Σ_j w_j)² / Σ_j w_j², between 1 and k; k for on-policy data. 0 when every weight is 0.
    pub effective_sample_size: f64,
    /// max_j w_j / Σ_j w_j, between 1/k and 1. 1 when every weight is 0.
    pub max_weight_share: f64,
    /// (1/k) Σ_j w_j: 1 in expectation under any behavior policy that covers πe, and exactly 1
    /// on-policy.
    pub mean_weight: f64,
    /// Its standard error √(s_w² / k), s_w² the sample variance of the weights.
    pub mean_weight_std_error: f64,
}

impl WeightSummary {
    /// The summary of the trajectory weights of `data`, computed in log space (the largest
    /// log-weight is subtracted first, so no weight overflows or underflows to a wrong ratio).
    pub fn of(data: &OffPolicyData) -> Self {
        Self::of_log_weights(&data.log_weights())
    }

    /// The summary of a batch whose trajectories have the log-weights `log_weights`
    /// ([`ope_core::estimators::log_weight`]).
    pub fn of_log_weights(log_weights: &[f64]) -> Self {
        let max = log_weights
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        if !max.is_finite() {
            return Self {
                effective_sample_size: 0.0,
                max_weight_share: 1.0,
                mean_weight: 0.0,
                mean_weight_std_error: 0.0,
            };
        }
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        let mut moments = RunningMoments::new();
        for &log_weight in log_weights {
            let w = libm::exp(log_weight - max);
            sum += w;
            sum_sq += w * w;
            moments.push(w);
        }
        // Scaled back by e^max, which is finite: no log-weight exceeds MAX_LOG_WEIGHT.
        let scale = libm::exp(max);
        Self {
            effective_sample_size: sum * sum / sum_sq,
            max_weight_share: 1.0 / sum,
            mean_weight: scale * moments.mean(),
            mean_weight_std_error: scale * moments.std_error().unwrap_or(0.0),
        }
    }
}

/// The thresholds past which a run is flagged as collapsed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CollapseCriteria {
    /// A batch whose effective sample size is below this fraction of its size.
    pub min_ess_fraction: f64,
    /// A batch in which one trajectory carries more than this share of the total weight.
    pub max_weight_share: f64,
    /// A batch whose uncentered variance is below this fraction of the first batch's squared
    /// mean (checked only when that mean is at least 3 standard errors from 0).
    pub min_uncentered_variance_ratio: f64,
    /// An update whose sample KL between old and new behavior policy exceeds this.
    pub max_step_kl: f64,
    /// A batch whose uncentered variance plus this many of its standard errors is below the
    /// square of the first batch's |mean| less this many of its standard errors: E\[OPE²\] ≥
    /// ρ² then fails at a level no healthy run reaches (5: a one-sided normal tail of 3·10⁻⁷
    /// per batch and per bound).
    pub variance_collapse_z: f64,
    /// ... and below it by at least this share of it.
    pub variance_collapse_margin: f64,
    /// The run is flagged by that test when at least this share of its batches (and at least
    /// one) fail it.
    pub max_collapsed_batch_share: f64,
    /// A mean importance weight this many standard errors or more below 1 over the run or its
    /// last half, quarter or tenth: under a behavior policy that covers πe, E\[w\] = 1, so a
    /// significant shortfall means the batches missed trajectories that carry πe's
    /// probability.
    pub mean_weight_z: f64,
    /// ... and at least this far below 1 (a share of πe's probability). Under a healthy but
    /// very heavy-tailed behavior (the time-dependent designs on π2, Pareto k̂ 2–3) the
    /// standard error understates the spread and a window can sit 0.1% below 1 by 6 of them.
    pub mean_weight_margin: f64,
}

/// The Pareto k̂ above which the weights' variance is likely infinite, so the estimate
/// converges slowly and its interval may be too narrow (Vehtari et al. 2024).
pub const PARETO_K_HEAVY: f64 = 0.5;

/// The Pareto k̂ above which importance-sampling estimates are unreliable (Vehtari et al.
/// 2024; their sample-size-dependent threshold min(1 − 1/log₁₀ S, 0.7) is 0.7 for S ≥ 10⁴/3).
pub const PARETO_K_UNRELIABLE: f64 = 0.7;

impl Default for CollapseCriteria {
    /// ESS below 5% of the batch, one trajectory over half the weight, an uncentered variance
    /// below 10% of the first batch's squared mean or, in 10% of the batches, 5 standard
    /// errors and 2% below its lower bound, a step of KL over 0.5, a mean weight 6 standard
    /// errors and 0.2% below 1 (over the run or its last half, quarter or tenth).
    fn default() -> Self {
        Self {
            min_ess_fraction: 0.05,
            max_weight_share: 0.5,
            min_uncentered_variance_ratio: 0.1,
            max_step_kl: 0.5,
            variance_collapse_z: 5.0,
            variance_collapse_margin: 0.02,
            max_collapsed_batch_share: 0.1,
            mean_weight_z: 6.0,
            mean_weight_margin: 0.002,
        }
    }
}

/// What kind of problem a [`Warning`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarningKind {
    /// Effective sample size far below the batch size.
    LowEffectiveSampleSize,
    /// One trajectory carries most of a batch's weight.
    DominantWeight,
    /// The uncentered variance fell far below the square of the on-policy estimate.
    VarianceCollapse,
    /// An update moved the behavior policy by a large KL.
    LargeStep,
    /// The mean importance weight fell significantly below 1: the behavior policy no longer
    /// samples trajectories that carry part of πe's probability.
    MeanWeightShortfall,
    /// The importance weights' tail is heavy (Pareto k̂ over 0.5): the interval may be too
    /// narrow. Reported only; it does not make the run unreliable.
    HeavyTail,
    /// Updates were refused (the behavior policy was kept).
    RefusedSteps,
    /// The run ended on a batch that could not be represented.
    NumericalOverflow,
    /// A refit of DR's learned model failed; the model of the last successful refit was kept
    /// (the estimate stays unbiased, the run reliable).
    ModelRefitFailed,
}

/// One problem found in a run, with the first iteration where it was seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Warning {
    /// What it is.
    pub kind: WarningKind,
    /// The first iteration (from 0) where it happened, if it belongs to one.
    pub iteration: Option<usize>,
    /// The problem in words.
    pub message: String,
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

/// Whether to trust a run, and why not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// False when the behavior policy collapsed (see the [module documentation](self)) or a
    /// batch was dropped: the estimate and its interval should not be believed.
    pub reliable: bool,
    /// The effective sample size of the last batch.
    pub effective_sample_size: f64,
    /// The smallest effective sample size of any batch.
    pub min_batch_ess: f64,
    /// The largest share of a batch's weight carried by one trajectory, over all batches.
    pub max_weight_share: f64,
    /// The largest sample KL of an update, when the policy class has it.
    pub max_step_kl: Option<f64>,
    /// The number of updates refused (the behavior policy was kept and collection went on).
    pub refused_steps: usize,
    /// The mean importance weight over every counted trajectory, (1/N) Σ w: 1 in expectation
    /// under any behavior policy that covers πe.
    pub mean_weight: f64,
    /// Its standard error √(Σ_j k_j² se_j²)/N from the batches' standard errors (the batches
    /// are conditionally independent given the past, so their deviations add as a martingale).
    pub mean_weight_std_error: f64,
    /// The Pareto k̂ of the importance weights of every counted trajectory
    /// ([`ope_core::stats::pareto_k_hat`]); `None` when the weights have no tail to fit
    /// (on-policy data: every weight is 1).
    pub pareto_k: Option<f64>,
    /// The problems found, in the order of their first iteration.
    pub warnings: Vec<Warning>,
}

impl Diagnostics {
    /// Examines the records of a run that ended with `termination`, and the log-weights of its
    /// counted trajectories. Each batch is judged against its own size, the difference of
    /// consecutive records' `n_trajectories` (an ask/tell Monte Carlo search may be told
    /// batches of any size).
    pub fn assess(
        records: &[IterationRecord],
        termination: &Termination,
        log_weights: &[f64],
        criteria: &CollapseCriteria,
    ) -> Self {
        let mut warnings = collapse_warnings(records, criteria);
        let (mean_weight, mean_weight_std_error) = run_mean_weight(records);
        warnings.extend(mean_weight_warning(records, criteria));
        let unreliable = !warnings.is_empty();
        // A heavy tail is reported, but does not make the run unreliable: the estimate stays
        // unbiased, and the healthy default runs on π2 have k̂ near 1 (SPEC §3.7).
        let pareto_k = ope_core::stats::pareto_k_hat(log_weights);
        warnings.extend(heavy_tail_warning(pareto_k));
        let refused_steps = records
            .iter()
            .filter(|r| matches!(r.update, Update::Refused { .. }))
            .count();
        warnings.extend(refusal_warning(records, refused_steps));
        warnings.extend(model_warning(records));
        let overflow = matches!(termination, Termination::NumericalOverflow { .. });
        if let Termination::NumericalOverflow { iteration, message } = termination {
            warnings.push(Warning {
                kind: WarningKind::NumericalOverflow,
                iteration: Some(*iteration),
                message: format!(
                    "iteration {iteration}: {message}; the run ended there, so its estimate is \
                     no longer guaranteed unbiased"
                ),
            });
        }
        warnings.sort_by_key(|w| w.iteration);
        Self {
            reliable: !(unreliable || overflow),
            effective_sample_size: records.last().map_or(0.0, |r| r.effective_sample_size),
            min_batch_ess: records
                .iter()
                .map(|r| r.effective_sample_size)
                .fold(f64::INFINITY, f64::min),
            max_weight_share: records
                .iter()
                .map(|r| r.max_weight_share)
                .fold(0.0, f64::max),
            max_step_kl: records.iter().filter_map(|r| r.kl_step).reduce(f64::max),
            refused_steps,
            mean_weight,
            mean_weight_std_error,
            pareto_k,
            warnings,
        }
    }
}

/// One warning for the refits of DR's model that failed, at the first of them.
fn model_warning(records: &[IterationRecord]) -> Option<Warning> {
    let mut failed = records
        .iter()
        .filter_map(|r| r.model_refit_failure.map(|failure| (r.iteration, failure)));
    let (iteration, error) = failed.next()?;
    let count = 1 + failed.count();
    Some(Warning {
        kind: WarningKind::ModelRefitFailed,
        iteration: Some(iteration),
        message: format!(
            "iteration {iteration}: DR's model could not be refitted ({error}); the model of the \
             last successful refit was kept ({count} failed refit{} in all): the estimate is \
             still unbiased, but its variance may be higher",
            if count == 1 { "" } else { "s" }
        ),
    })
}

/// The mean weight Σ_j k_j m_j / Σ_j k_j of `records` (consecutive batches) and its standard
/// error √(Σ_j k_j² se_j²) / Σ_j k_j.
fn window_mean_weight(records: &[IterationRecord], previous: usize) -> (f64, f64) {
    let (mut total, mut variance, mut previous, mut n) = (0.0, 0.0, previous, 0usize);
    for r in records {
        let k = r.n_trajectories - previous;
        previous = r.n_trajectories;
        n += k;
        total += k as f64 * r.mean_weight;
        variance += (k as f64 * r.mean_weight_std_error).powi(2);
    }
    let n = n.max(1) as f64;
    (total / n, variance.sqrt() / n)
}

/// The run's mean weight over every counted trajectory and its standard error.
fn run_mean_weight(records: &[IterationRecord]) -> (f64, f64) {
    window_mean_weight(records, 0)
}

/// The windows the mean weight is tested over: the whole run, and its last half, quarter and
/// tenth of iterations (a behavior policy that collapses late leaves the early batches
/// healthy), as the index of each window's first record.
fn mean_weight_windows(n_records: usize) -> Vec<usize> {
    let mut starts: Vec<usize> = [0, n_records / 2, 3 * n_records / 4, 9 * n_records / 10]
        .into_iter()
        .filter(|&s| s < n_records)
        .collect();
    starts.dedup();
    starts
}

/// (m − 1)/se, the shortfall of a mean weight m below 1 in standard errors; 0 when m is 1 to
/// within 10⁻⁹ (no practical shortfall, as on-policy), −∞ for a shortfall without spread.
fn shortfall_z(mean: f64, std_error: f64) -> f64 {
    if (mean - 1.0).abs() <= 1e-9 {
        0.0
    } else if std_error > 0.0 {
        (mean - 1.0) / std_error
    } else if mean < 1.0 {
        f64::NEG_INFINITY
    } else {
        f64::INFINITY
    }
}

/// The mean weight over one window of a run's last iterations, and its shortfall below 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanWeightWindow {
    /// The window's first iteration; it runs to the last.
    pub first_iteration: usize,
    /// The mean weight over the window's trajectories.
    pub mean_weight: f64,
    /// Its standard error.
    pub std_error: f64,
    /// (mean − 1)/standard error: 0 for a mean of 1 (to 10⁻⁹), −∞ for a shortfall without
    /// spread.
    pub z: f64,
}

/// Of the whole run and its last half, quarter and tenth of iterations, the window whose mean
/// weight lies the most standard errors below 1 (`None` for no records): what the
/// mean-weight test of [`CollapseCriteria::mean_weight_z`] looks at. A behavior policy that
/// collapses late leaves its early batches healthy, hence the later windows.
pub fn worst_mean_weight_window(records: &[IterationRecord]) -> Option<MeanWeightWindow> {
    mean_weight_window_list(records)
        .into_iter()
        .min_by(|a, b| a.z.total_cmp(&b.z))
}

/// The mean weight over the whole run and its last half, quarter and tenth of iterations.
fn mean_weight_window_list(records: &[IterationRecord]) -> Vec<MeanWeightWindow> {
    mean_weight_windows(records.len())
        .into_iter()
        .map(|start| {
            let previous = start
                .checked_sub(1)
                .map_or(0, |i| records[i].n_trajectories);
            let (mean_weight, std_error) = window_mean_weight(&records[start..], previous);
            MeanWeightWindow {
                first_iteration: records[start].iteration,
                mean_weight,
                std_error,
                z: shortfall_z(mean_weight, std_error),
            }
        })
        .collect()
}

/// A warning when the mean weight over the run, or over its last half, quarter or tenth of
/// iterations, lies `criteria.mean_weight_z` standard errors or more, and
/// `criteria.mean_weight_margin` or more, below 1 (the most significant such window is
/// reported). The test is over many batches, not one: a batch of k
/// trajectories usually holds none of the rare large weights of a heavy-tailed weight
/// distribution, so its own mean is often far below 1 with a small standard error even under a
/// healthy behavior policy; over thousands of trajectories those weights are seen, unless the
/// behavior policy really stopped sampling the paths that carry them.
fn mean_weight_warning(
    records: &[IterationRecord],
    criteria: &CollapseCriteria,
) -> Option<Warning> {
    let window = mean_weight_window_list(records)
        .into_iter()
        .filter(|w| {
            w.z <= -criteria.mean_weight_z && 1.0 - w.mean_weight >= criteria.mean_weight_margin
        })
        .min_by(|a, b| a.z.total_cmp(&b.z))?;
    let (first, last) = (window.first_iteration, records[records.len() - 1].iteration);
    let over = if first == records[0].iteration {
        "over the run".to_string()
    } else {
        format!("over iterations {first}–{last}")
    };
    Some(Warning {
        kind: WarningKind::MeanWeightShortfall,
        iteration: Some(first),
        message: format!(
            "the mean importance weight {over} is {:.6} ± {:.2e}, {} standard errors below 1: \
             under a behavior policy that covers the evaluation policy it is 1 in expectation, \
             so the batches missed trajectories that carry part of the evaluation policy's \
             probability, and the estimate leans towards the value of the paths that were \
             sampled",
            window.mean_weight,
            window.std_error,
            z_words(window.z)
        ),
    })
}

/// |z| in words, "infinitely many" for a shortfall without spread.
fn z_words(z: f64) -> String {
    if z.is_finite() {
        format!("{:.1}", -z)
    } else {
        "infinitely many".into()
    }
}

/// A warning when the run's Pareto k̂ exceeds [`PARETO_K_HEAVY`], stronger past
/// [`PARETO_K_UNRELIABLE`].
fn heavy_tail_warning(pareto_k: Option<f64>) -> Option<Warning> {
    let k = pareto_k.filter(|&k| k > PARETO_K_HEAVY)?;
    let message = if k > PARETO_K_UNRELIABLE {
        format!(
            "the importance weights have a heavy tail (Pareto k̂ = {k:.2}, over \
             {PARETO_K_UNRELIABLE}): a few rare trajectories can decide the estimate, so its \
             interval may be far too narrow"
        )
    } else {
        format!(
            "the importance weights have a heavy tail (Pareto k̂ = {k:.2}, over \
             {PARETO_K_HEAVY}): their variance is likely infinite, so the estimate converges \
             slowly and its interval may be too narrow"
        )
    };
    Some(Warning {
        kind: WarningKind::HeavyTail,
        iteration: None,
        message,
    })
}

/// Each record's batch size: the trajectories it added to the count.
fn batch_sizes(records: &[IterationRecord]) -> Vec<usize> {
    let mut previous = 0;
    records
        .iter()
        .map(|r| {
            let size = r.n_trajectories.saturating_sub(previous);
            previous = r.n_trajectories;
            size
        })
        .collect()
}

/// The first batch that breaks each collapse criterion (effective sample size, dominant
/// weight, variance collapse, step KL), as warnings.
fn collapse_warnings(records: &[IterationRecord], criteria: &CollapseCriteria) -> Vec<Warning> {
    let mut warnings = Vec::new();
    let mut first = |kind: WarningKind, found: Option<(usize, String)>| {
        if let Some((iteration, message)) = found {
            warnings.push(Warning {
                kind,
                iteration: Some(iteration),
                message,
            });
        }
    };
    let sizes = batch_sizes(records);
    first(
        WarningKind::LowEffectiveSampleSize,
        records
            .iter()
            .zip(&sizes)
            .find(|(r, size)| r.effective_sample_size < criteria.min_ess_fraction * **size as f64)
            .map(|(r, size)| {
                (
                    r.iteration,
                    format!(
                        "iteration {}: the effective sample size of the batch is {:.2} of \
                         {size} trajectories: the behavior policy has collapsed onto \
                         trajectories the evaluation policy rarely takes",
                        r.iteration, r.effective_sample_size
                    ),
                )
            }),
    );
    first(
        WarningKind::DominantWeight,
        records
            .iter()
            .find(|r| r.max_weight_share > criteria.max_weight_share)
            .map(|r| {
                (
                    r.iteration,
                    format!(
                        "iteration {}: one trajectory carries {:.0}% of the batch's \
                         importance weight",
                        r.iteration,
                        100.0 * r.max_weight_share
                    ),
                )
            }),
    );
    first(
        WarningKind::VarianceCollapse,
        variance_collapse(records, criteria),
    );
    first(
        WarningKind::LargeStep,
        records
            .iter()
            .find(|r| {
                r.kl_step
                    .is_some_and(|kl| kl.is_nan() || kl > criteria.max_step_kl)
            })
            .map(|r| {
                (
                    r.iteration,
                    format!(
                        "iteration {}: an update {} the behavior policy by a KL of {} per state \
                         (over {}); a smaller step size avoids it",
                        r.iteration,
                        if matches!(r.update, Update::Refused { .. }) {
                            "was refused that would have moved"
                        } else {
                            "moved"
                        },
                        compact(r.kl_step.unwrap_or(f64::NAN)),
                        criteria.max_step_kl
                    ),
                )
            }),
    );
    warnings
}

/// One warning for all refused updates, dated at the first.
fn refusal_warning(records: &[IterationRecord], refused_steps: usize) -> Option<Warning> {
    let first_refused = records.iter().find_map(|r| match r.update {
        Update::Refused { reason } => Some((r.iteration, reason)),
        _ => None,
    })?;
    let (iteration, reason) = first_refused;
    Some(Warning {
        kind: WarningKind::RefusedSteps,
        iteration: Some(iteration),
        message: format!(
            "{refused_steps} of {} updates were refused and the behavior policy kept (first at \
             iteration {iteration}: {reason})",
            records.len(),
        ),
    })
}

/// The first batch whose uncentered variance shows that it missed part of the value: below the
/// criterion's fraction of the first batch's squared mean when that mean is clearly away from
/// 0, or significantly below the square of a lower confidence bound of |ρ| from the first batch.
fn variance_collapse(
    records: &[IterationRecord],
    criteria: &CollapseCriteria,
) -> Option<(usize, String)> {
    let first = records.first()?;
    let (mean, std_error) = (first.batch_mean, first.std_error);
    let clear = mean.abs() >= 3.0 * std_error && mean != 0.0;
    let reference = mean * mean;
    let z = criteria.variance_collapse_z;
    // |ρ| ≥ |m₀| − z·se₀ at the test's level, so E[OPE²] ≥ ρ² ≥ that bound squared.
    let bound = mean.abs() - z * std_error;
    // The margin: a first batch that saw none of πe's rare outcomes has a tiny standard error
    // and overstates ρ² a little (π2: 94² against 93.875², 0.27%), so healthy batches may sit
    // just under its bound; a collapsed one sits well under (π2's main path: 8%).
    let limit = (1.0 - criteria.variance_collapse_margin) * bound * bound;
    let below = |r: &&IterationRecord| {
        bound > 0.0 && r.uncentered_variance + z * r.uncentered_variance_std_error < limit
    };
    let n_below = records.iter().filter(below).count();
    let ratio_collapse = records.iter().find(|r| {
        clear && r.uncentered_variance < criteria.min_uncentered_variance_ratio * reference
    });
    if let Some(r) = ratio_collapse {
        return Some((
            r.iteration,
            format!(
                "iteration {}: the batch's uncentered variance (1/k)Σ OPE² = {} is {:.1}% of the \
                 first batch's squared mean {}; an unbiased estimator has E[OPE²] ≥ ρ², so the \
                 batch missed the trajectories that carry the value",
                r.iteration,
                compact(r.uncentered_variance),
                100.0 * r.uncentered_variance / reference,
                compact(reference)
            ),
        ));
    }
    // One such batch among many moves the estimate little (default PDIS-BPG on π2 has a few);
    // a run flagged here has spent a share of its trajectories on them.
    let enough = (criteria.max_collapsed_batch_share * records.len() as f64).max(1.0);
    if (n_below as f64) < enough {
        return None;
    }
    let r = records.iter().find(below)?;
    Some((
        r.iteration,
        format!(
            "iteration {}, and {n_below} of the {} batches in all: the batch's (1/k)Σ OPE² = {} \
             (standard error {}) is {z} standard errors and {}% below {}, the square of the \
             first batch's |mean| less {z} standard errors; an unbiased estimator has E[OPE²] ≥ \
             ρ², \
             so the behavior policy stopped sampling trajectories that carry part of the value, \
             however even its importance weights look (a smaller --step-size or the defaults \
             avoid it)",
            r.iteration,
            records.len(),
            compact(r.uncentered_variance),
            compact(r.uncentered_variance_std_error),
            compact(100.0 * criteria.variance_collapse_margin),
            compact(bound * bound)
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A batch of k = 100 with the given mean, (1/k) Σ OPE² and its standard error; the running
    /// standard error is the first batch's (only the first record's is read).
    fn record(iteration: usize, mean: f64, std_error: f64, uv: f64, uv_se: f64) -> IterationRecord {
        IterationRecord {
            iteration,
            n_trajectories: 100 * (iteration + 1),
            n_steps: 0,
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            batch_mean: mean,
            estimate: mean,
            std_error,
            uncentered_variance: uv,
            uncentered_variance_std_error: uv_se,
            gradient_norm: None,
            kl_divergence: None,
            update: Update::Applied,
            kl_step: None,
            trust_radius: None,
            effective_sample_size: 100.0,
            max_weight_share: 0.01,
            model_r_squared: None,
            model_refit_failure: None,
            mean_weight: 1.0,
            mean_weight_std_error: 0.0,
        }
    }

    fn warned(records: &[IterationRecord]) -> Option<Warning> {
        Diagnostics::assess(
            records,
            &Termination::MaxIterations,
            &[],
            &CollapseCriteria::default(),
        )
        .warnings
        .into_iter()
        .find(|w| w.kind == WarningKind::VarianceCollapse)
    }

    #[test]
    fn batches_whose_second_moment_is_significantly_below_the_squared_value_are_a_collapse() {
        // First batch: mean 93.9, standard error 0.05, so |ρ| ≥ 93.9 − 5·0.05 = 93.65 and
        // E[OPE²] ≥ 93.65² = 8770.32 at the test's level; flagged below 0.98 of it, 8594.91. A batch whose 100 estimates are all
        // 89.86 (every weight equal, as on πe's main path) has (1/k) Σ OPE² = 8074.82 with
        // standard error 0, far below: the weights alone (ESS 100) cannot see it.
        let healthy = record(1, 94.0, 0.05, 8836.0, 3.0);
        let collapsed = record(2, 89.86, 0.0, 89.86 * 89.86, 0.0);
        let mut records = vec![record(0, 93.9, 0.05, 8817.3, 2.0)];
        // 9 collapsed batches of 91 are under 10% of the batches: not flagged.
        records.extend((1..83).map(|i| IterationRecord {
            iteration: i,
            ..healthy
        }));
        records.extend((83..91).map(|i| IterationRecord {
            iteration: i,
            ..collapsed
        }));
        assert!(warned(&records).is_none(), "8 of 91");
        // 10 of 92 are.
        records.extend((91..93).map(|i| IterationRecord {
            iteration: i,
            ..collapsed
        }));
        let warning = warned(&records).expect("10 of 93 batches collapsed");
        assert_eq!(warning.iteration, Some(83));
        assert!(
            warning.message.contains("10 of the 93 batches")
                && warning.message.contains("8074.82")
                && warning.message.contains("8770.32"),
            "{}",
            warning.message
        );
        // Within 5 standard errors of the bound is not significant: 8770.32 − 8700 = 70.32 <
        // 5 · 15 = 75.
        let noisy = record(2, 93.2, 0.1, 8700.0, 15.0);
        let mut records = vec![record(0, 93.9, 0.05, 8817.3, 2.0)];
        records.extend((1..20).map(|i| IterationRecord {
            iteration: i,
            ..noisy
        }));
        assert!(warned(&records).is_none());
        // Nor is a shortfall within the 2% margin, however certain: 0.997 · 8770.32 = 8744.01
        // with standard error 0 is above 0.98 · 8770.32 = 8594.91.
        let just_under = record(2, 93.5, 0.0, 8744.01, 0.0);
        let mut records = vec![record(0, 93.9, 0.05, 8817.3, 2.0)];
        records.extend((1..20).map(|i| IterationRecord {
            iteration: i,
            ..just_under
        }));
        assert!(warned(&records).is_none());
    }
}

#[cfg(test)]
mod mean_weight_tests {
    use super::*;
    use ope_core::OffPolicyStep;

    /// A record of batch `iteration` of `k` trajectories whose weights have mean `mean_weight`
    /// and standard error `std_error`, healthy in every other respect.
    fn record(iteration: usize, k: usize, mean_weight: f64, std_error: f64) -> IterationRecord {
        IterationRecord {
            iteration,
            n_trajectories: (iteration + 1) * k,
            n_steps: 0,
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            batch_mean: 1.0,
            estimate: 1.0,
            std_error: 0.1,
            uncentered_variance: 1.0,
            gradient_norm: None,
            kl_divergence: None,
            update: Update::Applied,
            kl_step: None,
            trust_radius: None,
            effective_sample_size: k as f64,
            max_weight_share: 1.0 / k as f64,
            mean_weight,
            mean_weight_std_error: std_error,
            uncentered_variance_std_error: 0.0,
            model_r_squared: None,
            model_refit_failure: None,
        }
    }

    #[test]
    fn the_mean_weight_of_a_batch_matches_the_hand_computation() {
        // Weights 2, 1/2, 1/2: mean 1, s² = (1 + 1/4 + 1/4)/2 = 3/4, se = √(3/4 / 3) = 1/2;
        // ESS = 3² / (4 + 1/4 + 1/4) = 2; the largest share 2/3.
        let mut data = OffPolicyData::new(1.0).unwrap();
        for w in [2.0f64, 0.5, 0.5] {
            data.push([OffPolicyStep {
                reward: 1.0,
                log_ratio: w.ln(),
                ..Default::default()
            }])
            .unwrap();
        }
        let summary = WeightSummary::of(&data);
        assert!((summary.mean_weight - 1.0).abs() < 1e-15);
        assert!((summary.mean_weight_std_error - 0.5).abs() < 1e-15);
        assert!((summary.effective_sample_size - 2.0).abs() < 1e-14);
        assert!((summary.max_weight_share - 2.0 / 3.0).abs() < 1e-15);
    }

    #[test]
    fn a_significant_shortfall_of_the_run_mean_weight_makes_it_unreliable() {
        let criteria = CollapseCriteria::default();
        let assess = |records: &[IterationRecord]| {
            Diagnostics::assess(records, &Termination::MaxIterations, &[], &criteria)
        };
        // Three batches of 100 at 0.999 ± 0.001: the run's mean weight is 0.999 with standard
        // error √3 · 100 · 0.001 / 300 = 0.000577, 1.7 standard errors short: not flagged.
        let noise: Vec<_> = (0..3).map(|i| record(i, 100, 0.999, 0.001)).collect();
        let healthy = assess(&noise);
        assert!(healthy.reliable, "{:?}", healthy.warnings);
        assert!((healthy.mean_weight - 0.999).abs() < 1e-12);
        assert!((healthy.mean_weight_std_error - 3f64.sqrt() / 3000.0).abs() < 1e-15);
        // At 0.98 ± 0.001 it is 0.02 / 0.000577 = 34.6 standard errors short.
        let short: Vec<_> = (0..3).map(|i| record(i, 100, 0.98, 0.001)).collect();
        let collapsed = assess(&short);
        assert!(!collapsed.reliable);
        assert_eq!(collapsed.warnings.len(), 1);
        let warning = &collapsed.warnings[0];
        assert_eq!(warning.kind, WarningKind::MeanWeightShortfall);
        assert!(
            warning
                .message
                .contains("0.980000 ± 5.77e-4, 34.6 standard errors below 1")
        );
        // Weights without spread below 1 are infinitely many standard errors short; exactly 1,
        // as on-policy, is no shortfall.
        let constant: Vec<_> = (0..2).map(|i| record(i, 100, 0.9, 0.0)).collect();
        assert!(
            assess(&constant).warnings[0]
                .message
                .contains("infinitely many")
        );
        let on_policy: Vec<_> = (0..2).map(|i| record(i, 100, 1.0, 0.0)).collect();
        assert!(assess(&on_policy).reliable);
        // 0.999 ± 0.0001 per batch over 100 batches: (0.999 − 1)/(10 · 0.0001 / 100) = −100
        // standard errors, but only 0.1% below 1, under the 0.2% margin (a heavy-tailed healthy
        // design looks like this); 0.997 is 0.3% below and flagged.
        let slight: Vec<_> = (0..100).map(|i| record(i, 100, 0.999, 0.0001)).collect();
        assert!(assess(&slight).reliable, "{:?}", assess(&slight).warnings);
        let beyond: Vec<_> = (0..100).map(|i| record(i, 100, 0.997, 0.0001)).collect();
        assert!(!assess(&beyond).reliable);
    }

    #[test]
    fn a_heavy_tail_is_reported_without_making_the_run_unreliable() {
        // Pareto weights u^(−0.9), u evenly spread: k̂ near 0.9, over 0.7.
        let n = 10_000;
        let log_weights: Vec<f64> = (0..n)
            .map(|i| -0.9 * ((i as f64 + 0.5) / n as f64).ln())
            .collect();
        let records: Vec<_> = (0..100).map(|i| record(i, 100, 1.0, 0.01)).collect();
        let diagnostics = Diagnostics::assess(
            &records,
            &Termination::MaxIterations,
            &log_weights,
            &CollapseCriteria::default(),
        );
        assert!(diagnostics.reliable);
        let k = diagnostics.pareto_k.unwrap();
        assert!(k > PARETO_K_UNRELIABLE, "{k}");
        assert_eq!(diagnostics.warnings.len(), 1);
        assert_eq!(diagnostics.warnings[0].kind, WarningKind::HeavyTail);
        assert!(diagnostics.warnings[0].message.contains("far too narrow"));
    }
}
