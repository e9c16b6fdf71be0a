//! A user's own tabular MDP, from a JSON file (SPEC §8.7) or from arrays ([`DenseMdp`]).
//!
//! Two forms are read, told apart by their fields:
//! - the **dense form** (`transitions`): the arrays a user writes by hand or from NumPy —
//!   `transitions[s][a][s']` probabilities, `reward_mean` per (s, a, s') or per (s, a), an
//!   optional `reward_second_moment` of either shape for random rewards, the start
//!   distribution, the terminal states, the horizon and γ;
//! - the **sparse form** (`outcomes`): the serde form of [`TabularMdp`] itself (the outcomes of
//!   every pair as lists), which is what `serde_json::to_string(&mdp)` writes and the only
//!   practical one for large MDPs with few next states per pair.
//!
//! Both are validated completely before anything is built, and every error names the field
//! with its indices and the state, action and next state concerned.

use std::io::Read;
use std::path::Path;

use serde_json::{Map, Value};

use crate::error::{Error, Result};
use crate::{Outcome, TabularMdp};

/// How far a row of `transitions`, or the start distribution, of a dense MDP may sum away from
/// 1; a row within it is divided by its sum. It is also the relative amount by which a second
/// moment may fall below the squared mean (rounding) before it is an error. 10⁻⁹ accepts any
/// probabilities computed in f64 (gymnasium's FrozenLake rows of three thirds sum to
/// 1 + 2·10⁻¹⁶) and refuses float32 data and decimals rounded by hand, which are off by 10⁻⁷
/// or more.
pub const DENSE_TOLERANCE: f64 = 1e-9;

/// The largest MDP file [`TabularMdp::load_json`] reads, in bytes (256 MiB).
pub const MAX_MDP_FILE_BYTES: u64 = 256 * 1024 * 1024;

/// The `kind` an MDP file may declare (the field is optional).
pub const TABULAR_MDP_KIND: &str = "tabular-mdp";

/// The fields of the dense form (and the keys of the Python module's MDP dicts), in the order
/// they are checked.
pub const DENSE_MDP_FIELDS: [&str; 10] = [
    "kind",
    "n_states",
    "n_actions",
    "horizon",
    "discount",
    "start_distribution",
    "terminal_states",
    "transitions",
    "reward_mean",
    "reward_second_moment",
];

/// Rewards, or their second moments, of a [`DenseMdp`]: per transition or per pair.
#[derive(Debug, Clone, PartialEq)]
pub enum RewardTable {
    /// One value per (s, a, s'), at (s·A + a)·S + s'.
    PerOutcome(Vec<f64>),
    /// One value per (s, a), at s·A + a: the same for every next state.
    PerPair(Vec<f64>),
}

impl RewardTable {
    /// The value for (s, a, s') in an MDP of `n_states` × `n_actions`.
    fn at(
        &self,
        state: usize,
        action: usize,
        next: usize,
        n_states: usize,
        n_actions: usize,
    ) -> f64 {
        match self {
            Self::PerOutcome(values) => values[(state * n_actions + action) * n_states + next],
            Self::PerPair(values) => values[state * n_actions + action],
        }
    }

    /// The field name with the indices of (s, a, s').
    fn field(&self, name: &str, state: usize, action: usize, next: usize) -> String {
        match self {
            Self::PerOutcome(_) => format!("{name}[{state}][{action}][{next}]"),
            Self::PerPair(_) => format!("{name}[{state}][{action}]"),
        }
    }

    fn values(&self) -> &[f64] {
        match self {
            Self::PerOutcome(values) | Self::PerPair(values) => values,
        }
    }
}

