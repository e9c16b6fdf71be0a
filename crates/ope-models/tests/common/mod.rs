//! What the tests share: the table policies of `ope_core::testing` (ope-models' tests do not
//! use ope-policies) and seeded roll-outs.

#![allow(dead_code)]

use ope_core::{Environment, Trajectory, rollout, seeding::rng_for};

/// The shared table policy of `ope_core::testing`, with the constructors these tests use.
pub(crate) use ope_core::testing::TablePolicy;

/// π(a | s) ∝ exp(preferences[a]) in every one of `n_states` states.
pub(crate) fn softmax(n_states: usize, preferences: &[f64]) -> TablePolicy {
    TablePolicy::softmax(preferences.len(), &preferences.repeat(n_states)).unwrap()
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
