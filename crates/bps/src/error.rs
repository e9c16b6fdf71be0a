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

    /// A told trajectory was not logged under the behavior policy handed out
    /// ([`crate::ask_tell`]): its logged log-probability differs from the behavior's by more
    /// than [`crate::ask_tell::LOG_PROB_TOLERANCE`].
    #[error(
        "trajectory {trajectory}, step {step}: the logged behavior log-probability {logged} is \
         not the handed-out behavior's {expected} (was the batch run with another policy?)"
    )]
    BehaviorMismatch {
        /// The trajectory's index in the batch, from 0.
        trajectory: usize,
        /// The step within it, from 0.
        step: usize,
        /// The logged `behavior_log_prob`.
        logged: f64,
        /// log πb(A|S) of the behavior handed out.
        expected: f64,
    },

    /// A told trajectory cannot be used ([`crate::ask_tell`]): a non-finite reward, a state or
    /// action outside the policy's spaces, more steps than the horizon.
    #[error("trajectory {trajectory}, step {step}: {reason}")]
    InvalidBatch {
        /// The trajectory's index in the batch, from 0.
        trajectory: usize,
        /// The step within it, from 0.
        step: usize,
        /// What is wrong.
        reason: String,
    },

    /// A batch was refused as a whole ([`crate::ask_tell`]): empty, told before, of a size
    /// the method does not accept.
    #[error("batch refused: {0}")]
    BatchRefused(String),

    /// A saved ask/tell state could not be read: not JSON, truncated, a checksum that does not
    /// match, another format version, or contents that do not fit together.
    #[error("saved search state: {0}")]
    State(String),

    /// The doubly robust model rejected data or could not be refitted (`ope-models`).
    #[error("DR model: {0}")]
    Model(#[from] ope_models::Error),
}

/// Shorthand for results whose error is [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
