//! Behavior Policy Gradient (Algorithm 1 of Hanna et al. 2017) and the on-policy baselines.

use ope_core::gradient::{Baseline, BatchCoefficients, OnOverflow, batch_gradient_coefficients};
use ope_core::{DifferentiablePolicy, Environment, Estimator, UnbiasedEstimator};
use serde::{Deserialize, Serialize};

use ope_models::LearnedModel;

use crate::collect::{BatchSpec, GradientRequest, InitialStateDraws};
use crate::method::{
    BehaviorSearch, Context, IterationOutcome, ModelFit, RefitFailure, Update, stream,
};
use crate::update::{
    BatchSummary, NaturalConfig, Refusal, StepReport, UpdateConfig, UpdateInput, UpdateRule,
};
use crate::{Error, Result};

/// The unbiased estimator whose MSE BPG descends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BpgEstimator {
    /// Importance sampling: Theorem 1.
    Is,
    /// Per-decision importance sampling.
    Pdis,
    /// Doubly robust: Corollary 1; needs a [`LearnedModel`].
    Dr,
}

impl BpgEstimator {
    fn estimator(self) -> &'static dyn UnbiasedEstimator {
        match self {
            BpgEstimator::Is => &ope_core::ImportanceSampling,
            BpgEstimator::Pdis => &ope_core::PerDecisionImportanceSampling,
            BpgEstimator::Dr => &ope_core::DoublyRobust,
        }
    }
}

/// The constant subtracted from the per-step coefficients of the gradient estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BaselineRule {
    /// No baseline.
    None,
    /// SPEC §3: the mean coefficient over the previous batch's steps (for IS, minus the mean of
    /// IS² weighted by trajectory length, which is the paper's b_i = E\[IS²\] when all
    /// trajectories have the same length); at the first iteration, the leave-one-out mean over
    /// the current batch.
    ///
    /// Weighting by steps rather than by trajectories is deliberate: the gradient's term from a
    /// trajectory is (−IS² − β) Σ_t ∇ log π for IS, and ‖Σ_t ∇ log π‖² grows with its length, so
    /// the variance-minimising constant, −E\[IS² ‖Σ_t ∇ log π‖²\] / E\[‖Σ_t ∇ log π‖²\], weights
    /// long trajectories more; the step-weighted mean is the cheap estimate of that.
    PreviousBatchMean,
}

/// The settings of [`Bpg`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BpgConfig {
    /// Which estimator's MSE to descend.
    pub estimator: BpgEstimator,
    /// How the gradient estimate becomes a step ([`crate::update`]).
    pub update: UpdateConfig,
    /// The baseline β.
    pub baseline: BaselineRule,
    /// At most this many visited states are used per iteration for the reported KL divergence
    /// and the support check (evenly spaced through the batch). Policies that can enumerate
    /// their table (softmax tables) are checked for support over the whole table instead.
    pub monitored_states: usize,
    /// M, the initial states drawn per trajectory for DR's start-state control variate (SPEC
    /// §3.12, [`crate::collect::InitialStateDraws`]); 0, the default, turns it off. Used by
    /// DR only, and only where the environment's reset can be called without running a policy
    /// (a simulator).
    #[serde(default)]
    pub initial_state_draws: usize,
}

impl Default for BpgConfig {
    /// IS, the natural rule with the automatic radius (κ = [`crate::update::DEFAULT_KAPPA`])
    /// and the Fisher matrix of every step of the batch ([`NaturalConfig::default`]), the
    /// previous batch's mean as baseline, 256 monitored states.
    ///
    /// The natural rule is the default for every policy class (SPEC §3.4). Its automatic
    /// radius is scale-free, so it moves on a table of any reward scale, where plain descent
    /// needs a step size tuned to the rewards (α = 1e-4 barely moves on FrozenLake's rewards of
    /// 0 and 1); on the softmax tables of the gridworlds it beats sgd at the tuned step sizes on
    /// π1 and the stochastic grid. Neural policies on long batches run faster with
    /// [`NaturalConfig::sampled`], the continuous domains' rule.
    fn default() -> Self {
        Self {
            estimator: BpgEstimator::Is,
            update: UpdateConfig::Natural(NaturalConfig::default()),
            baseline: BaselineRule::PreviousBatchMean,
            monitored_states: 256,
            initial_state_draws: 0,
        }
    }
}

