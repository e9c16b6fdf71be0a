//! [`GaussianMlp`] as an [`ope_core::Policy`] and [`ope_core::DifferentiablePolicy`] over any
//! observation `O: AsRef<[f64]>` and action [`ContinuousAction`]: thin adapters over the
//! batched forward and backward passes.

use ope_core::space::Space;
use ope_core::{DifferentiablePolicy, Policy};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

use super::{GaussianMlp, MlpWorkspace};
use crate::action::ContinuousAction;

impl<O, A> Policy<O, A> for GaussianMlp
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    type Workspace = MlpWorkspace;

    fn workspace(&self) -> MlpWorkspace {
        MlpWorkspace::default()
    }

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Continuous(self.config.observation_dim))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Continuous(self.config.action_dim))
    }

    /// A batch of observations shares each layer's matrix product.
    fn prefers_batches(&self) -> bool {
        true
    }

    fn log_prob(&self, observation: &O, action: &A, workspace: &mut MlpWorkspace) -> f64 {
        let mut out = [0.0];
        self.log_prob_batch(
            std::slice::from_ref(observation),
            std::slice::from_ref(action),
            &mut out,
            workspace,
        );
        out[0]
    }

    /// a = μ(o) + σ ⊙ ε with ε ~ N(0, I) drawn component by component with `StandardNormal`.
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &O,
        rng: &mut R,
        workspace: &mut MlpWorkspace,
    ) -> (A, f64) {
        self.forward_means(std::slice::from_ref(observation), workspace, false);
        let d = self.config.action_dim;
        for j in 0..d {
            let noise: f64 = rng.sample(StandardNormal);
            workspace.scratch[j] = workspace.mean[j] + self.std[j] * noise;
        }
        let action = A::from_slice(&workspace.scratch[..d]);
        let log_prob = self.log_density(&workspace.mean[..d], action.as_slice());
        (action, log_prob)
    }

    /// One forward pass for the whole batch, then the log-densities row by row.
    fn log_prob_batch(
        &self,
        observations: &[O],
        actions: &[A],
        log_probs: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        assert_eq!(
            observations.len(),
            actions.len(),
            "one action per observation"
        );
        assert_eq!(
            observations.len(),
            log_probs.len(),
            "one output per observation"
        );
        self.forward_means(observations, workspace, false);
        let d = self.config.action_dim;
        for ((mean, action), out) in workspace.mean.chunks_exact(d).zip(actions).zip(log_probs) {
            let action = action.as_slice();
            self.check_action(action);
            *out = self.log_density(mean, action);
        }
    }

    /// One forward pass for the whole batch; then, row by row, the noise from that row's
    /// generator, so the i-th action depends only on `rngs[i]` and o_i.
    fn sample_batch<R: Rng>(
        &self,
        observations: &[O],
        rngs: &mut [R],
        actions: &mut [A],
        log_probs: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        assert_eq!(
            observations.len(),
            rngs.len(),
            "one generator per observation"
        );
        assert_eq!(
            observations.len(),
            actions.len(),
            "one action per observation"
        );
        assert_eq!(
            observations.len(),
            log_probs.len(),
            "one output per observation"
        );
        let record = self.start_record(workspace);
        self.forward_means(observations, workspace, record);
        let d = self.config.action_dim;
        let noise = &mut workspace.scratch[..d];
        for (((mean, rng), action), out) in workspace
            .mean
            .chunks_exact(d)
            .zip(rngs.iter_mut())
            .zip(actions.iter_mut())
            .zip(log_probs.iter_mut())
        {
            for ((x, &m), &s) in noise.iter_mut().zip(mean).zip(&self.std) {
                let e: f64 = rng.sample(StandardNormal);
                *x = m + s * e;
            }
            action.assign(noise);
            *out = self.log_density(mean, action.as_slice());
        }
    }

    /// Closed form for two diagonal Gaussians; see [`GaussianMlp::mean_kl_divergence`].
    ///
    /// # Panics
    /// If the policies have different observation or action dimensions.
    fn kl_divergence(
        &self,
        other: &Self,
        observation: &O,
        workspace: &mut MlpWorkspace,
    ) -> Option<f64> {
        Some(self.mean_kl_divergence(other, std::slice::from_ref(observation), workspace))
    }

    /// Two batched forward passes, then the closed form row by row, summed in order.
    ///
    /// # Panics
    /// If the policies have different observation or action dimensions.
    fn kl_divergence_sum(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
    ) -> Option<f64> {
        Some(self.kl_divergence_total(other, observations, workspace))
    }

    /// The same architecture and the same θ.
    fn same_distribution(&self, other: &Self) -> bool {
        self.config == other.config && self.parameters == other.parameters
    }
}

impl<O, A> DifferentiablePolicy<O, A> for GaussianMlp
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    fn parameters(&self) -> &[f64] {
        &self.parameters
    }

    /// Replaces θ; fails (leaving the policy unchanged) for a wrong length, a non-finite value
    /// or a log σ outside \[−700, 700\].
    fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        self.set_parameters_checked(parameters)
    }

    fn n_parameters(&self) -> usize {
        self.parameters.len()
    }

    /// Keeps the inputs, hidden activations and means of the following `sample_batch` calls on
    /// this workspace, so that the weighted gradient over the same rows skips its forward pass.
    fn start_recording(&self, workspace: &mut MlpWorkspace) {
        workspace.tape.start();
    }

    fn stop_recording(&self, workspace: &mut MlpWorkspace) {
        workspace.tape.stop();
    }

    /// [`GaussianMlp::fisher_vector_product`]: exact, by one forward-mode and one backward pass.
    fn fisher_vector_product(
        &self,
        observations: &[O],
        vector: &[f64],
        out: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) -> Option<()> {
        GaussianMlp::fisher_vector_product(self, observations, vector, out, workspace);
        Some(())
    }

    fn add_grad_log_prob(
        &self,
        observation: &O,
        action: &A,
        weight: f64,
        grad: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        self.add_weighted_grad_log_probs(
            std::slice::from_ref(observation),
            std::slice::from_ref(action),
            &[weight],
            grad,
            workspace,
        );
    }

    /// One forward pass and one backward pass for the whole batch:
    /// ∂ log π/∂μ_j = (a_j − μ_j)/σ_j², ∂ log π/∂log σ_j = z_j² − 1 with z_j = (a_j − μ_j)/σ_j,
    /// each row scaled by its weight, then back-propagated through the layers.
    fn add_weighted_grad_log_probs(
        &self,
        observations: &[O],
        actions: &[A],
        weights: &[f64],
        grad: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        self.add_weighted_scores(observations, actions, weights, grad, workspace);
    }
}
