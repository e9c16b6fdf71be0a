//! Test-local policies (ope-models must not use ope-policies here): a policy given by its S×A
//! probability table, with the uniform policy and a softmax of fixed preferences as tables.

#![allow(dead_code)]

use ope_core::{Environment, Policy, Trajectory, rollout, seeding::rng_for};
use rand::{Rng, RngExt};

/// π(a | s) = `probabilities[s·A + a]`.
#[derive(Debug, Clone)]
pub(crate) struct TablePolicy {
    pub(crate) n_actions: usize,
    pub(crate) probabilities: Vec<f64>,
}

impl TablePolicy {
    /// π(a | s) = 1 / A.
    pub(crate) fn uniform(n_states: usize, n_actions: usize) -> Self {
        Self {
            n_actions,
            probabilities: vec![1.0 / n_actions as f64; n_states * n_actions],
        }
    }

    /// π(a | s) ∝ exp(preferences[a]) in every state.
    pub(crate) fn softmax(n_states: usize, preferences: &[f64]) -> Self {
        let total: f64 = preferences.iter().map(|p| p.exp()).sum();
        let row: Vec<f64> = preferences.iter().map(|p| p.exp() / total).collect();
        Self {
            n_actions: preferences.len(),
            probabilities: row.repeat(n_states),
        }
    }
}

impl Policy<usize, usize> for TablePolicy {
    type Workspace = ();
    fn workspace(&self) {}
    fn log_prob(&self, state: &usize, action: &usize, _ws: &mut ()) -> f64 {
        self.probabilities[state * self.n_actions + action].ln()
    }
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

/// Trajectories `first..first + n` of `policy` in `environment`, trajectory i seeded by
/// `rng_for(seed, &[i])`.
pub(crate) fn trajectories<E>(
    environment: &E,
    policy: &TablePolicy,
    seed: u64,
    first: u64,
    n: u64,
) -> Vec<Trajectory<usize, usize>>
where
    E: Environment<Observation = usize, Action = usize>,
{
    (first..first + n)
        .map(|i| rollout(environment, policy, &mut rng_for(seed, &[i]), &mut ()).unwrap())
        .collect()
}
