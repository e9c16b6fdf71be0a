//! The interface between a behavior-search method and the executor that runs it, in the manner
//! of argmin's solvers: a method advances one iteration at a time, and the executor owns the
//! loop, the stopping rules, the observers and the accounting.

use ope_core::{DifferentiablePolicy, Environment, Trajectory, ValueModel};
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::collect::{Batch, BatchSpec, Collector, InitialStateDraws};
use crate::update::{Refusal, StepReport};

/// What a method needs to run an iteration: the problem and the shared collection buffers.
pub struct Context<'a, E: Environment, P: DifferentiablePolicy<E::Observation, E::Action>> {
    /// The environment trajectories are collected in.
    pub environment: &'a E,
    /// πe, whose value is estimated.
    pub evaluation_policy: &'a P,
    /// k, the trajectories collected (and counted) per iteration.
    pub batch_size: usize,
    /// The run's seed; every random number of the run derives from it.
    pub seed: u64,
    /// Collection buffers, reused across iterations.
    pub collector: Collector<E, P>,
    /// The last batch collected.
    pub batch: Batch<E::Observation, E::Action>,
    /// A batch already run, that the next collection takes instead of rolling one out
    /// ([`BatchSpec::logged`]); `None` for in-process runs.
    pub logged: Option<&'a [Trajectory<E::Observation, E::Action>]>,
}

/// Seed streams: the first coordinate of every generator path, so that no two uses of the
/// run's seed can draw the same numbers.
pub(crate) mod stream {
    /// The counted batch of an iteration: `[BATCH, iteration, trajectory]`.
    pub(crate) const BATCH: u64 = 0;
    /// Oracle-CEM's candidate draws: `[CEM_SAMPLE, iteration]`.
    pub(crate) const CEM_SAMPLE: u64 = 1;
    /// Oracle-CEM's scoring trajectories, the same for every candidate of an iteration:
    /// `[CEM_SCORE, iteration, trajectory]`.
    pub(crate) const CEM_SCORE: u64 = 2;
    /// DR's start-state control variate, the initial states drawn for trajectory j of an
    /// iteration: `[INITIAL_STATES, iteration, trajectory]`.
    pub(crate) const INITIAL_STATES: u64 = 3;
    /// The bootstrap of the final interval ([`crate::RunReport::confidence_bounds`]):
    /// `[INTERVALS]`, and resample b within it.
    pub(crate) const INTERVALS: u64 = 4;
}

impl<'a, E, P> Context<'a, E, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// Collects the counted batch of `iteration` with `behavior` into `self.batch`, with DR's
    /// start-state control variate over `initial_state_draws` initial states per trajectory
    /// when it is positive and a model is given ([`InitialStateDraws`]).
    pub fn collect_batch(
        &mut self,
        behavior: &P,
        model: Option<&dyn ValueModel<E::Observation, E::Action>>,
        initial_state_draws: usize,
        iteration: usize,
    ) -> Result<()> {
        let initial_state_stream = [stream::INITIAL_STATES, iteration as u64];
        let spec = BatchSpec {
            environment: self.environment,
            behavior,
            evaluation: self.evaluation_policy,
            model,
            initial_states: (initial_state_draws > 0).then_some(InitialStateDraws {
                draws: initial_state_draws,
                stream: &initial_state_stream,
            }),
            n_trajectories: self.batch_size,
            seed: self.seed,
            stream: &[stream::BATCH, iteration as u64],
            logged: self.logged,
        };
        self.collector.collect(spec, &mut self.batch)
    }
}

/// How an iteration changed the behavior policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Update {
    /// The method never changes it (on-policy MC and DR).
    Fixed,
    /// A step was taken.
    Applied,
    /// A stopping rule froze it; the iteration only collected data.
    Frozen,
    /// The update rule refused the step: the behavior policy was kept, and the run goes on
    /// collecting with it (ending the run here would make its length depend on the data).
    Refused {
        /// Why.
        reason: Refusal,
    },
}

/// What one iteration produced, for the executor to record.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationOutcome {
    /// OPE(H_j, θ_i) for each counted trajectory of the batch.
    pub values: Vec<f64>,
    /// Environment steps of the counted batch.
    pub n_steps: usize,
    /// Trajectories collected but not counted (Oracle-CEM's scoring roll-outs).
    pub n_extra_trajectories: usize,
    /// Environment steps of those.
    pub n_extra_steps: usize,
    /// ‖ĝ‖₂ of the MSE-gradient estimate, for gradient methods.
    pub gradient_norm: Option<f64>,
    /// Mean KL(πe ‖ πb) over visited states of the batch, when the policy class has it.
    pub kl_divergence: Option<f64>,
    /// What happened to the behavior policy.
    pub update: Update,
    /// What the update rule did, for methods that have one.
    pub step: Option<StepReport>,
    /// What the method's learned DR model did, for methods that have one.
    pub model: Option<ModelFit>,
}

/// What a method's learned DR model did in an iteration.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelFit {
    /// The R² of the model the batch was estimated with on the batch's returns-to-go
    /// ([`ope_core::OffPolicyData::model_r_squared`]): held out, since the model was fitted on
    /// earlier batches only. `None` before the first successful refit.
    pub held_out_r_squared: Option<f64>,
    /// Why the refit after the batch failed, when it did: the model keeps the values of its
    /// last successful refit.
    pub refit_failure: Option<RefitFailure>,
}

/// Why a refit of DR's learned model failed; the model of the last successful refit was kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefitFailure {
    /// Singular or ill-conditioned normal equations (`ope_models::Error::IllConditioned`).
    IllConditioned,
    /// Any other error of the refit (a non-finite coefficient, a model that cannot be built).
    Failed,
}

impl RefitFailure {
    /// The failure of a refit that returned `error`.
    pub fn of(error: &ope_models::Error) -> Self {
        match error {
            ope_models::Error::IllConditioned { .. } => RefitFailure::IllConditioned,
            _ => RefitFailure::Failed,
        }
    }
}

impl std::fmt::Display for RefitFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RefitFailure::IllConditioned => "its normal equations are singular or ill-conditioned",
            RefitFailure::Failed => "the refit returned an error",
        })
    }
}

/// A behavior-search method: each iteration collects k trajectories with the current behavior
/// policy, estimates, and updates the behavior policy.
pub trait BehaviorSearch<E, P>: Send
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// The method's name as on the command line (`"mc"`, `"bpg"`, ...).
    fn name(&self) -> &'static str;

    /// Runs iteration `iteration` (0-based).
    fn iterate(
        &mut self,
        context: &mut Context<'_, E, P>,
        iteration: usize,
    ) -> Result<IterationOutcome>;

    /// The behavior policy the next iteration will collect with.
    fn behavior_policy(&self) -> &P;

    /// Stops changing the behavior policy; every later iteration collects with `parameters`.
    fn freeze(&mut self, parameters: &[f64]) -> Result<()>;
}

/// A boxed method is a method, so a caller can choose one at run time.
impl<E, P, M> BehaviorSearch<E, P> for Box<M>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
    M: BehaviorSearch<E, P> + ?Sized,
{
    fn name(&self) -> &'static str {
        (**self).name()
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, E, P>,
        iteration: usize,
    ) -> Result<IterationOutcome> {
        (**self).iterate(context, iteration)
    }

    fn behavior_policy(&self) -> &P {
        (**self).behavior_policy()
    }

    fn freeze(&mut self, parameters: &[f64]) -> Result<()> {
        (**self).freeze(parameters)
    }
}
