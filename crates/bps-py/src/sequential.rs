//! [`Sequential`]: a policy that makes the collector roll trajectories out one at a time.
//!
//! A Python environment is one stateful object, so it can hold one episode at a time; the
//! collector's lock-step roll-outs (for policies that [prefer batches](Policy::prefers_batches))
//! would interleave episodes. (A gymnasium vector environment holds one episode per copy and
//! asks for lock-step groups itself, `Environment::episodes_per_call`.) Everything else is delegated, so the numbers are the policy's own
//! (the `Policy` contract: batched and single-sample methods agree).

use ope_core::{DifferentiablePolicy, Policy, Result};
use rand::Rng;

/// `P`, with [`Policy::prefers_batches`] false; saved as `P` is (an ask/tell state).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub(crate) struct Sequential<P>(pub(crate) P);

impl<O, A, P: Policy<O, A>> Policy<O, A> for Sequential<P> {
    type Workspace = P::Workspace;

    fn workspace(&self) -> Self::Workspace {
        self.0.workspace()
    }

    fn log_prob(&self, observation: &O, action: &A, workspace: &mut Self::Workspace) -> f64 {
        self.0.log_prob(observation, action, workspace)
    }

    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &O,
        rng: &mut R,
        workspace: &mut Self::Workspace,
    ) -> (A, f64) {
        self.0.sample(observation, rng, workspace)
    }

    fn prefers_batches(&self) -> bool {
        false
    }

    fn log_prob_batch(
        &self,
        observations: &[O],
        actions: &[A],
        log_probs: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        self.0
            .log_prob_batch(observations, actions, log_probs, workspace)
    }

    fn sample_batch<R: Rng>(
        &self,
        observations: &[O],
        rngs: &mut [R],
        actions: &mut [A],
        log_probs: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        self.0
            .sample_batch(observations, rngs, actions, log_probs, workspace)
    }

    fn kl_divergence(
        &self,
        other: &Self,
        observation: &O,
        workspace: &mut Self::Workspace,
    ) -> Option<f64> {
        self.0.kl_divergence(&other.0, observation, workspace)
    }

    fn kl_divergence_sum(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut Self::Workspace,
    ) -> Option<f64> {
        self.0.kl_divergence_sum(&other.0, observations, workspace)
    }

    fn max_log_ratio(&self, other: &Self) -> Option<f64> {
        self.0.max_log_ratio(&other.0)
    }

    fn same_distribution(&self, other: &Self) -> bool {
        self.0.same_distribution(&other.0)
    }
}

impl<O, A, P: DifferentiablePolicy<O, A>> DifferentiablePolicy<O, A> for Sequential<P> {
    fn parameters(&self) -> &[f64] {
        self.0.parameters()
    }

    fn set_parameters(&mut self, parameters: &[f64]) -> Result<()> {
        self.0.set_parameters(parameters)
    }

    fn n_parameters(&self) -> usize {
        self.0.n_parameters()
    }

    fn add_grad_log_prob(
        &self,
        observation: &O,
        action: &A,
        weight: f64,
        grad: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        self.0
            .add_grad_log_prob(observation, action, weight, grad, workspace)
    }

    fn start_recording(&self, workspace: &mut Self::Workspace) {
        self.0.start_recording(workspace)
    }

    fn stop_recording(&self, workspace: &mut Self::Workspace) {
        self.0.stop_recording(workspace)
    }

    fn fisher_vector_product(
        &self,
        observations: &[O],
        vector: &[f64],
        out: &mut [f64],
        workspace: &mut Self::Workspace,
    ) -> Option<()> {
        self.0
            .fisher_vector_product(observations, vector, out, workspace)
    }

    fn add_weighted_grad_log_probs(
        &self,
        observations: &[O],
        actions: &[A],
        weights: &[f64],
        grad: &mut [f64],
        workspace: &mut Self::Workspace,
    ) {
        self.0
            .add_weighted_grad_log_probs(observations, actions, weights, grad, workspace)
    }
}
