//! Reproducible, parallel collection of batches of trajectories.
//!
//! A batch of k trajectories is split into a fixed number of chunks (independent of the number
//! of threads), and each chunk is rolled out and reduced to estimator inputs in parallel. Within
//! a chunk, for a policy that is cheaper in bulk (a neural network,
//! [`Policy::prefers_batches`]), the trajectories advance in lock-step, one time step at a
//! time, so that all of them are evaluated with one batched call, and the policy records those
//! forward passes for the gradient; other policies roll the trajectories out one by one.
//! Trajectory j of a batch draws every random number — initial state, actions, transitions —
//! from its own generator, `rng_for(seed, &[stream..., j])`, and every reduction runs in chunk
//! order, so a batch is bit-identical whatever the number of threads.

use std::time::{Duration, Instant};

use ope_core::estimators::MAX_LOG_WEIGHT;
use ope_core::gradient::{Baseline, BatchCoefficients, batch_gradient_coefficients};
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{
    DifferentiablePolicy, Environment, OffPolicyData, OffPolicyStep, Policy, Step, Trajectory,
    UnbiasedEstimator, ValueModel, rollout_into,
};
use rayon::prelude::*;

use crate::{Error, Result};

/// Scratch memory of one chunk, reused from batch to batch.
struct Chunk<E: Environment, W> {
    states: Vec<E::State>,
    rngs: Vec<SeedRng>,
    /// `slots[p]` is the index, within the chunk, of the trajectory in active position p.
    slots: Vec<usize>,
    observations: Vec<E::Observation>,
    actions: Vec<E::Action>,
    log_probs: Vec<f64>,
    /// Every step of the chunk in the order the behavior policy sampled it (time step by time
    /// step in lock-step, trajectory by trajectory otherwise): the rows of its recorded forward
    /// passes, of πe's batched log-probabilities and of the gradient pass.
    row_observations: Vec<E::Observation>,
    row_actions: Vec<E::Action>,
    /// The chunk-local index of each row's trajectory.
    row_trajectories: Vec<usize>,
    /// log πe of each row.
    row_target_log_probs: Vec<f64>,
    /// The gradient pass's weight of each row.
    row_weights: Vec<f64>,
    /// Whether the rows are in trajectory order (`rows` is then not used).
    rows_in_order: bool,
    /// `rows[i]` is the row of the chunk's i-th step in trajectory order.
    rows: Vec<usize>,
    /// Where the next step of each trajectory goes in trajectory order.
    cursors: Vec<usize>,
    /// The estimator inputs of the chunk's trajectories, in order.
    data: OffPolicyData,
    /// The error of the chunk's last collection, if any.
    error: Option<Error>,
    /// The chunk's MSE-gradient coefficients, when asked for with the batch.
    coefficients: BatchCoefficients,
    /// The error of computing them, if any.
    coefficient_error: Option<Error>,
    behavior_workspace: W,
    evaluation_workspace: W,
    gradient: Vec<f64>,
}

impl<E: Environment, W> Chunk<E, W> {
    /// The number of steps in the chunk's last batch.
    fn n_rows(&self) -> usize {
        self.row_observations.len()
    }

    /// The row of the chunk's i-th step in trajectory order.
    fn row(&self, i: usize) -> usize {
        if self.rows_in_order { i } else { self.rows[i] }
    }
}

/// The indices, in trajectory order over a whole batch of `total` steps, of up to `max_states`
/// steps evenly spaced through it (every stride-th one, from the first).
fn monitored_stride(total: usize, max_states: usize) -> Option<usize> {
    (total > 0 && max_states > 0).then(|| total.div_ceil(max_states))
}

/// A chunk-local error made global: the trajectory it names is counted from `offset`.
fn offset_trajectory(mut error: ope_core::Error, offset: usize) -> ope_core::Error {
    match &mut error {
        ope_core::Error::NonFinite { trajectory, .. }
        | ope_core::Error::WeightOverflow { trajectory, .. } => *trajectory += offset,
        _ => {}
    }
    error
}

