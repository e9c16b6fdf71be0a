//! The executor: owns the iteration loop of a [`BehaviorSearch`] method, the stopping rules,
//! the observers and the accounting, and turns what happened into a [`RunReport`].

use ope_core::intervals::{BatchedValues, ConfidenceBounds, IntervalMethod, IntervalOptions};
use ope_core::space::check_compatible;
use ope_core::stats::RunningMoments;
use ope_core::{DifferentiablePolicy, Environment, Trajectory};
use serde::{Deserialize, Serialize};

use crate::collect::{Batch, Collector, DEFAULT_N_CHUNKS};
use crate::diagnostics::{CollapseCriteria, Diagnostics, WeightSummary};
use crate::method::{BehaviorSearch, Context, IterationOutcome, Update};
use crate::stopping::{Decision, StoppingRule};
use crate::{Error, Result};

/// What is being estimated, with what budget per iteration and which seed.
pub struct Problem<'a, E, P> {
    /// The environment.
    pub environment: &'a E,
    /// πe.
    pub evaluation_policy: &'a P,
    /// k, trajectories per iteration (at least 2).
    pub batch_size: usize,
    /// The run's seed.
    pub seed: u64,
}

/// Why a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Termination {
    /// The iteration limit was reached.
    MaxIterations,
    /// A [`crate::stopping::TrajectoryBudget`] was spent.
    TrajectoryBudget,
    /// The smoothed uncentered variance stopped decreasing
    /// ([`crate::stopping::VarianceStalled`] with [`crate::stopping::StallAction::Stop`]).
    VarianceStalled,
    /// The caller asked the run to stop ([`crate::stopping::Interrupt`]: Ctrl-C in Python).
    Interrupted,
    /// An iteration's data could not be represented (an importance weight or a gradient
    /// coefficient overflowed); that batch is not part of the estimate. Dropping a batch
    /// because of its own values selects against large estimates, so the run's estimate is no
    /// longer exactly unbiased; a run that ends this way has a step size or behavior policy far
    /// outside what the estimator can represent, and its report says so.
    NumericalOverflow {
        /// The iteration whose batch was dropped.
        iteration: usize,
        /// The error.
        message: String,
    },
    /// The run has not ended: an ask/tell search ([`crate::ask_tell`]) goes on as long as its
    /// user tells it batches.
    Open,
}

impl Termination {
    /// A short, stable name (`"max_iterations"`, `"support_lost"`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Termination::MaxIterations => "max_iterations",
            Termination::TrajectoryBudget => "trajectory_budget",
            Termination::VarianceStalled => "variance_stalled",
            Termination::Interrupted => "interrupted",
            Termination::NumericalOverflow { .. } => "numerical_overflow",
            Termination::Open => "open",
        }
    }
}

impl std::fmt::Display for Termination {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Termination::MaxIterations => write!(f, "reached the iteration limit"),
            Termination::TrajectoryBudget => write!(f, "spent the trajectory budget"),
            Termination::VarianceStalled => {
                write!(f, "the uncentered variance stopped decreasing")
            }
            Termination::Interrupted => write!(f, "interrupted"),
            Termination::NumericalOverflow { iteration, message } => {
                write!(f, "iteration {iteration}: {message}; the batch was dropped")
            }
            Termination::Open => write!(f, "open: waiting for the next batch"),
        }
    }
}

