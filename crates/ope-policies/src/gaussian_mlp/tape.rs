//! The tape: the forward passes of the `sample_batch` calls made while recording
//! ([`DifferentiablePolicy::start_recording`]), kept so that the weighted gradient over the same
//! rows skips its own forward pass. A recorded pass gives the same bits as a new one; the tape
//! is used only when it holds exactly the rows asked for, computed with exactly this policy.

use super::{Activation, GaussianMlp, MlpWorkspace};
#[cfg(doc)]
use ope_core::DifferentiablePolicy;

/// The forward passes of the `sample_batch` calls made while recording: what the weighted
/// backward pass over the same rows needs (inputs, hidden activations, means), and the policy
/// they were computed with, so that a gradient for other rows or other parameters recomputes
/// them instead.
#[derive(Debug, Clone, Default)]
pub(super) struct Tape {
    recording: bool,
    /// False once a recorded call came from a policy other than the first one's.
    consistent: bool,
    /// The rows recorded so far, n.
    rows: usize,
    /// The recording policy's θ, hidden widths and activation.
    parameters: Vec<f64>,
    hidden_sizes: Vec<usize>,
    activation: Activation,
    /// n × observation_dim.
    pub(super) input: Vec<f64>,
    /// Per hidden layer, n × width.
    pub(super) hidden: Vec<Vec<f64>>,
    /// n × action_dim.
    pub(super) mean: Vec<f64>,
}

impl Tape {
    /// Starts recording from empty: the next `sample_batch` calls are kept.
    pub(super) fn start(&mut self) {
        self.recording = true;
        self.rows = 0;
        self.consistent = false;
    }

    /// Stops recording; what was recorded stays usable.
    pub(super) fn stop(&mut self) {
        self.recording = false;
    }

    /// Appends the t rows of one tile of a forward pass: the observations, each hidden
    /// layer's outputs (`tile_hidden[l]` holds t × `hidden_sizes[l]` of them) and the means.
    pub(super) fn append_tile(
        &mut self,
        t: usize,
        tile_input: &[f64],
        tile_hidden: &[Vec<f64>],
        hidden_sizes: &[usize],
        tile_mean: &[f64],
    ) {
        self.input.extend_from_slice(tile_input);
        for (recorded, (hidden, &width)) in self
            .hidden
            .iter_mut()
            .zip(tile_hidden.iter().zip(hidden_sizes))
        {
            recorded.extend_from_slice(&hidden[..t * width]);
        }
        self.mean.extend_from_slice(tile_mean);
    }

    /// Counts the n rows of a recorded call, once all its tiles are appended.
    pub(super) fn finish_call(&mut self, n: usize) {
        self.rows += n;
    }
}

/// Whether two slices hold the same numbers bit for bit.
pub(super) fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

impl GaussianMlp {
    /// Prepares the workspace's tape for the next `sample_batch` call and says whether that
    /// call's forward pass is to be appended to it: only while recording, and only while every
    /// recorded call comes from this same policy.
    pub(super) fn start_record(&self, workspace: &mut MlpWorkspace) -> bool {
        let tape = &mut workspace.tape;
        if !tape.recording {
            return false;
        }
        if tape.rows == 0 {
            tape.parameters.clear();
            tape.parameters.extend_from_slice(&self.parameters);
            tape.hidden_sizes.clear();
            tape.hidden_sizes
                .extend_from_slice(&self.config.hidden_sizes);
            tape.activation = self.config.activation;
            tape.consistent = true;
            tape.input.clear();
            tape.mean.clear();
            let n_hidden = self.config.hidden_sizes.len();
            if tape.hidden.len() < n_hidden {
                tape.hidden.resize_with(n_hidden, Vec::new);
            }
            tape.hidden.iter_mut().for_each(Vec::clear);
        } else if tape.consistent && !self.recorded(tape) {
            tape.consistent = false;
        }
        tape.consistent
    }

    /// Whether the tape was recorded by a policy identical to this one (θ compared bit for
    /// bit).
    fn recorded(&self, tape: &Tape) -> bool {
        same_bits(&tape.parameters, &self.parameters)
            && tape.hidden_sizes == self.config.hidden_sizes
            && tape.activation == self.config.activation
    }

    /// Whether the tape holds this policy's forward pass over exactly `observations`.
    pub(super) fn tape_covers<O: AsRef<[f64]>>(&self, observations: &[O], tape: &Tape) -> bool {
        let d_obs = self.config.observation_dim;
        tape.consistent
            && tape.rows == observations.len()
            && self.recorded(tape)
            && tape
                .input
                .chunks_exact(d_obs)
                .zip(observations)
                .all(|(row, observation)| same_bits(row, observation.as_ref()))
    }
}
