//! Evenly spaced steps of the last batch, and what is computed on them: the mean KL divergence
//! between two policies and the check that the behavior policy still covers πe.

use ope_core::estimators::MAX_LOG_WEIGHT;
use ope_core::{DifferentiablePolicy, Environment};

use super::Collector;
use super::rollout::Chunk;

/// The steps monitored by [`Collector::mean_kl_divergence`] and [`Collector::support_lost`],
/// gathered from the last batch.
pub(super) struct MonitoredSteps<E: Environment> {
    observations: Vec<E::Observation>,
    actions: Vec<E::Action>,
    /// log πe of each.
    targets: Vec<f64>,
    /// log πb of each, for the support check.
    log_probs: Vec<f64>,
}

impl<E: Environment> Default for MonitoredSteps<E> {
    fn default() -> Self {
        Self {
            observations: Vec::new(),
            actions: Vec::new(),
            targets: Vec::new(),
            log_probs: Vec::new(),
        }
    }
}

/// The stride of up to `max_states` steps evenly spaced through a batch of `total` steps, in
/// trajectory order (every stride-th one, from the first).
fn monitored_stride(total: usize, max_states: usize) -> Option<usize> {
    (total > 0 && max_states > 0).then(|| total.div_ceil(max_states))
}

impl<E, P> Collector<E, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// The observations of up to `max_states` steps of the last batch (`n_trajectories`
    /// trajectories), evenly spaced through it in trajectory order: every ⌈steps/max_states⌉-th
    /// step from the first. The same states as [`Collector::mean_kl_divergence`] and
    /// [`Collector::support_lost`] look at, for example for a Fisher matrix.
    pub fn monitored_observations(
        &mut self,
        n_trajectories: usize,
        max_states: usize,
    ) -> &[E::Observation] {
        self.gather_monitored(n_trajectories, max_states);
        &self.monitored.observations
    }

    /// Gathers the observations, actions and πe log-probabilities of the monitored steps of the
    /// last batch; returns how many there are.
    fn gather_monitored(&mut self, n_trajectories: usize, max_states: usize) -> usize {
        let n_chunks = self.n_chunks_of(n_trajectories);
        let (chunks, monitored) = (&self.chunks[..n_chunks], &mut self.monitored);
        monitored.observations.clear();
        monitored.actions.clear();
        monitored.targets.clear();
        let total: usize = chunks.iter().map(Chunk::n_rows).sum();
        let Some(stride) = monitored_stride(total, max_states) else {
            return 0;
        };
        let mut offset = 0usize;
        for chunk in chunks {
            let first = offset.div_ceil(stride) * stride;
            for index in (first..offset + chunk.n_rows()).step_by(stride) {
                let row = chunk.row(index - offset);
                monitored
                    .observations
                    .push(chunk.row_observations[row].clone());
                monitored.actions.push(chunk.row_actions[row].clone());
                monitored.targets.push(chunk.row_target_log_probs[row]);
            }
            offset += chunk.n_rows();
        }
        monitored.observations.len()
    }

    /// The mean of KL(`first`(·|s) ‖ `second`(·|s)) over the monitored states of the last batch
    /// (see [`Collector::monitored_observations`]); `None` if the policy class has no
    /// closed-form KL or there are no states. Any two policies of the class will do: BPG passes
    /// πe and πb.
    pub fn mean_kl_divergence(
        &mut self,
        first: &P,
        second: &P,
        n_trajectories: usize,
        max_states: usize,
    ) -> Option<f64> {
        let count = self
            .monitored_observations(n_trajectories, max_states)
            .len();
        if count == 0 {
            return None;
        }
        let sum = first.kl_divergence_sum(
            second,
            &self.monitored.observations,
            &mut self.chunks[0].evaluation_workspace,
        )?;
        Some(sum / count as f64)
    }

    /// Whether `behavior` gives an action of the last batch that the evaluation policy takes so
    /// little probability that the importance ratio of that single step would exceed
    /// e^[`MAX_LOG_WEIGHT`]: a sign that the behavior policy has (numerically) stopped
    /// covering πe. When the policy class can enumerate its table
    /// ([`ope_core::Policy::max_log_ratio`]), every state and action is checked, visited or
    /// not; otherwise the monitored steps of the last batch (`n_trajectories` trajectories, up
    /// to `max_states`), in one batched call.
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
        let monitored = &mut self.monitored;
        // Only steps πe can take matter.
        let mut kept = 0;
        for i in 0..monitored.targets.len() {
            if monitored.targets[i].is_finite() {
                monitored.observations.swap(kept, i);
                monitored.actions.swap(kept, i);
                monitored.targets.swap(kept, i);
                kept += 1;
            }
        }
        if kept == 0 {
            return false;
        }
        monitored.log_probs.resize(kept, 0.0);
        behavior.log_prob_batch(
            &monitored.observations[..kept],
            &monitored.actions[..kept],
            &mut monitored.log_probs,
            &mut self.chunks[0].behavior_workspace,
        );
        monitored.targets[..kept]
            .iter()
            .zip(&monitored.log_probs)
            .any(|(target, log_prob)| {
                let log_ratio = target - log_prob;
                log_ratio.is_nan() || log_ratio > MAX_LOG_WEIGHT
            })
    }
}

