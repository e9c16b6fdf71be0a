//! The KL divergence between two Gaussian MLPs over a batch of observations, in closed form,
//! and its gradient with respect to the second policy's parameters: TRPO's trust region.

use super::{GaussianMlp, MlpWorkspace};

impl GaussianMlp {
    /// The mean over the observations of KL(self(·|o) ‖ other(·|o)), in closed form for two
    /// diagonal Gaussians:
    ///
    /// KL = Σ_j [ log σ'_j − log σ_j + (σ_j² + (μ_j − μ'_j)²) / (2 σ'_j²) − ½ ].
    ///
    /// This is TRPO's trust-region constraint, with `self` the old policy. 0 for no observations.
    ///
    /// # Panics
    /// If the policies have different observation or action dimensions.
    pub fn mean_kl_divergence<O: AsRef<[f64]>>(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
    ) -> f64 {
        let n = observations.len();
        if n == 0 {
            return 0.0;
        }
        self.kl_divergence_total(other, observations, workspace) / n as f64
    }

    /// Σ_i KL(self(·|o_i) ‖ other(·|o_i)) in order: two batched forward passes, then the closed
    /// form row by row (each row the same number as for that observation alone). 0 for no
    /// observations.
    pub(super) fn kl_divergence_total<O: AsRef<[f64]>>(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
    ) -> f64 {
        let n = observations.len();
        if n == 0 {
            return 0.0;
        }
        let d = self.check_same_io(other);
        self.forward_means(observations, workspace, false);
        workspace.scratch[..n * d].copy_from_slice(&workspace.mean[..n * d]);
        other.forward_means(observations, workspace, false);
        let mut total = 0.0;
        for (mean, other_mean) in workspace.scratch[..n * d]
            .chunks_exact(d)
            .zip(workspace.mean[..n * d].chunks_exact(d))
        {
            total += self.kl_row(other, mean, other_mean);
        }
        total
    }

    /// Panics unless both policies map the same observations to the same actions; returns
    /// action_dim.
    pub(super) fn check_same_io(&self, other: &Self) -> usize {
        assert!(
            self.config.observation_dim == other.config.observation_dim
                && self.config.action_dim == other.config.action_dim,
            "KL between Gaussian MLPs of different shapes ({}→{} and {}→{})",
            self.config.observation_dim,
            self.config.action_dim,
            other.config.observation_dim,
            other.config.action_dim
        );
        self.config.action_dim
    }

    /// KL(self(·|o) ‖ other(·|o)) for one observation, from the two mean rows.
    fn kl_row(&self, other: &Self, mean: &[f64], other_mean: &[f64]) -> f64 {
        let mut kl = 0.0;
        for j in 0..mean.len() {
            let diff = (mean[j] - other_mean[j]) * other.inv_std[j];
            let ratio = self.std[j] * other.inv_std[j];
            kl +=
                other.log_std()[j] - self.log_std()[j] + 0.5 * (ratio * ratio + diff * diff) - 0.5;
        }
        kl
    }

    /// grad += ∇θ' of the mean KL(old(·|o) ‖ self_θ'(·|o)) over the observations, the
    /// gradient with respect to the *second* policy's parameters (`self`), which is what
    /// TRPO's line search and a KL penalty need:
    ///
    /// ∂KL/∂μ'_j = (μ'_j − μ_j) / σ'_j², ∂KL/∂log σ'_j = 1 − (σ_j² + (μ_j − μ'_j)²) / σ'_j².
    ///
    /// # Panics
    /// If the shapes differ or `grad.len() != n_parameters`.
    pub fn add_kl_gradient<O: AsRef<[f64]>>(
        &self,
        old: &Self,
        observations: &[O],
        grad: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let n = observations.len();
        assert_eq!(grad.len(), self.parameters.len(), "gradient buffer length");
        if n == 0 {
            return;
        }
        let d = self.check_same_io(old);
        old.forward_means(observations, workspace, false);
        workspace.scratch[..n * d].copy_from_slice(&workspace.mean[..n * d]);
        self.forward(observations, workspace);
        let scale = 1.0 / n as f64;
        for r in 0..n {
            for j in 0..d {
                let (m_old, m_new) = (workspace.scratch[r * d + j], workspace.mean[r * d + j]);
                let inv_var = self.inv_std[j] * self.inv_std[j];
                workspace.upstream[r * d + j] = scale * (m_new - m_old) * inv_var;
                let ratio = old.std[j] * self.inv_std[j];
                let diff = (m_old - m_new) * self.inv_std[j];
                grad[self.log_std_offset + j] += scale * (1.0 - ratio * ratio - diff * diff);
            }
        }
        self.backward(n, workspace, grad);
    }
}
