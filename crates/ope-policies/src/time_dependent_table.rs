//! A softmax table per time step: the class of the variance-optimal behavior policies of
//! finite-horizon tabular problems, μ_t(a|s) (`bps::design`).

use std::path::Path;

use ope_core::space::Space;
use ope_core::{DifferentiablePolicy, Policy, Timed};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::{Error, Result, SoftmaxTable};

/// The `kind` tag of a time-dependent table in files.
pub const TIME_DEPENDENT_TABLE_KIND: &str = "time-dependent-table";

/// The logit a probability of exactly 0 is stored as by
/// [`TimeDependentTable::from_probabilities`]: finite (parameters must be), and so far below
/// every other logit of its row (each at least ln(p_max) ≥ −ln A) that its softmax is exactly 0
/// in f64 for any A below e⁵⁰.
pub const ZERO_PROBABILITY_LOGIT: f64 = -800.0;

/// A policy over (time step, state) pairs with one softmax table per step for the first
/// `n_steps` steps: μ_t(a|s) = softmax(θ_{t,s}/τ)_a for t < n_steps, and the last table,
/// μ_{n_steps−1}, at every later step. With `n_steps = 1` it is a stationary softmax table
/// ([`TimeDependentTable::stationary`]).
///
/// It acts in a [`ope_core::TimeIndexed`] environment, whose observations are
/// [`Timed`]`<usize>`: the state index with the number of actions taken before it.
///
/// **Parameter layout.** θ is one flat vector of n_steps·S·A logits, step-major then row-major:
/// θ\[(t·S + s)·A + a\]. Gradients use the same layout.
///
/// **Out-of-range indices** behave as in [`SoftmaxTable`]: `log_prob` is `-inf` for a state or
/// action out of range, and the methods that must produce an action or a gradient panic naming
/// the index.
///
/// ```
/// use ope_core::{Policy, Timed};
/// use ope_policies::TimeDependentTable;
///
/// // One state, two actions: action 1 with probability 0.25 at t = 0, then 0.75 from t = 1 on.
/// let table = TimeDependentTable::from_probabilities(2, 1, 2, &[0.75, 0.25, 0.25, 0.75])?;
/// assert!((table.probabilities(0, 0)[1] - 0.25).abs() < 1e-15);
/// assert!((table.probabilities(7, 0)[1] - 0.75).abs() < 1e-15); // the last step's table
/// let log_p = table.log_prob(&Timed::new(5, 0), &1, &mut table.workspace());
/// assert!((log_p - 0.75f64.ln()).abs() < 1e-15);
/// # Ok::<(), ope_policies::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TimeDependentTableFile", into = "TimeDependentTableFile")]
pub struct TimeDependentTable {
    n_steps: usize,
    n_states: usize,
    /// One row per (t, s), row t·S + s.
    rows: SoftmaxTable,
}

/// The file format of a [`TimeDependentTable`] (SPEC §8), also its serde form:
/// `{"kind": "time-dependent-table", "n_steps": L, "n_states": S, "n_actions": A,
/// "temperature": τ, "theta": [[[...], ...], ...]}` with `n_steps` layers of S rows of A logits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeDependentTableFile {
    /// Always `"time-dependent-table"`.
    pub kind: String,
    /// The number of tables; step t uses table min(t, n_steps − 1).
    pub n_steps: usize,
    /// S, the number of states.
    pub n_states: usize,
    /// A, the number of actions.
    pub n_actions: usize,
    /// τ > 0.
    pub temperature: f64,
    /// θ: one layer per step, one row of A logits per state.
    pub theta: Vec<Vec<Vec<f64>>>,
}

fn invalid(reason: String) -> Error {
    Error::InvalidPolicy {
        policy: TIME_DEPENDENT_TABLE_KIND,
        reason,
    }
}

impl TryFrom<TimeDependentTableFile> for TimeDependentTable {
    type Error = Error;

    fn try_from(file: TimeDependentTableFile) -> Result<Self> {
        if file.kind != TIME_DEPENDENT_TABLE_KIND {
            return Err(Error::WrongKind {
                expected: TIME_DEPENDENT_TABLE_KIND,
                found: file.kind,
            });
        }
        if file.theta.len() != file.n_steps {
            return Err(invalid(format!(
                "n_steps is {} but theta has {} layers",
                file.n_steps,
                file.theta.len()
            )));
        }
        let mut theta = Vec::new();
        for (t, layer) in file.theta.iter().enumerate() {
            if layer.len() != file.n_states {
                return Err(invalid(format!(
                    "n_states is {} but layer {t} of theta has {} rows",
                    file.n_states,
                    layer.len()
                )));
            }
            for (s, row) in layer.iter().enumerate() {
                if row.len() != file.n_actions {
                    return Err(invalid(format!(
                        "n_actions is {} but row {s} of layer {t} of theta has {} entries",
                        file.n_actions,
                        row.len()
                    )));
                }
                theta.extend_from_slice(row);
            }
        }
        Self::new(
            file.n_steps,
            file.n_states,
            file.n_actions,
            file.temperature,
            theta,
        )
    }
}

