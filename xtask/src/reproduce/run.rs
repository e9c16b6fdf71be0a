//! Running one trial of one method of an experiment, and the record it leaves.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use bps::exact::ExactOracle;
use bps_cli::search::{RunSpec, run_search};
use ope_core::Estimator;
use ope_core::intervals::IntervalMethod;
use ope_envs::Gridworld;
use ope_policies::SoftmaxTable;
use serde::{Deserialize, Serialize};

use super::config::{Experiment, Method, MethodKind, trial_seed};
use crate::domains::{self, Loaded};

/// What one trial of one method leaves behind: enough to aggregate MSE curves, and nothing that
/// depends on the machine or the time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct TrialRecord {
    pub(crate) experiment: String,
    pub(crate) method: String,
    pub(crate) trial: usize,
    pub(crate) seed: u64,
    /// A hash of everything the trial's numbers depend on; a stored trial is reused only when
    /// it matches.
    pub(crate) config_hash: u64,
    /// The commit of the code that ran it (`-dirty` when the tree had uncommitted changes).
    pub(crate) commit: String,
    /// Counted trajectories after each iteration.
    pub(crate) n_trajectories: Vec<usize>,
    /// The running estimate after each iteration.
    pub(crate) estimates: Vec<f64>,
    /// The batch's uncentered variance (1/k) Σ OPE² at each iteration.
    pub(crate) uncentered_variance: Vec<f64>,
    /// Why the run ended (`max_iterations`, `support_lost`, ...).
    pub(crate) termination: String,
    /// The same, in words.
    pub(crate) termination_detail: String,
    /// Oracle-CEM's uncounted scoring trajectories.
    pub(crate) n_extra_trajectories: usize,
    /// Tabular domains: the exact per-trajectory MSE of the behavior policy the run ended with,
    /// for the estimator the method uses (IS for MC, BPG and Oracle-CEM; PDIS for PDIS-BPG,
    /// design and design-exact; none for the DR methods, whose model changes).
    pub(crate) final_behavior_exact_mse: Option<f64>,
    /// Whether that exact MSE is infinite or exceeds the range of f64 (the behavior policy
    /// gives some actions of πe zero or vanishing probability).
    pub(crate) final_behavior_exact_mse_overflows: bool,
    /// The mean of OPE over each iteration's batch: with the uncentered variance, each batch's
    /// mean of (OPE − ρ)², the per-trajectory (martingale) measure of the MSE.
    pub(crate) batch_means: Vec<f64>,
    /// Mean KL(πe ‖ πb) over visited states at each iteration, when the policy class has it.
    pub(crate) kl_divergence: Vec<Option<f64>>,
    /// `bps::Diagnostics::reliable`: false when the behavior policy collapsed.
    pub(crate) reliable: bool,
    /// Updates refused (the behavior policy was kept).
    pub(crate) refused_steps: usize,
    /// The diagnostics' warnings, in words.
    pub(crate) warnings: Vec<String>,
    /// DR methods with a learned model, at each iteration: the held-out R² of the model the
    /// batch was estimated with on the batch's returns-to-go (`None` before the first refit and
    /// for other methods).
    #[serde(default)]
    pub(crate) model_r_squared: Vec<Option<f64>>,
    /// The final estimate's 95% interval and one-sided 95% lower bound by every interval
    /// method that applies to the method's values (SPEC §1.7), by the method's name; empty on
    /// the continuous domains, whose truth is not exact and whose coverage is not reported.
    #[serde(default)]
    pub(crate) intervals: BTreeMap<String, TrialInterval>,
}

/// The final interval of a trial by one interval method.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct TrialInterval {
    /// The two-sided 95% interval.
    pub(crate) ci95: [f64; 2],
    /// The one-sided 95% lower bound.
    pub(crate) lower_bound_95: f64,
}

/// Every interval method's final interval of a run of `kind` on `loaded`: the bounded methods
/// only where the values have known bounds (Monte Carlo).
fn final_intervals(
    loaded: &Loaded,
    kind: &MethodKind,
    report: &bps::RunReport,
) -> Result<BTreeMap<String, TrialInterval>> {
    let bounds = bps_cli::intervals::value_bounds(loaded, kind);
    let mut intervals = BTreeMap::new();
    for method in IntervalMethod::ALL {
        if method.needs_bounds() && bounds.is_none() {
            continue;
        }
        let confidence = report.confidence_bounds(method, bounds)?;
        let interval = TrialInterval {
            ci95: confidence.interval(0.95)?,
            lower_bound_95: confidence.lower_bound(0.95)?,
        };
        // The bootstrap is unbounded on values with too few distinct ones (tiny batches); JSON
        // has no infinity, and such a trial leaves that method out of the coverage.
        if interval
            .ci95
            .iter()
            .chain([&interval.lower_bound_95])
            .all(|x| x.is_finite())
        {
            intervals.insert(method.name().to_string(), interval);
        }
    }
    Ok(intervals)
}