/// A batch of trajectories and the estimator inputs built from them.
pub struct Batch<O, A> {
    /// The k trajectories, in index order.
    pub trajectories: Vec<Trajectory<O, A>>,
    /// Their steps reduced to rewards, log-ratios and (for DR) model values, in the same order.
    pub data: OffPolicyData,
}

impl<O, A> Default for Batch<O, A> {
    fn default() -> Self {
        Self::new()
    }
}

impl<O, A> Batch<O, A> {
    /// An empty batch, to be filled by [`Collector::collect`].
    pub fn new() -> Self {
        Self {
            trajectories: Vec::new(),
            data: OffPolicyData::new(1.0).expect("1 is a valid discount"),
        }
    }

    /// The number of environment steps in the batch.
    pub fn n_steps(&self) -> usize {
        self.data.n_steps()
    }
}

/// What [`Collector::collect_with_gradient`] computes with a batch: the Lemma 1 coefficients of
/// `estimator` with the constant baseline `baseline` subtracted, and the gradient
/// Σ_{j,i} (c_{j,i} − β) / `divisor` · ∇θ log πb(A_{j,i}|S_{j,i}) of the behavior policy.
#[derive(Clone, Copy)]
pub struct GradientRequest<'a> {
    /// The unbiased estimator whose MSE gradient is estimated.
    pub estimator: &'a dyn UnbiasedEstimator,
    /// β, subtracted from every coefficient.
    pub baseline: f64,
    /// Every coefficient is divided by this before weighting the scores (k, for a mean).
    pub divisor: f64,
}

/// Collects batches of trajectories of one environment with policies of class `P`, reusing its
/// buffers from batch to batch.
pub struct Collector<E: Environment, P: Policy<E::Observation, E::Action>> {
    chunks: Vec<Chunk<E, P::Workspace>>,
    n_chunks: usize,
    /// The steps monitored by [`Collector::mean_kl_divergence`] and [`Collector::support_lost`].
    monitored_observations: Vec<E::Observation>,
    monitored_actions: Vec<E::Action>,
    monitored_targets: Vec<f64>,
    monitored_log_probs: Vec<f64>,
    /// How long the last batch took to collect: a batch that took less than
    /// [`PARALLEL_MIN_DURATION`] runs its chunks on one thread.
    last_batch_duration: Duration,
}

/// A batch whose previous batch took less than this to collect runs its chunks one after the
/// other on the calling thread: waking another thread costs more than such work (a
/// 4x4-gridworld batch of 100 trajectories takes about 0.3 ms, a cart-pole batch of 500 about
/// 20 ms). Only the scheduling depends on it: the chunks and the order of every sum are the
/// same either way, and so are the results.
pub const PARALLEL_MIN_DURATION: Duration = Duration::from_millis(2);

/// The number of chunks a batch is split into unless configured otherwise: enough to keep a few
/// cores busy, few enough that each chunk's batched policy calls stay large.
pub const DEFAULT_N_CHUNKS: usize = 8;