/// What the executor records after every iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    /// The iteration, from 0.
    pub iteration: usize,
    /// Counted trajectories so far, this iteration's included.
    pub n_trajectories: usize,
    /// Counted environment steps so far.
    pub n_steps: usize,
    /// Uncounted trajectories so far (Oracle-CEM's scoring roll-outs).
    pub n_extra_trajectories: usize,
    /// Uncounted environment steps so far.
    pub n_extra_steps: usize,
    /// The mean of OPE over this iteration's batch.
    pub batch_mean: f64,
    /// The running estimate: the mean of OPE(H_j, θ_j) over every counted trajectory so far,
    /// each weighted by the policy that produced it (SPEC §3; unbiased).
    pub estimate: f64,
    /// The naive standard error of that mean (the terms are unbiased but not independent).
    pub std_error: f64,
    /// (1/k) Σ OPE² over this batch: an estimate of E\[OPE²\] under this iteration's behavior
    /// policy, which the search is lowering.
    pub uncentered_variance: f64,
    /// The standard error of that mean over the batch, sd(OPE²)/√k: how far the batch's
    /// (1/k) Σ OPE² may be from E\[OPE²\] by chance (the variance-collapse test uses it).
    pub uncentered_variance_std_error: f64,
    /// ‖ĝ‖₂, for gradient methods.
    pub gradient_norm: Option<f64>,
    /// Mean KL(πe ‖ πb) over visited states, when the policy class has it.
    pub kl_divergence: Option<f64>,
    /// What happened to the behavior policy.
    pub update: Update,
    /// The sample KL(π_old ‖ π_new) of the update taken after this batch (of the last step
    /// tried when it was refused), for update rules and policy classes that have it.
    pub kl_step: Option<f64>,
    /// The trust-region radius δ of that update (the natural rule).
    pub trust_radius: Option<f64>,
    /// The effective sample size (Σw)²/Σw² of this batch's importance weights.
    pub effective_sample_size: f64,
    /// The largest share of this batch's importance weight carried by one trajectory.
    pub max_weight_share: f64,
    /// DR methods with a learned model: the R² of the model this batch was estimated with
    /// (fitted on earlier batches only) on this batch's returns-to-go, a held-out measure
    /// ([`ope_core::OffPolicyData::model_r_squared`]); `None` without a model or before its
    /// first successful refit.
    #[serde(default)]
    pub model_r_squared: Option<f64>,
    /// DR methods: why the model's refit after this batch failed, when it did; the model of
    /// the last successful refit was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_refit_failure: Option<crate::method::RefitFailure>,
    /// The mean importance weight (1/k) Σ_j w_j of this batch: 1 in expectation under any
    /// behavior policy that covers πe (SPEC §3.7).
    pub mean_weight: f64,
    /// Its standard error.
    pub mean_weight_std_error: f64,
}

/// Sees every iteration's record as it is made (for progress bars, logs, files).
pub trait Observer: Send {
    /// Called after every iteration.
    fn observe(&mut self, record: &IterationRecord);
}

impl<F: FnMut(&IterationRecord) + Send> Observer for F {
    fn observe(&mut self, record: &IterationRecord) {
        self(record)
    }
}

/// The result of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// The method's name.
    pub method: String,
    /// One record per completed iteration.
    pub records: Vec<IterationRecord>,
    /// Why the run ended.
    pub termination: Termination,
    /// The iteration at which a stopping rule froze the behavior policy, if one did.
    pub frozen_at: Option<usize>,
    /// The behavior policy's parameters at the end.
    pub behavior_parameters: Vec<f64>,
    /// Whether to trust the estimate: collapse of the behavior policy, refused steps.
    pub diagnostics: Diagnostics,
    /// OPE(H_j, θ_i) of every counted trajectory, batch by batch: what the running estimate
    /// averages, and what [`RunReport::confidence_bounds`] computes an interval from.
    pub values: BatchedValues,
    /// The run's seed ([`Problem::seed`]); the bootstrap of the final interval draws from a
    /// stream of its own.
    pub seed: u64,
}

impl RunReport {
    /// The last record.
    pub fn last(&self) -> &IterationRecord {
        self.records
            .last()
            .expect("a report has at least one iteration")
    }

