//! The forward pass: observations to means, tile by tile through every layer, either keeping
//! all activations (for a backward pass over the same rows) or only the means (optionally
//! appended to the workspace's tape).

use super::workspace::reserve;
use super::{GaussianMlp, MlpWorkspace, ROW_TILE};
use crate::kernels;

impl GaussianMlp {
    /// Copies the observations into `rows` (n × observation_dim), checking their lengths.
    fn copy_observations<O: AsRef<[f64]>>(&self, observations: &[O], rows: &mut [f64]) {
        let d_obs = self.config.observation_dim;
        for (row, observation) in rows.chunks_exact_mut(d_obs).zip(observations) {
            let observation = observation.as_ref();
            assert_eq!(
                observation.len(),
                d_obs,
                "an observation has length {} but the policy expects {d_obs}",
                observation.len()
            );
            row.copy_from_slice(observation);
        }
    }

    /// The layers on t rows: `input` (t × observation_dim) to `mean` (t × action_dim), writing
    /// each hidden layer's outputs into rows `first..first + t` of `hidden[l]`.
    fn forward_rows(
        &self,
        input: &[f64],
        t: usize,
        hidden: &mut [Vec<f64>],
        first: usize,
        mean: &mut [f64],
    ) {
        let theta = &self.parameters;
        let n_hidden = self.config.hidden_sizes.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let (below, here) = hidden.split_at_mut(l.min(n_hidden));
            let layer_input = if l == 0 {
                input
            } else {
                &below[l - 1][first * layer.d_in..(first + t) * layer.d_in]
            };
            let output = if l < n_hidden {
                &mut here[0][first * layer.d_out..(first + t) * layer.d_out]
            } else {
                &mut mean[..t * layer.d_out]
            };
            kernels::dense_forward(
                layer_input,
                t,
                layer.weights(theta),
                layer.bias(theta),
                output,
            );
            if l < n_hidden {
                self.config.activation.apply_in_place(output);
            }
        }
    }

    /// The forward pass keeping everything: the observations, the hidden activations and the
    /// means of the n rows are left in the workspace (for a backward pass over them).
    pub(super) fn forward<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
    ) {
        let n = observations.len();
        let d_obs = self.config.observation_dim;
        let d_act = self.config.action_dim;
        self.prepare(workspace, n);
        let n_hidden = self.config.hidden_sizes.len();
        if workspace.hidden.len() < n_hidden {
            workspace.hidden.resize_with(n_hidden, Vec::new);
        }
        for (buffer, &width) in workspace.hidden.iter_mut().zip(&self.config.hidden_sizes) {
            reserve(buffer, n * width);
        }
        reserve(&mut workspace.input, n * d_obs);
        self.copy_observations(observations, &mut workspace.input[..n * d_obs]);
        let held = &mut workspace.held;
        held.rows = n;
        held.parameters.clone_from(&self.parameters);
        held.hidden_sizes.clone_from(&self.config.hidden_sizes);
        held.activation = self.config.activation;
        let MlpWorkspace {
            input,
            hidden,
            mean,
            ..
        } = workspace;
        for first in (0..n).step_by(ROW_TILE) {
            let t = ROW_TILE.min(n - first);
            self.forward_rows(
                &input[first * d_obs..(first + t) * d_obs],
                t,
                hidden,
                first,
                &mut mean[first * d_act..(first + t) * d_act],
            );
        }
    }

    /// The forward pass for the means only (in `workspace.mean`), one tile at a time in small
    /// buffers; with `record`, each tile's observations, activations and means are appended to
    /// the workspace's tape.
    pub(super) fn forward_means<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
        record: bool,
    ) {
        let n = observations.len();
        let d_obs = self.config.observation_dim;
        let d_act = self.config.action_dim;
        self.prepare(workspace, n);
        let MlpWorkspace {
            mean,
            tile_input,
            tile_hidden,
            tape,
            ..
        } = workspace;
        for first in (0..n).step_by(ROW_TILE) {
            let t = ROW_TILE.min(n - first);
            let tile_input = &mut tile_input[..t * d_obs];
            self.copy_observations(&observations[first..first + t], tile_input);
            let tile_mean = &mut mean[first * d_act..(first + t) * d_act];
            self.forward_rows(tile_input, t, tile_hidden, 0, tile_mean);
            if record {
                tape.append_tile(
                    t,
                    tile_input,
                    tile_hidden,
                    &self.config.hidden_sizes,
                    tile_mean,
                );
            }
        }
        if record {
            tape.finish_call(n);
        }
    }

    /// Writes the means μ(o_i) of the n observations into `means` (n × action_dim, row-major).
    ///
    /// # Panics
    /// If `means.len() != n · action_dim` or an observation has the wrong length.
    pub fn mean_batch<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        means: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let len = observations.len() * self.config.action_dim;
        assert_eq!(means.len(), len, "one mean row per observation");
        self.forward_means(observations, workspace, false);
        means.copy_from_slice(&workspace.mean[..len]);
    }
}