impl<E, P> Collector<E, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// A collector that splits each batch into `n_chunks` chunks (at least 1).
    pub fn new(n_chunks: usize) -> Self {
        Self {
            chunks: Vec::new(),
            n_chunks: n_chunks.max(1),
            monitored_observations: Vec::new(),
            monitored_actions: Vec::new(),
            monitored_targets: Vec::new(),
            monitored_log_probs: Vec::new(),
            last_batch_duration: Duration::MAX,
        }
    }

    fn chunk_size(&self, n_trajectories: usize) -> usize {
        n_trajectories.div_ceil(self.n_chunks).max(1)
    }

    /// Rolls out `n_trajectories` episodes of `behavior` into `batch.trajectories`, trajectory j
    /// seeded by `rng_for(seed, &[stream.., j])`, and fills `batch.data` with the log-ratios
    /// against `evaluation` and, when `model` is given, its v̂ and q̂.
    ///
    /// Chunks run in parallel (unless the last batch took less than [`PARALLEL_MIN_DURATION`]),
    /// each from roll-out to estimator inputs; a policy that
    /// [prefers batches](Policy::prefers_batches) advances a chunk's trajectories in lock-step,
    /// and records its forward passes for [`Collector::accumulate_gradient`]. When `evaluation`
    /// has [the same distribution](Policy::same_distribution) as `behavior`, its
    /// log-probabilities are the behavior policy's and are not computed again.
    ///
    /// # Errors
    /// An environment error, or a trajectory whose data the estimators reject (a non-finite
    /// reward, an importance weight that overflows); the first in trajectory order is reported.
    #[allow(clippy::too_many_arguments)]
    pub fn collect(
        &mut self,
        environment: &E,
        behavior: &P,
        evaluation: &P,
        model: Option<&dyn ValueModel<E::Observation, E::Action>>,
        n_trajectories: usize,
        seed: u64,
        stream: &[u64],
        batch: &mut Batch<E::Observation, E::Action>,
    ) -> Result<()> {
        self.collect_chunks(
            environment,
            behavior,
            evaluation,
            model,
            n_trajectories,
            seed,
            stream,
            batch,
            None,
        )
    }

    /// [`Collector::collect`], and with it what `request` asks for: the coefficients of the
    /// batch into `coefficients` (the same numbers as
    /// [`ope_core::gradient::batch_gradient_coefficients`] with `Baseline::Constant`) and the
    /// behavior policy's weighted gradient into `grad` (the same numbers as
    /// [`Collector::accumulate_gradient`] afterwards). Each chunk computes its share right
    /// after its roll-out, while its data (and a recorded forward pass) are still in the cache,
    /// in the same parallel pass.
    ///
    /// # Errors
    /// As [`Collector::collect`], then a coefficient that overflows (the first in trajectory
    /// order).
    ///
    /// # Panics
    /// If `grad` is not of the behavior policy's parameter length.
    #[allow(clippy::too_many_arguments)]
    pub fn collect_with_gradient(
        &mut self,
        environment: &E,
        behavior: &P,
        evaluation: &P,
        model: Option<&dyn ValueModel<E::Observation, E::Action>>,
        n_trajectories: usize,
        seed: u64,
        stream: &[u64],
        batch: &mut Batch<E::Observation, E::Action>,
        request: GradientRequest<'_>,
        coefficients: &mut BatchCoefficients,
        grad: &mut [f64],
    ) -> Result<()> {
        assert_eq!(
            grad.len(),
            behavior.n_parameters(),
            "gradient buffer length"
        );
        self.collect_chunks(
            environment,
            behavior,
            evaluation,
            model,
            n_trajectories,
            seed,
            stream,
            batch,
            Some(request),
        )?;
        if batch.data.is_empty() {
            return Err(ope_core::Error::EmptyDataset.into());
        }
        let n_chunks = self.n_chunks_of(n_trajectories);
        for chunk in &mut self.chunks[..n_chunks] {
            if let Some(error) = chunk.coefficient_error.take() {
                return Err(error);
            }
        }
        coefficients.values.clear();
        coefficients.coefficients.clear();
        coefficients.coefficient_sums.clear();
        grad.fill(0.0);
        for chunk in &self.chunks[..n_chunks] {
            coefficients
                .values
                .extend_from_slice(&chunk.coefficients.values);
            coefficients
                .coefficients
                .extend_from_slice(&chunk.coefficients.coefficients);
            coefficients
                .coefficient_sums
                .extend_from_slice(&chunk.coefficients.coefficient_sums);
            for (g, c) in grad.iter_mut().zip(&chunk.gradient) {
                *g += c;
            }
        }
        // As batch_gradient_coefficients: the trajectories' sums, in order, over the steps.
        let total: f64 = coefficients.coefficient_sums.iter().sum();
        let n_steps = batch.data.n_steps();
        coefficients.mean_coefficient = if n_steps > 0 {
            total / n_steps as f64
        } else {
            0.0
        };
        Ok(())
    }

    fn n_chunks_of(&self, n_trajectories: usize) -> usize {
        n_trajectories.div_ceil(self.chunk_size(n_trajectories))
    }

    #[allow(clippy::too_many_arguments)]
    fn collect_chunks(
        &mut self,
        environment: &E,
        behavior: &P,
        evaluation: &P,
        model: Option<&dyn ValueModel<E::Observation, E::Action>>,
        n_trajectories: usize,
        seed: u64,
        stream: &[u64],
        batch: &mut Batch<E::Observation, E::Action>,
        request: Option<GradientRequest<'_>>,
    ) -> Result<()> {
        let chunk_size = self.chunk_size(n_trajectories);
        let n_chunks = n_trajectories.div_ceil(chunk_size);
        while self.chunks.len() < n_chunks {
            self.chunks.push(Chunk {
                states: Vec::new(),
                rngs: Vec::new(),
                slots: Vec::new(),
                observations: Vec::new(),
                actions: Vec::new(),
                log_probs: Vec::new(),
                row_observations: Vec::new(),
                row_actions: Vec::new(),
                row_trajectories: Vec::new(),
                row_target_log_probs: Vec::new(),
                row_weights: Vec::new(),
                rows_in_order: true,
                rows: Vec::new(),
                cursors: Vec::new(),
                data: OffPolicyData::new(1.0).expect("1 is a valid discount"),
                error: None,
                coefficients: BatchCoefficients::default(),
                coefficient_error: None,
                behavior_workspace: behavior.workspace(),
                evaluation_workspace: evaluation.workspace(),
                gradient: Vec::new(),
            });
        }
        batch
            .trajectories
            .resize_with(n_trajectories, Trajectory::new);
        let mut path = Vec::with_capacity(stream.len() + 1);
        path.extend_from_slice(stream);
        path.push(0);
        let same_distribution = evaluation.same_distribution(behavior);
        let collect_one =
            |c: usize,
             chunk: &mut Chunk<E, P::Workspace>,
             trajectories: &mut [Trajectory<E::Observation, E::Action>]| {
                let mut path = path.clone();
                let first_index = c * chunk_size;
                chunk.error = collect_chunk(
                    environment,
                    behavior,
                    evaluation,
                    same_distribution,
                    model,
                    seed,
                    &mut path,
                    first_index,
                    chunk,
                    trajectories,
                )
                .err();
                chunk.coefficient_error = None;
                if let (None, Some(request)) = (&chunk.error, request) {
                    chunk.coefficient_error =
                        chunk_coefficients_and_gradient(behavior, request, first_index, chunk)
                            .err();
                }
            };
        let start = Instant::now();
        if self.last_batch_duration >= PARALLEL_MIN_DURATION {
            self.chunks[..n_chunks]
                .par_iter_mut()
                .zip(batch.trajectories.par_chunks_mut(chunk_size))
                .enumerate()
                .for_each(|(c, (chunk, trajectories))| collect_one(c, chunk, trajectories));
        } else {
            self.chunks[..n_chunks]
                .iter_mut()
                .zip(batch.trajectories.chunks_mut(chunk_size))
                .enumerate()
                .for_each(|(c, (chunk, trajectories))| collect_one(c, chunk, trajectories));
        }
        self.last_batch_duration = start.elapsed();
        for chunk in &mut self.chunks[..n_chunks] {
            if let Some(error) = chunk.error.take() {
                return Err(error);
            }
        }
        if batch.data.discount() != environment.discount() {
            batch.data = OffPolicyData::new(environment.discount())?;
        }
        batch.data.clear();
        for chunk in &self.chunks[..n_chunks] {
            batch.data.append(&chunk.data)?;
        }
        Ok(())
    }

    /// grad = Σ_{j,i} (coefficients\[·\] / divisor) ∇θ log πθ(A_{j,i}|S_{j,i}) over the steps of
    /// the last batch collected (with `policy` its behavior policy, unchanged since), with
    /// `coefficients` aligned with `batch.data.all_steps()`. Chunks run in parallel, each in
    /// the order its steps were sampled (so that a policy can reuse its recorded forward
    /// passes), and their sums are added in chunk order.
    ///
    /// # Panics
    /// If `coefficients` does not have one entry per step of the last batch or `grad` is not
    /// of the policy's parameter length.
    pub fn accumulate_gradient(
        &mut self,
        policy: &P,
        n_trajectories: usize,
        coefficients: &[f64],
        divisor: f64,
        grad: &mut [f64],
    ) {
        let chunk_size = self.chunk_size(n_trajectories);
        let n_chunks = n_trajectories.div_ceil(chunk_size);
        let mut start = 0;
        let mut ranges = Vec::with_capacity(n_chunks);
        for chunk in &self.chunks[..n_chunks] {
            let end = start + chunk.n_rows();
            ranges.push(start..end);
            start = end;
        }
        assert_eq!(
            start,
            coefficients.len(),
            "one coefficient per step of the last batch"
        );
        let n_parameters = grad.len();
        self.chunks[..n_chunks]
            .par_iter_mut()
            .zip(ranges)
            .for_each(|(chunk, range)| {
                chunk_gradient(policy, chunk, &coefficients[range], divisor, n_parameters);
            });
        grad.fill(0.0);
        for chunk in &self.chunks[..n_chunks] {
            for (g, c) in grad.iter_mut().zip(&chunk.gradient) {
                *g += c;
            }
        }
    }

    /// Gathers the observations, actions and πe log-probabilities of the monitored steps of the
    /// last batch (see [`monitored_stride`]); returns how many there are.
    fn gather_monitored(&mut self, n_trajectories: usize, max_states: usize) -> usize {
        self.monitored_observations.clear();
        self.monitored_actions.clear();
        self.monitored_targets.clear();
        let chunk_size = self.chunk_size(n_trajectories);
        let n_chunks = n_trajectories.div_ceil(chunk_size);
        let total: usize = self.chunks[..n_chunks].iter().map(Chunk::n_rows).sum();
        let Some(stride) = monitored_stride(total, max_states) else {
            return 0;
        };
        let mut offset = 0usize;
        for chunk in &self.chunks[..n_chunks] {
            let first = offset.div_ceil(stride) * stride;
            for index in (first..offset + chunk.n_rows()).step_by(stride) {
                let row = chunk.row(index - offset);
                self.monitored_observations
                    .push(chunk.row_observations[row].clone());
                self.monitored_actions.push(chunk.row_actions[row].clone());
                self.monitored_targets.push(chunk.row_target_log_probs[row]);
            }
            offset += chunk.n_rows();
        }
        self.monitored_observations.len()
    }

    /// Up to `max_states` observations of the last batch (`n_trajectories` trajectories),
    /// evenly spaced through it in trajectory order: the states an update rule averages its
    /// Fisher matrix and step KL over.
    pub fn sample_observations(
        &mut self,
        n_trajectories: usize,
        max_states: usize,
    ) -> &[E::Observation] {
        self.gather_monitored(n_trajectories, max_states);
        &self.monitored_observations
    }

    /// The mean of KL(πe(·|s) ‖ πb(·|s)) over up to `max_states` states of the last batch,
    /// evenly spaced through it (in trajectory order); `None` if the policy class has no
    /// closed-form KL.
    pub fn mean_kl_divergence(
        &mut self,
        evaluation: &P,
        behavior: &P,
        n_trajectories: usize,
        max_states: usize,
    ) -> Option<f64> {
        let count = self.gather_monitored(n_trajectories, max_states);
        if count == 0 {
            return None;
        }
        let sum = evaluation.kl_divergence_sum(
            behavior,
            &self.monitored_observations,
            &mut self.chunks[0].evaluation_workspace,
        )?;
        Some(sum / count as f64)
    }
}

