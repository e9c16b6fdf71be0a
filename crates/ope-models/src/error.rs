//! The error type of `ope-models`.

use thiserror::Error as ThisError;

/// Everything that can go wrong in `ope-models`: a model configured with impossible constants,
/// a trajectory a tabular model cannot learn from, or an error of the layers below (an MDP the
/// builder rejects, a policy table that is not a distribution).
#[derive(Debug, Clone, PartialEq, ThisError)]
#[non_exhaustive]
pub enum Error {
    /// An error from `ope-envs`, for example [`ope_envs::Error::InvalidPolicy`] for an
    /// evaluation-policy table whose row does not sum to 1.
    #[error(transparent)]
    Envs(#[from] ope_envs::Error),

    /// An error from `ope-core`.
    #[error(transparent)]
    Core(#[from] ope_core::Error),

    /// A constant of a model is outside its valid range.
    #[error("invalid model parameter `{name}`: {reason}")]
    InvalidParameter {
        /// The parameter's name, as spelled in its configuration struct.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// A trajectory of a batch cannot be learned from; nothing of the batch was added.
    #[error("trajectory {trajectory} of the batch{}: {reason}", step_suffix(*step))]
    InvalidTrajectory {
        /// The index of the trajectory in the batch.
        trajectory: usize,
        /// The step concerned, when there is one.
        step: Option<usize>,
        /// What is wrong.
        reason: String,
    },

    /// A refit found its normal equations too ill-conditioned to solve accurately (singular
    /// to rounding although the ridge makes them positive definite); the model keeps the
    /// coefficients of its last successful refit.
    #[error("the refit is ill-conditioned: {reason}")]
    IllConditioned {
        /// What was found.
        reason: String,
    },

    /// A deserialised model is inconsistent.
    #[error("invalid saved model: {reason}")]
    InvalidModel {
        /// What is wrong, naming the field.
        reason: String,
    },
}

fn step_suffix(step: Option<usize>) -> String {
    step.map_or_else(String::new, |step| format!(", step {step}"))
}

/// Shorthand for results whose error is [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
