//! The Fisher-vector product F·v TRPO's conjugate gradient runs on: one forward-mode pass
//! (J v, the tangents of every layer) and one backward pass (Jᵀ M J v).

use super::tape::same_bits;
use super::workspace::reserve;
use super::{GaussianMlp, MlpWorkspace};
use crate::kernels;

impl GaussianMlp {
    /// The Fisher-vector product F·v of the mean Fisher information over the observations,
    /// F = (1/n) Σ_i J_iᵀ M J_i, with J_i the Jacobian of (μ(o_i), log σ) with respect to θ and
    /// M = diag(1/σ², 2) the Fisher information of a Gaussian in its mean and log σ. F is the
    /// Hessian at θ' = θ of the mean KL(πθ ‖ πθ'), which is how TRPO uses it. Computed exactly
    /// by one forward-mode pass (J v) and one backward pass (Jᵀ M J v), and written into `out`
    /// (overwritten, length n_parameters).
    ///
    /// # Panics
    /// If `vector.len()` or `out.len()` is not n_parameters, or an observation has the wrong
    /// length.
    pub fn fisher_vector_product<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        vector: &[f64],
        out: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let n_parameters = self.parameters.len();
        assert_eq!(vector.len(), n_parameters, "vector length");
        assert_eq!(out.len(), n_parameters, "output length");
        out.fill(0.0);
        let n = observations.len();
        if n == 0 {
            return;
        }
        if !self.holds_forward(observations, workspace) {
            self.forward(observations, workspace);
        }
        self.forward_tangents(n, vector, workspace);
        self.mean_tangents_to_upstream(n, workspace);
        // The log σ block: (1/n) Σ_i 2 v_logσ = 2 v_logσ.
        for j in 0..self.config.action_dim {
            out[self.log_std_offset + j] = 2.0 * vector[self.log_std_offset + j];
        }
        self.backward(n, workspace, out);
    }

    /// Whether the workspace's `input` and `hidden` are this policy's full forward pass over
    /// exactly `observations` (its `mean` may have been overwritten since: the product does not
    /// read it).
    fn holds_forward<O: AsRef<[f64]>>(&self, observations: &[O], workspace: &MlpWorkspace) -> bool {
        let (held, d_obs) = (&workspace.held, self.config.observation_dim);
        held.rows == observations.len()
            && held.activation == self.config.activation
            && held.hidden_sizes == self.config.hidden_sizes
            && same_bits(&held.parameters, &self.parameters)
            && workspace.input[..held.rows * d_obs]
                .chunks_exact(d_obs)
                .zip(observations)
                .all(|(row, observation)| same_bits(row, observation.as_ref()))
    }

    /// Forward mode, after [`Self::forward`] on the n rows: `workspace.tangent[l]` becomes the
    /// tangent of layer l's output in the direction `vector` (θ's layout),
    /// ẏ = ẋ·W + x·Ẇ + ḃ, then through the non-linearity ȧ = f′(z) ẏ; the last layer's is μ̇.
    pub(super) fn forward_tangents(&self, n: usize, vector: &[f64], workspace: &mut MlpWorkspace) {
        let n_layers = self.layers.len();
        if workspace.tangent.len() < n_layers {
            workspace.tangent.resize_with(n_layers, Vec::new);
        }
        for (l, layer) in self.layers.iter().enumerate() {
            let (below, here) = workspace.tangent.split_at_mut(l);
            let out_tangent = &mut here[0];
            reserve(out_tangent, n * layer.d_out);
            let out_tangent = &mut out_tangent[..n * layer.d_out];
            let input = if l == 0 {
                &workspace.input[..n * layer.d_in]
            } else {
                &workspace.hidden[l - 1][..n * layer.d_in]
            };
            // x·Ẇ + ḃ
            kernels::dense_forward(
                input,
                n,
                layer.weights(vector),
                layer.bias(vector),
                out_tangent,
            );
            if l > 0 {
                // + ẋ·W
                let in_tangent = &below[l - 1][..n * layer.d_in];
                kernels::dense_accumulate(
                    in_tangent,
                    n,
                    layer.weights(&self.parameters),
                    layer.d_out,
                    out_tangent,
                );
            }
            if l + 1 < n_layers {
                let activations = &workspace.hidden[l][..n * layer.d_out];
                self.config
                    .activation
                    .times_derivative(out_tangent, activations);
            }
        }
    }

    /// M's mean block applied to μ̇, averaged: `workspace.upstream` = (1/n) μ̇ / σ², row by row,
    /// the upstream gradient of the backward pass that gives Jᵀ M J v.
    fn mean_tangents_to_upstream(&self, n: usize, workspace: &mut MlpWorkspace) {
        let d = self.config.action_dim;
        let scale = 1.0 / n as f64;
        let mean_tangent = &workspace.tangent[self.layers.len() - 1];
        for r in 0..n {
            for j in 0..d {
                let inv_var = self.inv_std[j] * self.inv_std[j];
                workspace.upstream[r * d + j] = scale * mean_tangent[r * d + j] * inv_var;
            }
        }
    }
}
