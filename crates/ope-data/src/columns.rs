//! Columnar logged data ([`Columns`]): one row per step, as NumPy arrays or a data frame hold
//! it, turned into [`LoggedData`] by the same checks as a JSON Lines file.

use std::collections::HashMap;

use ope_core::Estimator;

use crate::data::{LoggedData, LoggedStep, LoggedTrajectory};
use crate::error::{EpisodeRows, Error, Location, Result, field_error};
use crate::value::LoggedValue;

/// A state or action column.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ValueColumn<'a> {
    /// A discrete index per row (negative indices are refused, naming the row).
    Discrete(&'a [i64]),
    /// `dim` numbers per row, row after row (`values[row * dim + i]`), `dim ≥ 1`.
    Continuous {
        /// The coordinates, row-major.
        values: &'a [f64],
        /// The number of coordinates per row.
        dim: usize,
    },
}

impl ValueColumn<'_> {
    /// The number of rows, or `None` when `values` is not a whole number of rows.
    fn rows(&self) -> Option<usize> {
        match *self {
            Self::Discrete(values) => Some(values.len()),
            Self::Continuous { values, dim } => {
                (dim > 0 && values.len() % dim == 0).then(|| values.len() / dim)
            }
        }
    }

    /// Row `row`'s value, or why it is not a state or action.
    fn value(&self, row: usize) -> std::result::Result<LoggedValue, String> {
        match *self {
            Self::Discrete(values) => usize::try_from(values[row])
                .map(LoggedValue::Discrete)
                .map_err(|_| {
                    format!(
                        "is {}, a negative number: a discrete value is a non-negative integer",
                        values[row]
                    )
                }),
            Self::Continuous { values, dim } => Ok(LoggedValue::Continuous(
                values[row * dim..(row + 1) * dim].to_vec(),
            )),
        }
    }
}

/// Logged steps as columns of equal length, one row per step, borrowed from the caller (NumPy
/// arrays are read in place). The rows of an episode are contiguous and in step order;
/// episodes keep the order of their first rows.
///
/// | column | type | required | meaning |
/// |---|---|---|---|
/// | `episode` | integer | yes | the episode's id; its rows are contiguous |
/// | `reward` | float | yes | R_t |
/// | `behavior_log_prob`, `target_log_prob` | float | for IS, PDIS, WIS, WPDIS, DR, WDR | as the JSON Lines fields |
/// | `v_hat`, `q_hat` | float | for DR, WDR | as the JSON Lines fields |
/// | `state`, `action` | integer, or float with `dim` per row | no | as the JSON Lines fields |
///
/// An episode with no steps, a final state and `terminated` have no columns (no estimator
/// reads the last two); use JSON Lines for them.
///
/// ```
/// use ope_core::Estimator;
/// use ope_data::{Columns, LoggedData};
///
/// // Two episodes (ids 7 and 3) of two and one steps.
/// let episode = [7, 7, 3];
/// let reward = [1.0, 2.0, 5.0];
/// let half = 0.5f64.ln();
/// let columns = Columns {
///     episode: Some(&episode),
///     reward: Some(&reward),
///     behavior_log_prob: Some(&[half, half, half]),
///     target_log_prob: Some(&[0.0, half, half]),
///     ..Columns::default()
/// };
/// let data = LoggedData::from_columns(&columns)?;
/// assert_eq!(data.len(), 2);
/// // IS: ((1 + 2) · (1/0.5) · (0.5/0.5) + 5 · 1) / 2 = 5.5
/// assert!((data.estimate(Estimator::Is, 1.0)?.value - 5.5).abs() < 1e-12);
///
/// let bad = [1.0, f64::NAN, 5.0];
/// let error = LoggedData::from_columns(&Columns { reward: Some(&bad), ..columns }).unwrap_err();
/// assert_eq!(error.to_string(), "row 1 (episode 7, step 1): column \"reward\" is not finite (NaN)");
/// # Ok::<(), ope_data::Error>(())
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Columns<'a> {
    /// The episode id of each row.
    pub episode: Option<&'a [i64]>,
    /// R_t.
    pub reward: Option<&'a [f64]>,
    /// log πb(A_t|S_t).
    pub behavior_log_prob: Option<&'a [f64]>,
    /// log πe(A_t|S_t) (`-inf` where πe never takes A_t).
    pub target_log_prob: Option<&'a [f64]>,
    /// v̂(S_t) with the steps left at t.
    pub v_hat: Option<&'a [f64]>,
    /// q̂(S_t, A_t) with the steps left at t.
    pub q_hat: Option<&'a [f64]>,
    /// S_t.
    pub state: Option<ValueColumn<'a>>,
    /// A_t.
    pub action: Option<ValueColumn<'a>>,
}