/// A tabular MDP as dense arrays, the dense form of SPEC §8.7 (what the JSON reader and the
/// Python module fill in); [`DenseMdp::build`] checks it and builds the [`TabularMdp`].
///
/// A state–action pair's outcomes are the next states of positive probability; a random
/// reward's variance is `reward_second_moment − reward_mean²`. A terminal state's transitions
/// are not used (entering it ends the episode): they must be all zeros or a distribution (a
/// self-loop, as gymnasium writes them), and its rewards must be finite.
///
/// ```
/// use ope_envs::{DenseMdp, RewardTable};
///
/// // From state 0, action 0 stays (reward 0) and action 1 reaches the terminal state 1 with
/// // probability ½, paying 1 on the way; three steps.
/// let mdp = DenseMdp {
///     n_states: 2,
///     n_actions: 2,
///     horizon: 3,
///     discount: 1.0,
///     start_distribution: vec![1.0, 0.0],
///     terminal_states: vec![1],
///     transitions: vec![1.0, 0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0],
///     reward_mean: RewardTable::PerOutcome(vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
///     reward_second_moment: None,
/// }
/// .build()?;
/// // Always action 1: reached within 3 steps with probability 7/8.
/// let values = mdp.evaluate_table(&[0.0, 1.0, 0.0, 1.0])?;
/// assert!((values.value() - 0.875).abs() < 1e-15);
/// # Ok::<(), ope_envs::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct DenseMdp {
    /// S ≥ 1.
    pub n_states: usize,
    /// A ≥ 1.
    pub n_actions: usize,
    /// L ≥ 1, the largest number of actions in an episode.
    pub horizon: usize,
    /// γ ∈ \[0, 1\].
    pub discount: f64,
    /// S probabilities summing to 1 (within [`DENSE_TOLERANCE`]).
    pub start_distribution: Vec<f64>,
    /// The terminal states, each once.
    pub terminal_states: Vec<usize>,
    /// P(s'|s, a) at (s·A + a)·S + s'.
    pub transitions: Vec<f64>,
    /// E[R | s, a, s'] (or per pair).
    pub reward_mean: RewardTable,
    /// E[R² | s, a, s'] (or per pair), at least reward_mean²; `None` for fixed rewards.
    pub reward_second_moment: Option<RewardTable>,
}

