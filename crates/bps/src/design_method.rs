//! The adaptive design methods (`design`, `dr-design`, `design-exact`): after every batch,
//! recompute the variance-optimal behavior of [`crate::design`] on a model of the MDP and
//! collect the next batch with a defensive mixture of it and πe (SPEC §3.13).

use ope_core::{Environment, Estimator, TimeIndexed, Timed, ValueModel, untimed};
use ope_envs::TabularMdp;
use ope_models::{MaximumLikelihoodConfig, MaximumLikelihoodModel};
use ope_policies::{SoftmaxTable, TimeDependentTable};
use serde::{Deserialize, Serialize};

use crate::design::{
    DesignConfig, Unseen, UnseenActions, behavior_only, optimal_behavior, posterior_values,
};
use crate::method::{BehaviorSearch, Context, IterationOutcome, Update};
use crate::{Error, Result};

/// Where the adaptive design's model of the MDP comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DesignSource {
    /// The maximum-likelihood model of all earlier batches, refitted after every batch: a
    /// method that needs nothing but trajectories (`design`, `dr-design`).
    Learned,
    /// The true MDP, given up front: a reference row that no user can run (`design-exact`,
    /// like Oracle-CEM's uncounted trajectories).
    Exact,
}

/// The settings of [`AdaptiveDesign`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptiveDesignConfig {
    /// PDIS (`design`) or DR with the learned model's v̂, q̂ (`dr-design`).
    pub estimator: Estimator,
    /// The model the design is computed on.
    pub source: DesignSource,
    /// ε ∈ (0, 1]: batches are collected with (1 − ε) μ* + ε πe, so every ratio is at most 1/ε.
    pub epsilon: f64,
    /// What a learned model assumes about pairs it has little or no data for. With
    /// [`UnseenActions::Posterior`] of weight α the design and DR's v̂, q̂ come from the
    /// posterior mean of a Dirichlet prior of that weight on each pair's next state.
    pub unseen: UnseenActions,
    /// At most this many visited states per iteration for the reported KL divergence.
    pub monitored_states: usize,
}

/// **Decision** (SPEC §3.13, by measurement): ε = 0.05 for the adaptive methods.
pub const DEFAULT_ADAPTIVE_EPSILON: f64 = 0.05;

/// **Decision** (SPEC §3.13, by measurement): the weight α = 0.1 of the Dirichlet prior of the
/// adaptive methods' model.
pub const DEFAULT_PRIOR_WEIGHT: f64 = 0.1;

impl Default for AdaptiveDesignConfig {
    /// `design`: PDIS on the learned model, ε = [`DEFAULT_ADAPTIVE_EPSILON`], the posterior of
    /// a Dirichlet prior of weight [`DEFAULT_PRIOR_WEIGHT`], 256 monitored states.
    fn default() -> Self {
        Self {
            estimator: Estimator::Pdis,
            source: DesignSource::Learned,
            epsilon: DEFAULT_ADAPTIVE_EPSILON,
            unseen: UnseenActions::Posterior {
                pseudo_count: DEFAULT_PRIOR_WEIGHT,
            },
            monitored_states: 256,
        }
    }
}

impl AdaptiveDesignConfig {
    /// `dr-design`: the default with DR.
    pub fn doubly_robust() -> Self {
        Self {
            estimator: Estimator::Dr,
            ..Self::default()
        }
    }

    /// The design settings of each redesign.
    fn design(&self) -> DesignConfig {
        DesignConfig {
            epsilon: self.epsilon,
            ..DesignConfig::default()
        }
    }

    /// Checks the settings.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for an estimator other than PDIS or DR, DR on the exact model
    /// (its estimates would be exact, not a method), or an ε outside (0, 1].
    pub fn validate(&self) -> Result<()> {
        if !matches!(self.estimator, Estimator::Pdis | Estimator::Dr) {
            return Err(Error::InvalidConfig {
                name: "estimator",
                reason: format!(
                    "the design methods use pdis or dr, not {}",
                    self.estimator.name()
                ),
            });
        }
        if self.estimator == Estimator::Dr && self.source == DesignSource::Exact {
            return Err(Error::InvalidConfig {
                name: "estimator",
                reason: "design-exact uses PDIS: DR with the exact model would need no data".into(),
            });
        }
        self.design().validate()
    }

    /// The collapse criteria a design run is judged by (SPEC §3.13). The design concentrates
    /// sampling where πe's variance is, with per-step ratios up to 1/ε, so the full-trajectory
    /// weights that the default criteria read are heavy-tailed by design: the exact optimum
    /// itself (`design-exact`) has batches with an effective sample size of 4.6% on the 4x4
    /// grid's π1. **Decision**: an effective sample size below 1% of the batch or one trajectory
    /// over 80% of its weight; the other criteria as by default.
    pub fn collapse_criteria(&self) -> crate::CollapseCriteria {
        crate::CollapseCriteria {
            min_ess_fraction: 0.01,
            max_weight_share: 0.8,
            ..crate::CollapseCriteria::default()
        }
    }

