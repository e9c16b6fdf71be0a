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
//!
//! A [`BatchSpec`] says what to collect. The roll-outs are in `rollout`, the MSE-gradient
//! coefficients and weighted gradient of a batch in `gradient`, and what is computed on evenly
//! spaced steps of the last batch (the KL divergence, the support check) in `monitor`.

mod gradient;
mod monitor;
mod rollout;

use std::time::{Duration, Instant};

use ope_core::gradient::OnOverflow;
use ope_core::{
    DifferentiablePolicy, Environment, OffPolicyData, Policy, StepValues, Trajectory,
    UnbiasedEstimator, ValueModel,
};
use rayon::prelude::*;

use crate::Result;
use monitor::MonitoredSteps;
use rollout::Chunk;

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

/// What one batch is: `n_trajectories` episodes of `behavior` in `environment`, trajectory j
/// drawing every random number from `rng_for(seed, &[stream.., j])`, reduced to log-ratios
/// against `evaluation` and, when `model` is given, its v̂ and q̂.
pub struct BatchSpec<'a, E: Environment, P> {
    /// The environment the episodes run in.
    pub environment: &'a E,
    /// πb, the policy that acts.
    pub behavior: &'a P,
    /// πe, whose log-probabilities give the importance ratios.
    pub evaluation: &'a P,
    /// v̂, q̂ for DR, or `None` (both 0).
    pub model: Option<&'a dyn ValueModel<E::Observation, E::Action>>,
    /// DR's start-state control variate, or `None`: see [`InitialStateDraws`].
    pub initial_states: Option<InitialStateDraws<'a>>,
    /// k, the number of trajectories.
    pub n_trajectories: usize,
    /// The run's seed.
    pub seed: u64,
    /// The generator path of the batch: trajectory j uses `[stream.., j]`.
    pub stream: &'a [u64],
    /// Trajectories already run, to take the batch from instead of sampling and stepping
    /// `environment` (ask/tell, [`crate::ask_tell`]): `None` rolls out as usual. A logged batch
    /// is reduced exactly as a rolled-out one: the same chunks, the same lock-step row order (a
    /// trajectory leaves the active positions after its last step, as a terminated one does),
    /// so the same batched policy calls run on the same rows; each step's logged
    /// `behavior_log_prob` is what the estimators read, after it has been checked against
    /// `behavior` ([`crate::Error::BehaviorMismatch`]). It must hold `n_trajectories`
    /// trajectories of at most the horizon's steps.
    pub logged: Option<&'a [Trajectory<E::Observation, E::Action>]>,
}

/// The start-state control variate of DR (SPEC §3.12): the leading term v̂(S₀) of trajectory
/// j's DR value is replaced by the mean of v̂ over `draws` initial states drawn from the
/// environment's reset distribution with the generator `rng_for(seed, &[stream.., j])`, a stream
/// independent of the roll-outs. No policy acts and no environment step is taken for them.
///
/// With v̂ fixed before the batch, E[(1/M) Σ_m v̂(S₀^m)] = E[v̂(S₀)], so the DR value
/// DR − v̂(S₀) + (1/M) Σ_m v̂(S₀^m) stays unbiased; it no longer has E[· | S₀] = v^πe(S₀), which
/// is what lets it go below the floor Var(v^πe(S₀)) of every S₀-conditionally unbiased
/// estimator. Each trajectory draws its own states, so the values of a batch stay independent
/// given the earlier batches. It needs a simulator whose reset can be called on its own, and
/// episodes that take at least one step (a trajectory that began in a terminal state is an
/// error, since its DR value has no v̂(S₀) term to replace).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InitialStateDraws<'a> {
    /// M ≥ 1, the initial states drawn per trajectory.
    pub draws: usize,
    /// The generator path of the draws: trajectory j uses `[stream.., j]`.
    pub stream: &'a [u64],
}

impl<E: Environment, P> Clone for BatchSpec<'_, E, P> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<E: Environment, P> Copy for BatchSpec<'_, E, P> {}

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
    /// Whether coefficients that overflow f64 are an error or are stored scaled (then the
    /// gradient is scaled by the same power of two, and has the true gradient's direction).
    pub on_overflow: OnOverflow,
}

/// Collects batches of trajectories of one environment with policies of class `P`, reusing its
/// buffers from batch to batch.
pub struct Collector<E: Environment, P: Policy<E::Observation, E::Action>> {
    chunks: Vec<Chunk<E, P::Workspace>>,
    n_chunks: usize,
    /// The steps of the last batch that [`Collector::mean_kl_divergence`] and
    /// [`Collector::support_lost`] look at.
    monitored: MonitoredSteps<E>,
    /// How long the last batch took to collect: a batch that took less than
    /// [`PARALLEL_MIN_DURATION`] runs its chunks on one thread.
    last_batch_duration: Duration,
}