/// An [`Error::InvalidMdpField`].
fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Error {
    Error::InvalidMdpField {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Checks that `probability` is finite and in \[0, 1\].
fn check_probability(probability: f64, field: impl FnOnce() -> (String, String)) -> Result<()> {
    if (0.0..=1.0).contains(&probability) {
        Ok(())
    } else {
        let (field, place) = field();
        Err(invalid(
            field,
            format!("({place}) is {probability}, not a probability in [0, 1]"),
        ))
    }
}

impl DenseMdp {
    /// Checks every field and builds the MDP. Rows summing to 1 within [`DENSE_TOLERANCE`] are
    /// divided by their sum; a second moment below the squared mean by at most that fraction
    /// is taken as a fixed reward.
    ///
    /// # Errors
    /// [`Error::InvalidMdpField`], naming the field with its indices and the state, action and
    /// next state: no states or actions; an array of the wrong length; a horizon of 0; a
    /// discount outside \[0, 1\]; a probability that is not finite or outside \[0, 1\]; a
    /// non-terminal row or the start distribution not summing to 1; a terminal state's row
    /// neither all zeros nor a distribution; a terminal state out of range or listed twice; a
    /// reward or second moment that is not finite; a second moment below the squared mean
    /// where the transition has positive probability.
    pub fn build(&self) -> Result<TabularMdp> {
        let (n_states, n_actions) = (self.n_states, self.n_actions);
        if n_states == 0 {
            return Err(invalid("n_states", "is 0: an MDP needs at least one state"));
        }
        if n_actions == 0 {
            return Err(invalid(
                "n_actions",
                "is 0: an MDP needs at least one action",
            ));
        }
        let n_pairs = n_states
            .checked_mul(n_actions)
            .ok_or_else(|| invalid("n_states", "× n_actions overflows"))?;
        let n_transitions = n_pairs
            .checked_mul(n_states)
            .ok_or_else(|| invalid("n_states", "× n_actions × n_states overflows"))?;
        if self.horizon == 0 {
            return Err(invalid(
                "horizon",
                "is 0: an episode needs at least one action",
            ));
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return Err(invalid(
                "discount",
                format!("is {}: it must lie in [0, 1]", self.discount),
            ));
        }
        let start = self.checked_start()?;
        let terminal = self.checked_terminal()?;
        let length = |field: &str, got: usize, expected: usize, shape: &str| {
            if got == expected {
                Ok(())
            } else {
                Err(invalid(
                    field,
                    format!("has {got} entries, expected {shape} = {expected}"),
                ))
            }
        };
        let sas = format!("{n_states} × {n_actions} × {n_states}");
        let sa = format!("{n_states} × {n_actions}");
        length("transitions", self.transitions.len(), n_transitions, &sas)?;
        for (name, table) in [
            ("reward_mean", Some(&self.reward_mean)),
            ("reward_second_moment", self.reward_second_moment.as_ref()),
        ] {
            match table {
                Some(RewardTable::PerOutcome(values)) => {
                    length(name, values.len(), n_transitions, &sas)?;
                }
                Some(RewardTable::PerPair(values)) => length(name, values.len(), n_pairs, &sa)?,
                None => {}
            }
        }
        let rows = self.checked_rows(&terminal)?;
        self.check_rewards()?;
        let mut builder = TabularMdp::builder(n_states, n_actions);
        builder
            .horizon(self.horizon)
            .discount(self.discount)
            .start_distribution(start);
        for (state, &is_terminal) in terminal.iter().enumerate() {
            if is_terminal {
                builder.terminal(state);
                continue;
            }
            for action in 0..n_actions {
                let pair = state * n_actions + action;
                let row = &self.transitions[pair * n_states..(pair + 1) * n_states];
                let total = rows[pair];
                let mut outcomes = Vec::new();
                for (next, &p) in row.iter().enumerate() {
                    if p > 0.0 {
                        outcomes.push(self.outcome(state, action, next, p / total)?);
                    }
                }
                builder.outcomes(state, action, outcomes);
            }
        }
        builder.build()
    }

    /// The start distribution, checked and divided by its sum.
    fn checked_start(&self) -> Result<Vec<f64>> {
        let start = &self.start_distribution;
        if start.len() != self.n_states {
            return Err(invalid(
                "start_distribution",
                format!(
                    "has {} entries, expected one per state ({})",
                    start.len(),
                    self.n_states
                ),
            ));
        }
        for (state, &p) in start.iter().enumerate() {
            check_probability(p, || {
                (
                    format!("start_distribution[{state}]"),
                    format!("state {state}"),
                )
            })?;
        }
        let total: f64 = start.iter().sum();
        if (total - 1.0).abs() > DENSE_TOLERANCE {
            return Err(invalid(
                "start_distribution",
                format!("sums to {total}, not 1 (tolerance {DENSE_TOLERANCE:e})"),
            ));
        }
        Ok(start.iter().map(|p| p / total).collect())
    }

    /// Whether each state is terminal, from `terminal_states` checked.
    fn checked_terminal(&self) -> Result<Vec<bool>> {
        let mut terminal = vec![false; self.n_states];
        for (i, &state) in self.terminal_states.iter().enumerate() {
            let field = format!("terminal_states[{i}]");
            if state >= self.n_states {
                return Err(invalid(
                    field,
                    format!(
                        "is state {state}, out of range (the MDP has {} states)",
                        self.n_states
                    ),
                ));
            }
            if terminal[state] {
                return Err(invalid(field, format!("lists state {state} a second time")));
            }
            terminal[state] = true;
        }
        Ok(terminal)
    }

    /// Checks every row of `transitions`; returns each pair's sum.
    fn checked_rows(&self, terminal: &[bool]) -> Result<Vec<f64>> {
        let (n_states, n_actions) = (self.n_states, self.n_actions);
        let mut sums = Vec::with_capacity(n_states * n_actions);
        for (pair, row) in self.transitions.chunks_exact(n_states).enumerate() {
            let (state, action) = (pair / n_actions, pair % n_actions);
            for (next, &p) in row.iter().enumerate() {
                check_probability(p, || {
                    (
                        format!("transitions[{state}][{action}][{next}]"),
                        format!("state {state}, action {action}, next state {next}"),
                    )
                })?;
            }
            let total: f64 = row.iter().sum();
            let field = format!("transitions[{state}][{action}]");
            let is_distribution = (total - 1.0).abs() <= DENSE_TOLERANCE;
            if terminal[state] {
                if total != 0.0 && !is_distribution {
                    return Err(invalid(
                        field,
                        format!(
                            "(state {state}, action {action}): state {state} is terminal, so its \
                             transitions are not used, but they sum to {total}; give all zeros \
                             or a distribution"
                        ),
                    ));
                }
            } else if !is_distribution {
                return Err(invalid(
                    field,
                    format!(
                        "(state {state}, action {action}): the probabilities sum to {total}, not \
                         1 (tolerance {DENSE_TOLERANCE:e})"
                    ),
                ));
            }
            sums.push(total);
        }
        Ok(sums)
    }

    /// Checks that every reward and second moment is finite.
    fn check_rewards(&self) -> Result<()> {
        let (n_states, n_actions) = (self.n_states, self.n_actions);
        for (name, table) in [
            ("reward_mean", Some(&self.reward_mean)),
            ("reward_second_moment", self.reward_second_moment.as_ref()),
        ] {
            let Some(table) = table else { continue };
            if let Some(i) = table.values().iter().position(|r| !r.is_finite()) {
                let value = table.values()[i];
                let (field, place) = match table {
                    RewardTable::PerOutcome(_) => {
                        let (pair, next) = (i / n_states, i % n_states);
                        let (state, action) = (pair / n_actions, pair % n_actions);
                        (
                            table.field(name, state, action, next),
                            format!("state {state}, action {action}, next state {next}"),
                        )
                    }
                    RewardTable::PerPair(_) => {
                        let (state, action) = (i / n_actions, i % n_actions);
                        (
                            table.field(name, state, action, 0),
                            format!("state {state}, action {action}"),
                        )
                    }
                };
                return Err(invalid(field, format!("({place}) is {value}, not finite")));
            }
        }
        Ok(())
    }

    /// The outcome (s, a, s') with probability `probability`, its variance from the second
    /// moment.
    fn outcome(
        &self,
        state: usize,
        action: usize,
        next: usize,
        probability: f64,
    ) -> Result<Outcome> {
        let (n_states, n_actions) = (self.n_states, self.n_actions);
        let mean = self
            .reward_mean
            .at(state, action, next, n_states, n_actions);
        let outcome = Outcome::new(next, probability, mean);
        let Some(table) = &self.reward_second_moment else {
            return Ok(outcome);
        };
        let second = table.at(state, action, next, n_states, n_actions);
        let square = mean * mean;
        if second < square * (1.0 - DENSE_TOLERANCE) {
            return Err(invalid(
                table.field("reward_second_moment", state, action, next),
                format!(
                    "(state {state}, action {action}, next state {next}) is {second}, below {}² = \
                     {square}: a second moment E[R²] is at least the squared mean",
                    self.reward_mean.field("reward_mean", state, action, next)
                ),
            ));
        }
        let variance = (second - square).max(0.0);
        if !(square + variance).is_finite() {
            return Err(invalid(
                table.field("reward_second_moment", state, action, next),
                format!("(state {state}, action {action}, next state {next}) overflows f64"),
            ));
        }
        Ok(outcome.with_reward_variance(variance))
    }
}

impl TabularMdp {
    /// Reads an MDP from the JSON text of an MDP file (SPEC §8.7): the dense form (with
    /// `transitions`) or the sparse serde form of [`TabularMdp`] (with `outcomes`), each with
    /// an optional `"kind": "tabular-mdp"`.
    ///
    /// ```
    /// use ope_envs::TabularMdp;
    ///
    /// let mdp = TabularMdp::from_json(
    ///     r#"{"horizon": 3, "start_distribution": [1, 0], "terminal_states": [1],
    ///         "transitions": [[[1, 0], [0.5, 0.5]], [[0, 0], [0, 0]]],
    ///         "reward_mean": [[0, 1], [0, 0]]}"#,
    /// )?;
    /// assert_eq!((mdp.n_states(), mdp.n_actions(), mdp.horizon()), (2, 2, 3));
    /// // Per-pair rewards: action 1 pays 1 on either outcome.
    /// assert_eq!(mdp.outcomes(0, 1)[1].reward, 1.0);
    /// # Ok::<(), ope_envs::Error>(())
    /// ```
    ///
    /// # Errors
    /// [`Error::InvalidMdp`] for text that is not a JSON object, a `kind` other than
    /// `"tabular-mdp"`, both or neither of `transitions` and `outcomes`, or a sparse form the
    /// builder refuses; [`Error::InvalidMdpField`] for a dense form that is not valid (see
    /// [`DenseMdp::build`]), including unknown fields and arrays of the wrong shape.
    pub fn from_json(text: &str) -> Result<Self> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let value: Value = serde_json::from_str(text).map_err(|e| Error::InvalidMdp {
            reason: if e.to_string().starts_with("number out of range") {
                format!(
                    "a number at line {}, column {} is not finite (too large for a 64-bit float)",
                    e.line(),
                    e.column()
                )
            } else {
                format!("not valid JSON ({e})")
            },
        })?;
        let Value::Object(mut object) = value else {
            return Err(Error::InvalidMdp {
                reason: "an MDP file is a JSON object".to_string(),
            });
        };
        match object.get("kind") {
            None => {}
            Some(Value::String(kind)) if kind == TABULAR_MDP_KIND => {}
            Some(kind) => {
                return Err(Error::InvalidMdp {
                    reason: format!(
                        "kind is {kind}, not \"{TABULAR_MDP_KIND}\": this is not an MDP file (a \
                         policy file, perhaps?)"
                    ),
                });
            }
        }
        match (
            object.contains_key("transitions"),
            object.contains_key("outcomes"),
        ) {
            (true, false) => dense_from_json(&object)?.build(),
            (false, true) => {
                object.remove("kind");
                serde_json::from_value(Value::Object(object)).map_err(|e| {
                    let message = e.to_string();
                    let prefix = "invalid tabular MDP: ";
                    Error::InvalidMdp {
                        reason: format!(
                            "sparse form: {}",
                            message.strip_prefix(prefix).unwrap_or(&message)
                        ),
                    }
                })
            }
            (true, true) => Err(Error::InvalidMdp {
                reason: "give transitions (the dense form) or outcomes (the sparse form), not both"
                    .to_string(),
            }),
            (false, false) => Err(Error::InvalidMdp {
                reason: "no transitions (the dense form) or outcomes (the sparse form) field"
                    .to_string(),
            }),
        }
    }

    /// Reads an MDP file (SPEC §8.7) of at most [`MAX_MDP_FILE_BYTES`]; see
    /// [`TabularMdp::from_json`].
    ///
    /// # Errors
    /// [`Error::ReadMdpFile`] if the file cannot be read, is too large or is not UTF-8 text;
    /// [`Error::MdpFile`] wrapping the error of [`TabularMdp::from_json`].
    pub fn load_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let fail = |reason: String| Error::ReadMdpFile {
            path: path.display().to_string(),
            reason,
        };
        if path.is_dir() {
            return Err(fail("it is a directory".to_string()));
        }
        let file = std::fs::File::open(path).map_err(|e| fail(e.to_string()))?;
        let mut bytes = Vec::new();
        file.take(MAX_MDP_FILE_BYTES + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| fail(e.to_string()))?;
        if bytes.len() as u64 > MAX_MDP_FILE_BYTES {
            return Err(fail(format!(
                "it is larger than {} MiB",
                MAX_MDP_FILE_BYTES / (1024 * 1024)
            )));
        }
        let text = String::from_utf8(bytes).map_err(|_| fail("it is not UTF-8 text".into()))?;
        Self::from_json(&text).map_err(|source| Error::MdpFile {
            path: path.display().to_string(),
            source: Box::new(source),
        })
    }
}

