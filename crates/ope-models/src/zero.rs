//! The zero model, v̂ = q̂ = 0, with which the doubly robust estimator is per-decision
//! importance sampling: for domains without a model, and as DR's worst reasonable case.

use ope_core::{Trajectory, ValueModel};
use serde::{Deserialize, Serialize};

use crate::{LearnedModel, Result};

/// v̂(o, k) = q̂(o, a, k) = 0 for every observation, action and number of steps left, for any
/// observation type `O` and action type `A`.
///
/// With it every TD error is δ_t = R_t − 0 + γ·0 = R_t and v̂(S_0) = 0, so
/// DR(H) = Σ_t γ^t w_t R_t = PDIS(H) exactly. It learns nothing: data given to it through
/// [`LearnedModel`] is ignored.
///
/// ```
/// use ope_core::ValueModel;
/// use ope_models::ZeroModel;
///
/// // Any observation and action types: here continuous states and actions.
/// let model = ZeroModel;
/// assert_eq!(ValueModel::<[f64; 4], [f64; 1]>::state_value(&model, &[0.1; 4], 50), 0.0);
/// assert_eq!(model.action_value(&[0.1; 4], &[2.0], 50), 0.0);
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ZeroModel;

impl<O, A> ValueModel<O, A> for ZeroModel {
    /// 0.
    fn state_value(&self, _observation: &O, _steps_left: usize) -> f64 {
        0.0
    }

    /// 0.
    fn action_value(&self, _observation: &O, _action: &A, _steps_left: usize) -> f64 {
        0.0
    }
}

impl<O, A> LearnedModel<O, A> for ZeroModel {
    /// Ignores the trajectories.
    fn add_batch(&mut self, _trajectories: &[Trajectory<O, A>]) -> Result<()> {
        Ok(())
    }

    /// Nothing to fit.
    fn refit(&mut self) -> Result<()> {
        Ok(())
    }

    fn value_model(&self) -> &dyn ValueModel<O, A> {
        self
    }
}
