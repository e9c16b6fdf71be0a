//! Oracle-CEM: the cross-entropy method over behavior-policy parameters, scored with
//! trajectories that are not counted in the data budget (SPEC §3, a decision of ours: the
//! paper's description could not be read).

use ope_core::{DifferentiablePolicy, Environment, Estimator};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::collect::{Batch, BatchSpec};
use crate::method::{BehaviorSearch, Context, IterationOutcome, Update, stream};
use crate::{Error, Result};

/// The settings of [`OracleCem`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OracleCemConfig {
    /// Candidates drawn per iteration.
    pub population: usize,
    /// The fraction of candidates (lowest score first) the Gaussian is refitted to.
    pub elite_fraction: f64,
    /// Extra trajectories per candidate used to score it; not counted in the budget.
    pub scoring_trajectories: usize,
    /// The initial standard deviation of every parameter.
    pub initial_std: f64,
    /// A floor on the refitted standard deviations, so the search never collapses to a point.
    pub min_std: f64,
}

impl Default for OracleCemConfig {
    fn default() -> Self {
        Self {
            population: 20,
            elite_fraction: 0.2,
            scoring_trajectories: 200,
            initial_std: 0.05,
            min_std: 0.005,
        }
    }
}

impl OracleCemConfig {
    /// Checks the settings once, before a run.
    pub fn validate(&self) -> Result<()> {
        let invalid = |name, reason: String| Err(Error::InvalidConfig { name, reason });
        if self.population < 2 {
            return invalid(
                "population",
                format!("need at least 2, got {}", self.population),
            );
        }
        if !(self.elite_fraction > 0.0 && self.elite_fraction <= 1.0) {
            return invalid(
                "elite_fraction",
                format!("must lie in (0, 1], got {}", self.elite_fraction),
            );
        }
        if self.scoring_trajectories == 0 {
            return invalid("scoring_trajectories", "need at least 1".into());
        }
        for (name, value) in [("initial_std", self.initial_std), ("min_std", self.min_std)] {
            if !(value.is_finite() && value >= 0.0) {
                return invalid(
                    name,
                    format!("must be finite and non-negative, got {value}"),
                );
            }
        }
        Ok(())
    }

    fn n_elites(&self) -> usize {
        ((self.population as f64 * self.elite_fraction).round() as usize).clamp(1, self.population)
    }
}

/// Oracle-CEM. Each iteration collects the k counted trajectories with the mean policy μ, then
/// draws `population` candidates θ ~ N(μ, diag σ²), scores each by the uncentered variance
/// (1/m) Σ IS² of m extra trajectories, and refits μ, σ to the elite candidates.
///
/// All candidates of an iteration are scored with the same random numbers (trajectory j of
/// every candidate uses the generator `[CEM_SCORE, iteration, j]`): IS² is heavy-tailed, and
/// with independent draws the ranking is dominated by which candidate happened to see a rare
/// large weight. The defaults were chosen on the 4x4 gridworld with the exact oracle: with
/// independent scoring, or 20–100 scoring trajectories, the mean policy ended with a *higher*
/// exact MSE than πe.
pub struct OracleCem<O, A, P> {
    config: OracleCemConfig,
    behavior: P,
    candidate: P,
    std: Vec<f64>,
    frozen: bool,
    scoring: Batch<O, A>,
}

impl<O, A, P: Clone> OracleCem<O, A, P> {
    /// Oracle-CEM with its mean at the evaluation policy.
    pub fn new(evaluation_policy: &P, config: OracleCemConfig) -> Result<Self>
    where
        P: DifferentiablePolicy<O, A>,
    {
        config.validate()?;
        Ok(Self {
            config,
            behavior: evaluation_policy.clone(),
            candidate: evaluation_policy.clone(),
            std: vec![config.initial_std; evaluation_policy.n_parameters()],
            frozen: false,
            scoring: Batch::new(),
        })
    }
}

impl<E, P> BehaviorSearch<E, P> for OracleCem<E::Observation, E::Action, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone,
{
    fn name(&self) -> &'static str {
        "oracle-cem"
    }

    fn iterate(
        &mut self,
        context: &mut Context<'_, E, P>,
        iteration: usize,
    ) -> Result<IterationOutcome> {
        context.collect_batch(&self.behavior, None, 0, iteration)?;
        let values = Estimator::Is.per_trajectory_values(&context.batch.data)?;
        let kl_divergence = context.collector.mean_kl_divergence(
            context.evaluation_policy,
            &self.behavior,
            context.batch_size,
            256,
        );
        let mut outcome = IterationOutcome {
            values,
            n_steps: context.batch.n_steps(),
            n_extra_trajectories: 0,
            n_extra_steps: 0,
            gradient_norm: None,
            kl_divergence,
            update: Update::Frozen,
            step: None,
            model: None,
        };
        if self.frozen {
            return Ok(outcome);
        }

        let mean = self.behavior.parameters().to_vec();
        let mut rng =
            ope_core::seeding::rng_for(context.seed, &[stream::CEM_SAMPLE, iteration as u64]);
        let scoring = &mut self.scoring;
        let mut candidates = Vec::with_capacity(self.config.population);
        for _ in 0..self.config.population {
            let theta: Vec<f64> = mean
                .iter()
                .zip(&self.std)
                .map(|(m, s)| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    m + s * z
                })
                .collect();
            self.candidate.set_parameters(&theta)?;
            let spec = BatchSpec {
                environment: context.environment,
                behavior: &self.candidate,
                evaluation: context.evaluation_policy,
                model: None,
                initial_states: None,
                n_trajectories: self.config.scoring_trajectories,
                seed: context.seed,
                stream: &[stream::CEM_SCORE, iteration as u64],
                logged: None,
            };
            let score = match context.collector.collect(spec, scoring) {
                Ok(()) => {
                    let is = Estimator::Is.per_trajectory_values(&scoring.data)?;
                    outcome.n_extra_steps += scoring.n_steps();
                    is.iter().map(|v| v * v).sum::<f64>() / is.len() as f64
                }
                // A candidate whose weights overflow has, for scoring, infinite variance.
                Err(Error::Core(ope_core::Error::WeightOverflow { .. })) => f64::INFINITY,
                Err(error) => return Err(error),
            };
            outcome.n_extra_trajectories += self.config.scoring_trajectories;
            candidates.push((score, theta));
        }
        // Lowest score first; ties keep draw order.
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        let elites = &candidates[..self.config.n_elites()];
        let n = elites.len() as f64;
        let mut new_mean = vec![0.0; mean.len()];
        for (_, theta) in elites {
            for (m, t) in new_mean.iter_mut().zip(theta) {
                *m += t / n;
            }
        }
        for (d, s) in self.std.iter_mut().enumerate() {
            let variance = elites
                .iter()
                .map(|(_, theta)| (theta[d] - new_mean[d]).powi(2))
                .sum::<f64>()
                / n;
            *s = variance.sqrt().max(self.config.min_std);
        }
        self.behavior.set_parameters(&new_mean)?;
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
