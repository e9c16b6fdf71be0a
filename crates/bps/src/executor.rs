//! The executor: owns the iteration loop of a [`BehaviorSearch`] method, the stopping rules,
//! the observers and the accounting, and turns what happened into a [`RunReport`].

use ope_core::{DifferentiablePolicy, Environment};
use serde::{Deserialize, Serialize};

use crate::collect::{Batch, Collector, DEFAULT_N_CHUNKS};
use crate::method::{BehaviorSearch, Context, Update};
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
    /// A gradient step would have made a parameter non-finite; the step was refused.
    NonFiniteStep {
        /// The iteration whose update was refused.
        iteration: usize,
    },
    /// A gradient step would have made the behavior policy give (numerically) zero probability
    /// to an action the evaluation policy takes; the step was refused.
    SupportLost {
        /// The iteration whose update was refused.
        iteration: usize,
    },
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
}

impl Termination {
    /// A short, stable name (`"max_iterations"`, `"support_lost"`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Termination::MaxIterations => "max_iterations",
            Termination::TrajectoryBudget => "trajectory_budget",
            Termination::VarianceStalled => "variance_stalled",
            Termination::NonFiniteStep { .. } => "non_finite_step",
            Termination::SupportLost { .. } => "support_lost",
            Termination::NumericalOverflow { .. } => "numerical_overflow",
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
            Termination::NonFiniteStep { iteration } => write!(
                f,
                "iteration {iteration}: the gradient step would make a parameter non-finite \
                 (step size too large?); it was refused"
            ),
            Termination::SupportLost { iteration } => write!(
                f,
                "iteration {iteration}: the gradient step would give an action of the \
                 evaluation policy (numerically) zero probability; it was refused"
            ),
            Termination::NumericalOverflow { iteration, message } => {
                write!(f, "iteration {iteration}: {message}; the batch was dropped")
            }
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
    pub batch_estimate: f64,
    /// The running estimate: the mean of OPE(H_j, θ_j) over every counted trajectory so far,
    /// each weighted by the policy that produced it (SPEC §3; unbiased).
    pub estimate: f64,
    /// The naive standard error of that mean (the terms are unbiased but not independent).
    pub std_error: f64,
    /// (1/k) Σ OPE² over this batch: an estimate of E\[OPE²\] under this iteration's behavior
    /// policy, which the search is lowering.
    pub uncentered_variance: f64,
    /// ‖ĝ‖₂, for gradient methods.
    pub gradient_norm: Option<f64>,
    /// Mean KL(πe ‖ πb) over visited states, when the policy class has it.
    pub kl_divergence: Option<f64>,
    /// What happened to the behavior policy.
    pub update: Update,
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
}

impl RunReport {
    /// The last record.
    pub fn last(&self) -> &IterationRecord {
        self.records
            .last()
            .expect("a report has at least one iteration")
    }
}

/// Welford's running mean and variance.
#[derive(Debug, Clone, Copy, Default)]
struct RunningMean {
    n: usize,
    mean: f64,
    m2: f64,
}

impl RunningMean {
    fn push(&mut self, x: f64) {
        self.n += 1;
        let delta = x - self.mean;
        self.mean += delta / self.n as f64;
        self.m2 += delta * (x - self.mean);
    }

