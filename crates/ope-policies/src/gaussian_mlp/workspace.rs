//! [`MlpWorkspace`], a Gaussian MLP's scratch memory for one thread, and the sizing of its
//! buffers for a batch.

use super::tape::Tape;
use super::{Activation, GaussianMlp, ROW_TILE};
#[cfg(doc)]
use ope_core::{DifferentiablePolicy, Policy};

/// Scratch memory of a [`GaussianMlp`] for one thread: the activations of the last batch and
/// the buffers of the backward pass. It grows to the largest batch it has seen and is then
/// reused without allocating. Make one with `MlpWorkspace::default()` (what
/// [`Policy::workspace`] returns); every pass sizes it for its batch.
///
/// Batches are processed in tiles of 64 rows through all layers, so that a tile's activations
/// are still in the L1 cache when the next layer reads them.
#[derive(Debug, Clone, Default)]
pub struct MlpWorkspace {
    /// The observations of the batch, n × observation_dim (kept only by the full forward pass).
    pub(super) input: Vec<f64>,
    /// The post-activation outputs of each hidden layer, n × width (kept only by the full
    /// forward pass).
    pub(super) hidden: Vec<Vec<f64>>,
    /// The means, n × action_dim.
    pub(super) mean: Vec<f64>,
    /// The gradient with respect to the means of the rows being back-propagated, n × action_dim.
    pub(super) upstream: Vec<f64>,
    /// One tile's observations, ROW_TILE × observation_dim.
    pub(super) tile_input: Vec<f64>,
    /// One tile's hidden outputs, ROW_TILE × width per layer.
    pub(super) tile_hidden: Vec<Vec<f64>>,
    /// Upstream gradient of the layer being back-propagated, ROW_TILE × width.
    pub(super) delta: Vec<f64>,
    /// Gradient with respect to the layer below, ROW_TILE × width.
    pub(super) delta_below: Vec<f64>,
    /// One row of action-sized scratch per observation (noise, a copied mean).
    pub(super) scratch: Vec<f64>,
    /// Tangents of the forward-mode pass of the Fisher-vector product.
    pub(super) tangent: Vec<Vec<f64>>,
    /// The forward passes recorded for the gradient pass (see
    /// [`DifferentiablePolicy::start_recording`]).
    pub(super) tape: Tape,
    /// Which full forward pass `input` and `hidden` hold.
    pub(super) held: HeldForward,
}

/// The policy and row count of the full forward pass a workspace's `input` and `hidden` hold,
/// so that the Fisher-vector products of one conjugate-gradient solve (same rows, same θ) run
/// the layers once: the same bits as running them again.
#[derive(Debug, Clone, Default)]
pub(super) struct HeldForward {
    /// n; 0 when no pass is held.
    pub(super) rows: usize,
    pub(super) parameters: Vec<f64>,
    pub(super) hidden_sizes: Vec<usize>,
    pub(super) activation: Activation,
}

/// Makes `buffer` at least `len` long, allocating only when it must grow.
pub(super) fn reserve(buffer: &mut Vec<f64>, len: usize) {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
}

impl GaussianMlp {
    /// Sizes the buffers every pass uses for a batch of n rows.
    pub(super) fn prepare(&self, workspace: &mut MlpWorkspace, n: usize) {
        let hidden = &self.config.hidden_sizes;
        if workspace.tile_hidden.len() < hidden.len() {
            workspace.tile_hidden.resize_with(hidden.len(), Vec::new);
        }
        for (buffer, &width) in workspace.tile_hidden.iter_mut().zip(hidden) {
            reserve(buffer, ROW_TILE * width);
        }
        // The widest layer, without allocating (this runs on every call).
        let widest = self
            .layers
            .iter()
            .map(|layer| layer.d_in.max(layer.d_out))
            .max()
            .unwrap_or(1);
        reserve(
            &mut workspace.tile_input,
            ROW_TILE * self.config.observation_dim,
        );
        reserve(&mut workspace.mean, n * self.config.action_dim);
        reserve(&mut workspace.upstream, n * self.config.action_dim);
        reserve(&mut workspace.delta, ROW_TILE * widest);
        reserve(&mut workspace.delta_below, ROW_TILE * widest);
        reserve(&mut workspace.scratch, n * self.config.action_dim);
    }
}