impl<E, P> Collector<E, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// Whether `behavior` gives an action of the last batch that the evaluation policy takes so
    /// little probability that the importance ratio of that single step would exceed
    /// e^[`MAX_LOG_WEIGHT`]: a sign that the behavior policy has (numerically) stopped
    /// covering πe. When the policy class can enumerate its table
    /// ([`Policy::max_log_ratio`]), every state and action is checked, visited or not;
    /// otherwise up to `max_states` steps of the last batch (`n_trajectories` trajectories),
    /// evenly spaced, in one batched call.
    pub fn support_lost(
        &mut self,
        evaluation: &P,
        behavior: &P,
        n_trajectories: usize,
        max_states: usize,
    ) -> bool {
        if let Some(max_log_ratio) = evaluation.max_log_ratio(behavior) {
            return max_log_ratio.is_nan() || max_log_ratio > MAX_LOG_WEIGHT;
        }
        self.gather_monitored(n_trajectories, max_states);
        // Only steps πe can take matter.
        let mut kept = 0;
        for i in 0..self.monitored_targets.len() {
            if self.monitored_targets[i].is_finite() {
                self.monitored_observations.swap(kept, i);
                self.monitored_actions.swap(kept, i);
                self.monitored_targets.swap(kept, i);
                kept += 1;
            }
        }
        if kept == 0 {
            return false;
        }
        self.monitored_log_probs.resize(kept, 0.0);
        behavior.log_prob_batch(
            &self.monitored_observations[..kept],
            &self.monitored_actions[..kept],
            &mut self.monitored_log_probs,
            &mut self.chunks[0].behavior_workspace,
        );
        self.monitored_targets[..kept]
            .iter()
            .zip(&self.monitored_log_probs)
            .any(|(target, log_prob)| {
                let log_ratio = target - log_prob;
                log_ratio.is_nan() || log_ratio > MAX_LOG_WEIGHT
            })
    }
}