impl BpgConfig {
    /// Checks the settings once, before a run.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the bad setting.
    pub fn validate(&self) -> Result<()> {
        if self.initial_state_draws > 0 && self.estimator != BpgEstimator::Dr {
            return Err(Error::InvalidConfig {
                name: "initial_state_draws",
                reason: format!(
                    "{} initial-state draws are a control variate of DR, not of {:?}",
                    self.initial_state_draws, self.estimator
                ),
            });
        }
        self.update.validate()
    }
}

/// BPG: descent on the estimator's MSE with respect to the behavior policy, starting from
/// θ_0 = θe. Each iteration estimates the gradient
///
/// ĝ_i = (1/k) Σ_j Σ_t (c_{j,t} − β_i) ∇θ log πθ_i(A_{j,t}|S_{j,t})
///
/// with the coefficients c of [`ope_core::gradient`], and its [update rule](crate::update)
/// turns ĝ_i into θ_{i+1}: θ_i − α ĝ_i for [`UpdateConfig::Sgd`], a natural-gradient
/// trust-region step for [`UpdateConfig::Natural`]. A step the rule refuses, or one that would
/// lose the evaluation policy's support, leaves θ unchanged; collection goes on.
pub struct Bpg<O, A, P: DifferentiablePolicy<O, A>> {
    config: BpgConfig,
    behavior: P,
    update: Box<dyn UpdateRule<O, A, P>>,
    model: Option<DrModel<O, A>>,
    previous_mean_coefficient: Option<f64>,
    frozen: bool,
    coefficients: BatchCoefficients,
    gradient: Vec<f64>,
    previous_parameters: Vec<f64>,
    workspace: Option<P::Workspace>,
}

impl<O: 'static, A: 'static, P> Bpg<O, A, P>
where
    P: DifferentiablePolicy<O, A> + Clone + 'static,
{
    /// BPG for IS or PDIS, starting at the evaluation policy, with the update rule of
    /// `config.update`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for bad settings, or DR without a model.
    pub fn new(evaluation_policy: &P, config: BpgConfig) -> Result<Self> {
        if config.estimator == BpgEstimator::Dr {
            return Err(Error::InvalidConfig {
                name: "estimator",
                reason: "DR-BPG needs a model: use Bpg::with_model".into(),
            });
        }
        config.validate()?;
        let update = config.update.build()?;
        Ok(Self::build(evaluation_policy, config, update, None))
    }

    /// BPG with DR's v̂, q̂ from `model`, which is refitted after every iteration on that
    /// iteration's trajectories (so each batch is estimated with a model of earlier batches).
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for bad settings.
    pub fn with_model(
        evaluation_policy: &P,
        config: BpgConfig,
        model: Box<dyn LearnedModel<O, A>>,
    ) -> Result<Self> {
        config.validate()?;
        let update = config.update.build()?;
        Ok(Self::build(evaluation_policy, config, update, Some(model)))
    }

    /// BPG with a user-written update rule instead of `config.update` (which is then only a
    /// record), and optionally a model for DR.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for DR without a model.
    pub fn with_update_rule(
        evaluation_policy: &P,
        config: BpgConfig,
        update: Box<dyn UpdateRule<O, A, P>>,
        model: Option<Box<dyn LearnedModel<O, A>>>,
    ) -> Result<Self> {
        if config.estimator == BpgEstimator::Dr && model.is_none() {
            return Err(Error::InvalidConfig {
                name: "estimator",
                reason: "DR-BPG needs a model".into(),
            });
        }
        Ok(Self::build(evaluation_policy, config, update, model))
    }

    fn build(
        evaluation_policy: &P,
        config: BpgConfig,
        update: Box<dyn UpdateRule<O, A, P>>,
        model: Option<Box<dyn LearnedModel<O, A>>>,
    ) -> Self {
        Self {
            config,
            behavior: evaluation_policy.clone(),
            update,
            model: model.map(DrModel::new),
            previous_mean_coefficient: None,
            frozen: false,
            coefficients: BatchCoefficients::default(),
            gradient: Vec::new(),
            previous_parameters: Vec::new(),
            workspace: None,
        }
    }
}