    /// The method's name as on the command line.
    pub fn name(&self) -> &'static str {
        match (self.source, self.estimator) {
            (DesignSource::Exact, _) => "design-exact",
            (_, Estimator::Dr) => "dr-design",
            _ => "design",
        }
    }
}

/// The adaptive design method on a tabular environment `E` (states and actions `usize`), run
/// in [`TimeIndexed<E>`] with [`TimeDependentTable`] behaviors.
///
/// Iteration i collects k trajectories with μ_i; their estimates are PDIS, or DR with v̂, q̂ of
/// the maximum-likelihood model of batches 0..i−1. The batch then joins the model, which is
/// refitted, and μ_{i+1} = (1 − ε) μ* + ε πe with μ* the design of [`crate::design`] on the
/// refitted model. μ_0 = πe (the first batch is on-policy, as in BPG). Each behavior depends only
/// on earlier batches and covers πe (every ratio ≤ 1/ε), so every estimate is unbiased given the
/// past and the running mean is unbiased (SPEC §3.5).
pub struct AdaptiveDesign {
    config: AdaptiveDesignConfig,
    /// πe as an S×A table, and with a terminal sink row for the learned model's MDP.
    evaluation: Vec<f64>,
    evaluation_with_sink: Vec<f64>,
    n_states: usize,
    n_actions: usize,
    model: MaximumLikelihoodModel,
    /// v̂, q̂ for DR and the design: the model's own, or its posterior mean.
    values: ope_envs::FiniteHorizonValues,
    exact: Option<TabularMdp>,
    behavior: TimeDependentTable,
    frozen: bool,
    /// The design's exact MSE in the model it was computed on, after the last redesign.
    model_mse: Option<f64>,
}

impl AdaptiveDesign {
    /// `design` or `dr-design` on a tabular environment of the shape, horizon and discount of
    /// `model` (its states and actions `usize`), learning the MDP from the trajectories alone.
    /// With [`UnseenActions::Posterior`] the design and DR's v̂, q̂ use the posterior-mean MDP
    /// of the counts ([`crate::design::posterior_values`]); `model.unvisited` then does not
    /// matter.
    ///
    /// # Errors
    /// Bad settings or an evaluation policy that does not fit the shape.
    pub fn learned(
        evaluation: &SoftmaxTable,
        model: MaximumLikelihoodConfig,
        config: AdaptiveDesignConfig,
    ) -> Result<Self> {
        if config.source != DesignSource::Learned {
            return Err(Error::InvalidConfig {
                name: "source",
                reason: "AdaptiveDesign::learned needs DesignSource::Learned".into(),
            });
        }
        Self::build(evaluation, model, None, config)
    }

    /// `design-exact`: the design of the true `mdp` from the first batch on (an oracle, for
    /// reference).
    ///
    /// # Errors
    /// Bad settings or an evaluation policy that does not fit the MDP.
    pub fn exact(
        evaluation: &SoftmaxTable,
        mdp: &TabularMdp,
        config: AdaptiveDesignConfig,
    ) -> Result<Self> {
        let config = AdaptiveDesignConfig {
            source: DesignSource::Exact,
            ..config
        };
        let mut method = Self::build(
            evaluation,
            MaximumLikelihoodConfig::for_mdp(mdp),
            Some(mdp.clone()),
            config,
        )?;
        method.redesign()?;
        Ok(method)
    }