impl From<TimeDependentTable> for TimeDependentTableFile {
    fn from(table: TimeDependentTable) -> Self {
        table.to_file()
    }
}

impl TimeDependentTable {
    /// A table of `n_steps` layers of `n_states` × `n_actions` logits `theta` (layout above) at
    /// temperature τ.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] if a size is zero, the length is not n_steps·S·A, a logit is
    /// not finite or τ is not finite and positive; the message names the step, state and action.
    pub fn new(
        n_steps: usize,
        n_states: usize,
        n_actions: usize,
        temperature: f64,
        theta: Vec<f64>,
    ) -> Result<Self> {
        if n_steps == 0 {
            return Err(invalid("needs at least one step's table, got 0".into()));
        }
        if n_states == 0 || n_actions == 0 {
            return Err(invalid(format!(
                "needs at least one state and one action, got {n_states} states and \
                 {n_actions} actions"
            )));
        }
        let n_rows = n_steps
            .checked_mul(n_states)
            .filter(|rows| rows.checked_mul(n_actions).is_some())
            .ok_or_else(|| {
                invalid(format!(
                    "{n_steps} × {n_states} × {n_actions} entries overflow usize"
                ))
            })?;
        if theta.len() != n_rows * n_actions {
            return Err(invalid(format!(
                "theta has {} entries, expected {n_steps} × {n_states} × {n_actions} = {}",
                theta.len(),
                n_rows * n_actions
            )));
        }
        if let Some(i) = theta.iter().position(|t| !t.is_finite()) {
            let row = i / n_actions;
            return Err(invalid(format!(
                "theta[step {}][state {}][action {}] is not finite ({})",
                row / n_states,
                row % n_states,
                i % n_actions,
                theta[i]
            )));
        }
        let rows =
            SoftmaxTable::new(n_rows, n_actions, temperature, theta).map_err(|e| match e {
                Error::InvalidPolicy { reason, .. } => invalid(reason),
                other => other,
            })?;
        Ok(Self {
            n_steps,
            n_states,
            rows,
        })
    }

    /// The stationary policy `table` as a one-step table: the same probabilities at every step.
    pub fn stationary(table: &SoftmaxTable) -> Self {
        Self {
            n_steps: 1,
            n_states: table.n_states(),
            rows: table.clone(),
        }
    }

    /// `table` at each of `n_steps` steps (≥ 1): the stationary policy, with one parameter per
    /// step, state and action, so that it can move step by step.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] for `n_steps = 0` or a size that overflows.
    pub fn repeated(table: &SoftmaxTable, n_steps: usize) -> Result<Self> {
        let theta = table.theta().repeat(n_steps);
        Self::new(
            n_steps,
            table.n_states(),
            table.n_actions(),
            table.temperature(),
            theta,
        )
    }

    /// The table whose step-t probabilities are `probabilities[(t·S + s)·A + a]`, each row a
    /// distribution (entries in \[0, 1\] summing to 1 within 1e-9), stored as the logits ln p at
    /// τ = 1 (a 0 as [`ZERO_PROBABILITY_LOGIT`]), so the table's probabilities are the given ones
    /// to rounding.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] for a wrong length or a row that is not a distribution, naming the
    /// step, state and action.
    pub fn from_probabilities(
        n_steps: usize,
        n_states: usize,
        n_actions: usize,
        probabilities: &[f64],
    ) -> Result<Self> {
        let expected = n_steps
            .checked_mul(n_states)
            .and_then(|n| n.checked_mul(n_actions));
        if expected != Some(probabilities.len()) || n_actions == 0 {
            return Err(invalid(format!(
                "{} probabilities given, expected {n_steps} × {n_states} × {n_actions}",
                probabilities.len()
            )));
        }
        for (row, entries) in probabilities.chunks_exact(n_actions).enumerate() {
            let (t, s) = (row / n_states, row % n_states);
            if let Some(a) = entries
                .iter()
                .position(|p| !(p.is_finite() && (0.0..=1.0).contains(p)))
            {
                return Err(invalid(format!(
                    "the probability of step {t}, state {s}, action {a} is {}, outside [0, 1]",
                    entries[a]
                )));
            }
            let total: f64 = entries.iter().sum();
            if (total - 1.0).abs() > 1e-9 {
                return Err(invalid(format!(
                    "the probabilities of step {t}, state {s} sum to {total}, not 1"
                )));
            }
        }
        let theta = probabilities
            .iter()
            .map(|&p| {
                if p > 0.0 {
                    libm::log(p)
                } else {
                    ZERO_PROBABILITY_LOGIT
                }
            })
            .collect();
        Self::new(n_steps, n_states, n_actions, 1.0, theta)
    }

