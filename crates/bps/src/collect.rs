//! Reproducible, parallel collection of batches of trajectories.
//!
//! A batch of k trajectories is split into a fixed number of chunks (independent of the number
//! of threads). Within a chunk the trajectories advance in lock-step, one time step at a time, so
//! a policy that is cheaper in bulk (a neural network) evaluates all of them with one batched
//! call. Trajectory j of a batch draws every random number — initial state, actions,
//! transitions — from its own generator, `rng_for(seed, &[stream..., j])`, and every reduction
//! runs in chunk order, so a batch is bit-identical whatever the number of threads.

use ope_core::estimators::MAX_LOG_WEIGHT;
use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{
    DifferentiablePolicy, Environment, OffPolicyData, OffPolicyStep, Policy, Step, Trajectory,
    ValueModel,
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
    /// All steps of the chunk's trajectories, flat, in trajectory order.
    flat_observations: Vec<E::Observation>,
    flat_actions: Vec<E::Action>,
    flat_target_log_probs: Vec<f64>,
    behavior_workspace: W,
    evaluation_workspace: W,
    gradient: Vec<f64>,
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

/// Collects batches of trajectories of one environment with policies of class `P`, reusing its
/// buffers from batch to batch.
pub struct Collector<E: Environment, P: Policy<E::Observation, E::Action>> {
    chunks: Vec<Chunk<E, P::Workspace>>,
    n_chunks: usize,
}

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
        }
    }

    fn chunk_size(&self, n_trajectories: usize) -> usize {
        n_trajectories.div_ceil(self.n_chunks).max(1)
    }

    /// Rolls out `n_trajectories` episodes of `behavior` into `batch.trajectories`, trajectory j
    /// seeded by `rng_for(seed, &[stream.., j])`, and fills `batch.data` with the log-ratios
    /// against `evaluation` and, when `model` is given, its v̂ and q̂.
    ///
    /// # Errors
    /// An environment error, or a trajectory whose data the estimators reject (a non-finite
    /// reward, an importance weight that overflows).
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
                flat_observations: Vec::new(),
                flat_actions: Vec::new(),
                flat_target_log_probs: Vec::new(),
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
        self.chunks[..n_chunks]
            .par_iter_mut()
            .zip(batch.trajectories.par_chunks_mut(chunk_size))
            .enumerate()
            .try_for_each(|(c, (chunk, trajectories))| {
                let mut path = path.clone();
                roll_out_chunk(
                    environment,
                    behavior,
                    seed,
                    &mut path,
                    c * chunk_size,
                    chunk,
                    trajectories,
                )?;
                flatten_chunk(evaluation, chunk, trajectories);
                Ok::<(), Error>(())
            })?;

        // Estimator inputs, sequentially in trajectory order.
        if batch.data.discount() != environment.discount() {
            batch.data = OffPolicyData::new(environment.discount())?;
        }
        batch.data.clear();
        let horizon = environment.horizon();
        for (c, trajectories) in batch.trajectories.chunks(chunk_size).enumerate() {
            let chunk = &self.chunks[c];
            let mut offset = 0;
            for trajectory in trajectories {
                let targets = &chunk.flat_target_log_probs[offset..offset + trajectory.len()];
                offset += trajectory.len();
                let steps = trajectory.steps.iter().zip(targets).enumerate().map(
                    |(t, (step, &target_log_prob))| {
                        let (v_hat, q_hat) = match model {
                            Some(model) => (
                                model.state_value(&step.observation, horizon - t),
                                model.action_value(&step.observation, &step.action, horizon - t),
                            ),
                            None => (0.0, 0.0),
                        };
                        OffPolicyStep {
                            reward: step.reward,
                            log_ratio: target_log_prob - step.behavior_log_prob,
                            v_hat,
                            q_hat,
                        }
                    },
                );
                batch.data.push(steps)?;
            }
        }
        Ok(())
    }

    /// grad = Σ_{j,i} weights\[·\] ∇θ log πθ(A_{j,i}|S_{j,i}) over the steps of the last batch
    /// collected, with `weights` aligned with `batch.data.all_steps()`. Chunks run in parallel
    /// and their sums are added in chunk order.
    ///
    /// # Panics
    /// If `weights` does not have one entry per step of the last batch or `grad` is not of the
    /// policy's parameter length.
    pub fn accumulate_gradient(
        &mut self,
        policy: &P,
        n_trajectories: usize,
        weights: &[f64],
        grad: &mut [f64],
    ) {
        let chunk_size = self.chunk_size(n_trajectories);
        let n_chunks = n_trajectories.div_ceil(chunk_size);
        let mut start = 0;
        let mut ranges = Vec::with_capacity(n_chunks);
        for chunk in &self.chunks[..n_chunks] {
            let end = start + chunk.flat_observations.len();
            ranges.push(start..end);
            start = end;
        }
        assert_eq!(
            start,
            weights.len(),
            "one weight per step of the last batch"
        );
        self.chunks[..n_chunks]
            .par_iter_mut()
            .zip(ranges)
            .for_each(|(chunk, range)| {
                chunk.gradient.clear();
                chunk.gradient.resize(grad.len(), 0.0);
                policy.add_weighted_grad_log_probs(
                    &chunk.flat_observations,
                    &chunk.flat_actions,
                    &weights[range],
                    &mut chunk.gradient,
                    &mut chunk.behavior_workspace,
                );
            });
        grad.fill(0.0);
        for chunk in &self.chunks[..n_chunks] {
            for (g, c) in grad.iter_mut().zip(&chunk.gradient) {
                *g += c;
            }
        }
    }

    /// The mean of KL(πe(·|s) ‖ πb(·|s)) over up to `max_states` states of the last batch,
    /// evenly spaced through it; `None` if the policy class has no closed-form KL.
    pub fn mean_kl_divergence(
        &mut self,
        evaluation: &P,
        behavior: &P,
        n_trajectories: usize,
        max_states: usize,
    ) -> Option<f64> {
        let chunk_size = self.chunk_size(n_trajectories);
        let n_chunks = n_trajectories.div_ceil(chunk_size);
        let total: usize = self.chunks[..n_chunks]
            .iter()
            .map(|c| c.flat_observations.len())
            .sum();
        if total == 0 || max_states == 0 {
            return None;
        }
        let stride = total.div_ceil(max_states);
        let (mut sum, mut count) = (0.0, 0usize);
        let mut index = 0usize;
        for chunk in &mut self.chunks[..n_chunks] {
            for observation in &chunk.flat_observations {
                if index % stride == 0 {
                    sum += evaluation.kl_divergence(
                        behavior,
                        observation,
                        &mut chunk.evaluation_workspace,
                    )?;
                    count += 1;
                }
                index += 1;
            }
        }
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
    /// covering πe. Checks up to `max_states` steps, evenly spaced through the batch.
    pub fn support_lost(&mut self, behavior: &P, n_trajectories: usize, max_states: usize) -> bool {
        let chunk_size = self.chunk_size(n_trajectories);
        let n_chunks = n_trajectories.div_ceil(chunk_size);
        let total: usize = self.chunks[..n_chunks]
            .iter()
            .map(|c| c.flat_observations.len())
            .sum();
        if total == 0 || max_states == 0 {
            return false;
        }
        let stride = total.div_ceil(max_states);
        let mut index = 0usize;
        for chunk in &mut self.chunks[..n_chunks] {
            for ((observation, action), &target) in chunk
                .flat_observations
                .iter()
                .zip(&chunk.flat_actions)
                .zip(&chunk.flat_target_log_probs)
            {
                if index % stride == 0 && target.is_finite() {
                    let log_prob =
                        behavior.log_prob(observation, action, &mut chunk.behavior_workspace);
                    let log_ratio = target - log_prob;
                    if log_ratio.is_nan() || log_ratio > MAX_LOG_WEIGHT {
                        return true;
                    }
                }
                index += 1;
            }
        }
        false
    }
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

/// Copies the chunk's steps into flat buffers and evaluates the evaluation policy on all of
/// them in one batched call.
fn flatten_chunk<E, P>(
    evaluation: &P,
    chunk: &mut Chunk<E, P::Workspace>,
    trajectories: &[Trajectory<E::Observation, E::Action>],
) where
    E: Environment,
    P: Policy<E::Observation, E::Action>,
{
    chunk.flat_observations.clear();
    chunk.flat_actions.clear();
    for trajectory in trajectories {
        for step in &trajectory.steps {
            chunk.flat_observations.push(step.observation.clone());
            chunk.flat_actions.push(step.action.clone());
        }
    }
    chunk
        .flat_target_log_probs
        .resize(chunk.flat_observations.len(), 0.0);
    evaluation.log_prob_batch(
        &chunk.flat_observations,
        &chunk.flat_actions,
        &mut chunk.flat_target_log_probs,
        &mut chunk.evaluation_workspace,
    );
}