/// chunk.gradient = Σ (coefficients\[i\] / divisor) ∇θ log π(A_i|S_i) over the chunk's steps,
/// `coefficients` in trajectory order, the rows visited in the order they were sampled.
fn chunk_gradient<E, P>(
    policy: &P,
    chunk: &mut Chunk<E, P::Workspace>,
    coefficients: &[f64],
    divisor: f64,
    n_parameters: usize,
) where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    chunk.row_weights.resize(coefficients.len(), 0.0);
    if chunk.rows_in_order {
        for (w, c) in chunk.row_weights.iter_mut().zip(coefficients) {
            *w = c / divisor;
        }
    } else {
        for (&row, c) in chunk.rows.iter().zip(coefficients) {
            chunk.row_weights[row] = c / divisor;
        }
    }
    chunk.gradient.clear();
    chunk.gradient.resize(n_parameters, 0.0);
    policy.add_weighted_grad_log_probs(
        &chunk.row_observations,
        &chunk.row_actions,
        &chunk.row_weights,
        &mut chunk.gradient,
        &mut chunk.behavior_workspace,
    );
}

/// The coefficients of a chunk's trajectories (trajectory indices in errors counted from
/// `first_index`) and the gradient they weight.
fn chunk_coefficients_and_gradient<E, P>(
    behavior: &P,
    request: GradientRequest<'_>,
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
) -> Result<()>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    let mut coefficients = std::mem::take(&mut chunk.coefficients);
    let computed = batch_gradient_coefficients(
        request.estimator,
        &chunk.data,
        Baseline::Constant(request.baseline),
        &mut coefficients,
    );
    if computed.is_ok() {
        chunk_gradient(
            behavior,
            chunk,
            &coefficients.coefficients,
            request.divisor,
            behavior.n_parameters(),
        );
    }
    chunk.coefficients = coefficients;
    computed.map_err(|error| offset_trajectory(error, first_index).into())
}

