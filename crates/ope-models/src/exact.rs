//! The exact model: the true MDP of a tabular domain and its evaluation policy's exact values,
//! behind the same interface as the learned models. DR's best case, and a test oracle.

use ope_core::{Policy, Trajectory, ValueModel};
use ope_envs::{FiniteHorizonValues, TabularMdp};
use serde::{Deserialize, Serialize};

use crate::{LearnedModel, Result};

/// The true MDP of a tabular domain with v_k, q_k of the evaluation policy computed in it by
/// [`TabularMdp::evaluate_table`] (steps left k = 0..=L).
///
/// With it the doubly robust estimator's TD errors δ_t = R_t − q(S_t, A_t) + γ v(S_{t+1}) have
/// mean zero given (S_t, A_t), so DR keeps only the transition noise (Jiang & Li 2016). It
/// learns nothing: data given to it through [`LearnedModel`] is ignored.
///
/// Serialised as the MDP and the policy table; the values are recomputed when it is read back.
///
/// ```
/// use ope_core::ValueModel;
/// use ope_envs::Gridworld;
/// use ope_models::ExactModel;
///
/// let gridworld = Gridworld::stochastic();
/// let uniform = vec![0.25; gridworld.n_states() * Gridworld::N_ACTIONS];
/// let model = ExactModel::new(gridworld.mdp().clone(), uniform)?;
/// let start = gridworld.state_index(0, 0);
/// // The uniform policy's exact value from the start with the full horizon of 100 steps.
/// assert!((model.state_value(&start, 100) - -126.04082121415023).abs() < 1e-9);
/// assert_eq!(model.values().value(), model.state_value(&start, 100));
/// # Ok::<(), ope_models::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ExactModelParts", into = "ExactModelParts")]
pub struct ExactModel {
    mdp: TabularMdp,
    evaluation_policy: Vec<f64>,
    values: FiniteHorizonValues,
}

impl ExactModel {
    /// The model of `mdp` for the evaluation policy given as a row-major S×A table of
    /// probabilities πe(a | s).
    ///
    /// # Errors
    /// As [`TabularMdp::evaluate_table`]: a table of the wrong length, or a row that is not a
    /// probability distribution.
    pub fn new(mdp: TabularMdp, evaluation_policy: Vec<f64>) -> Result<Self> {
        let values = mdp.evaluate_table(&evaluation_policy)?;
        Ok(Self {
            mdp,
            evaluation_policy,
            values,
        })
    }

    /// The model of `mdp` for any tabular evaluation policy (its table is read once, through
    /// [`TabularMdp::policy_table`]).
    ///
    /// # Errors
    /// As [`TabularMdp::policy_table`].
    pub fn with_policy<P>(mdp: TabularMdp, evaluation_policy: &P) -> Result<Self>
    where
        P: Policy<usize, usize> + ?Sized,
    {
        let table = mdp.policy_table(evaluation_policy)?;
        Self::new(mdp, table)
    }

    /// The true MDP.
    pub fn mdp(&self) -> &TabularMdp {
        &self.mdp
    }

    /// πe as a row-major S×A table.
    pub fn evaluation_policy(&self) -> &[f64] {
        &self.evaluation_policy
    }

    /// The exact v_k, q_k and ρ(πe).
    pub fn values(&self) -> &FiniteHorizonValues {
        &self.values
    }
}

impl ValueModel<usize, usize> for ExactModel {
    /// v_k(s), k = `steps_left`.
    ///
    /// # Panics
    /// If the state or `steps_left` is out of range.
    fn state_value(&self, state: &usize, steps_left: usize) -> f64 {
        self.values.state_value(state, steps_left)
    }

    /// q_k(s, a), k = `steps_left`.
    ///
    /// # Panics
    /// If the state, the action or `steps_left` is out of range.
    fn action_value(&self, state: &usize, action: &usize, steps_left: usize) -> f64 {
        self.values.action_value(state, action, steps_left)
    }
}

impl LearnedModel<usize, usize> for ExactModel {
    /// Ignores the trajectories.
    fn add_batch(&mut self, _trajectories: &[Trajectory<usize, usize>]) -> Result<()> {
        Ok(())
    }

    /// Nothing to fit.
    fn refit(&mut self) -> Result<()> {
        Ok(())
    }

    fn value_model(&self) -> &dyn ValueModel<usize, usize> {
        &self.values
    }
}

/// The serialised form of an [`ExactModel`]: its inputs, not the values derived from them.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExactModelParts {
    mdp: TabularMdp,
    evaluation_policy: Vec<f64>,
}

impl From<ExactModel> for ExactModelParts {
    fn from(model: ExactModel) -> Self {
        Self {
            mdp: model.mdp,
            evaluation_policy: model.evaluation_policy,
        }
    }
}

impl TryFrom<ExactModelParts> for ExactModel {
    type Error = crate::Error;

    fn try_from(parts: ExactModelParts) -> Result<Self> {
        Self::new(parts.mdp, parts.evaluation_policy)
    }
}
