//! The shape every model of this crate shares: it may learn from trajectories, is refitted on
//! demand, and serves the doubly robust estimator's v̂, q̂ as an [`ope_core::ValueModel`].

use ope_core::{StepValues, Trajectory, ValueModel};

use crate::Result;

/// A source of v̂_k, q̂_k (k = steps left) for the doubly robust estimator that may learn from
/// trajectories.
///
/// Data and fitting are separate so a caller controls which data the values it reads depend
/// on: [`add_batch`](LearnedModel::add_batch) (or [`observe`](LearnedModel::observe)) only
/// records trajectories, and [`value_model`](LearnedModel::value_model) keeps serving the values
/// of the last [`refit`](LearnedModel::refit) until the next one. DR-BPG (SPEC §3) reads the
/// values for an iteration's batch *before* adding that batch, so each iteration's DR estimate
/// uses a model fitted on earlier iterations only and stays unbiased.
///
/// Fixed models ([`crate::ExactModel`], [`crate::ZeroModel`]) accept and ignore the data.
///
/// DR is unbiased for any fixed model, but its variance is smallest when
/// v̂(o, k) = Σ_a πe(a|o) q̂(o, a, k) and both approximate the true values; a model that plugs
/// in its own regression should keep that identity (compute v̂ from q̂ under πe). See the crate
/// documentation for an example of a user-written model on continuous observations.
///
/// ```
/// use ope_core::{Step, Trajectory};
/// use ope_models::{LearnedModel, MaximumLikelihoodConfig, MaximumLikelihoodModel};
///
/// // Two states (1 terminal), one action; the evaluation policy is the only action.
/// let config = MaximumLikelihoodConfig::new(2, 1, 5, 1.0);
/// let mut model = MaximumLikelihoodModel::new(config, vec![1.0, 1.0])?;
/// let step = Step { observation: 0, action: 0, reward: 2.0, behavior_log_prob: 0.0 };
/// let h = Trajectory { steps: vec![step], final_observation: Some(1), terminated: true };
/// model.add_batch(&[h])?;
/// // Not refitted yet: the values are still those of the empty model.
/// assert_eq!(model.value_model().action_value(&0, &0, 5), 0.0);
/// model.refit()?;
/// assert_eq!(model.value_model().action_value(&0, &0, 5), 2.0);
/// # Ok::<(), ope_models::Error>(())
/// ```
pub trait LearnedModel<O, A>: Send + Sync {
    /// Records a batch of trajectories, without refitting. Atomic: on error nothing of the
    /// batch is recorded.
    ///
    /// # Errors
    /// A trajectory the model cannot learn from (see each model).
    fn add_batch(&mut self, trajectories: &[Trajectory<O, A>]) -> Result<()>;

    /// Records one trajectory, without refitting.
    ///
    /// # Errors
    /// As [`LearnedModel::add_batch`].
    fn observe(&mut self, trajectory: &Trajectory<O, A>) -> Result<()> {
        self.add_batch(std::slice::from_ref(trajectory))
    }

    /// [`add_batch`](LearnedModel::add_batch) for trajectories whose values were just computed
    /// by this model's [`ValueModel::step_values`]: `evaluated` holds those values for
    /// consecutive runs of `trajectories`, in order, covering all of them (for example one per
    /// chunk of a collector). A model may reuse what it kept in [`StepValues::scratch`] (a
    /// regression model's feature rows) instead of computing it again; it must record exactly
    /// what `add_batch` would, and ignore anything that does not belong to these trajectories.
    /// The default calls `add_batch`.
    ///
    /// # Errors
    /// As [`LearnedModel::add_batch`].
    fn add_evaluated_batch(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        evaluated: &[&StepValues],
    ) -> Result<()> {
        let _ = evaluated;
        self.add_batch(trajectories)
    }

    /// Refits v̂ and q̂ to all data recorded so far.
    ///
    /// # Errors
    /// When the fitted model cannot be built or evaluated (see each model). On error the model
    /// keeps serving the values of its last successful refit, so a caller may go on with them
    /// (bps' methods do, with a warning).
    fn refit(&mut self) -> Result<()>;

    /// v̂ and q̂ as of the last refit.
    fn value_model(&self) -> &dyn ValueModel<O, A>;
}
