//! REINFORCE for softmax tables (Williams 1992), the training of the gridworlds' evaluation
//! policies π1 and π2 (SPEC §6).
//!
//! Iteration i samples a batch of k trajectories from π_{θ_i} and takes the gradient step
//!
//! θ_{i+1} = θ_i + α · (1/k) Σ_H Σ_t γ^t (G_t − b_t) ∇θ log π_{θ_i}(A_t | S_t),
//!
//! with G_t = Σ_{j≥t} γ^{j−t} R_j the return-to-go and b_t the batch's mean return-to-go at
//! time t (over the trajectories still running at t), a baseline that lowers the variance.
//! The caller supplies the exact value of each iterate (dynamic programming lives in
//! ope-envs, which this crate does not depend on), which gives the convergence test and the
//! choice of π1 and π2.

use ope_core::{DifferentiablePolicy, Environment, Trajectory, rollout_into, seeding::rng_for};
use rayon::prelude::*;

use crate::{Error, Result, SoftmaxTable};

/// The settings of [`reinforce`]. The defaults are the ones the shipped gridworld policies
/// were trained with.
#[derive(Debug, Clone, PartialEq)]
pub struct ReinforceConfig {
    /// Trajectories per iteration, k (default 100, SPEC §4's batch size for the discrete
    /// domains).
    pub batch_size: usize,
    /// The step size α (default 0.01).
    pub step_size: f64,
    /// Convergence test: training stops at the first iteration i ≥ `convergence_window` with
    /// ρ(θ_i) − ρ(θ_{i−window}) < `convergence_tolerance`, i.e. once the exact value has gained
    /// less than the tolerance over the last `window` iterations (default 200).
    pub convergence_window: usize,
    /// See `convergence_window` (default 0.01, in units of return).
    pub convergence_tolerance: f64,
    /// Training also stops, unconverged, after this many iterations (default 20,000).
    pub max_iterations: usize,
    /// The seed: trajectory j of iteration i is sampled with `rng_for(seed, &[i, j])`.
    pub seed: u64,
}

impl Default for ReinforceConfig {
    fn default() -> Self {
        Self {
            batch_size: 100,
            step_size: 0.01,
            convergence_window: 200,
            convergence_tolerance: 0.01,
            max_iterations: 20_000,
            seed: 0,
        }
    }
}

impl ReinforceConfig {
    /// Whether the convergence test stops the run at the last of `records` (one per iterate,
    /// θ_0 first): ρ(θ_i) − ρ(θ_{i−window}) < tolerance.
    fn has_converged(&self, records: &[ReinforceRecord]) -> bool {
        let iteration = records.len() - 1;
        iteration >= self.convergence_window
            && records[iteration].value - records[iteration - self.convergence_window].value
                < self.convergence_tolerance
    }

    /// Rejects an empty batch, a step size that is not finite and positive, and a convergence
    /// test without a window or a finite tolerance.
    fn validate(&self) -> Result<()> {
        let bad = |reason: String| Err(training_error(reason));
        if self.batch_size == 0 {
            return bad("batch_size must be positive".to_owned());
        }
        if !(self.step_size.is_finite() && self.step_size > 0.0) {
            return bad(format!(
                "step_size must be finite and positive, got {}",
                self.step_size
            ));
        }
        if self.convergence_window == 0 || !self.convergence_tolerance.is_finite() {
            return bad(format!(
                "the convergence test needs a positive window and a finite tolerance, got {} and {}",
                self.convergence_window, self.convergence_tolerance
            ));
        }
        Ok(())
    }
}

/// One iterate of a REINFORCE run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReinforceRecord {
    /// i: the iterate θ_i (θ_0 = 0, the uniform policy).
    pub iteration: usize,
    /// The mean return of the batch sampled from π_{θ_i}.
    pub mean_return: f64,
    /// ρ(π_{θ_i}), as the caller's evaluation gave it.
    pub value: f64,
}

/// The result of [`reinforce`]: every iterate, its value, and whether the convergence test
/// stopped the run.
#[derive(Debug, Clone, PartialEq)]
pub struct ReinforceRun {
    n_states: usize,
    n_actions: usize,
    thetas: Vec<Vec<f64>>,
    /// One record per iterate, θ_0 first.
    pub records: Vec<ReinforceRecord>,
    /// Whether the convergence test stopped the run (`false`: it hit `max_iterations`).
    pub converged: bool,
}

impl ReinforceRun {
    /// The softmax table of iterate i (τ = 1).
    ///
    /// # Panics
    /// If `iteration` is past the last iterate.
    pub fn policy(&self, iteration: usize) -> SoftmaxTable {
        SoftmaxTable::new(
            self.n_states,
            self.n_actions,
            1.0,
            self.thetas[iteration].clone(),
        )
        .expect("iterates are finite (checked after every step)")
    }