impl Columns<'_> {
    /// The names of the columns, in the table's order.
    pub const NAMES: [&'static str; 8] = [
        "episode",
        "reward",
        "behavior_log_prob",
        "target_log_prob",
        "v_hat",
        "q_hat",
        "state",
        "action",
    ];

    /// Checks that the columns `estimator` reads are there: the two log-probabilities for all
    /// but MC, and `v_hat`, `q_hat` too for DR and WDR.
    ///
    /// # Errors
    /// [`Error::Column`] naming the first missing column.
    pub fn check_needed(&self, estimator: Estimator) -> Result<()> {
        let mut needed = Vec::new();
        if estimator != Estimator::Mc {
            needed.push(("behavior_log_prob", self.behavior_log_prob.is_some()));
            needed.push(("target_log_prob", self.target_log_prob.is_some()));
        }
        if estimator.uses_model() {
            needed.push(("v_hat", self.v_hat.is_some()));
            needed.push(("q_hat", self.q_hat.is_some()));
        }
        match needed.into_iter().find(|&(_, present)| !present) {
            None => Ok(()),
            Some((column, _)) => Err(Error::Column {
                column: column.to_owned(),
                reason: format!(
                    "is missing, and {} needs it",
                    estimator.name().to_uppercase()
                ),
            }),
        }
    }

    /// The number of rows of each column given, by name.
    fn lengths(&self) -> Vec<(&'static str, Option<usize>)> {
        let float = |name, column: Option<&[f64]>| column.map(|c| (name, Some(c.len())));
        let value = |name, column: Option<ValueColumn<'_>>| column.map(|c| (name, c.rows()));
        [
            self.episode.map(|c| ("episode", Some(c.len()))),
            float("reward", self.reward),
            float("behavior_log_prob", self.behavior_log_prob),
            float("target_log_prob", self.target_log_prob),
            float("v_hat", self.v_hat),
            float("q_hat", self.q_hat),
            value("state", self.state),
            value("action", self.action),
        ]
        .into_iter()
        .flatten()
        .collect()
    }
}

impl LoggedData {
    /// The trajectories of columnar data, checked as [`LoggedData::push`] checks a file's line
    /// (finite numbers, possible probabilities, states and actions of one kind and dimension);
    /// every message names the row (from 0), the episode and the column. Each episode becomes
    /// one trajectory, in the order of the episodes' first rows, without a final state and not
    /// marked terminated.
    ///
    /// # Errors
    /// [`Error::Column`] for a missing `episode` or `reward`, a column whose length differs
    /// from `episode`'s, no rows, or an episode id that reappears after another episode's rows;
    /// [`Error::Field`] (naming the row) for a value that fails the checks.
    pub fn from_columns(columns: &Columns<'_>) -> Result<Self> {
        let missing = |column: &str| Error::Column {
            column: column.to_owned(),
            reason: "is missing: columnar data needs at least \"episode\" and \"reward\""
                .to_owned(),
        };
        let episode = columns.episode.ok_or_else(|| missing("episode"))?;
        let reward = columns.reward.ok_or_else(|| missing("reward"))?;
        let rows = episode.len();
        for (column, length) in columns.lengths() {
            if length != Some(rows) {
                let has = match length {
                    Some(n) => format!("{n} rows"),
                    None => "a length that is not a whole number of rows".to_owned(),
                };
                return Err(Error::Column {
                    column: column.to_owned(),
                    reason: format!(
                        "has {has}, but column \"episode\" has {rows}: every column has one row \
                         per step"
                    ),
                });
            }
        }
        if rows == 0 {
            return Err(Error::Column {
                column: "episode".to_owned(),
                reason: "has no rows: there is no step to estimate from".to_owned(),
            });
        }
        let mut data = Self::new();
        // The last row of each episode seen, to refuse one that comes back.
        let mut ended: HashMap<i64, usize> = HashMap::new();
        let mut start = 0;
        while start < rows {
            let id = episode[start];
            if let Some(&last) = ended.get(&id) {
                return Err(Error::Column {
                    column: "episode".to_owned(),
                    reason: format!(
                        "has episode {id} again at row {start}, but its rows ended at row \
                         {last}: the rows of an episode must be contiguous and in step order"
                    ),
                });
            }
            let end = start + episode[start..].iter().take_while(|&&e| e == id).count();
            let origin = Location {
                line: data.len() + 1,
                step: None,
                rows: Some(EpisodeRows {
                    episode: id,
                    first_row: start,
                }),
            };
            let value = |column: Option<ValueColumn<'_>>, row: usize, field| {
                column
                    .map(|c| {
                        c.value(row).map_err(|reason| {
                            field_error(origin.at_step(row - start), field, reason)
                        })
                    })
                    .transpose()
            };
            let at = |column: Option<&[f64]>, row: usize| column.map(|c| c[row]);
            let steps = (start..end)
                .map(|row| {
                    Ok(LoggedStep {
                        state: value(columns.state, row, "state")?,
                        action: value(columns.action, row, "action")?,
                        reward: reward[row],
                        behavior_log_prob: at(columns.behavior_log_prob, row),
                        target_log_prob: at(columns.target_log_prob, row),
                        v_hat: at(columns.v_hat, row),
                        q_hat: at(columns.q_hat, row),
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let trajectory = LoggedTrajectory {
                steps,
                final_state: None,
                terminated: false,
            };
            data.push_at(trajectory, origin)?;
            ended.insert(id, end - 1);
            start = end;
        }
        Ok(data)
    }
}
