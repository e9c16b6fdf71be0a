//! The network's passes for an output head other than the Gaussian one: the outputs of a
//! batch, pairs of outputs of two networks, the weighted backward pass
//! ([`GaussianMlp::add_weighted_head_scores`], in `backward`) and the Fisher-vector product
//! for a caller's metric. [`crate::CategoricalMlp`] is a softmax head on these.

use super::{GaussianMlp, MlpWorkspace};

impl GaussianMlp {
    /// The network's outputs (the means, n × action_dim) for the observations; with `record`,
    /// appended to the workspace's tape while it records (see
    /// [`ope_core::DifferentiablePolicy::start_recording`]).
    pub(crate) fn head_outputs<'w, O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        workspace: &'w mut MlpWorkspace,
        record: bool,
    ) -> &'w [f64] {
        let record = record && self.start_record(workspace);
        self.forward_means(observations, workspace, record);
        &workspace.mean[..observations.len() * self.config.action_dim]
    }

    /// Calls `row(output, other_output)` for each observation in order, with the outputs of
    /// `self` and of `other` (two batched forward passes).
    ///
    /// # Panics
    /// If the networks differ in their input or output widths.
    pub(crate) fn head_output_pairs<O: AsRef<[f64]>>(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
        mut row: impl FnMut(&[f64], &[f64]),
    ) {
        let n = observations.len();
        if n == 0 {
            return;
        }
        let d = self.check_same_io(other);
        self.forward_means(observations, workspace, false);
        workspace.scratch[..n * d].copy_from_slice(&workspace.mean[..n * d]);
        other.forward_means(observations, workspace, false);
        for (own, others) in workspace.scratch[..n * d]
            .chunks_exact(d)
            .zip(workspace.mean[..n * d].chunks_exact(d))
        {
            row(own, others);
        }
    }

    /// out = (1/n) Σ_i J_iᵀ M_i J_i v over the weights and biases (θ without log σ; `vector`
    /// and `out` both of that length), with J_i the Jacobian of the outputs at o_i and M_i the
    /// head's metric: `metric(output, tangent, product)` writes M_i·tangent for the row's
    /// output. One full forward pass, one forward-mode pass (J v) and one backward pass.
    /// `out` is overwritten; zeros for no observations.
    pub(crate) fn head_fisher_vector_product<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        vector: &[f64],
        out: &mut [f64],
        workspace: &mut MlpWorkspace,
        mut metric: impl FnMut(&[f64], &[f64], &mut [f64]),
    ) {
        assert_eq!(vector.len(), self.log_std_offset, "vector length");
        assert_eq!(out.len(), self.log_std_offset, "output length");
        out.fill(0.0);
        let n = observations.len();
        if n == 0 {
            return;
        }
        // Always a new pass: the product needs the outputs, which a held pass may have lost.
        self.forward(observations, workspace);
        self.forward_tangents(n, vector, workspace);
        let d = self.config.action_dim;
        let scale = 1.0 / n as f64;
        let MlpWorkspace {
            mean,
            tangent,
            upstream,
            ..
        } = &mut *workspace;
        let output_tangent = &tangent[self.layers.len() - 1];
        for ((output, tangent), product) in mean[..n * d]
            .chunks_exact(d)
            .zip(output_tangent[..n * d].chunks_exact(d))
            .zip(upstream[..n * d].chunks_exact_mut(d))
        {
            metric(output, tangent, product);
            product.iter_mut().for_each(|p| *p *= scale);
        }
        self.backward(n, workspace, out);
    }
}

impl MlpWorkspace {
    /// Starts recording the forward passes of the following `sample_batch` calls.
    pub(crate) fn start_recording(&mut self) {
        self.tape.start();
    }

    /// Stops recording, keeping what was recorded.
    pub(crate) fn stop_recording(&mut self) {
        self.tape.stop();
    }
}