    /// The number of step tables.
    pub fn n_steps(&self) -> usize {
        self.n_steps
    }

    /// S, the number of states.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// A, the number of actions.
    pub fn n_actions(&self) -> usize {
        self.rows.n_actions()
    }

    /// τ, the temperature.
    pub fn temperature(&self) -> f64 {
        self.rows.temperature()
    }

    /// The table used at step `step`: min(step, n_steps − 1).
    pub fn layer(&self, step: usize) -> usize {
        step.min(self.n_steps - 1)
    }

    /// The row of (step, state) in the flat layout; `None` for a state out of range.
    #[inline]
    fn row(&self, step: usize, state: usize) -> Option<usize> {
        (state < self.n_states).then(|| self.layer(step) * self.n_states + state)
    }

    #[inline]
    fn row_or_panic(&self, observation: &Timed<usize>) -> usize {
        self.row(observation.step, observation.observation)
            .unwrap_or_else(|| {
                panic!(
                    "state {} is out of range for a time-dependent table of {} states",
                    observation.observation, self.n_states
                )
            })
    }

    /// μ_t(·|s), the A probabilities at step `step` in state `state`.
    ///
    /// # Panics
    /// If `state >= n_states`.
    pub fn probabilities(&self, step: usize, state: usize) -> &[f64] {
        self.rows
            .probabilities(self.row_or_panic(&Timed::new(step, state)))
    }

    /// Every step's S×A probabilities, step-major and row-major (μ_t(a|s) at (t·S + s)·A + a):
    /// what the exact oracle (`bps::exact`) takes.
    pub fn probability_layers(&self) -> &[f64] {
        self.rows.probability_matrix()
    }

    /// The SPEC §8 file form of this table.
    pub fn to_file(&self) -> TimeDependentTableFile {
        let n_actions = self.n_actions();
        TimeDependentTableFile {
            kind: TIME_DEPENDENT_TABLE_KIND.to_owned(),
            n_steps: self.n_steps,
            n_states: self.n_states,
            n_actions,
            temperature: self.temperature(),
            theta: self
                .rows
                .theta()
                .chunks_exact(self.n_states * n_actions)
                .map(|layer| layer.chunks_exact(n_actions).map(<[f64]>::to_vec).collect())
                .collect(),
        }
    }

    /// The table as JSON in the SPEC §8 format; reading it back gives the same bits.
    ///
    /// ```
    /// use ope_policies::TimeDependentTable;
    /// let table = TimeDependentTable::from_probabilities(2, 1, 2, &[0.5, 0.5, 0.1, 0.9])?;
    /// assert_eq!(TimeDependentTable::from_json(&table.to_json())?, table);
    /// # Ok::<(), ope_policies::Error>(())
    /// ```
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(&self.to_file()).expect("a table serialises to JSON")
    }

    /// Reads a table from JSON, validating it.
    ///
    /// # Errors
    /// [`Error::Json`] for malformed JSON or missing or unknown fields, [`Error::WrongKind`] for
    /// another `kind`, [`Error::InvalidPolicy`] for shapes that do not match or bad values.
    pub fn from_json(json: &str) -> Result<Self> {
        let file: TimeDependentTableFile = serde_json::from_str(json)?;
        Self::try_from(file)
    }

    /// Writes [`TimeDependentTable::to_json`] to `path`.
    ///
    /// # Errors
    /// [`Error::Io`] if the file cannot be written.
    pub fn save_json(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut json = self.to_json();
        json.push('\n');
        std::fs::write(path, json).map_err(|source| Error::Io {
            action: "write",
            path: path.to_owned(),
            source,
        })
    }

    /// Maps observations to rows of the flat table, into `rows`.
    fn rows_of(&self, observations: &[Timed<usize>], rows: &mut Vec<usize>) {
        rows.clear();
        rows.extend(observations.iter().map(|o| self.row_or_panic(o)));
    }
}

impl Policy<Timed<usize>, usize> for TimeDependentTable {
    /// Row indices of a batch, reused across calls.
    type Workspace = Vec<usize>;

