//! The error type of `ope-core`.

use thiserror::Error;

/// Everything that can go wrong in `ope-core`: bad input data, inconsistent shapes, and numbers
/// that cannot be represented. Every message names the offending value and where it was found.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum Error {
    /// An estimate was requested from a dataset with no trajectories.
    #[error("the dataset holds no trajectories")]
    EmptyDataset,

    /// A number that must be finite was NaN or infinite.
    #[error("{what} is not finite ({value}) at trajectory {trajectory}, step {step}")]
    NonFinite {
        /// Which quantity (for example `"reward"`).
        what: &'static str,
        /// The value found.
        value: f64,
        /// Index of the trajectory in its dataset.
        trajectory: usize,
        /// Index of the step in its trajectory.
        step: usize,
    },

    /// An importance weight is too large to be represented as an `f64`.
    #[error(
        "the importance weight of trajectory {trajectory} overflows f64 at step {step} \
         (log-weight {log_weight:.3}); the behavior policy gives far too little probability \
         to actions the evaluation policy takes"
    )]
    WeightOverflow {
        /// Index of the trajectory in its dataset.
        trajectory: usize,
        /// The step at which the weight first overflows.
        step: usize,
        /// The log-weight there, which is finite.
        log_weight: f64,
    },

    /// Two buffers that must have the same length do not.
    #[error("{what}: expected length {expected}, found {found}")]
    LengthMismatch {
        /// Which buffer.
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        found: usize,
    },

    /// A parameter of a computation is outside its valid range.
    #[error("invalid {name}: {reason}")]
    InvalidParameter {
        /// The parameter's name.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// A policy does not fit an environment: it reads observations or gives actions of another
    /// kind or size (see [`crate::space::check_compatible`]).
    #[error("the {role}'s {what} are {policy}, but the environment's are {environment}")]
    ShapeMismatch {
        /// Which policy (`"behavior policy"`, `"evaluation policy"`).
        role: &'static str,
        /// `"observations"` or `"actions"`.
        what: &'static str,
        /// The policy's space.
        policy: crate::space::Space,
        /// The environment's space.
        environment: crate::space::Space,
    },

    /// An environment was given an action it cannot execute.
    #[error("invalid action: {reason}")]
    InvalidAction {
        /// What is wrong with the action.
        reason: String,
    },
}

/// Shorthand for results whose error is [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
