//! From trial records to MSE curves with confidence intervals, relative MSE to Monte Carlo on
//! paired trials, and the exact comparisons of the tabular domains.

use std::collections::BTreeMap;

use ope_core::stats::{Summary, Z_95, binomial_cdf, wilson_interval};
use serde::{Deserialize, Serialize};

use super::config::{Experiment, Purpose};
use super::run::{ExactBaselines, TrialRecord, Truth};

/// Per-iteration results of one method over its trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct MethodResults {
    /// The number of trials.
    pub(crate) n_trials: usize,
    /// Counted trajectories per trial after each iteration.
    pub(crate) n_trajectories: Vec<usize>,
    /// The mean over trials of the running estimate.
    pub(crate) mean_estimate: Vec<f64>,
    /// The mean over trials of (estimate − ρ)².
    pub(crate) mse: Vec<f64>,
    /// A 95% normal interval for the MSE (lower end clamped at 0).
    pub(crate) mse_ci95: Vec<[f64; 2]>,
    /// MSE / MSE of MC at the same iteration (same number of trajectories), on paired trials;
    /// `null` when the experiment has no MC.
    pub(crate) relative_mse: Vec<Option<f64>>,
    /// A 95% interval for the relative MSE (delta method on the log-ratio, paired trials).
    pub(crate) relative_mse_ci95: Vec<Option<[f64; 2]>>,
    /// The mean over trials of the batch's uncentered variance (1/k) Σ OPE².
    pub(crate) mean_uncentered_variance: Vec<f64>,
    /// How the trials ended, with counts.
    pub(crate) terminations: BTreeMap<String, usize>,
    /// Mean uncounted trajectories per trial (Oracle-CEM's scoring roll-outs).
    pub(crate) mean_extra_trajectories: f64,
    /// Tabular domains: mean and standard error over trials of the exact per-trajectory MSE of
    /// the final behavior policy, over the trials where it is finite.
    pub(crate) final_behavior_exact_mse: Option<[f64; 2]>,
    /// The number of trials whose final behavior policy has an exact MSE beyond f64.
    pub(crate) final_behavior_exact_mse_overflows: usize,
    /// The per-trajectory (martingale) MSE: the mean over trials, and over every counted
    /// trajectory of a trial, of (OPE − ρ)², less the truth's own variance (see
    /// [`per_trajectory_errors`]). For an unbiased method it is N times the MSE of the final
    /// estimate after N trajectories, measured with far less noise.
    pub(crate) per_trajectory_mse: f64,
    /// Its 95% normal interval over trials.
    pub(crate) per_trajectory_mse_ci95: [f64; 2],
    /// `per_trajectory_mse` / MC's on paired trials, with a 95% interval (delta method on the
    /// log-ratio); `null` without MC.
    pub(crate) relative_per_trajectory_mse: Option<f64>,
    /// Its 95% interval.
    pub(crate) relative_per_trajectory_mse_ci95: Option<[f64; 2]>,
    /// Per iteration: Σ_trials of the batch's mean (OPE − ρ)² over the same for MC (paired
    /// trials), how the behavior policy's MSE per trajectory moved; `null` without MC.
    pub(crate) relative_batch_mse: Vec<Option<f64>>,
    /// Trials whose diagnostics flag a collapsed behavior policy (not reliable).
    pub(crate) unreliable_trials: usize,
    /// Updates refused over all trials (the behavior policy was kept).
    pub(crate) refused_steps: usize,
    /// Per iteration: the mean over trials of KL(πe ‖ πb) over visited states, when the policy
    /// class has it.
    pub(crate) mean_kl_divergence: Vec<Option<f64>>,
    /// DR methods with a learned model, per iteration: the mean over trials of the held-out R²
    /// of the model the batch was estimated with on the batch's returns-to-go; `null` before
    /// the first refit and for other methods.
    #[serde(default)]
    pub(crate) mean_model_r_squared: Vec<Option<f64>>,
    /// With an exact truth: how often each interval method's final 95% interval and one-sided
    /// 95% lower bound held ρ over the trials, by the interval method's name; `{}` when the
    /// truth is a Monte Carlo estimate.
    #[serde(default)]
    pub(crate) coverage: BTreeMap<String, Coverage>,
}

