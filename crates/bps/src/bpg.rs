//! Behavior Policy Gradient (Algorithm 1 of Hanna et al. 2017) and the on-policy baselines.

use ope_core::gradient::{Baseline, BatchCoefficients, OnOverflow, batch_gradient_coefficients};
use ope_core::{DifferentiablePolicy, Environment, Estimator, UnbiasedEstimator};
use serde::{Deserialize, Serialize};

use ope_models::LearnedModel;

use crate::collect::{BatchSpec, GradientRequest};
use crate::method::{BehaviorSearch, Context, IterationOutcome, Update, stream};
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
    /// α in θ_{i+1} = θ_i − α ĝ_i. The paper sweeps {1e-2, ..., 1e-6}.
    pub step_size: f64,
    /// The baseline β.
    pub baseline: BaselineRule,
    /// At most this many visited states are used per iteration for the reported KL divergence
    /// and the support check (evenly spaced through the batch). Policies that can enumerate
    /// their table (softmax tables) are checked for support over the whole table instead.
    pub monitored_states: usize,
}

impl Default for BpgConfig {
    fn default() -> Self {
        Self {
            estimator: BpgEstimator::Is,
            step_size: 1e-4,
            baseline: BaselineRule::PreviousBatchMean,
            monitored_states: 256,
        }
    }
}

impl BpgConfig {
    /// Checks the settings once, before a run.
    pub fn validate(&self) -> Result<()> {
        if !(self.step_size.is_finite() && self.step_size > 0.0) {
            return Err(Error::InvalidConfig {
                name: "step_size",
                reason: format!("must be finite and positive, got {}", self.step_size),
            });
        }
        Ok(())
    }
}

/// BPG: gradient descent on the estimator's MSE with respect to the behavior policy,
/// θ_{i+1} = θ_i − α (1/k) Σ_j Σ_t (c_{j,t} − β_i) ∇θ log πθ_i(A_{j,t}|S_{j,t}),
/// starting from θ_0 = θe, with the coefficients c of [`ope_core::gradient`].
pub struct Bpg<O, A, P> {
    config: BpgConfig,
    behavior: P,
    model: Option<Box<dyn LearnedModel<O, A>>>,
    previous_mean_coefficient: Option<f64>,
    frozen: bool,
    coefficients: BatchCoefficients,
    gradient: Vec<f64>,
}

impl<O, A, P: Clone> Bpg<O, A, P> {
    /// BPG for IS or PDIS, starting at the evaluation policy.
    pub fn new(evaluation_policy: &P, config: BpgConfig) -> Result<Self> {
        config.validate()?;
        if config.estimator == BpgEstimator::Dr {
            return Err(Error::InvalidConfig {
                name: "estimator",
                reason: "DR-BPG needs a model: use Bpg::with_model".into(),
            });
        }
        Ok(Self::build(evaluation_policy, config, None))
    }

    /// BPG with DR's v̂, q̂ from `model`, which is refitted after every iteration on that
    /// iteration's trajectories (so each batch is estimated with a model of earlier batches).
    pub fn with_model(
        evaluation_policy: &P,
        config: BpgConfig,
        model: Box<dyn LearnedModel<O, A>>,
    ) -> Result<Self> {
        config.validate()?;
        Ok(Self::build(evaluation_policy, config, Some(model)))
    }

