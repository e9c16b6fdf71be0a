//! Exact finite-horizon policy evaluation on a [`TabularMdp`] by backward induction: the one
//! place in the workspace where v_t, q_t and ρ(π) of a tabular policy are computed.
//!
//! With k = steps left (k = L − t at time t):
//!
//! - v_0(s) = q_0(s, a) = 0, and v_k(s) = q_k(s, a) = 0 for a terminal s;
//! - q_k(s, a) = Σ_{s'} P(s' | s, a) (r(s, a, s') + γ v_{k−1}(s'));
//! - v_k(s) = Σ_a π(a | s) q_k(s, a);
//! - ρ(π) = Σ_s start(s) v_L(s).

use ope_core::{Policy, ValueModel};

use crate::TabularMdp;
use crate::error::{Error, Result};

/// How far a row of a tabular policy may sum away from 1.
pub const POLICY_TOLERANCE: f64 = 1e-9;

/// The time-indexed values of one policy in one [`TabularMdp`], from
/// [`TabularMdp::evaluate_policy`] or [`TabularMdp::evaluate_table`].
///
/// Indexed by steps left k = 0..=L, so that [`ValueModel`] (which DR queries with
/// `steps_left = L − t`) reads them directly.
#[derive(Debug, Clone, PartialEq)]
pub struct FiniteHorizonValues {
    n_states: usize,
    n_actions: usize,
    horizon: usize,
    /// v_k(s) at `k * n_states + s`.
    state_values: Vec<f64>,
    /// q_k(s, a) at `(k * n_states + s) * n_actions + a`.
    action_values: Vec<f64>,
    value: f64,
}

impl FiniteHorizonValues {
    /// Values given as tables, for a model that does not come from dynamic programming here
    /// (DR's v̂, q̂ of any fixed model): `state_values[k·S + s]` = v_k(s) and
    /// `action_values[(k·S + s)·A + a]` = q_k(s, a) for k = 0..=`horizon` steps left, and the
    /// value ρ the model gives the start distribution.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] for lengths that do not match or values that are not finite.
    pub fn from_tables(
        n_states: usize,
        n_actions: usize,
        horizon: usize,
        state_values: Vec<f64>,
        action_values: Vec<f64>,
        value: f64,
    ) -> Result<Self> {
        let invalid = |reason: String| {
            Err(Error::InvalidParameter {
                context: "finite-horizon values",
                name: "values",
                reason,
            })
        };
        let layers = horizon.checked_add(1).and_then(|l| l.checked_mul(n_states));
        if layers != Some(state_values.len()) {
            return invalid(format!(
                "{} state values given, expected (horizon + 1) × states = {} × {n_states}",
                state_values.len(),
                horizon.saturating_add(1)
            ));
        }
        if layers.and_then(|l| l.checked_mul(n_actions)) != Some(action_values.len()) {
            return invalid(format!(
                "{} action values given, expected (horizon + 1) × states × actions = {} × \
                 {n_states} × {n_actions}",
                action_values.len(),
                horizon.saturating_add(1)
            ));
        }
        if let Some(i) = state_values.iter().position(|v| !v.is_finite()) {
            return invalid(format!(
                "v with {} steps left of state {} is not finite",
                i / n_states,
                i % n_states
            ));
        }
        if let Some(i) = action_values.iter().position(|v| !v.is_finite()) {
            let row = i / n_actions;
            return invalid(format!(
                "q with {} steps left of state {}, action {} is not finite",
                row / n_states,
                row % n_states,
                i % n_actions
            ));
        }
        if !value.is_finite() {
            return invalid(format!("the value {value} is not finite"));
        }
        Ok(Self {
            n_states,
            n_actions,
            horizon,
            state_values,
            action_values,
            value,
        })
    }

    /// ρ(π) = Σ_s start(s) v_L(s), the policy's exact expected return.
    pub fn value(&self) -> f64 {
        self.value
    }

    /// L, the largest number of steps left.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// The number of states S.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// The number of actions A.
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// v_k(s) for every state s, with k = `steps_left`.
    ///
    /// # Panics
    /// If `steps_left > horizon()`.
    pub fn state_values(&self, steps_left: usize) -> &[f64] {
        self.check_steps_left(steps_left);
        &self.state_values[steps_left * self.n_states..(steps_left + 1) * self.n_states]
    }

    /// q_k(s, a) for every pair, row-major (s·A + a), with k = `steps_left`.
    ///
    /// # Panics
    /// If `steps_left > horizon()`.
    pub fn action_values(&self, steps_left: usize) -> &[f64] {
        self.check_steps_left(steps_left);
        let width = self.n_states * self.n_actions;
        &self.action_values[steps_left * width..(steps_left + 1) * width]
    }