/// How often one interval method's final interval held the exact ρ over a method's trials,
/// with 95% Wilson intervals (SPEC §7.6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct Coverage {
    /// The trials.
    pub(crate) n_trials: usize,
    /// Trials whose 95% interval contains ρ.
    pub(crate) covered: usize,
    /// `covered / n_trials`.
    pub(crate) coverage: f64,
    /// Its 95% Wilson interval.
    pub(crate) coverage_ci95: [f64; 2],
    /// Whether that interval lies entirely below 0.95: the interval covers significantly less
    /// often than it claims.
    pub(crate) below_level: bool,
    /// Trials whose one-sided 95% lower bound is at most ρ.
    pub(crate) lower_bound_holds: usize,
    /// `lower_bound_holds / n_trials`.
    pub(crate) lower_bound_coverage: f64,
    /// Its 95% Wilson interval.
    pub(crate) lower_bound_ci95: [f64; 2],
    /// Whether that interval lies entirely below 0.95.
    pub(crate) lower_bound_below_level: bool,
    /// The mean over trials of the 95% interval's width.
    pub(crate) mean_width: f64,
}

/// Whether `covered` of `n` is significantly below 0.95: the exact one-sided binomial test at
/// 2.5%, P(X ≤ covered) < 0.025 for X ~ Binomial(n, 0.95) (SPEC §7.6).
fn significantly_below(covered: usize, n: usize) -> anyhow::Result<bool> {
    Ok(binomial_cdf(covered, n, 0.95)? < 0.025)
}

/// The coverage of every interval method recorded in every trial, against an exact `truth`.
fn coverage(records: &[TrialRecord], truth: f64) -> anyhow::Result<BTreeMap<String, Coverage>> {
    let mut all = BTreeMap::new();
    let Some(first) = records.first() else {
        return Ok(all);
    };
    for name in first.intervals.keys() {
        let intervals: Vec<_> = records
            .iter()
            .filter_map(|r| r.intervals.get(name))
            .collect();
        if intervals.len() != records.len() {
            continue;
        }
        let n = intervals.len();
        let covered = intervals
            .iter()
            .filter(|i| i.ci95[0] <= truth && truth <= i.ci95[1])
            .count();
        let holds = intervals
            .iter()
            .filter(|i| i.lower_bound_95 <= truth)
            .count();
        let coverage_ci95 = wilson_interval(covered, n, 0.95)?;
        let lower_bound_ci95 = wilson_interval(holds, n, 0.95)?;
        all.insert(
            name.clone(),
            Coverage {
                n_trials: n,
                covered,
                coverage: covered as f64 / n as f64,
                coverage_ci95,
                below_level: significantly_below(covered, n)?,
                lower_bound_holds: holds,
                lower_bound_coverage: holds as f64 / n as f64,
                lower_bound_ci95,
                lower_bound_below_level: significantly_below(holds, n)?,
                mean_width: intervals.iter().map(|i| i.ci95[1] - i.ci95[0]).sum::<f64>() / n as f64,
            },
        );
    }
    Ok(all)
}

/// The aggregated results of one experiment: the content of `results.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Results {
    pub(crate) experiment: String,
    pub(crate) config: Experiment,
    pub(crate) truth: Truth,
    /// Method keys in report order.
    pub(crate) method_order: Vec<String>,
    pub(crate) methods: BTreeMap<String, MethodResults>,
    /// Tabular domains: the exact per-trajectory MSEs of MC and of the best softmax behavior
    /// policies.
    pub(crate) exact: Option<ExactBaselines>,
    /// Unbiasedness experiments: the test at every iteration, of the first method.
    pub(crate) unbiasedness: Option<bps::UnbiasednessCheck>,
    /// Unbiasedness experiments: the same test of every other method, by key.
    #[serde(default)]
    pub(crate) other_unbiasedness: BTreeMap<String, bps::UnbiasednessCheck>,
    /// Continuous comparisons: the initial state's share of Var(g) by nested Monte Carlo.
    #[serde(default)]
    pub(crate) initial_state: Option<ope_envs::InitialStateShare>,
}

