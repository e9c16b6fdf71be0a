//! How much of the variance of a return its initial state explains, by nested Monte Carlo:
//! Var(E[g | S₀]) / Var(g), the floor every S₀-conditionally unbiased estimator (IS, PDIS, DR
//! with any fixed model, under any behavior policy) has relative to Monte Carlo (SPEC §3.12).
//!
//! N initial states S₀⁽ⁱ⁾ are drawn from the environment's reset with `rng_for(seed, &[0, i])`,
//! and n returns g_ij of the policy from each with `rng_for(seed, &[1, i, j])`. With ȳ_i the
//! mean of start i's returns, s_i² their sample variance, W = mean_i s_i² and B the sample
//! variance of the ȳ_i,
//!
//! - E[W] = E[Var(g | S₀)], the within-start variance;
//! - E[B] = Var(v(S₀)) + E[Var(g | S₀)] / n, so B − W/n is unbiased for Var(v(S₀)), the
//!   between-start variance (the correction for the noise of ȳ_i);
//! - the share is (B − W/n) / (B − W/n + W), with a jackknife standard error over the starts.
//!
//! Each start is independent of the others and is reduced on its own, so the result is the same
//! for any number of threads.

use ope_core::seeding::rng_for;
use ope_core::space::Space;
use ope_core::{Environment, Policy, Result as CoreResult, Trajectory, Transition, rollout_into};
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, invalid};

/// The variance of the return split into the initial state's share and the rest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InitialStateShare {
    /// N, the initial states drawn.
    pub n_starts: usize,
    /// n, the returns drawn from each.
    pub n_returns: usize,
    /// B − W/n: Var(E[g | S₀]), the variance of the initial state's value.
    pub between_variance: f64,
    /// W: E[Var(g | S₀)], what the policy's actions and the transitions add.
    pub within_variance: f64,
    /// (B − W/n) / (B − W/n + W).
    pub share: f64,
    /// The jackknife standard error of `share` over the starts.
    pub share_std_error: f64,
}

/// An environment that always starts in one state: the policy's returns from that state.
struct FromState<'a, E: Environment> {
    environment: &'a E,
    start: E::State,
}

impl<E: Environment> Environment for FromState<'_, E> {
    type Observation = E::Observation;
    type Action = E::Action;
    type State = E::State;

    fn horizon(&self) -> usize {
        self.environment.horizon()
    }

    fn discount(&self) -> f64 {
        self.environment.discount()
    }

    fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) -> E::State {
        self.start.clone()
    }

    fn observe(&self, state: &E::State) -> E::Observation {
        self.environment.observe(state)
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut E::State,
        action: &E::Action,
        rng: &mut R,
    ) -> CoreResult<Transition> {
        self.environment.step(state, action, rng)
    }

    // Forwarded so that the shape check of `rollout_into` still sees the real environment.
    fn observation_space(&self) -> Option<Space> {
        self.environment.observation_space()
    }

    fn action_space(&self) -> Option<Space> {
        self.environment.action_space()
    }
}

/// The share of Var(g) that the initial state explains, for `policy` in `environment`, from
/// `n_starts` initial states and `n_returns` returns from each (see the module documentation).
///
/// ```
/// use ope_core::testing::UniformPolicy; // the `testing` feature of ope-core
/// use ope_envs::{Gridworld, initial_state_share};
///
/// // The gridworld always starts in one cell: its initial state explains nothing.
/// let share = initial_state_share(&Gridworld::deterministic(), &UniformPolicy { n_actions: 4 }, 200, 5, 1)?;
/// // Its noise: sd(B − W/n) ≈ (W/n)·√(2/199), about 0.02 of the share's denominator; 0.1 is 5 sd.
/// assert!(share.share.abs() < 0.1);
/// # Ok::<(), ope_envs::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidParameter`] for fewer than 3 starts or 2 returns per start, or a non-finite
/// return; [`Error::Rollout`] for a roll-out that fails (numbered i·n + j).
pub fn initial_state_share<E, P>(
    environment: &E,
    policy: &P,
    n_starts: usize,
    n_returns: usize,
    seed: u64,
) -> Result<InitialStateShare>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    if n_starts < 3 || n_returns < 2 {
        return Err(invalid(
            "initial-state share",
            "n_starts, n_returns",
            format!(
                "needs at least 3 starts and 2 returns per start, got {n_starts} and {n_returns}"
            ),
        ));
    }
    let discount = environment.discount();
    // (ȳ_i, s_i²) per start.
    let per_start: Vec<Result<(f64, f64)>> = (0..n_starts)
        .into_par_iter()
        .map(|i| {
            let start = environment.reset(&mut rng_for(seed, &[0, i as u64]));
            let from = FromState { environment, start };
            let mut workspace = policy.workspace();
            let mut trajectory = Trajectory::new();
            let mut returns = Vec::with_capacity(n_returns);
            for j in 0..n_returns {
                let rollout = (i * n_returns + j) as u64;
                let mut rng = rng_for(seed, &[1, i as u64, j as u64]);
                rollout_into(&from, policy, &mut rng, &mut workspace, &mut trajectory)
                    .map_err(|source| Error::Rollout { rollout, source })?;
                let g = trajectory.discounted_return(discount);
                if !g.is_finite() {
                    return Err(invalid(
                        "initial-state share",
                        "return",
                        format!("roll-out {rollout} has a non-finite return {g}"),
                    ));
                }
                returns.push(g);
            }
            let mean = returns.iter().sum::<f64>() / n_returns as f64;
            let variance =
                returns.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / (n_returns - 1) as f64;
            Ok((mean, variance))
        })
        .collect();
    let per_start = per_start.into_iter().collect::<Result<Vec<_>>>()?;
    let n = n_returns as f64;
    // The share from sums over the starts, leaving out start `skip` if given.
    let sums = per_start
        .iter()
        .fold([0.0; 3], |[a, b, c], &(y, s2)| [a + y, b + y * y, c + s2]);
    let share_of = |[sum_y, sum_y2, sum_s2]: [f64; 3], count: f64| {
        let mean = sum_y / count;
        let between_raw = (sum_y2 - count * mean * mean) / (count - 1.0);
        let within = sum_s2 / count;
        let between = between_raw - within / n;
        (between, within, between / (between + within))
    };
    let total = n_starts as f64;
    let (between_variance, within_variance, share) = share_of(sums, total);
    let leave_one_out: Vec<f64> = per_start
        .iter()
        .map(|&(y, s2)| share_of([sums[0] - y, sums[1] - y * y, sums[2] - s2], total - 1.0).2)
        .collect();
    let mean_loo = leave_one_out.iter().sum::<f64>() / total;
    let share_std_error = ((total - 1.0) / total
        * leave_one_out
            .iter()
            .map(|s| (s - mean_loo).powi(2))
            .sum::<f64>())
    .sqrt();
    Ok(InitialStateShare {
        n_starts,
        n_returns,
        between_variance,
        within_variance,
        share,
        share_std_error,
    })
}