/// Rolls out one chunk and builds its estimator inputs: the roll-out (in lock-step or one
/// trajectory at a time), πe's log-probabilities of every row, and the validated data.
#[allow(clippy::too_many_arguments)]
fn collect_chunk<E, P>(
    environment: &E,
    behavior: &P,
    evaluation: &P,
    same_distribution: bool,
    model: Option<&dyn ValueModel<E::Observation, E::Action>>,
    seed: u64,
    path: &mut [u64],
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    chunk.row_observations.clear();
    chunk.row_actions.clear();
    chunk.row_trajectories.clear();
    chunk.row_target_log_probs.clear();
    behavior.start_recording(&mut chunk.behavior_workspace);
    let rolled_out = if behavior.prefers_batches() {
        roll_out_chunk(
            environment,
            behavior,
            seed,
            path,
            first_index,
            chunk,
            trajectories,
        )
    } else {
        roll_out_one_by_one(
            environment,
            behavior,
            seed,
            path,
            first_index,
            chunk,
            trajectories,
        )
    };
    behavior.stop_recording(&mut chunk.behavior_workspace);
    rolled_out?;
    chunk.rows_in_order = !behavior.prefers_batches();
    if !chunk.rows_in_order {
        index_rows(chunk, trajectories);
    }
    // The roll-out stored the behavior policy's log-probabilities; πe's replace them unless
    // they are the same.
    if !same_distribution {
        evaluation.log_prob_batch(
            &chunk.row_observations,
            &chunk.row_actions,
            &mut chunk.row_target_log_probs,
            &mut chunk.evaluation_workspace,
        );
    }
    let discount = environment.discount();
    if chunk.data.discount() != discount {
        chunk.data = OffPolicyData::new(discount)?;
    }
    chunk.data.clear();
    let horizon = environment.horizon();
    let mut offset = 0;
    for trajectory in trajectories.iter() {
        let len = trajectory.len();
        let (targets, rows, in_order) = (
            &chunk.row_target_log_probs,
            &chunk.rows,
            chunk.rows_in_order,
        );
        let steps = trajectory.steps.iter().enumerate().map(|(t, step)| {
            let row = if in_order {
                offset + t
            } else {
                rows[offset + t]
            };
            let (v_hat, q_hat) = match model {
                Some(model) => (
                    model.state_value(&step.observation, horizon - t),
                    model.action_value(&step.observation, &step.action, horizon - t),
                ),
                None => (0.0, 0.0),
            };
            OffPolicyStep {
                reward: step.reward,
                log_ratio: targets[row] - step.behavior_log_prob,
                v_hat,
                q_hat,
            }
        });
        chunk
            .data
            .push(steps)
            .map_err(|error| offset_trajectory(error, first_index))?;
        offset += len;
    }
    Ok(())
}