/// The dense form's fields from a JSON object, with every shape checked.
fn dense_from_json(object: &Map<String, Value>) -> Result<DenseMdp> {
    if let Some(key) = object
        .keys()
        .find(|k| !DENSE_MDP_FIELDS.contains(&k.as_str()))
    {
        return Err(invalid(
            key.as_str(),
            format!(
                "is not a field of the dense form; expected {}",
                DENSE_MDP_FIELDS.join(", ")
            ),
        ));
    }
    let required = |name: &str| {
        object
            .get(name)
            .ok_or_else(|| invalid(name, "is missing (a required field of the dense form)"))
    };
    let transitions = required("transitions")?;
    let rows = transitions.as_array().ok_or_else(|| {
        invalid(
            "transitions",
            format!(
                "is {}, not an array of S × A × S probabilities",
                brief(transitions)
            ),
        )
    })?;
    let n_states = match object.get("n_states") {
        Some(value) => count(value, "n_states")?,
        None => rows.len(),
    };
    let n_actions = match object.get("n_actions") {
        Some(value) => count(value, "n_actions")?,
        None => rows.first().and_then(Value::as_array).map_or(0, Vec::len),
    };
    if n_states == 0 {
        return Err(invalid(
            "transitions",
            "is empty: an MDP needs at least one state",
        ));
    }
    if n_actions == 0 {
        return Err(invalid(
            "transitions[0]",
            "has no actions: an MDP needs at least one action",
        ));
    }
    let horizon = count(required("horizon")?, "horizon")?;
    let discount = match object.get("discount") {
        None => 1.0,
        Some(value) => value
            .as_f64()
            .ok_or_else(|| invalid("discount", format!("is {}, not a number", brief(value))))?,
    };
    let start_distribution = numbers(
        required("start_distribution")?,
        "start_distribution",
        &[(n_states, "state")],
    )?;
    let terminal_states = match object.get("terminal_states") {
        None => Vec::new(),
        Some(value) => {
            let list = value.as_array().ok_or_else(|| {
                invalid(
                    "terminal_states",
                    format!("is {}, not an array of state indices", brief(value)),
                )
            })?;
            list.iter()
                .enumerate()
                .map(|(i, v)| count(v, &format!("terminal_states[{i}]")))
                .collect::<Result<_>>()?
        }
    };
    let per_outcome = [
        (n_states, "state"),
        (n_actions, "action"),
        (n_states, "next state"),
    ];
    let transitions = numbers(transitions, "transitions", &per_outcome)?;
    let reward_mean = rewards(required("reward_mean")?, "reward_mean", n_states, n_actions)?;
    let reward_second_moment = object
        .get("reward_second_moment")
        .map(|v| rewards(v, "reward_second_moment", n_states, n_actions))
        .transpose()?;
    Ok(DenseMdp {
        n_states,
        n_actions,
        horizon,
        discount,
        start_distribution,
        terminal_states,
        transitions,
        reward_mean,
        reward_second_moment,
    })
}

