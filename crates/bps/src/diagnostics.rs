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
use ope_core::estimators::log_weight;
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
}

impl Default for CollapseCriteria {
    /// ESS below 5% of the batch, one trajectory over half the weight, an uncentered variance
    /// below 10% of the first batch's squared mean or, in 10% of the batches, 5 standard
    /// errors and 2% below its lower bound, a step of KL over 0.5.
    fn default() -> Self {
        Self {
            min_ess_fraction: 0.05,
            max_weight_share: 0.5,
            min_uncentered_variance_ratio: 0.1,
            max_step_kl: 0.5,
            variance_collapse_z: 5.0,
            variance_collapse_margin: 0.02,
            max_collapsed_batch_share: 0.1,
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
        }
    }

    fn warned(records: &[IterationRecord]) -> Option<Warning> {
        Diagnostics::assess(
            records,
            &Termination::MaxIterations,
            100,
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