/// Fills `chunk.rows` from `chunk.row_trajectories`: the rows of each trajectory, in the order
/// they were sampled, are its steps in time order.
fn index_rows<E: Environment, W>(
    chunk: &mut Chunk<E, W>,
    trajectories: &[Trajectory<E::Observation, E::Action>],
) {
    chunk.cursors.clear();
    let mut start = 0;
    for trajectory in trajectories {
        chunk.cursors.push(start);
        start += trajectory.len();
    }
    chunk.rows.clear();
    chunk.rows.resize(start, 0);
    for (row, &trajectory) in chunk.row_trajectories.iter().enumerate() {
        let cursor = &mut chunk.cursors[trajectory];
        chunk.rows[*cursor] = row;
        *cursor += 1;
    }
}

/// Rolls out the trajectories of one chunk one after the other, for policies that gain nothing
/// from batches: each trajectory draws from its own generator in the same order as in
/// lock-step, so the trajectories are the same.
fn roll_out_one_by_one<E, P>(
    environment: &E,
    behavior: &P,
    seed: u64,
    path: &mut [u64],
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    let last = path.len() - 1;
    for (c, trajectory) in trajectories.iter_mut().enumerate() {
        path[last] = (first_index + c) as u64;
        let mut rng = rng_for(seed, path);
        rollout_into(
            environment,
            behavior,
            &mut rng,
            &mut chunk.behavior_workspace,
            trajectory,
        )?;
        for step in &trajectory.steps {
            chunk.row_observations.push(step.observation.clone());
            chunk.row_actions.push(step.action.clone());
            chunk.row_trajectories.push(c);
            chunk.row_target_log_probs.push(step.behavior_log_prob);
        }
    }
    Ok(())
}

