//! Small policies for tests, examples and benches (the `testing` feature), so that the crates
//! above `ope-core` need not write them again, in the manner of argmin's `test_utils`: a
//! crate's tests enable it with
//!
//! ```toml
//! [dev-dependencies]
//! ope-core = { workspace = true, features = ["testing"] }
//! ```
//!
//! None of them is differentiable: behavior-policy search needs a real policy class such as
//! `ope_policies::SoftmaxTable`.

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

use crate::{Error, Policy, Result};

/// π(a | s) = 1 / `n_actions` in every state, over actions 0..`n_actions`; an action outside
/// that range has probability 0.
///
/// ```
/// use ope_core::{Policy, testing::UniformPolicy};
/// let uniform = UniformPolicy { n_actions: 4 };
/// assert_eq!(uniform.log_prob(&7, &2, &mut ()), -(4f64.ln()));
/// assert_eq!(uniform.log_prob(&7, &4, &mut ()), f64::NEG_INFINITY);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UniformPolicy {
    /// The number of actions.
    pub n_actions: usize,
}

impl Policy<usize, usize> for UniformPolicy {
    type Workspace = ();

    fn workspace(&self) {}

    fn action_space(&self) -> Option<crate::space::Space> {
        Some(crate::space::Space::Discrete(self.n_actions))
    }

    fn log_prob(&self, _state: &usize, action: &usize, _workspace: &mut ()) -> f64 {
        if *action < self.n_actions {
            -(self.n_actions as f64).ln()
        } else {
            f64::NEG_INFINITY
        }
    }

    /// One draw of `rng.random_range(0..n_actions)`.
    fn sample<R: Rng + ?Sized>(&self, _state: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        let action = rng.random_range(0..self.n_actions);
        (action, -(self.n_actions as f64).ln())
    }
}

/// π(a | s) = `probabilities[s·A + a]`: any tabular policy, given by its row-major S×A table.
///
/// ```
/// use ope_core::{Policy, testing::TablePolicy};
/// let policy = TablePolicy::new(2, vec![1.0, 0.0, 0.25, 0.75])?;
/// assert_eq!(policy.log_prob(&1, &1, &mut ()), 0.75f64.ln());
/// assert_eq!(policy.log_prob(&0, &1, &mut ()), f64::NEG_INFINITY);
/// # Ok::<(), ope_core::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct TablePolicy {
    n_actions: usize,
    probabilities: Vec<f64>,
}

impl TablePolicy {
    /// The policy of a row-major S×A probability table.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] for no actions, a table whose length is not a multiple of
    /// `n_actions`, a negative or non-finite probability, or a row that does not sum to 1
    /// within 1e-9.
    pub fn new(n_actions: usize, probabilities: Vec<f64>) -> Result<Self> {
        let invalid = |reason: String| Error::InvalidParameter {
            name: "probabilities",
            reason,
        };
        if n_actions == 0 || probabilities.len() % n_actions != 0 {
            return Err(invalid(format!(
                "need a row of {n_actions} probabilities per state, got {} values",
                probabilities.len()
            )));
        }
        for (state, row) in probabilities.chunks_exact(n_actions).enumerate() {
            if let Some(p) = row.iter().find(|p| !(p.is_finite() && **p >= 0.0)) {
                return Err(invalid(format!("state {state} has the probability {p}")));
            }
            let total: f64 = row.iter().sum();
            if (total - 1.0).abs() > 1e-9 {
                return Err(invalid(format!(
                    "the probabilities of state {state} sum to {total}, not 1"
                )));
            }
        }
        Ok(Self {
            n_actions,
            probabilities,
        })
    }

    /// π(a | s) = 1 / `n_actions` in each of `n_states` states.
    pub fn uniform(n_states: usize, n_actions: usize) -> Self {
        Self {
            n_actions,
            probabilities: vec![1.0 / n_actions as f64; n_states * n_actions],
        }
    }

