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
//!   the first batch's mean. For an unbiased estimator E\[OPE²\] ≥ ρ², so a batch whose
//!   estimates are all much smaller in size than the on-policy estimate of ρ has missed the
//!   trajectories that carry the value;
//! - **large steps**: an update whose sample KL exceeds a bound;
//! - **refused steps** and batches dropped for overflow, which are reported, not hidden.
//!
//! A run with any of the first three is not [`reliable`](Diagnostics::reliable). The thresholds
//! are [`CollapseCriteria`], with defaults set far from what healthy runs reach (SPEC §3).

use ope_core::OffPolicyData;
use ope_core::estimators::log_weight;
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
}

impl WeightSummary {
    /// The summary of the trajectory weights of `data`, computed in log space (the largest
    /// log-weight is subtracted first, so no weight overflows or underflows to a wrong ratio).
    pub fn of(data: &OffPolicyData) -> Self {
        let mut max = f64::NEG_INFINITY;
        for steps in data.trajectories() {
            max = max.max(log_weight(steps));
        }
        if !max.is_finite() {
            return Self {
                effective_sample_size: 0.0,
                max_weight_share: 1.0,
            };
        }
        let (mut sum, mut sum_sq) = (0.0, 0.0);
        for steps in data.trajectories() {
            let w = libm::exp(log_weight(steps) - max);
            sum += w;
            sum_sq += w * w;
        }
        Self {
            effective_sample_size: sum * sum / sum_sq,
            max_weight_share: 1.0 / sum,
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
}

impl Default for CollapseCriteria {
    /// ESS below 5% of the batch, one trajectory over half the weight, an uncentered variance
    /// below 10% of the first batch's squared mean, a step of KL over 0.5.
    fn default() -> Self {
        Self {
            min_ess_fraction: 0.05,
            max_weight_share: 0.5,
            min_uncentered_variance_ratio: 0.1,
            max_step_kl: 0.5,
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
    /// The problems found, in the order of their first iteration.
    pub warnings: Vec<Warning>,
}

impl Diagnostics {
    /// Examines the records of a run that ended with `termination`, with batches of
    /// `batch_size` trajectories.
    pub fn assess(
        records: &[IterationRecord],
        termination: &Termination,
        batch_size: usize,
        criteria: &CollapseCriteria,
    ) -> Self {
        let mut warnings = collapse_warnings(records, batch_size, criteria);
        let unreliable = !warnings.is_empty();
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
            warnings,
        }
    }
}

/// One warning for the refits of DR's model that failed, at the first of them.
fn model_warning(records: &[IterationRecord]) -> Option<Warning> {
    let mut failed = records.iter().filter_map(|r| {
        r.model_refit_error
            .as_ref()
            .map(|error| (r.iteration, error))
    });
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

/// The first batch that breaks each collapse criterion (effective sample size, dominant
/// weight, variance collapse, step KL), as warnings.
fn collapse_warnings(
    records: &[IterationRecord],
    batch_size: usize,
    criteria: &CollapseCriteria,
) -> Vec<Warning> {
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
    let k = batch_size as f64;
    first(
        WarningKind::LowEffectiveSampleSize,
        records
            .iter()
            .find(|r| r.effective_sample_size < criteria.min_ess_fraction * k)
            .map(|r| {
                (
                    r.iteration,
                    format!(
                        "iteration {}: the effective sample size of the batch is {:.2} of \
                         {batch_size} trajectories: the behavior policy has collapsed onto \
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
                        "iteration {}: an update moved the behavior policy by a KL of {:.3} \
                         per state (over {})",
                        r.iteration,
                        r.kl_step.unwrap_or(f64::NAN),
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

/// The first batch whose uncentered variance is below the criterion's fraction of the first
/// batch's squared mean, when that mean is clearly away from 0.
fn variance_collapse(
    records: &[IterationRecord],
    criteria: &CollapseCriteria,
) -> Option<(usize, String)> {
    let first = records.first()?;
    let (mean, std_error) = (first.batch_mean, first.std_error);
    if !(mean.abs() >= 3.0 * std_error && mean != 0.0) {
        return None;
    }
    let reference = mean * mean;
    records
        .iter()
        .find(|r| r.uncentered_variance < criteria.min_uncentered_variance_ratio * reference)
        .map(|r| {
            (
                r.iteration,
                format!(
                    "iteration {}: the batch's uncentered variance (1/k)Σ OPE² = {:.4} is {:.1}% \
                     of the first batch's squared mean {:.4}; an unbiased estimator has \
                     E[OPE²] ≥ ρ², so the batch missed the trajectories that carry the value",
                    r.iteration,
                    r.uncentered_variance,
                    100.0 * r.uncentered_variance / reference,
                    reference
                ),
            )
        })
}