    /// The confidence bounds of the final estimate by `method` (SPEC §1.7), from the values of
    /// every batch, with `bounds` on every value for the bounded methods (for Monte Carlo, the
    /// range of the returns). The bootstrap resamples within each batch, which keeps it valid
    /// for data whose behavior policy depends on earlier batches; it draws its
    /// [`DEFAULT_BOOTSTRAP_RESAMPLES`](ope_core::intervals::DEFAULT_BOOTSTRAP_RESAMPLES)
    /// resamples from a stream of the run's seed, so the interval is the same for any number of
    /// threads.
    ///
    /// ```
    /// use bps::{Executor, OnPolicy, Problem};
    /// use ope_core::intervals::IntervalMethod;
    /// use ope_envs::Gridworld;
    /// use ope_policies::SoftmaxTable;
    ///
    /// let gridworld = Gridworld::deterministic();
    /// let policy = SoftmaxTable::uniform(16, 4)?;
    /// let problem = Problem { environment: &gridworld, evaluation_policy: &policy, batch_size: 50, seed: 3 };
    /// let report = Executor::new(problem, OnPolicy::monte_carlo(&policy), 4).run()?;
    /// let bounds = report.confidence_bounds(IntervalMethod::Bootstrap, None)?;
    /// let [lo, hi] = bounds.interval(0.95)?;
    /// assert!(lo < report.last().estimate && report.last().estimate < hi);
    /// assert!(bounds.lower_bound(0.95)? > lo);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// # Errors
    /// As [`ConfidenceBounds::new`]: a bounded method without bounds, or values outside them.
    pub fn confidence_bounds(
        &self,
        method: IntervalMethod,
        bounds: Option<[f64; 2]>,
    ) -> Result<ConfidenceBounds<'_>> {
        let options = IntervalOptions {
            bounds,
            seed: ope_core::seeding::derive_seed(self.seed, &[crate::method::stream::INTERVALS]),
            ..IntervalOptions::default()
        };
        Ok(ConfidenceBounds::new(&self.values, method, &options)?)
    }

    /// The per-trajectory squared error of the run against a known value ρ,
    ///
    /// (1/N) Σ_j Σ_{h ∈ batch j} (OPE_h − ρ)² = Σ_j k_j (U_j − 2ρ m_j + ρ²) / Σ_j k_j,
    ///
    /// from each batch's mean m_j and uncentered variance U_j. For an unbiased method each
    /// batch's behavior policy depends only on earlier batches, so the expected squared error
    /// of the final running mean is (1/N²) Σ_j E\[Σ_h (OPE_h − ρ)²\]: this average, divided by
    /// N, estimates the final estimate's MSE with far less noise than its own squared error.
    pub fn squared_error_per_trajectory(&self, truth: f64) -> f64 {
        let mut previous = 0;
        let (mut total, mut n) = (0.0, 0usize);
        for record in &self.records {
            let k = record.n_trajectories - previous;
            previous = record.n_trajectories;
            let batch =
                record.uncentered_variance - 2.0 * truth * record.batch_mean + truth * truth;
            total += k as f64 * batch;
            n += k;
        }
        total / n.max(1) as f64
    }
}

/// Runs a method until its iteration limit or a stopping rule ends it.
pub struct Executor<'a, E, P, M>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    problem: Problem<'a, E, P>,
    method: M,
    max_iterations: usize,
    rules: Vec<Box<dyn StoppingRule + 'a>>,
    observers: Vec<Box<dyn Observer + 'a>>,
    criteria: CollapseCriteria,
}

/// The running totals of a run.
#[derive(Default, Clone)]
struct Totals {
    running: RunningMoments,
    n_steps: usize,
    n_extra_trajectories: usize,
    n_extra_steps: usize,
    /// Every counted value, batch by batch.
    values: BatchedValues,
    /// The log-weight of every counted trajectory, for the Pareto k̂.
    log_weights: Vec<f64>,
}

impl Totals {
    /// The log-weight of every counted trajectory so far.
    pub(crate) fn log_weights(&self) -> &[f64] {
        &self.log_weights
    }

    /// Every counted value so far, batch by batch.
    pub(crate) fn values(&self) -> &BatchedValues {
        &self.values
    }

    /// Adds an iteration's outcome to the totals and turns it into its record; `data` is the
    /// batch's estimator inputs. The totals are unchanged when it fails.
    pub(crate) fn record(
        &mut self,
        iteration: usize,
        outcome: IterationOutcome,
        data: &ope_core::OffPolicyData,
    ) -> Result<IterationRecord> {
        let k = outcome.values.len();
        let batch_sum: f64 = outcome.values.iter().sum();
        let batch_sum_sq: f64 = outcome.values.iter().map(|v| v * v).sum();
        let mut squares = ope_core::stats::RunningMoments::default();
        for &v in &outcome.values {
            squares.push(v * v);
        }
        let uncentered_variance_std_error = squares.std_error().unwrap_or(0.0);
        if !(batch_sum.is_finite() && batch_sum_sq.is_finite()) {
            return Err(ope_core::Error::NonFinite {
                what: "sum of squared estimates of the batch",
                value: batch_sum_sq,
                trajectory: 0,
                step: 0,
            }
            .into());
        }
        for &v in &outcome.values {
            self.running.push(v);
        }
        self.values.push_batch(&outcome.values);
        let log_weights = data.log_weights();
        self.log_weights.extend_from_slice(&log_weights);
        self.n_steps += outcome.n_steps;
        self.n_extra_trajectories += outcome.n_extra_trajectories;
        self.n_extra_steps += outcome.n_extra_steps;
        let weights = WeightSummary::of_log_weights(&log_weights);
        Ok(IterationRecord {
            iteration,
            n_trajectories: self.running.count() as usize,
            n_steps: self.n_steps,
            n_extra_trajectories: self.n_extra_trajectories,
            n_extra_steps: self.n_extra_steps,
            batch_mean: batch_sum / k as f64,
            estimate: self.running.mean(),
            std_error: self.running.std_error().unwrap_or(0.0),
            uncentered_variance: batch_sum_sq / k as f64,
            uncentered_variance_std_error,
            gradient_norm: outcome.gradient_norm,
            kl_divergence: outcome.kl_divergence,
            update: outcome.update,
            kl_step: outcome.step.and_then(|s| s.kl),
            trust_radius: outcome.step.and_then(|s| s.radius),
            effective_sample_size: weights.effective_sample_size,
            max_weight_share: weights.max_weight_share,
            model_r_squared: outcome.model.as_ref().and_then(|m| m.held_out_r_squared),
            model_refit_failure: outcome.model.and_then(|m| m.refit_failure),
            mean_weight: weights.mean_weight,
            mean_weight_std_error: weights.mean_weight_std_error,
        })
    }
}

