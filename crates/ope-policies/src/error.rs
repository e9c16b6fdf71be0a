//! The error type of `ope-policies`.

use std::path::PathBuf;

use thiserror::Error;

/// Everything that can go wrong when building, reading or writing a policy. Every message names
/// the offending value or file.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum Error {
    /// An error of the layer below (a bad parameter vector, a length mismatch).
    #[error(transparent)]
    Core(#[from] ope_core::Error),

    /// A policy's description is inconsistent: wrong shape, a value that is not finite, a
    /// temperature that is not positive.
    #[error("invalid {policy} policy: {reason}")]
    InvalidPolicy {
        /// Which policy class (`"softmax-table"`, `"gaussian-mlp"`).
        policy: &'static str,
        /// What is wrong.
        reason: String,
    },

    /// A file or document holds a different kind of policy than the one requested.
    #[error("expected a {expected} policy, found kind {found:?}")]
    WrongKind {
        /// The kind requested.
        expected: &'static str,
        /// The kind found.
        found: String,
    },

    /// A JSON document could not be parsed into a policy description.
    #[error("invalid policy JSON: {0}")]
    Json(#[from] serde_json::Error),

    /// A binary checkpoint is not one (wrong magic bytes).
    #[error(
        "not a bps policy checkpoint: the file does not start with the magic bytes {expected:?}"
    )]
    NotACheckpoint {
        /// The magic bytes every checkpoint starts with.
        expected: &'static str,
    },

    /// A binary checkpoint was written in a format version this build cannot read.
    #[error("unsupported checkpoint format version {found} (this build reads version {supported})")]
    UnsupportedVersion {
        /// The version in the file.
        found: u16,
        /// The version this build reads and writes.
        supported: u16,
    },

    /// A binary checkpoint ends before its header or payload does.
    #[error("truncated checkpoint: expected {expected} bytes, found {found}")]
    Truncated {
        /// Bytes the header announces (header included).
        expected: usize,
        /// Bytes present.
        found: usize,
    },

    /// A binary checkpoint's payload could not be decoded or encoded.
    #[error("corrupt checkpoint payload: {reason}")]
    Payload {
        /// What the decoder reported.
        reason: String,
    },

    /// Training could not go on: the caller's evaluation callback failed, a configuration value
    /// is out of range, or a computed quantity is not finite.
    #[error("{algorithm}: {reason}")]
    Training {
        /// `"REINFORCE"`, `"TRPO"` or `"linear baseline"`.
        algorithm: &'static str,
        /// What went wrong, with the iteration where it happened.
        reason: String,
    },

    /// Reading or writing a file failed.
    #[error("cannot {action} {path}: {source}")]
    Io {
        /// `"read"` or `"write"`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
}

/// Shorthand for results whose error is [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