/// The mean and sample variance (0 for one value) of `values`.
fn mean_and_variance(values: &[f64]) -> (f64, f64) {
    Summary::of(values).map_or((f64::NAN, 0.0), |s| {
        (s.mean, s.sample_variance.unwrap_or(0.0))
    })
}

/// Each batch's mean of (OPE − ρ̂)², from its mean m and uncentered variance U:
/// U − 2ρ̂m + ρ̂², less se² (the truth's variance).
///
/// With ρ̂ a Monte Carlo estimate of ρ with standard error se, independent of the trials,
/// E\[(x − ρ̂)²\] = E\[(x − ρ)²\] + se² for any x: subtracting se² removes the truth's own error in
/// expectation, for this and for the final-estimate measure alike.
fn batch_errors(record: &TrialRecord, truth: Truth) -> impl Iterator<Item = f64> + '_ {
    let (rho, se2) = (truth.value, truth.std_error * truth.std_error);
    record
        .uncentered_variance
        .iter()
        .zip(&record.batch_means)
        .map(move |(u, m)| u - 2.0 * rho * m + rho * rho - se2)
}

/// The per-trajectory squared error of each trial: the mean of its batches'
/// [`batch_errors`] (all batches have k trajectories). For an unbiased method each batch's
/// behavior policy depends only on earlier ones, so E\[(estimate_N − ρ)²\] =
/// (1/N²) Σ_j E\[Σ_{h ∈ batch j} (OPE_h − ρ)²\]: this is N times the final estimate's MSE.
fn per_trajectory_errors(records: &[TrialRecord], truth: Truth) -> Vec<f64> {
    records
        .iter()
        .map(|r| {
            let n = r.batch_means.len().max(1) as f64;
            batch_errors(r, truth).sum::<f64>() / n
        })
        .collect()
}

/// The running estimate of a trial at iteration i; a trial that ended early keeps its last
/// estimate (its data stops there).
fn estimate_at(record: &TrialRecord, i: usize) -> f64 {
    record.estimates[i.min(record.estimates.len() - 1)]
}