    fn std_error(&self) -> f64 {
        if self.n < 2 {
            return 0.0;
        }
        (self.m2 / (self.n - 1) as f64 / self.n as f64).sqrt()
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
    n_chunks: usize,
    rules: Vec<Box<dyn StoppingRule + 'a>>,
    observers: Vec<Box<dyn Observer + 'a>>,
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
            n_chunks: DEFAULT_N_CHUNKS,
            rules: Vec::new(),
            observers: Vec::new(),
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

    /// Splits each batch into `n_chunks` chunks for parallel collection (default
    /// [`DEFAULT_N_CHUNKS`]). Results depend on this number only through floating-point
    /// summation order, never on the number of threads.
    pub fn with_chunks(mut self, n_chunks: usize) -> Self {
        self.n_chunks = n_chunks.max(1);
        self
    }

    /// Runs the search.
    ///
    /// # Errors
    /// A bad configuration (k < 2, no iterations), an environment or model error, or a
    /// numerical overflow in the very first iteration (when there is no estimate to report).
    pub fn run(mut self) -> Result<RunReport> {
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
        let mut context = Context {
            environment: self.problem.environment,
            evaluation_policy: self.problem.evaluation_policy,
            batch_size: self.problem.batch_size,
            seed: self.problem.seed,
            collector: Collector::new(self.n_chunks),
            batch: Batch::new(),
        };
        let mut running = RunningMean::default();
        let mut records: Vec<IterationRecord> = Vec::with_capacity(self.max_iterations);
        let (mut n_steps, mut n_extra_trajectories, mut n_extra_steps) = (0, 0, 0);
        let mut frozen_at = None;
        let mut termination = Termination::MaxIterations;
        for iteration in 0..self.max_iterations {
            let collecting_parameters = self.method.behavior_policy().parameters().to_vec();
            let outcome = match self.method.iterate(&mut context, iteration) {
                Ok(outcome) => outcome,
                Err(Error::Core(
                    error @ (ope_core::Error::WeightOverflow { .. }
                    | ope_core::Error::NonFinite { .. }),
                )) if !records.is_empty() => {
                    termination = Termination::NumericalOverflow {
                        iteration,
                        message: error.to_string(),
                    };
                    break;
                }
                Err(error) => return Err(error),
            };
            let k = outcome.values.len();
            let batch_sum: f64 = outcome.values.iter().sum();
            let batch_sum_sq: f64 = outcome.values.iter().map(|v| v * v).sum();
            if !(batch_sum.is_finite() && batch_sum_sq.is_finite()) {
                let error = ope_core::Error::NonFinite {
                    what: "sum of squared estimates of the batch",
                    value: batch_sum_sq,
                    trajectory: 0,
                    step: 0,
                };
                if records.is_empty() {
                    return Err(error.into());
                }
                termination = Termination::NumericalOverflow {
                    iteration,
                    message: error.to_string(),
                };
                break;
            }
            for &v in &outcome.values {
                running.push(v);
            }
            n_steps += outcome.n_steps;
            n_extra_trajectories += outcome.n_extra_trajectories;
            n_extra_steps += outcome.n_extra_steps;
            let record = IterationRecord {
                iteration,
                n_trajectories: running.n,
                n_steps,
                n_extra_trajectories,
                n_extra_steps,
                batch_estimate: batch_sum / k as f64,
                estimate: running.mean,
                std_error: running.std_error(),
                uncentered_variance: batch_sum_sq / k as f64,
                gradient_norm: outcome.gradient_norm,
                kl_divergence: outcome.kl_divergence,
                update: outcome.update,
            };
            for observer in &mut self.observers {
                observer.observe(&record);
            }
            records.push(record);
            let record = records.last().expect("just pushed");
            match outcome.update {
                Update::RejectedNonFinite => {
                    termination = Termination::NonFiniteStep { iteration };
                    break;
                }
                Update::RejectedSupport => {
                    termination = Termination::SupportLost { iteration };
                    break;
                }
                _ => {}
            }
            let mut stop = None;
            for rule in &mut self.rules {
                match rule.check(record, &collecting_parameters) {
                    Decision::Continue => {}
                    Decision::Freeze(parameters) => {
                        if frozen_at.is_none() {
                            self.method.freeze(&parameters)?;
                            frozen_at = Some(iteration);
                        }
                    }
                    Decision::Stop(reason) => {
                        stop = Some(reason);
                        break;
                    }
                }
            }
            if let Some(reason) = stop {
                termination = reason;
                break;
            }
        }
        Ok(RunReport {
            method: self.method.name().to_string(),
            records,
            termination,
            frozen_at,
            behavior_parameters: self.method.behavior_policy().parameters().to_vec(),
        })
    }
}