/// A batch whose previous batch took less than this to collect runs its chunks one after the
/// other on the calling thread: waking another thread costs more than such work (a
/// 4x4-gridworld batch of 100 trajectories takes about 0.2 ms, one of 1,000 about 2 ms, which
/// two threads collect 1.9× as fast; a cart-pole batch of 500 about 5 ms). Only the scheduling depends on it: the chunks and the order of every sum are the
/// same either way, and so are the results.
pub const PARALLEL_MIN_DURATION: Duration = Duration::from_micros(500);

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
            monitored: MonitoredSteps::default(),
            last_batch_duration: Duration::MAX,
        }
    }

    /// The model's values of the last batch of `n_trajectories` (collected with a model), one
    /// per chunk in order: what [`ope_models::LearnedModel::add_evaluated_batch`] reuses when
    /// the model then learns from the batch.
    pub fn model_values(&self, n_trajectories: usize) -> Vec<&StepValues> {
        self.chunks[..self.n_chunks_of(n_trajectories).min(self.chunks.len())]
            .iter()
            .map(|chunk| &chunk.model_values)
            .collect()
    }

    fn chunk_size(&self, n_trajectories: usize) -> usize {
        n_trajectories.div_ceil(self.n_chunks).max(1)
    }

    fn n_chunks_of(&self, n_trajectories: usize) -> usize {
        n_trajectories.div_ceil(self.chunk_size(n_trajectories))
    }

    /// Rolls out the batch `spec` describes into `batch.trajectories` and fills `batch.data`
    /// with its estimator inputs.
    ///
    /// Chunks run in parallel (unless the last batch took less than [`PARALLEL_MIN_DURATION`]),
    /// each from roll-out to estimator inputs; a policy that
    /// [prefers batches](Policy::prefers_batches) advances a chunk's trajectories in lock-step,
    /// and records its forward passes for [`Collector::accumulate_gradient`]. When the
    /// evaluation policy has [the same distribution](Policy::same_distribution) as the behavior
    /// policy, its log-probabilities are the behavior policy's and are not computed again.
    ///
    /// # Errors
    /// An environment error, or a trajectory whose data the estimators reject (a non-finite
    /// reward, an importance weight that overflows); the first in trajectory order is reported.
    pub fn collect(
        &mut self,
        spec: BatchSpec<'_, E, P>,
        batch: &mut Batch<E::Observation, E::Action>,
    ) -> Result<()> {
        self.collect_chunks(spec, batch, None)
    }

    /// Runs every chunk of the batch (with its share of `request`, if any) and appends their
    /// data to `batch.data` in chunk order.
    fn collect_chunks(
        &mut self,
        spec: BatchSpec<'_, E, P>,
        batch: &mut Batch<E::Observation, E::Action>,
        request: Option<GradientRequest<'_>>,
    ) -> Result<()> {
        if let Some(logged) = spec.logged {
            check_logged_shape(logged, spec.n_trajectories, spec.environment.horizon())?;
        }
        let chunk_size = self.chunk_size(spec.n_trajectories);
        let n_chunks = self.n_chunks_of(spec.n_trajectories);
        while self.chunks.len() < n_chunks {
            self.chunks.push(Chunk::new(spec.behavior, spec.evaluation));
        }
        batch
            .trajectories
            .resize_with(spec.n_trajectories, Trajectory::new);
        let same_distribution = spec.evaluation.same_distribution(spec.behavior);
        let collect_one =
            |c: usize,
             chunk: &mut Chunk<E, P::Workspace>,
             trajectories: &mut [Trajectory<E::Observation, E::Action>]| {
                let first_index = c * chunk_size;
                chunk.error = rollout::collect_chunk(
                    spec,
                    same_distribution,
                    first_index,
                    chunk,
                    trajectories,
                )
                .err();
                chunk.coefficient_error = None;
                if let (None, Some(request)) = (&chunk.error, request) {
                    chunk.coefficient_error = gradient::chunk_coefficients_and_gradient(
                        spec.behavior,
                        request,
                        first_index,
                        chunk,
                    )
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
        self.append_chunk_data(n_chunks, spec.environment.discount(), &mut batch.data)
    }

    /// The first chunk error in chunk order, or the data of every chunk appended to `data`.
    fn append_chunk_data(
        &mut self,
        n_chunks: usize,
        discount: f64,
        data: &mut OffPolicyData,
    ) -> Result<()> {
        for chunk in &mut self.chunks[..n_chunks] {
            if let Some(error) = chunk.error.take() {
                return Err(error);
            }
        }
        if data.discount() != discount {
            *data = OffPolicyData::new(discount)?;
        }
        let parts: Vec<&OffPolicyData> = self.chunks[..n_chunks]
            .iter()
            .map(|chunk| &chunk.data)
            .collect();
        Ok(data.concatenate(&parts)?)
    }
}

/// Refuses a logged batch of the wrong size or with a trajectory longer than the horizon,
/// before any chunk indexes into it.
fn check_logged_shape<O, A>(
    logged: &[Trajectory<O, A>],
    n_trajectories: usize,
    horizon: usize,
) -> Result<()> {
    if logged.len() != n_trajectories {
        return Err(crate::Error::InvalidConfig {
            name: "logged",
            reason: format!(
                "the batch is of {n_trajectories} trajectories, {} were given",
                logged.len()
            ),
        });
    }
    if let Some(j) = logged.iter().position(|h| h.len() > horizon) {
        return Err(crate::Error::InvalidBatch {
            trajectory: j,
            step: horizon,
            reason: format!(
                "it has {} steps, more than the horizon of {horizon}",
                logged[j].len()
            ),
        });
    }
    Ok(())
}