/// Aggregates the trials of every method of `experiment` (each list sorted by trial).
pub(crate) fn aggregate(
    experiment: &Experiment,
    truth: Truth,
    exact: Option<ExactBaselines>,
    initial_state: Option<ope_envs::InitialStateShare>,
    trials: &BTreeMap<String, Vec<TrialRecord>>,
) -> anyhow::Result<Results> {
    let iterations = experiment.iterations;
    let n_trajectories: Vec<usize> = (1..=iterations)
        .map(|i| i * experiment.batch_size)
        .collect();
    // Less the truth's variance: see `batch_errors`.
    let se2 = truth.std_error * truth.std_error;
    let squared_errors = |records: &[TrialRecord], i: usize| -> Vec<f64> {
        records
            .iter()
            .map(|r| (estimate_at(r, i) - truth.value).powi(2) - se2)
            .collect()
    };
    let mc = trials.get("mc");
    let mut methods = BTreeMap::new();
    for method in &experiment.methods {
        let records = trials
            .get(&method.key)
            .filter(|r| !r.is_empty())
            .ok_or_else(|| anyhow::anyhow!("{}: no trials of {}", experiment.name, method.key))?;
        let t = records.len() as f64;
        let mut results = MethodResults {
            n_trials: records.len(),
            n_trajectories: n_trajectories.clone(),
            mean_estimate: Vec::with_capacity(iterations),
            mse: Vec::with_capacity(iterations),
            mse_ci95: Vec::with_capacity(iterations),
            relative_mse: Vec::with_capacity(iterations),
            relative_mse_ci95: Vec::with_capacity(iterations),
            mean_uncentered_variance: Vec::with_capacity(iterations),
            terminations: BTreeMap::new(),
            mean_extra_trajectories: records
                .iter()
                .map(|r| r.n_extra_trajectories as f64)
                .sum::<f64>()
                / t,
            final_behavior_exact_mse: None,
            final_behavior_exact_mse_overflows: records
                .iter()
                .filter(|r| r.final_behavior_exact_mse_overflows)
                .count(),
            per_trajectory_mse: 0.0,
            per_trajectory_mse_ci95: [0.0, 0.0],
            relative_per_trajectory_mse: None,
            relative_per_trajectory_mse_ci95: None,
            relative_batch_mse: Vec::with_capacity(iterations),
            unreliable_trials: records.iter().filter(|r| !r.reliable).count(),
            refused_steps: records.iter().map(|r| r.refused_steps).sum(),
            mean_kl_divergence: Vec::with_capacity(iterations),
            mean_model_r_squared: Vec::with_capacity(iterations),
            coverage: if truth.std_error == 0.0 {
                coverage(records, truth.value)?
            } else {
                BTreeMap::new()
            },
        };
        let paired_mc = mc.filter(|mc| mc.len() == records.len());
        per_trajectory(&mut results, records, paired_mc, truth, iterations);
        for i in 0..iterations {
            let estimates: Vec<f64> = records.iter().map(|r| estimate_at(r, i)).collect();
            results
                .mean_estimate
                .push(estimates.iter().sum::<f64>() / t);
            let errors = squared_errors(records, i);
            let (mse, variance) = mean_and_variance(&errors);
            let half = Z_95 * (variance / t).sqrt();
            results.mse.push(mse);
            results.mse_ci95.push([(mse - half).max(0.0), mse + half]);
            let (ratio, interval) = match mc {
                Some(mc) if mc.len() == records.len() => {
                    paired_ratio(&errors, &squared_errors(mc, i))
                }
                _ => (None, None),
            };
            results.relative_mse.push(ratio);
            results.relative_mse_ci95.push(interval);
            let variances: Vec<f64> = records
                .iter()
                .filter_map(|r| r.uncentered_variance.get(i).copied())
                .collect();
            results
                .mean_uncentered_variance
                .push(variances.iter().sum::<f64>() / variances.len().max(1) as f64);
            let fits: Vec<f64> = records
                .iter()
                .filter_map(|r| r.model_r_squared.get(i).copied().flatten())
                .collect();
            results
                .mean_model_r_squared
                .push((!fits.is_empty()).then(|| fits.iter().sum::<f64>() / fits.len() as f64));
        }
        for record in records {
            *results
                .terminations
                .entry(record.termination.clone())
                .or_default() += 1;
        }
        let exact_final: Vec<f64> = records
            .iter()
            .filter_map(|r| r.final_behavior_exact_mse)
            .collect();
        if !exact_final.is_empty() {
            let (mean, variance) = mean_and_variance(&exact_final);
            let n = exact_final.len() as f64;
            results.final_behavior_exact_mse = Some([mean, (variance / n).sqrt()]);
        }
        methods.insert(method.key.clone(), results);
    }
    let check = |key: &str| -> anyhow::Result<bps::UnbiasednessCheck> {
        let estimates: Vec<Vec<f64>> = trials[key].iter().map(|r| r.estimates.clone()).collect();
        Ok(bps::check_estimates(
            &estimates,
            &n_trajectories,
            truth.value,
            truth.std_error,
            0.99,
        )?)
    };
    let mut other_unbiasedness = BTreeMap::new();
    let unbiasedness = if experiment.purpose == Purpose::Unbiasedness {
        for method in &experiment.methods[1..] {
            other_unbiasedness.insert(method.key.clone(), check(&method.key)?);
        }
        Some(check(&experiment.methods[0].key)?)
    } else {
        None
    };
    Ok(Results {
        experiment: experiment.name.clone(),
        config: experiment.clone(),
        truth,
        method_order: experiment.methods.iter().map(|m| m.key.clone()).collect(),
        methods,
        exact,
        unbiasedness,
        other_unbiasedness,
        initial_state,
    })
}