    fn build(
        evaluation: &SoftmaxTable,
        model: MaximumLikelihoodConfig,
        exact: Option<TabularMdp>,
        config: AdaptiveDesignConfig,
    ) -> Result<Self> {
        config.validate()?;
        let (n_states, n_actions) = (model.n_states, model.n_actions);
        if (evaluation.n_states(), evaluation.n_actions()) != (n_states, n_actions) {
            return Err(Error::InvalidConfig {
                name: "evaluation_policy",
                reason: format!(
                    "a table of {} states × {} actions does not fit a problem of {n_states} × \
                     {n_actions}",
                    evaluation.n_states(),
                    evaluation.n_actions()
                ),
            });
        }
        let table = evaluation.probability_matrix().to_vec();
        let mut with_sink = table.clone();
        with_sink.push(1.0);
        with_sink.resize((n_states + 1) * n_actions, 0.0);
        let behavior = TimeDependentTable::repeated(evaluation, model.horizon).map_err(|e| {
            Error::InvalidConfig {
                name: "evaluation_policy",
                reason: e.to_string(),
            }
        })?;
        let model = MaximumLikelihoodModel::new(model, table.clone())?;
        Ok(Self {
            config,
            evaluation: table,
            evaluation_with_sink: with_sink,
            n_states,
            n_actions,
            values: model.values().clone(),
            model,
            exact,
            behavior,
            frozen: false,
            model_mse: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &AdaptiveDesignConfig {
        &self.config
    }

    /// The design's exact per-trajectory MSE in the model it was last computed on (the true
    /// MDP for `design-exact`); `None` before the first redesign.
    pub fn model_mse(&self) -> Option<f64> {
        self.model_mse
    }

    /// Recomputes μ* on the current model and sets the next behavior.
    fn redesign(&mut self) -> Result<()> {
        let (n_states, n_actions) = (self.n_states, self.n_actions);
        let design = match &self.exact {
            Some(mdp) => optimal_behavior(
                mdp,
                &self.evaluation,
                self.config.estimator,
                None,
                self.config.design(),
            )?,
            None => {
                let visits: Vec<u64> = (0..n_states * n_actions)
                    .map(|pair| self.model.n_visits(pair / n_actions, pair % n_actions))
                    .collect();
                self.values = match self.config.unseen {
                    UnseenActions::Posterior { pseudo_count } => posterior_values(
                        self.model.fitted_mdp(),
                        &self.evaluation_with_sink,
                        &visits,
                        pseudo_count,
                    )?,
                    _ => self.model.values().clone(),
                };
                let values = (self.config.estimator == Estimator::Dr).then_some(&self.values);
                behavior_only(
                    self.model.fitted_mdp(),
                    &self.evaluation_with_sink,
                    self.config.estimator,
                    values,
                    self.config.design(),
                    Unseen {
                        visits: &visits,
                        prior: self.config.unseen,
                    },
                )?
            }
        };
        self.model_mse = Some(design.mse.mse_per_trajectory);
        // The learned model's MDP has a sink state after the S states: drop its rows.
        let rows = design.n_states;
        let mut probabilities = Vec::with_capacity(design.n_steps * n_states * n_actions);
        for layer in design.behavior.chunks_exact(rows * n_actions) {
            probabilities.extend_from_slice(&layer[..n_states * n_actions]);
        }
        self.behavior = TimeDependentTable::from_probabilities(
            design.n_steps,
            n_states,
            n_actions,
            &probabilities,
        )
        .map_err(|e| Error::InvalidConfig {
            name: "behavior",
            reason: e.to_string(),
        })?;
        Ok(())
    }
}

/// The learned model's v̂, q̂ read at a timed observation's state.
struct TimedValues<'a>(&'a dyn ValueModel<usize, usize>);

impl ValueModel<Timed<usize>, usize> for TimedValues<'_> {
    fn state_value(&self, observation: &Timed<usize>, steps_left: usize) -> f64 {
        self.0.state_value(&observation.observation, steps_left)
    }

    fn action_value(&self, observation: &Timed<usize>, action: &usize, steps_left: usize) -> f64 {
        self.0
            .action_value(&observation.observation, action, steps_left)
    }
}

impl<E> BehaviorSearch<TimeIndexed<E>, TimeDependentTable> for AdaptiveDesign
where
    E: Environment<Observation = usize, Action = usize>,
{
    fn name(&self) -> &'static str {
        self.config.name()
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, TimeIndexed<E>, TimeDependentTable>,
        iteration: usize,
    ) -> Result<IterationOutcome> {
        let dr = self.config.estimator == Estimator::Dr;
        let view = TimedValues(&self.values);
        let model: Option<&dyn ValueModel<Timed<usize>, usize>> = dr.then_some(&view as _);
        context.collect_batch(&self.behavior, model, 0, iteration)?;
        let values = self
            .config
            .estimator
            .per_trajectory_values(&context.batch.data)?;
        let kl_divergence = context.collector.mean_kl_divergence(
            context.evaluation_policy,
            &self.behavior,
            context.batch_size,
            self.config.monitored_states,
        );
        let update = if self.frozen {
            Update::Frozen
        } else if self.exact.is_some() {
            Update::Fixed
        } else {
            // The batch was estimated with a model of earlier batches only; now it may learn.
            let batch: Vec<_> = context.batch.trajectories.iter().map(untimed).collect();
            self.model.add_batch(&batch)?;
            self.model.refit()?;
            self.redesign()?;
            Update::Applied
        };
        Ok(IterationOutcome {
            values,
            n_steps: context.batch.n_steps(),
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            gradient_norm: None,
            kl_divergence,
            update,
            step: None,
            // The tabular model has no held-out fit measure (ModelFit is the continuous
            // models' R²).
            model: None,
        })
    }

    fn behavior_policy(&self) -> &TimeDependentTable {
        &self.behavior
    }

    fn freeze(&mut self, parameters: &[f64]) -> Result<()> {
        ope_core::DifferentiablePolicy::set_parameters(&mut self.behavior, parameters)?;
        self.frozen = true;
        Ok(())
    }
}