#[cfg(test)]
mod tests {
    use ope_core::seeding::rng_for;
    use ope_envs::Gridworld;
    use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};

    use crate::collect::{Batch, BatchSpec, Collector};

    /// The observations of every step of `batch`, trajectories laid end to end.
    fn all_observations<O: Clone, A>(batch: &Batch<O, A>) -> Vec<O> {
        batch
            .trajectories
            .iter()
            .flat_map(|h| h.steps.iter().map(|step| step.observation.clone()))
            .collect()
    }

    #[test]
    fn monitored_observations_are_every_stride_th_step_in_trajectory_order() {
        // 7 trajectories in 3 chunks of 3, 3 and 1; whatever the chunking, the monitored states
        // are steps 0, s, 2s, … of the batch's trajectories laid end to end, s = ⌈steps / 40⌉.
        let gridworld = Gridworld::deterministic();
        let uniform = SoftmaxTable::uniform(gridworld.n_states(), 4).unwrap();
        let mut collector = Collector::new(3);
        let mut batch = Batch::new();
        let spec = BatchSpec {
            environment: &gridworld,
            behavior: &uniform,
            evaluation: &uniform,
            model: None,
            initial_states: None,
            n_trajectories: 7,
            seed: 5,
            stream: &[9],
            logged: None,
        };
        collector.collect(spec, &mut batch).unwrap();
        let all = all_observations(&batch);
        let stride = all.len().div_ceil(40);
        let expected: Vec<usize> = all.iter().copied().step_by(stride).collect();
        assert!(expected.len() <= 40 && expected.len() >= 20);
        assert_eq!(collector.monitored_observations(7, 40), expected);
        assert_eq!(collector.monitored_observations(7, all.len() + 5), all);
        // What the natural rule asks for by default: every step.
        assert_eq!(collector.monitored_observations(7, usize::MAX), all);
        assert!(collector.monitored_observations(7, 0).is_empty());
    }

    #[test]
    fn monitored_observations_of_a_lock_step_batch_are_in_trajectory_order_too() {
        // A neural policy advances a chunk's trajectories in lock-step (rows in time order); the
        // monitored states are still read in trajectory order.
        let cartpole = ope_envs::CartPoleSwingUp::default();
        let config = MlpConfig::new(4, 1).with_hidden_sizes(vec![8]);
        let policy = GaussianMlp::new(config, &mut rng_for(3, &[])).unwrap();
        let mut collector = Collector::new(2);
        let mut batch = Batch::new();
        let spec = BatchSpec {
            environment: &cartpole,
            behavior: &policy,
            evaluation: &policy,
            model: None,
            initial_states: None,
            n_trajectories: 3,
            seed: 1,
            stream: &[],
            logged: None,
        };
        collector.collect(spec, &mut batch).unwrap();
        let all = all_observations(&batch);
        let stride = all.len().div_ceil(100);
        let expected: Vec<[f64; 4]> = all.iter().copied().step_by(stride).collect();
        assert_eq!(collector.monitored_observations(3, 100), expected);
    }
}