    fn build(
        evaluation_policy: &P,
        config: BpgConfig,
        model: Option<Box<dyn LearnedModel<O, A>>>,
    ) -> Self {
        Self {
            config,
            behavior: evaluation_policy.clone(),
            model,
            previous_mean_coefficient: None,
            frozen: false,
            coefficients: BatchCoefficients::default(),
            gradient: Vec::new(),
        }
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
        let baseline = match (self.config.baseline, self.previous_mean_coefficient) {
            (BaselineRule::None, _) => Baseline::None,
            (BaselineRule::PreviousBatchMean, Some(beta)) => Baseline::Constant(beta),
            (BaselineRule::PreviousBatchMean, None) if context.batch_size >= 2 => {
                Baseline::LeaveOneOut
            }
            (BaselineRule::PreviousBatchMean, None) => Baseline::None,
        };
        let model = self.model.as_ref().map(|m| m.value_model());
        let k = context.batch_size as f64;
        self.gradient.resize(self.behavior.n_parameters(), 0.0);
        // With a baseline known before the batch, each chunk computes its coefficients and
        // its share of the gradient right after its roll-out (the same numbers as below).
        let constant_baseline = match baseline {
            Baseline::None => Some(0.0),
            Baseline::Constant(beta) => Some(beta),
            Baseline::LeaveOneOut => None,
        };
        let gradient_done = match constant_baseline {
            Some(beta) if !self.frozen => {
                let spec = BatchSpec {
                    environment: context.environment,
                    behavior: &self.behavior,
                    evaluation: context.evaluation_policy,
                    model,
                    n_trajectories: context.batch_size,
                    seed: context.seed,
                    stream: &[stream::BATCH, iteration as u64],
                };
                context.collector.collect_with_gradient(
                    spec,
                    &mut context.batch,
                    GradientRequest {
                        estimator: self.config.estimator.estimator(),
                        baseline: beta,
                        divisor: k,
                        on_overflow: OnOverflow::Error,
                    },
                    &mut self.coefficients,
                    &mut self.gradient,
                )?;
                true
            }
            _ => {
                context.collect_batch(&self.behavior, model, iteration)?;
                batch_gradient_coefficients(
                    self.config.estimator.estimator(),
                    &context.batch.data,
                    baseline,
                    &mut self.coefficients,
                )?;
                false
            }
        };
        self.previous_mean_coefficient = Some(self.coefficients.mean_coefficient);
        let kl_divergence = context.collector.mean_kl_divergence(
            context.evaluation_policy,
            &self.behavior,
            context.batch_size,
            self.config.monitored_states,
        );
        // The batch was estimated with a model of earlier batches only; now it may learn.
        if let Some(model) = self.model.as_mut() {
            model.add_batch(&context.batch.trajectories)?;
            model.refit()?;
        }
        let mut outcome = IterationOutcome {
            values: self.coefficients.values.clone(),
            n_steps: context.batch.n_steps(),
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            gradient_norm: None,
            kl_divergence,
            update: Update::Frozen,
        };
        if self.frozen {
            return Ok(outcome);
        }

        // ĝ = (1/k) Σ (c − β) ∇ log πθ, applied by the policy's weighted backward pass.
        if !gradient_done {
            context.collector.accumulate_gradient(
                &self.behavior,
                context.batch_size,
                &self.coefficients.coefficients,
                k,
                &mut self.gradient,
            );
        }
        let norm = self.gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
        outcome.gradient_norm = Some(norm);
        let alpha = self.config.step_size;
        let proposal: Vec<f64> = self
            .behavior
            .parameters()
            .iter()
            .zip(&self.gradient)
            .map(|(theta, g)| theta - alpha * g)
            .collect();
        if !norm.is_finite() || proposal.iter().any(|p| !p.is_finite()) {
            outcome.update = Update::RejectedNonFinite;
            return Ok(outcome);
        }
        let previous = self.behavior.parameters().to_vec();
        self.behavior.set_parameters(&proposal)?;
        if context.collector.support_lost(
            context.evaluation_policy,
            &self.behavior,
            context.batch_size,
            self.config.monitored_states,
        ) {
            self.behavior.set_parameters(&previous)?;
            outcome.update = Update::RejectedSupport;
            return Ok(outcome);
        }
        outcome.update = Update::Applied;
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

/// Which estimator an on-policy method applies to the evaluation policy's own trajectories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnPolicyEstimator {
    /// Monte Carlo: the mean return.
    Mc,
    /// DR with every ratio 1, a model learned from earlier batches as a control variate.
    Dr,
}

/// The on-policy baselines: the behavior policy stays πe. With [`OnPolicyEstimator::Mc`] this
/// is plain Monte Carlo, the method behavior policy search must beat.
pub struct OnPolicy<O, A, P> {
    estimator: OnPolicyEstimator,
    behavior: P,
    model: Option<Box<dyn LearnedModel<O, A>>>,
}

impl<O, A, P: Clone> OnPolicy<O, A, P> {
    /// On-policy Monte Carlo.
    pub fn monte_carlo(evaluation_policy: &P) -> Self {
        Self {
            estimator: OnPolicyEstimator::Mc,
            behavior: evaluation_policy.clone(),
            model: None,
        }
    }

    /// On-policy DR with `model`, refitted after every iteration.
    pub fn doubly_robust(evaluation_policy: &P, model: Box<dyn LearnedModel<O, A>>) -> Self {
        Self {
            estimator: OnPolicyEstimator::Dr,
            behavior: evaluation_policy.clone(),
            model: Some(model),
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
        let model = self.model.as_ref().map(|m| m.value_model());
        context.collect_batch(&self.behavior, model, iteration)?;
        let estimator = match self.estimator {
            OnPolicyEstimator::Mc => Estimator::Mc,
            OnPolicyEstimator::Dr => Estimator::Dr,
        };
        let values = estimator.per_trajectory_values(&context.batch.data)?;
        // The batch was estimated with a model of earlier batches only; now it may learn.
        if let Some(model) = self.model.as_mut() {
            model.add_batch(&context.batch.trajectories)?;
            model.refit()?;
        }
        Ok(IterationOutcome {
            values,
            n_steps: context.batch.n_steps(),
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            gradient_norm: None,
            kl_divergence: Some(0.0),
            update: Update::Fixed,
        })
    }

    fn behavior_policy(&self) -> &P {
        &self.behavior
    }

    fn freeze(&mut self, _parameters: &[f64]) -> Result<()> {
        Ok(())
    }
}