    fn workspace(&self) -> Self::Workspace {
        Vec::new()
    }

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_states))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_actions()))
    }

    /// log μ_t(a|s); `-inf` for a state or action out of range.
    #[inline]
    fn log_prob(&self, observation: &Timed<usize>, action: &usize, _: &mut Vec<usize>) -> f64 {
        match self.row(observation.step, observation.observation) {
            Some(row) => self.rows.log_prob(&row, action, &mut ()),
            None => f64::NEG_INFINITY,
        }
    }

    /// As [`SoftmaxTable`]'s sampler on the row of (t, s): one uniform draw.
    ///
    /// # Panics
    /// If the state is out of range.
    #[inline]
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &Timed<usize>,
        rng: &mut R,
        _: &mut Vec<usize>,
    ) -> (usize, f64) {
        self.rows
            .sample(&self.row_or_panic(observation), rng, &mut ())
    }

    /// KL(μ_t(·|s) ‖ μ'_t(·|s)) at the observation's step and state, each table at its own
    /// layer for that step.
    ///
    /// # Panics
    /// If the tables differ in states or actions, or the state is out of range.
    fn kl_divergence(
        &self,
        other: &Self,
        observation: &Timed<usize>,
        _: &mut Vec<usize>,
    ) -> Option<f64> {
        assert!(
            self.n_states == other.n_states && self.n_actions() == other.n_actions(),
            "KL between time-dependent tables of different shapes"
        );
        let (mine, theirs) = (
            self.row_or_panic(observation),
            other.row_or_panic(observation),
        );
        let (p, log_p, log_q) = (
            self.rows.probabilities(mine),
            self.rows.log_probabilities(mine),
            other.rows.log_probabilities(theirs),
        );
        let kl: f64 = p
            .iter()
            .zip(log_p)
            .zip(log_q)
            .filter(|((p, _), _)| **p > 0.0)
            .map(|((p, lp), lq)| p * (lp - lq))
            .sum();
        Some(kl.max(0.0))
    }

    /// Over every step (up to the larger of the two step counts), state and action; `None`
    /// when the tables differ in states or actions.
    fn max_log_ratio(&self, other: &Self) -> Option<f64> {
        if self.n_states != other.n_states || self.n_actions() != other.n_actions() {
            return None;
        }
        let mut max = f64::NEG_INFINITY;
        for step in 0..self.n_steps.max(other.n_steps) {
            for state in 0..self.n_states {
                let mine = self.rows.log_probabilities(self.row(step, state)?);
                let theirs = other.rows.log_probabilities(other.row(step, state)?);
                for (&lp, &lq) in mine.iter().zip(theirs) {
                    if lp > f64::NEG_INFINITY {
                        let log_ratio = lp - lq;
                        if log_ratio.is_nan() {
                            return Some(f64::INFINITY);
                        }
                        max = max.max(log_ratio);
                    }
                }
            }
        }
        Some(max)
    }

    fn same_distribution(&self, other: &Self) -> bool {
        self.n_steps == other.n_steps
            && self.n_states == other.n_states
            && self.rows.same_distribution(&other.rows)
    }
}

impl DifferentiablePolicy<Timed<usize>, usize> for TimeDependentTable {
    fn parameters(&self) -> &[f64] {
        self.rows.parameters()
    }

    fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        self.rows.set_parameters(parameters)
    }

    fn n_parameters(&self) -> usize {
        self.rows.n_parameters()
    }

    /// The softmax score of row (t, s): grad\[(t·S+s)·A + b\] += weight·(1{b = a} − μ_t(b|s))/τ.
    ///
    /// # Panics
    /// If the state or action is out of range or `grad` has the wrong length.
    fn add_grad_log_prob(
        &self,
        observation: &Timed<usize>,
        action: &usize,
        weight: f64,
        grad: &mut [f64],
        _: &mut Vec<usize>,
    ) {
        self.rows.add_grad_log_prob(
            &self.row_or_panic(observation),
            action,
            weight,
            grad,
            &mut (),
        );
    }

    fn add_weighted_grad_log_probs(
        &self,
        observations: &[Timed<usize>],
        actions: &[usize],
        weights: &[f64],
        grad: &mut [f64],
        rows: &mut Vec<usize>,
    ) {
        self.rows_of(observations, rows);
        self.rows
            .add_weighted_grad_log_probs(rows, actions, weights, grad, &mut ());
    }

    /// The softmax table's Fisher product over the rows (t, s) of the observations.
    fn fisher_vector_product(
        &self,
        observations: &[Timed<usize>],
        vector: &[f64],
        out: &mut [f64],
        rows: &mut Vec<usize>,
    ) -> Option<()> {
        self.rows_of(observations, rows);
        self.rows.fisher_vector_product(rows, vector, out, &mut ())
    }
}