    /// π(a | s) = exp(θ[s, a]) / Σ_b exp(θ[s, b]) for row-major S×A `logits` θ (computed with
    /// the largest logit of each row subtracted).
    ///
    /// # Errors
    /// As [`TablePolicy::new`], and for a logit that is not finite.
    pub fn softmax(n_actions: usize, logits: &[f64]) -> Result<Self> {
        if let Some(logit) = logits.iter().find(|t| !t.is_finite()) {
            return Err(Error::InvalidParameter {
                name: "logits",
                reason: format!("every logit must be finite, got {logit}"),
            });
        }
        if n_actions == 0 {
            return Self::new(0, Vec::new());
        }
        let mut probabilities = Vec::with_capacity(logits.len());
        for row in logits.chunks(n_actions) {
            let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let start = probabilities.len();
            probabilities.extend(row.iter().map(|t| (t - max).exp()));
            let total: f64 = probabilities[start..].iter().sum();
            probabilities[start..].iter_mut().for_each(|p| *p /= total);
        }
        Self::new(n_actions, probabilities)
    }

    /// A softmax table whose logits are drawn independently from N(0, `scale`²) with `rng`,
    /// row by row.
    pub fn random_softmax<R: Rng + ?Sized>(
        n_states: usize,
        n_actions: usize,
        scale: f64,
        rng: &mut R,
    ) -> Result<Self> {
        let logits: Vec<f64> = (0..n_states * n_actions)
            .map(|_| scale * rng.sample::<f64, _>(StandardNormal))
            .collect();
        Self::softmax(n_actions, &logits)
    }

    /// The number of actions A.
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// The row-major S×A table.
    pub fn probabilities(&self) -> &[f64] {
        &self.probabilities
    }
}

impl Policy<usize, usize> for TablePolicy {
    type Workspace = ();

    fn workspace(&self) {}

    fn observation_space(&self) -> Option<crate::space::Space> {
        Some(crate::space::Space::Discrete(
            self.probabilities.len() / self.n_actions,
        ))
    }

    fn action_space(&self) -> Option<crate::space::Space> {
        Some(crate::space::Space::Discrete(self.n_actions))
    }

    /// log π(a | s); −∞ for a state or action outside the table.
    fn log_prob(&self, state: &usize, action: &usize, _workspace: &mut ()) -> f64 {
        if *action >= self.n_actions {
            return f64::NEG_INFINITY;
        }
        self.probabilities
            .get(state * self.n_actions + action)
            .map_or(f64::NEG_INFINITY, |p| p.ln())
    }

    /// Inverts the row's cumulative distribution at one uniform draw; rounding that leaves the
    /// draw above the row's total picks the last action of positive probability.
    ///
    /// # Panics
    /// If `state` is outside the table.
    fn sample<R: Rng + ?Sized>(&self, state: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        let row = &self.probabilities[state * self.n_actions..(state + 1) * self.n_actions];
        let u: f64 = rng.random();
        let mut cumulative = 0.0;
        let mut last_positive = 0;
        for (action, &p) in row.iter().enumerate() {
            if p > 0.0 {
                last_positive = action;
            }
            cumulative += p;
            if u < cumulative {
                return (action, p.ln());
            }
        }
        (last_positive, row[last_positive].ln())
    }
}

/// a ~ N(`mean`, `std`²) for a one-dimensional action, whatever the observation.
///
/// ```
/// use ope_core::{Policy, testing::GaussianPolicy};
/// let policy = GaussianPolicy { mean: 0.0, std: 1.0 };
/// let density_at_mean = -0.5 * (2.0 * std::f64::consts::PI).ln();
/// assert_eq!(policy.log_prob(&(), &[0.0], &mut ()), density_at_mean);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussianPolicy {
    /// The mean action.
    pub mean: f64,
    /// The standard deviation of the action (positive).
    pub std: f64,
}

impl<O> Policy<O, [f64; 1]> for GaussianPolicy {
    type Workspace = ();

    fn workspace(&self) {}

    fn action_space(&self) -> Option<crate::space::Space> {
        Some(crate::space::Space::Continuous(1))
    }

    fn log_prob(&self, _observation: &O, action: &[f64; 1], _workspace: &mut ()) -> f64 {
        let z = (action[0] - self.mean) / self.std;
        -0.5 * z * z - self.std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }

    /// `mean + std · z` with z one draw of `StandardNormal`.
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &O,
        rng: &mut R,
        ws: &mut (),
    ) -> ([f64; 1], f64) {
        let action = [self.mean + self.std * rng.sample::<f64, _>(StandardNormal)];
        (action, self.log_prob(observation, &action, ws))
    }
}