    /// The index of the last iterate: π2, the converged policy, when [`Self::converged`].
    pub fn final_iteration(&self) -> usize {
        self.records.len() - 1
    }

    /// The index of π1 (SPEC §6): the first iterate whose value exceeds the midpoint between
    /// the uniform policy's value (iterate 0) and the final iterate's. `None` if no iterate
    /// does (the run did not improve on the uniform policy).
    pub fn midpoint_iteration(&self) -> Option<usize> {
        let values: Vec<f64> = self.records.iter().map(|r| r.value).collect();
        first_past_midpoint(&values)
    }
}

/// The first index i with `values[i] > (values[0] + values[last]) / 2`; `None` for fewer than
/// two values or if the last value does not exceed the first.
///
/// ```
/// use ope_policies::training::first_past_midpoint;
/// // Midpoint (−10 + 30)/2 = 10: the first value above it is 12, at index 2.
/// assert_eq!(first_past_midpoint(&[-10.0, 4.0, 12.0, 8.0, 30.0]), Some(2));
/// assert_eq!(first_past_midpoint(&[1.0, 0.0]), None);
/// ```
pub fn first_past_midpoint(values: &[f64]) -> Option<usize> {
    let (&first, &last) = (values.first()?, values.last()?);
    if values.len() < 2 || last <= first {
        return None;
    }
    let midpoint = 0.5 * (first + last);
    values.iter().position(|&v| v > midpoint)
}

/// Trains a softmax table on `environment` by REINFORCE from θ = 0, calling `evaluate` on every
/// iterate for its exact value ρ(π_θ) (the convergence test and the choice of π1 use it).
///
/// Each batch is sampled in parallel with rayon, trajectory j of iteration i with its own
/// generator `rng_for(seed, &[i, j])`, and reduced in trajectory order: the run is
/// bit-identical for any number of threads.
///
/// ```
/// use ope_core::{Environment, Result, Transition};
/// use ope_policies::training::{reinforce, ReinforceConfig};
/// use rand::Rng;
///
/// /// A one-step bandit: action 1 pays 1, action 0 pays 0.
/// struct Bandit;
/// impl Environment for Bandit {
///     type Observation = usize;
///     type Action = usize;
///     type State = ();
///     fn horizon(&self) -> usize { 1 }
///     fn discount(&self) -> f64 { 1.0 }
///     fn reset<R: Rng + ?Sized>(&self, _rng: &mut R) {}
///     fn observe(&self, _state: &()) -> usize { 0 }
///     fn step<R: Rng + ?Sized>(&self, _s: &mut (), action: &usize, _rng: &mut R) -> Result<Transition> {
///         Ok(Transition { reward: *action as f64, terminated: true })
///     }
/// }
///
/// let config = ReinforceConfig { step_size: 1.0, convergence_window: 20, ..Default::default() };
/// // The exact value is π(1 | 0).
/// let run = reinforce(&Bandit, 1, 2, &config, |table| Ok::<_, String>(table.probabilities(0)[1]))?;
/// assert!(run.converged);
/// assert_eq!(run.records[0].value, 0.5);
/// assert!(run.records[run.final_iteration()].value > 0.95);
/// # Ok::<(), ope_policies::Error>(())
/// ```
///
/// # Errors
/// [`Error::Training`] for a bad configuration, an evaluation that fails or is not finite, or
/// parameters that stop being finite; [`Error::Core`] if the environment rejects an action
/// (a table of the wrong shape).
pub fn reinforce<E, F, V>(
    environment: &E,
    n_states: usize,
    n_actions: usize,
    config: &ReinforceConfig,
    mut evaluate: F,
) -> Result<ReinforceRun>
where
    E: Environment<Observation = usize, Action = usize>,
    F: FnMut(&SoftmaxTable) -> std::result::Result<f64, V>,
    V: std::fmt::Display,
{
    config.validate()?;
    let mut policy = SoftmaxTable::uniform(n_states, n_actions)?;
    let discount = environment.discount();
    let mut batch = Batch::new(config.batch_size, n_states * n_actions);
    let mut thetas = Vec::new();
    let mut records: Vec<ReinforceRecord> = Vec::new();
    let mut converged = false;
    for iteration in 0..=config.max_iterations {
        batch.sample(environment, &policy, config.seed, iteration)?;
        let value = evaluate_iterate(&mut evaluate, &policy, iteration)?;
        thetas.push(policy.theta().to_vec());
        records.push(ReinforceRecord {
            iteration,
            mean_return: batch.mean_return(discount),
            value,
        });
        if config.has_converged(&records) {
            converged = true;
            break;
        }
        if iteration == config.max_iterations {
            break;
        }
        let grad = batch.policy_gradient(&policy, discount);
        take_step(&mut policy, grad, config.step_size, iteration)?;
    }
    Ok(ReinforceRun {
        n_states,
        n_actions,
        thetas,
        records,
        converged,
    })
}