/// Fills the per-trajectory (martingale) measures of `results` and the mean KL per iteration.
fn per_trajectory(
    results: &mut MethodResults,
    records: &[TrialRecord],
    mc: Option<&Vec<TrialRecord>>,
    truth: Truth,
    iterations: usize,
) {
    let errors = per_trajectory_errors(records, truth);
    let (mean, variance) = mean_and_variance(&errors);
    let half = Z_95 * (variance / errors.len() as f64).sqrt();
    results.per_trajectory_mse = mean;
    results.per_trajectory_mse_ci95 = [(mean - half).max(0.0), mean + half];
    if let Some(mc) = mc {
        let (ratio, interval) = paired_ratio(&errors, &per_trajectory_errors(mc, truth));
        results.relative_per_trajectory_mse = ratio;
        results.relative_per_trajectory_mse_ci95 = interval;
    }
    let at = |records: &[TrialRecord], i: usize| -> Option<f64> {
        let mut total = 0.0;
        for r in records {
            total += batch_errors(r, truth).nth(i)?;
        }
        Some(total)
    };
    for i in 0..iterations {
        let ratio = mc.and_then(|mc| Some(at(records, i)? / at(mc, i)?));
        results
            .relative_batch_mse
            .push(ratio.filter(|r| r.is_finite()));
        let kls: Vec<f64> = records
            .iter()
            .filter_map(|r| r.kl_divergence.get(i).copied().flatten())
            .collect();
        results
            .mean_kl_divergence
            .push((kls.len() == records.len()).then(|| kls.iter().sum::<f64>() / kls.len() as f64));
    }
}