impl<'a, E, P, M> Executor<'a, E, P, M>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
    M: BehaviorSearch<E, P>,
{
    /// An executor running `method` on `problem` for at most `max_iterations` iterations.
    pub fn new(problem: Problem<'a, E, P>, method: M, max_iterations: usize) -> Self {
        Self {
            problem,
            method,
            max_iterations,
            rules: Vec::new(),
            observers: Vec::new(),
            criteria: CollapseCriteria::default(),
        }
    }

    /// Adds a stopping rule; rules are consulted in the order added after every iteration.
    pub fn with_rule(mut self, rule: impl StoppingRule + 'a) -> Self {
        self.rules.push(Box::new(rule));
        self
    }

    /// Adds an observer.
    pub fn with_observer(mut self, observer: impl Observer + 'a) -> Self {
        self.observers.push(Box::new(observer));
        self
    }

    /// Replaces the thresholds past which [`RunReport::diagnostics`] calls the run collapsed.
    pub fn with_collapse_criteria(mut self, criteria: CollapseCriteria) -> Self {
        self.criteria = criteria;
        self
    }

    fn validate(&self) -> Result<()> {
        if self.problem.batch_size < 2 {
            return Err(Error::InvalidConfig {
                name: "batch_size",
                reason: format!(
                    "need at least 2 trajectories per iteration, got {}",
                    self.problem.batch_size
                ),
            });
        }
        if self.max_iterations == 0 {
            return Err(Error::InvalidConfig {
                name: "max_iterations",
                reason: "need at least one iteration".into(),
            });
        }
        // Shapes once, here, so that a policy of the wrong size is an error and never an index
        // out of range inside a worker.
        check_compatible(
            self.problem.environment,
            self.problem.evaluation_policy,
            "evaluation policy",
        )?;
        check_compatible(
            self.problem.environment,
            self.method.behavior_policy(),
            "behavior policy",
        )?;
        Ok(())
    }

    /// Runs the search: a loop of one step on batches it rolls out, the same
    /// step an ask/tell search ([`crate::AskTell::tell`]) takes on batches it is told, with the
    /// stopping rules and observers consulted after every iteration.
    ///
    /// A step the method's update rule refuses keeps the behavior policy and the run goes on
    /// (see [`Update::Refused`]); [`RunReport::diagnostics`] counts them and says whether the
    /// behavior policy collapsed.
    ///
    /// # Errors
    /// A bad configuration (k < 2, no iterations, a policy whose observations or actions do
    /// not fit the environment: [`ope_core::Error::ShapeMismatch`]), an environment or model error, or a
    /// numerical overflow in the very first iteration (when there is no estimate to report).
    pub fn run(mut self) -> Result<RunReport> {
        self.validate()?;
        let Problem {
            environment,
            evaluation_policy,
            batch_size,
            seed,
        } = self.problem;
        // Reserved up to a bound: a huge iteration limit must not allocate before it runs.
        let mut state = SearchState::new(self.method, self.max_iterations.min(4096));
        let mut frozen_at = None;
        let mut termination = Termination::MaxIterations;
        for iteration in 0..self.max_iterations {
            let collecting_parameters = state.method.behavior_policy().parameters().to_vec();
            match state.advance(environment, evaluation_policy, batch_size, seed, None) {
                Ok(()) => {}
                Err(error) if !state.records.is_empty() => match overflow(error) {
                    Ok(message) => {
                        termination = Termination::NumericalOverflow { iteration, message };
                        break;
                    }
                    Err(error) => return Err(error),
                },
                Err(error) => return Err(error),
            }
            let record = state.records.last().expect("just advanced");
            for observer in &mut self.observers {
                observer.observe(record);
            }
            if let Some(reason) = consult_rules(
                &mut self.rules,
                &mut state.method,
                record,
                &collecting_parameters,
                iteration,
                &mut frozen_at,
            )? {
                termination = reason;
                break;
            }
        }
        Ok(state.report(termination, frozen_at, seed, &self.criteria))
    }
}

