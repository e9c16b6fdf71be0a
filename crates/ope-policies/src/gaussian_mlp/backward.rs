//! The backward pass: an upstream gradient with respect to the means, back-propagated through
//! the layers into the gradient of every weight and bias; and on it the weighted score
//! Σ_i w_i ∇θ log π(a_i|o_i) that BPG's and TRPO's gradients are made of.

use std::ops::Range;

use super::{GaussianMlp, MlpWorkspace, ROW_TILE};
use crate::action::ContinuousAction;
use crate::kernels;

/// What the layers read on the way back, for the n rows being back-propagated: the
/// observations (n × observation_dim) and each hidden layer's outputs (n × width), from the
/// workspace's last full forward pass or from its tape.
#[derive(Clone, Copy)]
struct LayerInputs<'a> {
    observations: &'a [f64],
    hidden: &'a [Vec<f64>],
}

impl<'a> LayerInputs<'a> {
    /// The elements `range` of layer l's input: the observations for l = 0, else the outputs
    /// of hidden layer l − 1.
    fn of_layer(self, l: usize, range: Range<usize>) -> &'a [f64] {
        if l == 0 {
            &self.observations[range]
        } else {
            &self.hidden[l - 1][range]
        }
    }
}

impl GaussianMlp {
    /// Back-propagates the upstream gradient with respect to the means held in
    /// `workspace.upstream[..n·action_dim]` (after [`Self::forward`] on the same n
    /// observations), adding the gradient with respect to every weight and bias into `grad`
    /// (log σ untouched).
    pub(super) fn backward(&self, n: usize, workspace: &mut MlpWorkspace, grad: &mut [f64]) {
        let MlpWorkspace {
            input,
            hidden,
            upstream,
            delta,
            delta_below,
            ..
        } = workspace;
        let inputs = LayerInputs {
            observations: input,
            hidden,
        };
        self.backward_from(n, inputs, upstream, delta, delta_below, grad);
    }

    /// [`Self::backward`] with the layer inputs given explicitly, and the upstream gradient
    /// `upstream` (n × action_dim). Rows go [`ROW_TILE`] at a time through all layers; every
    /// gradient entry still accumulates the rows in order, so the result does not depend on
    /// the tiling.
    fn backward_from(
        &self,
        n: usize,
        inputs: LayerInputs<'_>,
        upstream: &[f64],
        delta: &mut Vec<f64>,
        delta_below: &mut Vec<f64>,
        grad: &mut [f64],
    ) {
        let d_act = self.config.action_dim;
        for first in (0..n).step_by(ROW_TILE) {
            let t = ROW_TILE.min(n - first);
            delta[..t * d_act].copy_from_slice(&upstream[first * d_act..(first + t) * d_act]);
            for (l, layer) in self.layers.iter().enumerate().rev() {
                let layer_input = inputs.of_layer(l, first * layer.d_in..(first + t) * layer.d_in);
                let (grad_weights, grad_bias) = layer.grads(grad);
                let below = (l > 0).then(|| &mut delta_below[..t * layer.d_in]);
                kernels::dense_backward(
                    layer_input,
                    t,
                    layer.weights(&self.transposed),
                    &delta[..t * layer.d_out],
                    grad_weights,
                    grad_bias,
                    below,
                );
                if l > 0 {
                    // Through the non-linearity of the layer below, whose outputs are
                    // `layer_input`.
                    let below = &mut delta_below[..t * layer.d_in];
                    self.config.activation.times_derivative(below, layer_input);
                    std::mem::swap(delta, delta_below);
                }
            }
        }
    }

    /// grad += Σ_i w_i ∇θ log π(a_i|o_i): the Gaussian head's scores, then one backward pass
    /// for the whole batch ([`Self::add_weighted_head_scores`]).
    ///
    /// # Panics
    /// If the lengths disagree or an observation or action has the wrong length.
    pub(super) fn add_weighted_scores<O, A>(
        &self,
        observations: &[O],
        actions: &[A],
        weights: &[f64],
        grad: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) where
        O: AsRef<[f64]>,
        A: ContinuousAction,
    {
        let n = observations.len();
        assert_eq!(n, actions.len(), "one action per observation");
        assert_eq!(n, weights.len(), "one weight per observation");
        assert_eq!(grad.len(), self.parameters.len(), "gradient buffer length");
        let (grad_network, grad_log_std) = grad.split_at_mut(self.log_std_offset);
        self.add_weighted_head_scores(observations, grad_network, workspace, |means, upstream| {
            self.add_head_scores(means, actions, weights, upstream, grad_log_std);
        });
    }

    /// The backward pass of any output head: `head(outputs, upstream)` gets the network's
    /// outputs of the n rows (n × action_dim) and writes the gradient of the rows' weighted
    /// objective with respect to them into `upstream` (n × action_dim); that is then
    /// back-propagated into `grad_network`, the weights and biases (θ without log σ). The
    /// forward pass is the tape's when it holds exactly these rows (the same numbers as a new
    /// one), else a new one. Nothing happens for no rows.
    pub(crate) fn add_weighted_head_scores<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        grad_network: &mut [f64],
        workspace: &mut MlpWorkspace,
        head: impl FnOnce(&[f64], &mut [f64]),
    ) {
        let n = observations.len();
        assert_eq!(
            grad_network.len(),
            self.log_std_offset,
            "gradient buffer length"
        );
        if n == 0 {
            return;
        }
        let taped = self.tape_covers(observations, &workspace.tape);
        if taped {
            self.prepare(workspace, n);
        } else {
            self.forward(observations, workspace);
        }
        let d = self.config.action_dim;
        let outputs = if taped {
            &workspace.tape.mean
        } else {
            &workspace.mean
        };
        head(&outputs[..n * d], &mut workspace.upstream[..n * d]);
        if taped {
            let MlpWorkspace {
                tape,
                upstream,
                delta,
                delta_below,
                ..
            } = workspace;
            let inputs = LayerInputs {
                observations: &tape.input,
                hidden: &tape.hidden,
            };
            self.backward_from(n, inputs, upstream, delta, delta_below, grad_network);
        } else {
            self.backward(n, workspace, grad_network);
        }
    }

    /// The Gaussian head's weighted scores, row by row: ∂ log π/∂μ_j = (a_j − μ_j)/σ_j² into
    /// `upstream` (n × action_dim, each row scaled by its weight, for the backward pass), and
    /// ∂ log π/∂log σ_j = z_j² − 1 with z_j = (a_j − μ_j)/σ_j, weighted, added into
    /// `grad_log_std`.
    fn add_head_scores<A: ContinuousAction>(
        &self,
        means: &[f64],
        actions: &[A],
        weights: &[f64],
        upstream: &mut [f64],
        grad_log_std: &mut [f64],
    ) {
        let d = self.config.action_dim;
        for (((delta, mean), action), &weight) in upstream
            .chunks_exact_mut(d)
            .zip(means.chunks_exact(d))
            .zip(actions)
            .zip(weights)
        {
            let action = action.as_slice();
            self.check_action(action);
            for j in 0..d {
                let z = (action[j] - mean[j]) * self.inv_std[j];
                delta[j] = weight * z * self.inv_std[j];
                grad_log_std[j] += weight * (z * z - 1.0);
            }
        }
    }
}
