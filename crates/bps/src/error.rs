//! The error type of `bps`.

use thiserror::Error;

/// What can go wrong in a behavior policy search.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum Error {
    /// An error from the estimators, the data or an environment (`ope-core`).
    #[error(transparent)]
    Core(#[from] ope_core::Error),

    /// A configuration value is outside its valid range; checked before a run starts.
    #[error("invalid {name}: {reason}")]
    InvalidConfig {
        /// The parameter's name.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// The doubly robust model could not be refitted.
    #[error("DR model: {0}")]
    Model(String),
}

/// Shorthand for results whose error is [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