/// Consults the stopping rules after an iteration; returns the termination if one ends the
/// run.
fn consult_rules<E, P, M>(
    rules: &mut [Box<dyn StoppingRule + '_>],
    method: &mut M,
    record: &IterationRecord,
    collecting_parameters: &[f64],
    iteration: usize,
    frozen_at: &mut Option<usize>,
) -> Result<Option<Termination>>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
    M: BehaviorSearch<E, P>,
{
    for rule in rules {
        match rule.check(record, collecting_parameters) {
            Decision::Continue => {}
            Decision::Freeze(parameters) => {
                if frozen_at.is_none() {
                    method.freeze(&parameters)?;
                    *frozen_at = Some(iteration);
                }
            }
            Decision::Stop(reason) => return Ok(Some(reason)),
        }
    }
    Ok(None)
}

/// One search in progress: the method, the collection buffers, the running totals and one
/// record per batch. Every run is a loop over [`SearchState::advance`]: the [`Executor`] on
/// batches it rolls out, [`crate::AskTell`] on batches it is told. The two differ only in
/// where a batch's trajectories come from, so the same trajectories give the same estimates
/// and the same next behavior to the bit.
pub(crate) struct SearchState<E, P, M>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// The method, whose behavior policy runs the next batch.
    pub(crate) method: M,
    /// Collection buffers, reused across batches.
    collector: Collector<E, P>,
    /// The last batch.
    batch: Batch<E::Observation, E::Action>,
    totals: Totals,
    /// One record per batch, in order.
    pub(crate) records: Vec<IterationRecord>,
}

impl<E, P, M> SearchState<E, P, M>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
    M: BehaviorSearch<E, P>,
{
    /// A search that has run no batch, with room for `capacity` records.
    pub(crate) fn new(method: M, capacity: usize) -> Self {
        Self {
            method,
            collector: Collector::new(DEFAULT_N_CHUNKS),
            batch: Batch::new(),
            totals: Totals::default(),
            records: Vec::with_capacity(capacity),
        }
    }

    /// Runs the method's next iteration and records it. With `logged`, the batch is those
    /// trajectories, as they were run with the method's behavior policy; without, the method
    /// rolls out `batch_size` trajectories in `environment`, trajectory j of iteration i from
    /// `rng_for(seed, [BATCH, i, j])`. On an error of the record (a sum that overflows) the
    /// totals and records are unchanged, but the method may have moved.
    pub(crate) fn advance(
        &mut self,
        environment: &E,
        evaluation_policy: &P,
        batch_size: usize,
        seed: u64,
        logged: Option<&[Trajectory<E::Observation, E::Action>]>,
    ) -> Result<()> {
        let iteration = self.records.len();
        let mut context = Context {
            environment,
            evaluation_policy,
            batch_size: logged.map_or(batch_size, <[_]>::len),
            seed,
            collector: std::mem::replace(&mut self.collector, Collector::new(DEFAULT_N_CHUNKS)),
            batch: std::mem::take(&mut self.batch),
            logged,
        };
        let outcome = self.method.iterate(&mut context, iteration);
        self.collector = context.collector;
        self.batch = context.batch;
        let record = self.totals.record(iteration, outcome?, &self.batch.data)?;
        self.records.push(record);
        Ok(())
    }

    /// The log-weight of every counted trajectory so far.
    pub(crate) fn log_weights(&self) -> &[f64] {
        self.totals.log_weights()
    }

    /// The run so far as a report that ended with `termination`.
    pub(crate) fn report(
        &self,
        termination: Termination,
        frozen_at: Option<usize>,
        seed: u64,
        criteria: &CollapseCriteria,
    ) -> RunReport {
        let diagnostics =
            Diagnostics::assess(&self.records, &termination, self.log_weights(), criteria);
        RunReport {
            method: self.method.name().to_string(),
            records: self.records.clone(),
            termination,
            frozen_at,
            behavior_parameters: self.method.behavior_policy().parameters().to_vec(),
            diagnostics,
            values: self.totals.values().clone(),
            seed,
        }
    }
}

/// The message of an error that means an iteration's data could not be represented (the run
/// then ends, keeping the earlier batches); any other error is passed on.
fn overflow(error: Error) -> Result<String> {
    match error {
        Error::Core(
            error @ (ope_core::Error::WeightOverflow { .. } | ope_core::Error::NonFinite { .. }),
        ) => Ok(error.to_string()),
        error => Err(error),
    }
}