/// A REINFORCE error with its reason.
fn training_error(reason: String) -> Error {
    Error::Training {
        algorithm: "REINFORCE",
        reason,
    }
}

/// ρ(π_θ) of the iterate from the caller's evaluation, which must succeed and be finite.
fn evaluate_iterate<F, V>(evaluate: &mut F, policy: &SoftmaxTable, iteration: usize) -> Result<f64>
where
    F: FnMut(&SoftmaxTable) -> std::result::Result<f64, V>,
    V: std::fmt::Display,
{
    let value = evaluate(policy)
        .map_err(|e| training_error(format!("evaluating iterate {iteration} failed: {e}")))?;
    if !value.is_finite() {
        return Err(training_error(format!(
            "the evaluation of iterate {iteration} is not finite ({value})"
        )));
    }
    Ok(value)
}

/// θ ← θ + α · grad.
fn take_step(
    policy: &mut SoftmaxTable,
    grad: &[f64],
    step_size: f64,
    iteration: usize,
) -> Result<()> {
    let theta: Vec<f64> = policy
        .theta()
        .iter()
        .zip(grad)
        .map(|(t, g)| t + step_size * g)
        .collect();
    policy.set_parameters(&theta).map_err(|e| {
        training_error(format!(
            "the step after iterate {iteration} gives invalid parameters: {e}"
        ))
    })
}

/// One iteration's k trajectories and the buffers their gradient is computed in, reused from
/// one iteration to the next.
struct Batch {
    trajectories: Vec<Trajectory<usize, usize>>,
    /// G_t of every step, per trajectory.
    returns_to_go: Vec<Vec<f64>>,
    /// Σ G_t over the trajectories still running at t, and how many they are: b_t is the ratio.
    baseline_sum: Vec<f64>,
    baseline_count: Vec<f64>,
    /// The gradient estimate.
    grad: Vec<f64>,
}

impl Batch {
    fn new(batch_size: usize, n_parameters: usize) -> Self {
        Self {
            trajectories: vec![Trajectory::new(); batch_size],
            returns_to_go: vec![Vec::new(); batch_size],
            baseline_sum: Vec::new(),
            baseline_count: Vec::new(),
            grad: vec![0.0; n_parameters],
        }
    }

    /// Samples the trajectories from `policy` in parallel, trajectory j of `iteration` with its
    /// own generator `rng_for(seed, &[iteration, j])`.
    fn sample<E>(
        &mut self,
        environment: &E,
        policy: &SoftmaxTable,
        seed: u64,
        iteration: usize,
    ) -> Result<()>
    where
        E: Environment<Observation = usize, Action = usize>,
    {
        self.trajectories
            .par_iter_mut()
            .enumerate()
            .try_for_each(|(j, trajectory)| {
                let mut rng = rng_for(seed, &[iteration as u64, j as u64]);
                rollout_into(environment, policy, &mut rng, &mut (), trajectory)
            })?;
        Ok(())
    }

    /// The mean discounted return of the trajectories.
    fn mean_return(&self, discount: f64) -> f64 {
        self.trajectories
            .iter()
            .map(|h| h.discounted_return(discount))
            .sum::<f64>()
            / self.trajectories.len() as f64
    }

    /// (1/k) Σ_H Σ_t γ^t (G_t − b_t) ∇θ log π(A_t | S_t) at `policy`, summed in trajectory
    /// order.
    fn policy_gradient(&mut self, policy: &SoftmaxTable, discount: f64) -> &[f64] {
        self.fit_baseline(discount);
        self.grad.fill(0.0);
        let scale = 1.0 / self.trajectories.len() as f64;
        for (trajectory, to_go) in self.trajectories.iter().zip(&self.returns_to_go) {
            let mut discount_power = 1.0;
            for (t, step) in trajectory.steps.iter().enumerate() {
                let advantage = to_go[t] - self.baseline_sum[t] / self.baseline_count[t];
                policy.add_grad_log_prob(
                    &step.observation,
                    &step.action,
                    scale * discount_power * advantage,
                    &mut self.grad,
                    &mut (),
                );
                discount_power *= discount;
            }
        }
        &self.grad
    }

    /// The returns-to-go G_t of every trajectory and the sums and counts of the time-indexed
    /// baseline b_t.
    fn fit_baseline(&mut self, discount: f64) {
        self.baseline_sum.clear();
        self.baseline_count.clear();
        for (trajectory, to_go) in self.trajectories.iter().zip(&mut self.returns_to_go) {
            trajectory.returns_to_go_into(discount, to_go);
            if self.baseline_sum.len() < to_go.len() {
                self.baseline_sum.resize(to_go.len(), 0.0);
                self.baseline_count.resize(to_go.len(), 0.0);
            }
            for (t, &g) in to_go.iter().enumerate() {
                self.baseline_sum[t] += g;
                self.baseline_count[t] += 1.0;
            }
        }
    }
}