    fn check_steps_left(&self, steps_left: usize) {
        assert!(
            steps_left <= self.horizon,
            "steps_left {steps_left} exceeds the horizon {} of these values",
            self.horizon
        );
    }
}

impl ValueModel<usize, usize> for FiniteHorizonValues {
    /// v_k(s) with k = `steps_left`.
    ///
    /// # Panics
    /// If the state or `steps_left` is out of range.
    fn state_value(&self, state: &usize, steps_left: usize) -> f64 {
        assert!(
            *state < self.n_states,
            "state {state} out of range ({} states)",
            self.n_states
        );
        self.state_values(steps_left)[*state]
    }

    /// q_k(s, a) with k = `steps_left`.
    ///
    /// # Panics
    /// If the state, the action or `steps_left` is out of range.
    fn action_value(&self, state: &usize, action: &usize, steps_left: usize) -> f64 {
        assert!(
            *state < self.n_states && *action < self.n_actions,
            "state {state} or action {action} out of range ({} states, {} actions)",
            self.n_states,
            self.n_actions
        );
        self.action_values(steps_left)[*state * self.n_actions + *action]
    }
}

/// The row-major S×A table of π(a | s) = exp(log π(a | s)) for states 0..`n_states` and
/// actions 0..`n_actions`, unchecked: [`TabularMdp::policy_table`] checks it against an MDP.
///
/// ```
/// use ope_core::testing::UniformPolicy;
/// let table = ope_envs::tabulate_policy(&UniformPolicy { n_actions: 2 }, 3, 2);
/// assert_eq!(table, [0.5; 6]);
/// ```
pub fn tabulate_policy<P>(policy: &P, n_states: usize, n_actions: usize) -> Vec<f64>
where
    P: Policy<usize, usize> + ?Sized,
{
    let mut workspace = policy.workspace();
    let mut table = Vec::with_capacity(n_states * n_actions);
    for state in 0..n_states {
        for action in 0..n_actions {
            table.push(policy.log_prob(&state, &action, &mut workspace).exp());
        }
    }
    table
}

