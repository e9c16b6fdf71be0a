//! The error type of `ope-data`.

use std::fmt;

use thiserror::Error;

/// Where in logged data something is: a 1-based line of the file (for data built in memory,
/// the line it would have when written: trajectory i is line i + 1) and, inside it, a 0-based
/// index into the line's `steps` array; for columnar data ([`crate::Columns`]), also the
/// episode's id and first row, so that messages name the row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Location {
    /// The line, from 1 (for columnar data, the episode's position among the episodes, from 1).
    pub line: usize,
    /// The index into `steps`, from 0, when the problem is inside a step.
    pub step: Option<usize>,
    /// For columnar data: the episode's rows.
    pub rows: Option<EpisodeRows>,
}

/// Where an episode of columnar data lies: its id in the `episode` column and its first row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeRows {
    /// The episode's id, as given in the `episode` column.
    pub episode: i64,
    /// Its first row, from 0 (step t is row `first_row + t`).
    pub first_row: usize,
}

impl Location {
    /// A whole line.
    pub fn line(line: usize) -> Self {
        Self {
            line,
            step: None,
            rows: None,
        }
    }

    /// One step of a line.
    pub fn step(line: usize, step: usize) -> Self {
        Self {
            line,
            step: Some(step),
            rows: None,
        }
    }

    /// The same trajectory's step `step`.
    pub fn at_step(self, step: usize) -> Self {
        Self {
            step: Some(step),
            ..self
        }
    }
}

/// `line 3` or `line 3, steps[0]`; for columnar data `episode 7 (rows from 12)` or
/// `row 13 (episode 7, step 1)`.
impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.rows, self.step) {
            (None, None) => write!(f, "line {}", self.line),
            (None, Some(step)) => write!(f, "line {}, steps[{step}]", self.line),
            (Some(rows), None) => {
                write!(f, "episode {} (rows from {})", rows.episode, rows.first_row)
            }
            (Some(rows), Some(step)) => write!(
                f,
                "row {} (episode {}, step {step})",
                rows.first_row + step,
                rows.episode
            ),
        }
    }
}

/// Everything that can go wrong reading, writing or estimating from logged data. Every message
/// names the line (1-based) and, where there is one, the step and the field.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum Error {
    /// A line is not a JSON document of the right structure: invalid JSON, a duplicate key, an
    /// unknown field, a value of the wrong JSON type at the top level.
    #[error("{at}: {reason}")]
    Invalid {
        /// Where.
        at: Location,
        /// What is wrong.
        reason: String,
    },

    /// A field is missing, of the wrong type, out of range, or disagrees with earlier lines.
    /// For columnar data the field is a column, and the message says so.
    #[error(
        "{at}: {} \"{field}\" {reason}",
        if at.rows.is_some() { "column" } else { "field" }
    )]
    Field {
        /// Where.
        at: Location,
        /// The field's name in the file (`"reward"`, `"behavior_prob"`, ...).
        field: &'static str,
        /// What is wrong, as the rest of a sentence that starts with the field.
        reason: String,
    },

    /// A trajectory's cumulative importance weight is too large for an `f64`.
    #[error(
        "{at}: the cumulative log importance weight reaches {log_weight:.3}, above the limit \
         {limit}: the behavior policy gives far too little probability to actions the target \
         policy takes"
    )]
    WeightOverflow {
        /// The step where the limit is first passed.
        at: Location,
        /// The log-weight there (finite).
        log_weight: f64,
        /// [`ope_core::estimators::MAX_LOG_WEIGHT`].
        limit: f64,
    },

    /// A line is longer than [`crate::MAX_LINE_BYTES`] (or the input has no line breaks at all,
    /// like `/dev/zero`).
    #[error(
        "line {line} is longer than {limit} bytes (the limit of one trajectory); is this a JSON \
         Lines file?"
    )]
    LineTooLong {
        /// The line.
        line: usize,
        /// The limit in bytes.
        limit: usize,
    },

    /// A line is not valid UTF-8.
    #[error("line {line}: not valid UTF-8 (invalid byte at offset {offset} of the line)")]
    NotUtf8 {
        /// The line.
        line: usize,
        /// The byte offset in the line of the first invalid byte.
        offset: usize,
    },

    /// A line holds NUL bytes or the file starts with a UTF-16 byte-order mark: the file was
    /// saved as UTF-16 (as Windows tools often do), not UTF-8.
    #[error(
        "line {line}: the file looks like UTF-16 text (a UTF-16 byte-order mark, or NUL bytes \
         between the characters), but logged data must be UTF-8: save it as UTF-8 (for \
         example `iconv -f UTF-16 -t UTF-8 logs.jsonl > logs-utf8.jsonl`)"
    )]
    Utf16 {
        /// The line.
        line: usize,
    },

    /// Columnar data is malformed as a whole: a column missing, unknown, or of another length
    /// than `episode`.
    #[error("column \"{column}\" {reason}")]
    Column {
        /// The column's name.
        column: String,
        /// What is wrong, as the rest of a sentence that starts with the column.
        reason: String,
    },

    /// The data holds no trajectory.
    #[error("no trajectories: the data holds no JSON lines")]
    Empty,

    /// An estimate or its standard error cannot be represented: the per-trajectory values are
    /// too large for an `f64`.
    #[error("{what} is not finite ({value}): {reason}")]
    NotFinite {
        /// `"the IS estimate"`, `"the standard error of the IS estimate"`, ...
        what: String,
        /// The value computed.
        value: f64,
        /// Why, and what to do.
        reason: String,
    },

    /// Reading or writing failed.
    #[error("cannot {action} {what}: {cause}")]
    Io {
        /// `"read"`, `"create"` or `"write"`.
        action: &'static str,
        /// The file, or `the input` / `the output` for a stream.
        what: String,
        /// The operating system's error (shown in the message, not repeated as a source).
        cause: std::io::Error,
    },

    /// An error of the layer below.
    #[error(transparent)]
    Core(#[from] ope_core::Error),
}

/// Shorthand for results whose error is [`enum@Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A [`Error::Field`].
pub(crate) fn field_error(at: Location, field: &'static str, reason: impl Into<String>) -> Error {
    Error::Field {
        at,
        field,
        reason: reason.into(),
    }
}