impl<O, A, P: DifferentiablePolicy<O, A>> Bpg<O, A, P> {
    /// The settings.
    pub fn config(&self) -> &BpgConfig {
        &self.config
    }

    /// The baseline of this iteration: the previous batch's mean coefficient, or at the first
    /// iteration the leave-one-out mean (SPEC §3).
    fn baseline(&self, batch_size: usize) -> Baseline {
        match (self.config.baseline, self.previous_mean_coefficient) {
            (BaselineRule::None, _) => Baseline::None,
            (BaselineRule::PreviousBatchMean, Some(beta)) => Baseline::Constant(beta),
            (BaselineRule::PreviousBatchMean, None) if batch_size >= 2 => Baseline::LeaveOneOut,
            (BaselineRule::PreviousBatchMean, None) => Baseline::None,
        }
    }
}

impl<O, A, P> Bpg<O, A, P>
where
    P: DifferentiablePolicy<O, A> + Clone,
{
    /// Collects the batch and its coefficients; with a baseline known before the batch, each
    /// chunk also computes its share of ĝ right after its roll-out (the same numbers as
    /// [`Bpg::accumulate_gradient`]). Returns whether ĝ is done.
    fn collect<E>(&mut self, context: &mut Context<'_, E, P>, iteration: usize) -> Result<bool>
    where
        E: Environment<Observation = O, Action = A>,
    {
        let baseline = self.baseline(context.batch_size);
        let model = self.model.as_ref().map(|m| m.model.value_model());
        let estimator = self.config.estimator.estimator();
        self.gradient.resize(self.behavior.n_parameters(), 0.0);
        let constant_baseline = match baseline {
            Baseline::None => Some(0.0),
            Baseline::Constant(beta) => Some(beta),
            Baseline::LeaveOneOut => None,
        };
        match constant_baseline {
            Some(beta) if !self.frozen => {
                let initial_state_stream = [stream::INITIAL_STATES, iteration as u64];
                let spec = BatchSpec {
                    environment: context.environment,
                    behavior: &self.behavior,
                    evaluation: context.evaluation_policy,
                    model,
                    initial_states: (self.config.initial_state_draws > 0).then_some(
                        InitialStateDraws {
                            draws: self.config.initial_state_draws,
                            stream: &initial_state_stream,
                        },
                    ),
                    n_trajectories: context.batch_size,
                    seed: context.seed,
                    stream: &[stream::BATCH, iteration as u64],
                    logged: context.logged,
                };
                context.collector.collect_with_gradient(
                    spec,
                    &mut context.batch,
                    GradientRequest {
                        estimator,
                        baseline: beta,
                        divisor: context.batch_size as f64,
                        on_overflow: OnOverflow::Error,
                    },
                    &mut self.coefficients,
                    &mut self.gradient,
                )?;
                Ok(true)
            }
            _ => {
                context.collect_batch(
                    &self.behavior,
                    model,
                    self.config.initial_state_draws,
                    iteration,
                )?;
                batch_gradient_coefficients(
                    estimator,
                    &context.batch.data,
                    baseline,
                    &mut self.coefficients,
                )?;
                Ok(false)
            }
        }
    }

    /// ĝ = (1/k) Σ (c − β) ∇ log πθ, by the policy's weighted backward pass.
    fn accumulate_gradient<E>(&mut self, context: &mut Context<'_, E, P>)
    where
        E: Environment<Observation = O, Action = A>,
    {
        context.collector.accumulate_gradient(
            &self.behavior,
            context.batch_size,
            &self.coefficients.coefficients,
            context.batch_size as f64,
            &mut self.gradient,
        );
    }

    /// Hands ĝ to the update rule, then checks the new behavior policy still covers πe; a
    /// refused or support-losing step leaves θ as it was.
    fn apply_update<E>(
        &mut self,
        context: &mut Context<'_, E, P>,
        n_steps: usize,
    ) -> Result<(Update, StepReport)>
    where
        E: Environment<Observation = O, Action = A>,
    {
        let states = context
            .collector
            .monitored_observations(context.batch_size, self.update.wanted_states());
        let input = UpdateInput {
            gradient: &self.gradient,
            states,
            batch: BatchSummary::new(&self.coefficients.values, n_steps),
        };
        let workspace = self
            .workspace
            .get_or_insert_with(|| self.behavior.workspace());
        self.previous_parameters.clear();
        self.previous_parameters
            .extend_from_slice(self.behavior.parameters());
        let report = self.update.step(&mut self.behavior, &input, workspace)?;
        if let Some(reason) = report.refusal {
            return Ok((Update::Refused { reason }, report));
        }
        if context.collector.support_lost(
            context.evaluation_policy,
            &self.behavior,
            context.batch_size,
            self.config.monitored_states,
        ) {
            self.behavior.set_parameters(&self.previous_parameters)?;
            let reason = Refusal::SupportLost;
            return Ok((
                Update::Refused { reason },
                StepReport {
                    refusal: Some(reason),
                    ..report
                },
            ));
        }
        Ok((Update::Applied, report))
    }
}

impl<E, P> BehaviorSearch<E, P> for Bpg<E::Observation, E::Action, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone,
{
    fn name(&self) -> &'static str {
        match self.config.estimator {
            BpgEstimator::Is => "bpg",
            BpgEstimator::Pdis => "pdis-bpg",
            BpgEstimator::Dr => "dr-bpg",
        }
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, E, P>,
        iteration: usize,
    ) -> Result<IterationOutcome> {
        let gradient_done = self.collect(context, iteration)?;
        self.previous_mean_coefficient = Some(self.coefficients.mean_coefficient);
        let kl_divergence = context.collector.mean_kl_divergence(
            context.evaluation_policy,
            &self.behavior,
            context.batch_size,
            self.config.monitored_states,
        );
        // The batch was estimated with a model of earlier batches only; now it may learn.
        let model = match self.model.as_mut() {
            Some(model) => Some(model.learn(context)?),
            None => None,
        };
        let n_steps = context.batch.n_steps();
        let mut outcome = IterationOutcome {
            values: self.coefficients.values.clone(),
            n_steps,
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            gradient_norm: None,
            kl_divergence,
            update: Update::Frozen,
            step: None,
            model,
        };
        if self.frozen {
            return Ok(outcome);
        }
        if !gradient_done {
            self.accumulate_gradient(context);
        }
        outcome.gradient_norm = Some(self.gradient.iter().map(|g| g * g).sum::<f64>().sqrt());
        let (update, step) = self.apply_update(context, n_steps)?;
        outcome.update = update;
        outcome.step = Some(step);
        Ok(outcome)
    }

    fn behavior_policy(&self) -> &P {
        &self.behavior
    }

    fn freeze(&mut self, parameters: &[f64]) -> Result<()> {
        self.behavior.set_parameters(parameters)?;
        self.frozen = true;
        Ok(())
    }
}

/// A DR method's learned model and whether it has been fitted yet.
struct DrModel<O, A> {
    model: Box<dyn LearnedModel<O, A>>,
    /// Whether a refit has succeeded: before, the model's values are those of no data, and no
    /// held-out R² is reported.
    fitted: bool,
}

impl<O, A> DrModel<O, A> {
    fn new(model: Box<dyn LearnedModel<O, A>>) -> Self {
        Self {
            model,
            fitted: false,
        }
    }

    /// After a batch was estimated with the model: its held-out R² on the batch, then the
    /// batch added (reusing what the model computed when it evaluated it) and a refit. A refit
    /// that fails (singular or ill-conditioned normal equations, say) leaves the model serving
    /// the values of its last successful refit, and is reported, not fatal: the estimate stays
    /// unbiased, since those values too come from earlier batches only.
    ///
    /// # Errors
    /// A batch the model cannot learn from.
    fn learn<E, P>(&mut self, context: &Context<'_, E, P>) -> Result<ModelFit>
    where
        E: Environment<Observation = O, Action = A>,
        P: DifferentiablePolicy<O, A>,
    {
        let held_out_r_squared = self
            .fitted
            .then(|| context.batch.data.model_r_squared())
            .flatten();
        let evaluated = context.collector.model_values(context.batch_size);
        self.model
            .add_evaluated_batch(&context.batch.trajectories, &evaluated)?;
        let refit_failure = match self.model.refit() {
            Ok(()) => {
                self.fitted = true;
                None
            }
            Err(error) => Some(RefitFailure::of(&error)),
        };
        Ok(ModelFit {
            held_out_r_squared,
            refit_failure,
        })
    }
}

/// Which estimator an on-policy method applies to the evaluation policy's own trajectories.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum OnPolicyEstimator {
    /// Monte Carlo: the mean return.
    Mc,
    /// DR with every ratio 1, a model learned from earlier batches as a control variate.
    Dr,
}

/// The on-policy baselines: the behavior policy stays πe. With [`OnPolicy::monte_carlo`] this
/// is plain Monte Carlo, the method behavior policy search must beat.
pub struct OnPolicy<O, A, P> {
    estimator: OnPolicyEstimator,
    behavior: P,
    model: Option<DrModel<O, A>>,
    initial_state_draws: usize,
}

impl<O, A, P: Clone> OnPolicy<O, A, P> {
    /// On-policy Monte Carlo.
    pub fn monte_carlo(evaluation_policy: &P) -> Self {
        Self {
            estimator: OnPolicyEstimator::Mc,
            behavior: evaluation_policy.clone(),
            model: None,
            initial_state_draws: 0,
        }
    }

    /// On-policy DR with `model`, refitted after every iteration.
    pub fn doubly_robust(evaluation_policy: &P, model: Box<dyn LearnedModel<O, A>>) -> Self {
        Self {
            estimator: OnPolicyEstimator::Dr,
            behavior: evaluation_policy.clone(),
            model: Some(DrModel::new(model)),
            initial_state_draws: 0,
        }
    }

    /// The same method with DR's start-state control variate over `draws` initial states per
    /// trajectory (SPEC §3.12, [`crate::collect::InitialStateDraws`]); 0 turns it off. With a
    /// state-only model, on-policy DR without it is exactly Monte Carlo (every ratio is 1 and
    /// the v̂ terms telescope), so on the continuous domains this is where on-policy DR's gain
    /// comes from. Ignored by Monte Carlo.
    pub fn with_initial_state_draws(self, draws: usize) -> Self {
        Self {
            initial_state_draws: draws,
            ..self
        }
    }
}

impl<E, P> BehaviorSearch<E, P> for OnPolicy<E::Observation, E::Action, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone,
{
    fn name(&self) -> &'static str {
        match self.estimator {
            OnPolicyEstimator::Mc => "mc",
            OnPolicyEstimator::Dr => "dr",
        }
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, E, P>,
        iteration: usize,
    ) -> Result<IterationOutcome> {
        let model = self.model.as_ref().map(|m| m.model.value_model());
        context.collect_batch(&self.behavior, model, self.initial_state_draws, iteration)?;
        let estimator = match self.estimator {
            OnPolicyEstimator::Mc => Estimator::Mc,
            OnPolicyEstimator::Dr => Estimator::Dr,
        };
        let values = estimator.per_trajectory_values(&context.batch.data)?;
        // The batch was estimated with a model of earlier batches only; now it may learn.
        let model = match self.model.as_mut() {
            Some(model) => Some(model.learn(context)?),
            None => None,
        };
        Ok(IterationOutcome {
            values,
            n_steps: context.batch.n_steps(),
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            gradient_norm: None,
            kl_divergence: Some(0.0),
            update: Update::Fixed,
            step: None,
            model,
        })
    }

    fn behavior_policy(&self) -> &P {
        &self.behavior
    }

    fn freeze(&mut self, _parameters: &[f64]) -> Result<()> {
        Ok(())
    }
}