impl TabularMdp {
    /// [g_min, g_max], the smallest and the largest return of any episode any policy can
    /// produce: backward induction over the outcomes of positive probability, with the max and
    /// the min over actions in place of the policy's mean, from the start states of positive
    /// probability. Every per-trajectory value of Monte Carlo lies in it, so it is the bound
    /// the bounded interval methods (`ope_core::intervals`) need.
    ///
    /// ```
    /// use ope_envs::Gridworld;
    /// // SPEC §4.2: farm the +1 cell against the top wall and end on the goal at the last
    /// // action: −3 + 1 + 94 − 1 + 10 = 101; alternate in and out of the −10 cell: −1 − 549.
    /// assert_eq!(Gridworld::deterministic().mdp().return_range(), [-550.0, 101.0]);
    /// ```
    pub fn return_range(&self) -> [f64; 2] {
        let (n_states, n_actions, discount) = (self.n_states(), self.n_actions(), self.discount());
        let mut previous = vec![[0.0f64; 2]; n_states];
        let mut current = previous.clone();
        for _ in 1..=self.horizon() {
            for state in 0..n_states {
                if self.is_terminal(state) {
                    current[state] = [0.0, 0.0];
                    continue;
                }
                let mut range = [f64::INFINITY, f64::NEG_INFINITY];
                for action in 0..n_actions {
                    for o in self
                        .outcomes(state, action)
                        .iter()
                        .filter(|o| o.probability > 0.0)
                    {
                        let [lo, hi] = previous[o.next_state];
                        range[0] = range[0].min(o.reward + discount * lo);
                        range[1] = range[1].max(o.reward + discount * hi);
                    }
                }
                current[state] = range;
            }
            std::mem::swap(&mut previous, &mut current);
        }
        self.start_distribution()
            .iter()
            .zip(&previous)
            .filter(|(p, _)| **p > 0.0)
            .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], (_, r)| {
                [lo.min(r[0]), hi.max(r[1])]
            })
    }

    /// The row-major S×A table of π(a | s) = exp(log π(a | s)) of any tabular policy, checked
    /// to be a probability distribution at every state.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] if a probability is negative or not finite (a NaN
    /// log-probability), or a row does not sum to 1 within [`POLICY_TOLERANCE`].
    pub fn policy_table<P>(&self, policy: &P) -> Result<Vec<f64>>
    where
        P: Policy<usize, usize> + ?Sized,
    {
        let table = tabulate_policy(policy, self.n_states(), self.n_actions());
        self.check_policy_table(&table)?;
        Ok(table)
    }

    /// Evaluates any tabular policy exactly: v_k, q_k for k = 0..=L and ρ(π).
    ///
    /// ```
    /// use ope_core::Policy;
    /// use ope_envs::Gridworld;
    /// use rand::Rng;
    ///
    /// /// Always moves east (action 3).
    /// struct East;
    /// impl Policy<usize, usize> for East {
    ///     type Workspace = ();
    ///     fn workspace(&self) {}
    ///     fn log_prob(&self, _s: &usize, a: &usize, _ws: &mut ()) -> f64 {
    ///         if *a == Gridworld::EAST { 0.0 } else { f64::NEG_INFINITY }
    ///     }
    ///     fn sample<R: Rng + ?Sized>(&self, _s: &usize, _rng: &mut R, _ws: &mut ()) -> (usize, f64) {
    ///         (Gridworld::EAST, 0.0)
    ///     }
    /// }
    ///
    /// let gridworld = Gridworld::deterministic();
    /// let values = gridworld.mdp().evaluate_policy(&East)?;
    /// // From (0,0): enter (1,0), (2,0), (3,0) for −1 each, then bump the east wall 97 times.
    /// assert_eq!(values.value(), -100.0);
    /// # Ok::<(), ope_envs::Error>(())
    /// ```
    ///
    /// # Errors
    /// As [`TabularMdp::policy_table`].
    pub fn evaluate_policy<P>(&self, policy: &P) -> Result<FiniteHorizonValues>
    where
        P: Policy<usize, usize> + ?Sized,
    {
        let table = self.policy_table(policy)?;
        Ok(self.backward_induction(&table))
    }

    /// Evaluates the policy given as a row-major S×A table of probabilities π(a | s).
    ///
    /// # Errors
    /// [`ope_core::Error::LengthMismatch`] (wrapped) if the table does not have S·A entries;
    /// [`Error::InvalidPolicy`] if a row is not a probability distribution (see
    /// [`TabularMdp::policy_table`]).
    pub fn evaluate_table(&self, probabilities: &[f64]) -> Result<FiniteHorizonValues> {
        self.check_policy_table(probabilities)?;
        Ok(self.backward_induction(probabilities))
    }

    fn check_policy_table(&self, table: &[f64]) -> Result<()> {
        let expected = self.n_states() * self.n_actions();
        if table.len() != expected {
            return Err(ope_core::Error::LengthMismatch {
                what: "policy probability table (states × actions, row-major)",
                expected,
                found: table.len(),
            }
            .into());
        }
        for (state, row) in table.chunks_exact(self.n_actions()).enumerate() {
            let mut total = 0.0;
            for (action, &probability) in row.iter().enumerate() {
                if !(probability.is_finite() && probability >= 0.0) {
                    return Err(Error::InvalidPolicy {
                        state,
                        reason: format!("the probability of action {action} is {probability}"),
                    });
                }
                total += probability;
            }
            if (total - 1.0).abs() > POLICY_TOLERANCE {
                return Err(Error::InvalidPolicy {
                    state,
                    reason: format!(
                        "the action probabilities sum to {total}, not 1 \
                         (tolerance {POLICY_TOLERANCE:e})"
                    ),
                });
            }
        }
        Ok(())
    }

    /// Backward induction over a checked table.
    fn backward_induction(&self, table: &[f64]) -> FiniteHorizonValues {
        let (n_states, n_actions, horizon) = (self.n_states(), self.n_actions(), self.horizon());
        let discount = self.discount();
        let mut state_values = vec![0.0; (horizon + 1) * n_states];
        let mut action_values = vec![0.0; (horizon + 1) * n_states * n_actions];
        for k in 1..=horizon {
            let (done, current) = state_values.split_at_mut(k * n_states);
            let previous = &done[(k - 1) * n_states..];
            let current = &mut current[..n_states];
            let q_k = &mut action_values[k * n_states * n_actions..(k + 1) * n_states * n_actions];
            for state in 0..n_states {
                if self.is_terminal(state) {
                    continue;
                }
                let mut v = 0.0;
                for action in 0..n_actions {
                    let q: f64 = self
                        .outcomes(state, action)
                        .iter()
                        .map(|o| o.probability * (o.reward + discount * previous[o.next_state]))
                        .sum();
                    q_k[state * n_actions + action] = q;
                    v += table[state * n_actions + action] * q;
                }
                current[state] = v;
            }
        }
        let last = &state_values[horizon * n_states..];
        let value = self
            .start_distribution()
            .iter()
            .zip(last)
            .map(|(p, v)| p * v)
            .sum();
        FiniteHorizonValues {
            n_states,
            n_actions,
            horizon,
            state_values,
            action_values,
            value,
        }
    }
}
