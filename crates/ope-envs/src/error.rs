//! The error type of `ope-envs`.

use thiserror::Error as ThisError;

/// Everything that can go wrong in `ope-envs`: a domain configured with impossible constants, an
/// inconsistent tabular MDP, a policy table that is not a probability distribution, or an error
/// of the layer below (an invalid action during a roll-out, for example).
#[derive(Debug, Clone, PartialEq, ThisError)]
#[non_exhaustive]
pub enum Error {
    /// An error from `ope-core`, for example [`ope_core::Error::InvalidAction`] raised by a step.
    #[error(transparent)]
    Core(#[from] ope_core::Error),

    /// A Monte Carlo roll-out failed; `rollout` is its index (its generator is
    /// `rng_for(seed, &[rollout])`, so it can be replayed alone).
    #[error("roll-out {rollout} failed: {source}")]
    Rollout {
        /// The index of the roll-out.
        rollout: u64,
        /// What went wrong.
        source: ope_core::Error,
    },

    /// A constant of a domain or a parameter of a computation is outside its valid range.
    #[error("invalid {context} parameter `{name}`: {reason}")]
    InvalidParameter {
        /// What the parameter configures (`"gridworld"`, `"cart-pole"`, `"Monte Carlo"`, ...).
        context: &'static str,
        /// The parameter's name, as spelled in its configuration struct.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },

    /// The parts given to [`crate::TabularMdpBuilder`] do not form a valid MDP.
    #[error("invalid tabular MDP: {reason}")]
    InvalidMdp {
        /// What is wrong, naming the state, action or outcome concerned.
        reason: String,
    },

    /// A field of a tabular MDP file or of its arrays ([`crate::DenseMdp`], SPEC §8.7) is not
    /// valid.
    #[error("invalid tabular MDP: {field} {reason}")]
    InvalidMdpField {
        /// The field with its indices, as in the file: `transitions[3][1]`.
        field: String,
        /// What is wrong, naming the state, action and next state concerned.
        reason: String,
    },

    /// A tabular MDP file could not be read.
    #[error("cannot read MDP file {path}: {reason}")]
    ReadMdpFile {
        /// The file, as given.
        path: String,
        /// Why (the operating system's message, or the file's size or encoding).
        reason: String,
    },

    /// A tabular MDP file was read but does not describe a valid MDP.
    #[error("MDP file {path}: {source}")]
    MdpFile {
        /// The file, as given.
        path: String,
        /// What is wrong with it.
        source: Box<Error>,
    },

    /// A tabular policy does not give a probability distribution over actions at some state.
    #[error("invalid tabular policy at state {state}: {reason}")]
    InvalidPolicy {
        /// The state whose row is wrong.
        state: usize,
        /// What is wrong with the row.
        reason: String,
    },
}

/// Shorthand for results whose error is [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An [`Error::InvalidParameter`], for the configuration checks of every domain.
pub(crate) fn invalid(context: &'static str, name: &'static str, reason: String) -> Error {
    Error::InvalidParameter {
        context,
        name,
        reason,
    }
}

/// Checks that `value` is finite.
pub(crate) fn check_finite(context: &'static str, name: &'static str, value: f64) -> Result<()> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(invalid(
            context,
            name,
            format!("must be finite, got {value}"),
        ))
    }
}

/// Checks that `value` is finite and strictly positive.
pub(crate) fn check_positive(context: &'static str, name: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            context,
            name,
            format!("must be finite and positive, got {value}"),
        ))
    }
}

/// Checks that `value` is finite and not negative.
pub(crate) fn check_non_negative(
    context: &'static str,
    name: &'static str,
    value: f64,
) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(invalid(
            context,
            name,
            format!("must be finite and non-negative, got {value}"),
        ))
    }
}

/// Checks that a horizon allows at least one action.
pub(crate) fn check_horizon(context: &'static str, horizon: usize) -> Result<()> {
    if horizon == 0 {
        Err(invalid(
            context,
            "horizon",
            "must allow at least one action, got 0".to_string(),
        ))
    } else {
        Ok(())
    }
}

/// Checks that a discount lies in \[0, 1\].
pub(crate) fn check_discount(context: &'static str, discount: f64) -> Result<()> {
    if (0.0..=1.0).contains(&discount) {
        Ok(())
    } else {
        Err(invalid(
            context,
            "discount",
            format!("must lie in [0, 1], got {discount}"),
        ))
    }
}