/// The ground truth ρ(πe) with its standard error (0 when exact).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct Truth {
    pub(crate) value: f64,
    pub(crate) std_error: f64,
}

/// Exact per-trajectory MSEs of a tabular experiment (SPEC §7 and the exact oracle).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct ExactBaselines {
    /// Var(g) under πe: the per-trajectory MSE of on-policy MC.
    pub(crate) mc: f64,
    /// The per-trajectory MSE of IS under the best softmax behavior policy.
    pub(crate) best_is: f64,
    /// The same for PDIS.
    pub(crate) best_pdis: f64,
    /// (E|g|)² − ρ²: no behavior distribution at all does better with IS.
    pub(crate) is_floor: Option<f64>,
    /// The per-trajectory MSE of PDIS under the variance-optimal time-dependent behavior
    /// (`bps::design` at its default ε): the optimum over all Markov behaviors.
    #[serde(default)]
    pub(crate) design_pdis: Option<f64>,
}

/// Loads the domain and the shipped evaluation policy of `experiment`, and the bytes of the
/// policy's file (part of every trial's configuration hash).
pub(crate) fn load(experiment: &Experiment) -> Result<(Loaded, Vec<u8>)> {
    let domain = experiment.domain;
    let dir = domains::shipped_policies_dir();
    let policy = domains::resolve_policy(domain, &experiment.policy, &dir)?;
    let path = dir.join(domain.shipped_file(&experiment.policy));
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok((Loaded::new(domain, policy)?, bytes))
}

/// ρ(πe): exact for the gridworlds, the shipped Monte Carlo value otherwise.
pub(crate) fn truth(loaded: &Loaded, experiment: &Experiment) -> Result<Truth> {
    match loaded {
        Loaded::Tabular { policy, .. } => Ok(Truth {
            value: domains::exact_value(experiment.domain, policy)?,
            std_error: 0.0,
        }),
        _ => {
            let (value, std_error) = domains::shipped_truth(experiment.domain, &experiment.policy)?;
            Ok(Truth { value, std_error })
        }
    }
}

/// The initial state's share of Var(g) under πe by nested Monte Carlo, for an experiment that
/// asks for it (SPEC §3.12); seeded from the experiment's seed and name.
pub(crate) fn initial_state_share(
    loaded: &Loaded,
    experiment: &Experiment,
) -> Result<Option<ope_envs::InitialStateShare>> {
    let Some([n_starts, n_returns]) = experiment.initial_state_share else {
        return Ok(None);
    };
    let seed = ope_core::seeding::derive_seed(
        experiment.seed,
        &[super::config::fnv1a(experiment.name.as_bytes()), u64::MAX],
    );
    let share = match loaded {
        Loaded::Tabular { gridworld, policy } => {
            ope_envs::initial_state_share(gridworld, policy, n_starts, n_returns, seed)
        }
        Loaded::CartPole {
            environment,
            policy,
        } => ope_envs::initial_state_share(environment, policy, n_starts, n_returns, seed),
        Loaded::Acrobot {
            environment,
            policy,
        } => ope_envs::initial_state_share(environment, policy, n_starts, n_returns, seed),
    };
    Ok(Some(share?))
}

/// The exact per-trajectory MSEs of MC and of the best softmax behavior policies.
pub(crate) fn exact_baselines(loaded: &Loaded) -> Result<Option<ExactBaselines>> {
    let Loaded::Tabular { gridworld, policy } = loaded else {
        return Ok(None);
    };
    let table = policy.probability_matrix();
    let best = |estimator| -> Result<f64> {
        let oracle = ExactOracle::new(gridworld.mdp(), table, estimator, None)?;
        let best = oracle.best_behavior(
            policy.theta(),
            policy.temperature(),
            bps::exact::DescentConfig::default(),
        )?;
        Ok(best.mse.mse_per_trajectory)
    };
    let is = ExactOracle::new(gridworld.mdp(), table, Estimator::Is, None)?;
    let design = bps::design::optimal_behavior(
        gridworld.mdp(),
        table,
        Estimator::Pdis,
        None,
        bps::design::DesignConfig::default(),
    )?;
    Ok(Some(ExactBaselines {
        mc: is.mse(table)?.mse_per_trajectory,
        best_is: best(Estimator::Is)?,
        best_pdis: best(Estimator::Pdis)?,
        is_floor: is.importance_sampling_floor(),
        design_pdis: Some(design.mse.mse_per_trajectory),
    }))
}

