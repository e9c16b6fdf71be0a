//! Monte Carlo ground truth: the value of a policy in any domain, from many independent
//! roll-outs in parallel, bit-identical for any number of threads.
//!
//! Roll-out i uses its own generator `rng_for(seed, &[i])`. Roll-outs are grouped in fixed
//! chunks of [`CHUNK_SIZE`] consecutive indices; each chunk is reduced sequentially (Welford's
//! running mean and sum of squared deviations), and the chunks are merged in index order (Chan
//! et al.'s pairwise formula). Which thread runs which chunk therefore cannot change a bit of
//! the result.

use ope_core::stats::RunningMoments;
use ope_core::{Environment, Policy, Trajectory, rollout_into, seeding::rng_for};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, invalid};

/// The number of roll-outs SPEC §6 asks for: 1,000,000.
pub const DEFAULT_N_ROLLOUTS: usize = 1_000_000;

/// Roll-outs per unit of parallel work (and per progress update).
pub const CHUNK_SIZE: usize = 1024;

/// A Monte Carlo estimate of ρ(π): the mean return over `n_rollouts` independent roll-outs and
/// its standard error √(s² / n), s² the unbiased sample variance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MonteCarloValue {
    /// The mean return.
    pub value: f64,
    /// The standard error of the mean.
    pub std_error: f64,
    /// The number of roll-outs.
    pub n_rollouts: usize,
}

/// Estimates ρ(π) of `policy` in `environment` from `n_rollouts` roll-outs on rayon's current
/// thread pool; roll-out i is seeded by `rng_for(seed, &[i])`. The result does not depend on
/// the number of threads.
///
/// ```
/// use ope_core::testing::UniformPolicy; // the `testing` feature of ope-core
/// use ope_envs::{Gridworld, monte_carlo_value};
///
/// let gridworld = Gridworld::deterministic();
/// let uniform = UniformPolicy { n_actions: 4 };
/// let estimate = monte_carlo_value(&gridworld, &uniform, 20_000, 1)?;
/// let exact = gridworld.evaluate_policy(&uniform)?.value();
/// // Five standard errors: a failure would be a 1-in-1.7-million event, and the seed is fixed.
/// assert!((estimate.value - exact).abs() < 5.0 * estimate.std_error);
/// # Ok::<(), ope_envs::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidParameter`] if `n_rollouts < 2` (a standard error needs two);
/// [`Error::Rollout`] with the lowest failing roll-out index if a roll-out fails (an invalid
/// action, for example); [`Error::InvalidParameter`] if a return is not finite.
pub fn monte_carlo_value<E, P>(
    environment: &E,
    policy: &P,
    n_rollouts: usize,
    seed: u64,
) -> Result<MonteCarloValue>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    monte_carlo_value_with_progress(environment, policy, n_rollouts, seed, &|_| {})
}

/// As [`monte_carlo_value`], also calling `on_progress(n)` from the worker that has just
/// finished a chunk of n roll-outs (at most [`CHUNK_SIZE`]), so a progress bar can be advanced
/// by the workers themselves.
///
/// # Errors
/// As [`monte_carlo_value`].
pub fn monte_carlo_value_with_progress<E, P>(
    environment: &E,
    policy: &P,
    n_rollouts: usize,
    seed: u64,
    on_progress: &(dyn Fn(u64) + Sync),
) -> Result<MonteCarloValue>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    if n_rollouts < 2 {
        return Err(invalid(
            "Monte Carlo",
            "n_rollouts",
            format!("a standard error needs at least 2 roll-outs, got {n_rollouts}"),
        ));
    }
    let discount = environment.discount();
    let n_chunks = n_rollouts.div_ceil(CHUNK_SIZE);
    // Chunks run in parallel a group at a time and are merged in chunk order, so the memory of
    // their results stays bounded for any count and the bits do not depend on the grouping.
    const CHUNKS_PER_GROUP: usize = 4096;
    let mut total = RunningMoments::new();
    for group in (0..n_chunks).step_by(CHUNKS_PER_GROUP) {
        let chunks: Vec<Result<RunningMoments>> = (group..(group + CHUNKS_PER_GROUP).min(n_chunks))
            .into_par_iter()
            .map(|chunk| {
                let first = chunk * CHUNK_SIZE;
                let last = (first + CHUNK_SIZE).min(n_rollouts);
                let mut workspace = policy.workspace();
                let mut trajectory = Trajectory::new();
                let mut moments = RunningMoments::new();
                for index in first..last {
                    let rollout = index as u64;
                    let mut rng = rng_for(seed, &[rollout]);
                    rollout_into(
                        environment,
                        policy,
                        &mut rng,
                        &mut workspace,
                        &mut trajectory,
                    )
                    .map_err(|source| Error::Rollout { rollout, source })?;
                    let discounted_return = trajectory.discounted_return(discount);
                    if !discounted_return.is_finite() {
                        return Err(invalid(
                            "Monte Carlo",
                            "return",
                            format!(
                                "roll-out {rollout} has a non-finite return {discounted_return}"
                            ),
                        ));
                    }
                    moments.push(discounted_return);
                }
                on_progress((last - first) as u64);
                Ok(moments)
            })
            .collect();
        for chunk in chunks {
            total = total.merge(chunk?);
        }
    }
    Ok(MonteCarloValue {
        value: total.mean(),
        std_error: total.std_error().ok_or_else(|| {
            invalid(
                "Monte Carlo",
                "n_rollouts",
                "a standard error needs at least 2 roll-outs".into(),
            )
        })?,
        n_rollouts,
    })
}