/// A short description of a JSON value for messages.
fn brief(value: &Value) -> String {
    match value {
        Value::Array(items) => format!("an array of {}", items.len()),
        Value::Object(_) => "an object".to_string(),
        other => other.to_string(),
    }
}

/// A non-negative whole number.
fn count(value: &Value, field: &str) -> Result<usize> {
    value
        .as_u64()
        .and_then(|n| usize::try_from(n).ok())
        .ok_or_else(|| {
            invalid(
                field,
                format!("is {}, not a whole number ≥ 0", brief(value)),
            )
        })
}

/// A per-outcome (`[S][A][S]`) or per-pair (`[S][A]`) table, told apart by whether
/// `value[0][0]` is an array.
fn rewards(value: &Value, field: &str, n_states: usize, n_actions: usize) -> Result<RewardTable> {
    let per_outcome = value
        .get(0)
        .and_then(|row| row.get(0))
        .is_some_and(Value::is_array);
    let pair = [(n_states, "state"), (n_actions, "action")];
    Ok(if per_outcome {
        let shape = [pair[0], pair[1], (n_states, "next state")];
        RewardTable::PerOutcome(numbers(value, field, &shape)?)
    } else {
        RewardTable::PerPair(numbers(value, field, &pair)?)
    })
}

/// The numbers of a nested JSON array of `shape` (each dimension's length and what it counts),
/// flattened row-major.
fn numbers(value: &Value, field: &str, shape: &[(usize, &str)]) -> Result<Vec<f64>> {
    let size = shape.iter().map(|(n, _)| n).product();
    let mut out = Vec::with_capacity(size);
    collect_numbers(value, field, shape, &mut String::new(), &mut out)?;
    Ok(out)
}

fn collect_numbers(
    value: &Value,
    field: &str,
    shape: &[(usize, &str)],
    path: &mut String,
    out: &mut Vec<f64>,
) -> Result<()> {
    let Some(&(length, what)) = shape.first() else {
        return match value.as_f64() {
            Some(x) => {
                out.push(x);
                Ok(())
            }
            None => Err(invalid(
                format!("{field}{path}"),
                format!("is {}, not a number", brief(value)),
            )),
        };
    };
    let Some(items) = value.as_array() else {
        return Err(invalid(
            format!("{field}{path}"),
            format!(
                "is {}, not an array of {length} entries (one per {what})",
                brief(value)
            ),
        ));
    };
    if items.len() != length {
        return Err(invalid(
            format!("{field}{path}"),
            format!(
                "has {} entries, expected {length} (one per {what})",
                items.len()
            ),
        ));
    }
    for (i, item) in items.iter().enumerate() {
        let before = path.len();
        path.push_str(&format!("[{i}]"));
        collect_numbers(item, field, &shape[1..], path, out)?;
        path.truncate(before);
    }
    Ok(())
}