/// Runs trial `trial` of `method`.
pub(crate) fn run_trial(
    loaded: &Loaded,
    experiment: &Experiment,
    method: &Method,
    trial: usize,
    config_hash: u64,
) -> Result<TrialRecord> {
    let seed = trial_seed(experiment, trial);
    let spec = RunSpec {
        kind: method.kind,
        iterations: experiment.iterations,
        batch_size: experiment.batch_size,
        seed,
    };
    let report = run_search(loaded, &spec, &mut |_| {})?;
    let final_mse = match loaded {
        Loaded::Tabular { gridworld, policy } => {
            final_behavior_mse(gridworld, policy, method, &report.behavior_parameters)
        }
        _ => Ok(None),
    };
    let (final_behavior_exact_mse, final_behavior_exact_mse_overflows) = match final_mse {
        Ok(mse) => (mse, false),
        // A behavior policy that gives an action of πe probability 0 (or so little that the
        // second moment leaves f64) has an infinite exact MSE: recorded, not fatal.
        Err(bps::Error::NumericalOverflow(_) | bps::Error::InfiniteSecondMoment { .. }) => {
            (None, true)
        }
        Err(error) => return Err(error.into()),
    };
    // Coverage needs an exact ρ: where the truth is a Monte Carlo estimate (the continuous
    // domains) no interval is reported, and the bootstrap's 2,000 resamples of 7,500–15,000
    // values would only cost time.
    let intervals = match loaded {
        Loaded::Tabular { .. } => final_intervals(loaded, &method.kind, &report)?,
        _ => BTreeMap::new(),
    };
    Ok(TrialRecord {
        experiment: experiment.name.clone(),
        method: method.key.clone(),
        trial,
        seed,
        config_hash,
        commit: super::git_commit(),
        n_trajectories: report.records.iter().map(|r| r.n_trajectories).collect(),
        estimates: report.records.iter().map(|r| r.estimate).collect(),
        uncentered_variance: report
            .records
            .iter()
            .map(|r| r.uncentered_variance)
            .collect(),
        termination: report.termination.name().into(),
        termination_detail: report.termination.to_string(),
        n_extra_trajectories: report.last().n_extra_trajectories,
        final_behavior_exact_mse,
        final_behavior_exact_mse_overflows,
        batch_means: report.records.iter().map(|r| r.batch_mean).collect(),
        kl_divergence: report.records.iter().map(|r| r.kl_divergence).collect(),
        reliable: report.diagnostics.reliable,
        refused_steps: report.diagnostics.refused_steps,
        warnings: report
            .diagnostics
            .warnings
            .iter()
            .map(|w| w.message.clone())
            .collect(),
        model_r_squared: report.records.iter().map(|r| r.model_r_squared).collect(),
        intervals,
    })
}

/// The exact per-trajectory MSE of the behavior policy a tabular run ended with.
fn final_behavior_mse(
    gridworld: &Gridworld,
    evaluation: &SoftmaxTable,
    method: &Method,
    parameters: &[f64],
) -> Result<Option<f64>, bps::Error> {
    let estimator = match method.kind {
        MethodKind::Mc | MethodKind::Bpg { .. } | MethodKind::OracleCem => Estimator::Is,
        MethodKind::PdisBpg { .. } | MethodKind::Design { .. } | MethodKind::DesignExact { .. } => {
            Estimator::Pdis
        }
        MethodKind::Dr { .. } | MethodKind::DrBpg { .. } | MethodKind::DrDesign { .. } => {
            return Ok(None);
        }
    };
    let oracle = ExactOracle::new(
        gridworld.mdp(),
        evaluation.probability_matrix(),
        estimator,
        None,
    )?;
    // A design method's behavior is a time-dependent table (one softmax per step, τ = 1).
    let temperature = if method.kind.design_config().is_some() {
        1.0
    } else {
        evaluation.temperature()
    };
    let behavior = bps::exact::softmax_table(parameters, evaluation.n_actions(), temperature)?;
    Ok(Some(
        oracle.mse_time_dependent(&behavior)?.mse_per_trajectory,
    ))
}
