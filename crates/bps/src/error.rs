//! The error type of `bps`.

use thiserror::Error;

/// What can go wrong in a behavior policy search.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum Error {
    /// An error from the estimators, the data or an environment (`ope-core`).
    #[error(transparent)]
    Core(#[from] ope_core::Error),

    /// An error from a domain or its dynamic programming (`ope-envs`).
    #[error(transparent)]
    Environment(#[from] ope_envs::Error),

    /// The behavior policy gives probability zero to an action the evaluation policy takes, so
    /// the importance-sampling estimators have no finite second moment.
    #[error(
        "the behavior policy never takes action {action} in state {state}, which the evaluation \
         policy takes with probability {evaluation_probability}: the second moment is infinite"
    )]
    InfiniteSecondMoment {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// πe(action | state).
        evaluation_probability: f64,
    },

    /// An exact computation exceeded the range of f64.
    #[error("numerical overflow: {0}")]
    NumericalOverflow(String),

    /// A configuration value is outside its valid range; checked before a run starts.
    #[error("invalid {name}: {reason}")]
    InvalidConfig {
        /// The parameter's name.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// The doubly robust model rejected data or could not be refitted (`ope-models`).
    #[error("DR model: {0}")]
    Model(#[from] ope_models::Error),
}

/// Shorthand for results whose error is [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