/// Runs the trajectories of one chunk in lock-step until each terminates or reaches the
/// horizon. Active trajectories are kept in positions 0..n_active so that the policy sees one
/// contiguous batch per time step.
fn roll_out_chunk<E, P>(
    environment: &E,
    behavior: &P,
    seed: u64,
    path: &mut [u64],
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &mut [Trajectory<E::Observation, E::Action>],
) -> Result<()>
where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    chunk.states.clear();
    chunk.rngs.clear();
    chunk.slots.clear();
    let last = path.len() - 1;
    for (c, trajectory) in trajectories.iter_mut().enumerate() {
        trajectory.clear();
        path[last] = (first_index + c) as u64;
        let mut rng = rng_for(seed, path);
        chunk.states.push(environment.reset(&mut rng));
        chunk.rngs.push(rng);
        chunk.slots.push(c);
    }
    let mut n_active = trajectories.len();
    for _ in 0..environment.horizon() {
        if n_active == 0 {
            break;
        }
        chunk.observations.clear();
        chunk.observations.extend(
            chunk.states[..n_active]
                .iter()
                .map(|s| environment.observe(s)),
        );
        chunk.actions.resize(n_active, E::Action::default());
        chunk.log_probs.resize(n_active, 0.0);
        behavior.sample_batch(
            &chunk.observations,
            &mut chunk.rngs[..n_active],
            &mut chunk.actions[..n_active],
            &mut chunk.log_probs[..n_active],
            &mut chunk.behavior_workspace,
        );
        chunk
            .row_observations
            .extend_from_slice(&chunk.observations);
        chunk
            .row_actions
            .extend_from_slice(&chunk.actions[..n_active]);
        chunk
            .row_trajectories
            .extend_from_slice(&chunk.slots[..n_active]);
        chunk
            .row_target_log_probs
            .extend_from_slice(&chunk.log_probs[..n_active]);
        let mut p = 0;
        while p < n_active {
            let transition =
                environment.step(&mut chunk.states[p], &chunk.actions[p], &mut chunk.rngs[p])?;
            let trajectory = &mut trajectories[chunk.slots[p]];
            trajectory.steps.push(Step {
                observation: chunk.observations[p].clone(),
                action: chunk.actions[p].clone(),
                reward: transition.reward,
                behavior_log_prob: chunk.log_probs[p],
            });
            if transition.terminated {
                trajectory.terminated = true;
                trajectory.final_observation = Some(environment.observe(&chunk.states[p]));
                // Move the last active trajectory into this position; it has not stepped yet.
                n_active -= 1;
                chunk.states.swap(p, n_active);
                chunk.rngs.swap(p, n_active);
                chunk.slots.swap(p, n_active);
                chunk.observations.swap(p, n_active);
                chunk.actions.swap(p, n_active);
                chunk.log_probs.swap(p, n_active);
            } else {
                p += 1;
            }
        }
    }
    for p in 0..n_active {
        trajectories[chunk.slots[p]].final_observation =
            Some(environment.observe(&chunk.states[p]));
    }
    Ok(())
}