/// Ā/B̄ for paired samples a_t, b_t with a 95% interval from the delta method on log(Ā/B̄):
/// Var ≈ (s_a²/Ā² + s_b²/B̄² − 2 s_ab/(ĀB̄)) / T.
fn paired_ratio(a: &[f64], b: &[f64]) -> (Option<f64>, Option<[f64; 2]>) {
    let t = a.len() as f64;
    let (mean_a, var_a) = mean_and_variance(a);
    let (mean_b, var_b) = mean_and_variance(b);
    if !(mean_a > 0.0 && mean_b > 0.0) {
        return (None, None);
    }
    let ratio = mean_a / mean_b;
    if a.len() < 2 {
        return (Some(ratio), None);
    }
    let covariance = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - mean_a) * (y - mean_b))
        .sum::<f64>()
        / (t - 1.0);
    let log_variance = (var_a / (mean_a * mean_a) + var_b / (mean_b * mean_b)
        - 2.0 * covariance / (mean_a * mean_b))
        .max(0.0)
        / t;
    let half = Z_95 * log_variance.sqrt();
    (
        Some(ratio),
        Some([ratio * (-half).exp(), ratio * half.exp()]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domains::Domain;
    use crate::reproduce::config::{Method, MethodKind};

    fn record(method: &str, trial: usize, estimates: &[f64], termination: &str) -> TrialRecord {
        TrialRecord {
            experiment: "test".into(),
            method: method.into(),
            trial,
            seed: trial as u64,
            config_hash: 0,
            commit: "test".into(),
            n_trajectories: (1..=estimates.len()).map(|i| 10 * i).collect(),
            estimates: estimates.to_vec(),
            uncentered_variance: vec![1.0; estimates.len()],
            termination: termination.into(),
            termination_detail: String::new(),
            n_extra_trajectories: 0,
            final_behavior_exact_mse: None,
            final_behavior_exact_mse_overflows: false,
            batch_means: vec![1.0; estimates.len()],
            kl_divergence: vec![None; estimates.len()],
            reliable: true,
            refused_steps: 0,
            warnings: Vec::new(),
            model_r_squared: vec![None; estimates.len()],
            intervals: BTreeMap::new(),
        }
    }

    #[test]
    fn aggregate_matches_the_hand_computation() {
        let experiment = Experiment {
            name: "test".into(),
            purpose: Purpose::Comparison,
            domain: Domain::Gridworld,
            policy: "pi1".into(),
            methods: vec![
                Method {
                    key: "mc".into(),
                    kind: MethodKind::Mc,
                },
                Method {
                    key: "bpg".into(),
                    kind: MethodKind::Bpg {
                        update: bps::UpdateConfig::sgd(1e-4),
                    },
                },
            ],
            trials: 3,
            iterations: 2,
            batch_size: 10,
            seed: 0,
            initial_state_share: None,
        };
        let mut trials = BTreeMap::new();
        trials.insert(
            "mc".to_string(),
            vec![
                record("mc", 0, &[1.5, 1.2], "max_iterations"),
                record("mc", 1, &[0.5, 0.9], "max_iterations"),
                record("mc", 2, &[1.0, 1.0], "max_iterations"),
            ],
        );
        // Trial 1 of BPG stopped after one iteration: it keeps 0.8 at iteration 1.
        trials.insert(
            "bpg".to_string(),
            vec![
                record("bpg", 0, &[1.2, 1.1], "max_iterations"),
                record("bpg", 1, &[0.8], "support_lost"),
                record("bpg", 2, &[1.1, 1.0], "max_iterations"),
            ],
        );
        let truth = Truth {
            value: 1.0,
            std_error: 0.0,
        };
        let results = aggregate(&experiment, truth, None, None, &trials).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        let mc = &results.methods["mc"];
        // Iteration 0: squared errors 0.25, 0.25, 0 → MSE 1/6; sample variance 1/48, standard
        // error √(1/48/3) = 1/12, interval 1/6 ± 1.96/12.
        assert!(close(mc.mse[0], 1.0 / 6.0));
        assert!(close(mc.mse_ci95[0][0], 1.0 / 6.0 - Z_95 / 12.0));
        assert!(close(mc.mse_ci95[0][1], 1.0 / 6.0 + Z_95 / 12.0));
        // Iteration 1: 0.04, 0.01, 0 → 0.05/3.
        assert!(close(mc.mse[1], 0.05 / 3.0));
        assert!(close(mc.mean_estimate[1], (1.2 + 0.9 + 1.0) / 3.0));
        assert_eq!(mc.n_trajectories, vec![10, 20]);
        let bpg = &results.methods["bpg"];
        // Iteration 0: 0.04, 0.04, 0.01 → 0.03; relative to MC 0.03/(1/6) = 0.18.
        assert!(close(bpg.mse[0], 0.03));
        assert!(close(bpg.relative_mse[0].unwrap(), 0.18));
        // Iteration 1, with the carried 0.8: 0.01, 0.04, 0 → 0.05/3, the same as MC.
        assert!(close(bpg.mse[1], 0.05 / 3.0));
        assert!(close(bpg.relative_mse[1].unwrap(), 1.0));
        assert_eq!(bpg.terminations["support_lost"], 1);
        assert_eq!(bpg.terminations["max_iterations"], 2);
        assert_eq!(mc.relative_mse[1], Some(1.0));
    }

    #[test]
    fn per_trajectory_mse_matches_the_hand_computation() {
        // ρ̂ = 2 with standard error 0.5 (se² = 0.25). A batch's mean of (OPE − ρ̂)² less se² is
        // U − 2ρ̂m + ρ̂² − se² = U − 4m + 3.75:
        //   MC  trial 0: (m, U) = (1, 2), (3, 10) → 1.75, 1.75 → 1.75
        //   MC  trial 1: (2, 5), (2, 6)           → 0.75, 1.75 → 1.25
        //   BPG trial 0: (1, 2), (2, 4.5)         → 1.75, 0.25 → 1.0
        //   BPG trial 1: (2, 5), (2, 4.5)         → 0.75, 0.25 → 0.5
        let experiment = Experiment {
            name: "test".into(),
            purpose: Purpose::Comparison,
            domain: Domain::CartPoleSwingUp,
            policy: "pie".into(),
            methods: vec![
                Method {
                    key: "mc".into(),
                    kind: MethodKind::Mc,
                },
                Method {
                    key: "bpg".into(),
                    kind: MethodKind::Bpg {
                        update: bps::UpdateConfig::natural_automatic(0.01),
                    },
                },
            ],
            trials: 2,
            iterations: 2,
            batch_size: 10,
            seed: 0,
            initial_state_share: None,
        };
        let with = |method: &str, trial, means: [f64; 2], u: [f64; 2]| TrialRecord {
            batch_means: means.to_vec(),
            uncentered_variance: u.to_vec(),
            ..record(method, trial, &means, "max_iterations")
        };
        let mut trials = BTreeMap::new();
        trials.insert(
            "mc".to_string(),
            vec![
                with("mc", 0, [1.0, 3.0], [2.0, 10.0]),
                with("mc", 1, [2.0, 2.0], [5.0, 6.0]),
            ],
        );
        trials.insert(
            "bpg".to_string(),
            vec![
                with("bpg", 0, [1.0, 2.0], [2.0, 4.5]),
                with("bpg", 1, [2.0, 2.0], [5.0, 4.5]),
            ],
        );
        let truth = Truth {
            value: 2.0,
            std_error: 0.5,
        };
        let results = aggregate(&experiment, truth, None, None, &trials).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        let (mc, bpg) = (&results.methods["mc"], &results.methods["bpg"]);
        assert!(
            close(mc.per_trajectory_mse, 1.5),
            "{}",
            mc.per_trajectory_mse
        );
        assert!(close(bpg.per_trajectory_mse, 0.75));
        // Over trials: 1.0 and 0.5 have sample variance 0.125, standard error 0.25.
        assert!(close(bpg.per_trajectory_mse_ci95[0], 0.75 - Z_95 * 0.25));
        assert!(close(bpg.per_trajectory_mse_ci95[1], 0.75 + Z_95 * 0.25));
        // Ratio 0.75/1.5; log-variance (0.125/0.75² + 0.125/1.5² − 2·0.125/(0.75·1.5))/2 = 1/36.
        assert!(close(bpg.relative_per_trajectory_mse.unwrap(), 0.5));
        let [lo, hi] = bpg.relative_per_trajectory_mse_ci95.unwrap();
        assert!(close(lo, 0.5 * (-Z_95 / 6.0).exp()) && close(hi, 0.5 * (Z_95 / 6.0).exp()));
        // Per batch, summed over trials: (1.75 + 0.75)/(1.75 + 0.75) and (0.25 + 0.25)/3.5.
        assert!(close(bpg.relative_batch_mse[0].unwrap(), 1.0));
        assert!(close(bpg.relative_batch_mse[1].unwrap(), 1.0 / 7.0));
        // The final-estimate MSE less se² too: MC's estimates at iteration 1 are 3 and 2, so
        // ((3 − 2)² + 0 − 2·0.25)/2 = 0.25.
        assert!(close(mc.mse[1], 0.25));
    }

    #[test]
    fn coverage_counts_the_trials_whose_interval_holds_the_exact_truth() {
        use crate::reproduce::run::TrialInterval;
        let experiment = Experiment {
            name: "test".into(),
            purpose: Purpose::Comparison,
            domain: Domain::Gridworld,
            policy: "pi1".into(),
            methods: vec![Method {
                key: "mc".into(),
                kind: MethodKind::Mc,
            }],
            trials: 4,
            iterations: 1,
            batch_size: 10,
            seed: 0,
            initial_state_share: None,
        };
        // ρ = 1. Intervals [0.5, 1.5], [0.9, 1.0], [1.1, 2.0], [0, 3]: three hold 1 (the second
        // at its upper end), widths 1, 0.1, 0.9, 3 (mean 1.25). Lower bounds 0.6, 1.2, 1.0,
        // 0.1: three are at most 1.
        let with = |trial, ci95: [f64; 2], lower_bound_95| TrialRecord {
            intervals: [(
                "normal".to_string(),
                TrialInterval {
                    ci95,
                    lower_bound_95,
                },
            )]
            .into_iter()
            .collect(),
            ..record("mc", trial, &[1.0], "max_iterations")
        };
        let records = vec![
            with(0, [0.5, 1.5], 0.6),
            with(1, [0.9, 1.0], 1.2),
            with(2, [1.1, 2.0], 1.0),
            with(3, [0.0, 3.0], 0.1),
        ];
        let mut trials = BTreeMap::new();
        trials.insert("mc".to_string(), records);
        let exact = Truth {
            value: 1.0,
            std_error: 0.0,
        };
        let results = aggregate(&experiment, exact, None, None, &trials).unwrap();
        let coverage = results.methods["mc"].coverage["normal"];
        assert_eq!((coverage.n_trials, coverage.covered), (4, 3));
        assert_eq!(coverage.coverage, 0.75);
        assert_eq!(coverage.lower_bound_holds, 3);
        assert!((coverage.mean_width - 1.25).abs() < 1e-15);
        // Wilson at 3/4 with z = 1.959964: centre (0.75 + z²/8)/(1 + z²/4), half-width
        // z √(0.75·0.25/4 + z²/64)/(1 + z²/4): [0.3006, 0.9544], which holds 0.95.
        let [lo, hi] = coverage.coverage_ci95;
        assert!(
            (lo - 0.3006).abs() < 1e-4 && (hi - 0.9544).abs() < 1e-4,
            "{lo} {hi}"
        );
        assert!(!coverage.below_level);
        // 17 of 20 is not significantly below 0.95 (P(X ≤ 17) = 0.0755), 16 of 20 is
        // (0.0159), although the Wilson interval of 17/20 ends at 0.948.
        assert!(!significantly_below(17, 20).unwrap());
        assert!(significantly_below(16, 20).unwrap());
        // A Monte Carlo truth (std_error > 0) gives no coverage.
        let estimated = Truth {
            value: 1.0,
            std_error: 0.1,
        };
        let results = aggregate(&experiment, estimated, None, None, &trials).unwrap();
        assert!(results.methods["mc"].coverage.is_empty());
    }

    #[test]
    fn paired_ratio_of_identical_samples_is_exactly_one() {
        let a = [1.0, 2.0, 4.0];
        let (ratio, interval) = paired_ratio(&a, &a);
        assert_eq!(ratio, Some(1.0));
        // Perfectly correlated: the log-variance is 1/4·... − 2·... + ... = 0, so the interval
        // collapses to the point.
        let [lo, hi] = interval.unwrap();
        assert!((lo - 1.0).abs() < 1e-12 && (hi - 1.0).abs() < 1e-12);
    }

    #[test]
    fn paired_ratio_matches_the_hand_computation() {
        // a = (1, 3): mean 2, variance 2; b = (2, 2): mean 2, variance 0; covariance 0.
        // Ratio 1; log-variance (2/4 + 0 − 0)/2 = 0.25, half-width 1.96·0.5.
        let (ratio, interval) = paired_ratio(&[1.0, 3.0], &[2.0, 2.0]);
        assert_eq!(ratio, Some(1.0));
        let [lo, hi] = interval.unwrap();
        assert!((lo - (-Z_95 * 0.5f64).exp()).abs() < 1e-12);
        assert!((hi - (Z_95 * 0.5f64).exp()).abs() < 1e-12);
    }
}
