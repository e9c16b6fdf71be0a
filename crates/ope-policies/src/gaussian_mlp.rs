//! The Gaussian multilayer-perceptron policy of the continuous domains, with hand-written
//! backpropagation.
//!
//! π(a|o) = Π_j N(a_j; μ_j(o), σ_j²), μ = MLP(o) with tanh hidden layers and a linear output,
//! log σ a learnable vector that does not depend on o.
//!
//! Every computation runs on a batch of observations at once (a single sample is a batch of
//! one, through the same code): the forward pass fills the activations of the
//! [`MlpWorkspace`], and the backward pass propagates an upstream gradient with respect to the
//! means down the layers. The log-density gradient, the KL gradient and the Fisher-vector
//! product TRPO needs are thin wrappers over these two passes.

use ope_core::{DifferentiablePolicy, Policy};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::action::ContinuousAction;
use crate::kernels::{self, MatmulKernel};
use crate::{Error, Result};

/// Rows per tile of the batched passes: a tile's activations (32 rows of 32 units, 8 KiB per
/// layer) stay in the L1 cache from one layer to the next.
const ROW_TILE: usize = 64;

/// The `kind` tag of a Gaussian MLP in files.
pub const GAUSSIAN_MLP_KIND: &str = "gaussian-mlp";

/// ½ ln(2π).
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// The non-linearity of the hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// tanh (the paper's choice and the default); its derivative is 1 − tanh².
    #[default]
    Tanh,
    /// max(0, z); its derivative is taken as 0 at z = 0.
    Relu,
}

/// The architecture of a [`GaussianMlp`].
///
/// ```
/// use ope_policies::MlpConfig;
/// let config = MlpConfig::new(4, 1); // cart-pole: 4 observations, 1 action
/// assert_eq!(config.hidden_sizes, vec![32, 32]);
/// assert_eq!(config.n_parameters(), (4 * 32 + 32) + (32 * 32 + 32) + (32 * 1 + 1) + 1);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    /// The length of an observation.
    pub observation_dim: usize,
    /// The length of an action.
    pub action_dim: usize,
    /// The widths of the hidden layers, input side first (default two of 32). May be empty: the
    /// mean is then linear in the observation.
    pub hidden_sizes: Vec<usize>,
    /// The hidden layers' non-linearity (default tanh).
    pub activation: Activation,
    /// log σ of every action dimension at initialisation (default 0, so σ = 1).
    pub initial_log_std: f64,
}

impl MlpConfig {
    /// SPEC §5's architecture: two hidden layers of 32 tanh units, log σ initialised to 0.
    pub fn new(observation_dim: usize, action_dim: usize) -> Self {
        Self {
            observation_dim,
            action_dim,
            hidden_sizes: vec![32, 32],
            activation: Activation::Tanh,
            initial_log_std: 0.0,
        }
    }

    /// The same configuration with other hidden layers.
    pub fn with_hidden_sizes(mut self, hidden_sizes: impl Into<Vec<usize>>) -> Self {
        self.hidden_sizes = hidden_sizes.into();
        self
    }

    /// The same configuration with another non-linearity.
    pub fn with_activation(mut self, activation: Activation) -> Self {
        self.activation = activation;
        self
    }

    /// The same configuration with another initial log σ.
    pub fn with_initial_log_std(mut self, initial_log_std: f64) -> Self {
        self.initial_log_std = initial_log_std;
        self
    }

    /// The widths of all layers, observation first and action last.
    fn widths(&self) -> Vec<usize> {
        let mut widths = Vec::with_capacity(self.hidden_sizes.len() + 2);
        widths.push(self.observation_dim);
        widths.extend_from_slice(&self.hidden_sizes);
        widths.push(self.action_dim);
        widths
    }

    /// The length of the flat parameter vector: Σ_layers (in·out + out) + action_dim.
    pub fn n_parameters(&self) -> usize {
        let widths = self.widths();
        widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum::<usize>() + self.action_dim
    }

    fn validate(&self) -> Result<()> {
        let invalid = |reason: String| Error::InvalidPolicy {
            policy: GAUSSIAN_MLP_KIND,
            reason,
        };
        if self.observation_dim == 0 || self.action_dim == 0 {
            return Err(invalid(format!(
                "observation_dim and action_dim must be positive, got {} and {}",
                self.observation_dim, self.action_dim
            )));
        }
        if let Some(l) = self.hidden_sizes.iter().position(|&h| h == 0) {
            return Err(invalid(format!("hidden layer {l} has width 0")));
        }
        if !self.initial_log_std.is_finite() {
            return Err(invalid(format!(
                "initial_log_std is not finite ({})",
                self.initial_log_std
            )));
        }
        Ok(())
    }
}

/// Where one dense layer's parameters sit in θ.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Layer {
    d_in: usize,
    d_out: usize,
    /// Offset of the weights (d_in × d_out, input-major) in θ.
    weights: usize,
    /// Offset of the biases (d_out) in θ.
    bias: usize,
}

impl Layer {
    fn weights<'a>(&self, theta: &'a [f64]) -> &'a [f64] {
        &theta[self.weights..self.weights + self.d_in * self.d_out]
    }

    fn bias<'a>(&self, theta: &'a [f64]) -> &'a [f64] {
        &theta[self.bias..self.bias + self.d_out]
    }

    fn grads<'a>(&self, grad: &'a mut [f64]) -> (&'a mut [f64], &'a mut [f64]) {
        let (weights, bias) =
            grad[self.weights..self.bias + self.d_out].split_at_mut(self.bias - self.weights);
        (weights, bias)
    }
}

/// A Gaussian policy whose mean is a multilayer perceptron of the observation and whose
/// log standard deviation is a learnable vector independent of the observation:
///
/// log π(a|o) = Σ_j [ −½ ((a_j − μ_j(o)) / σ_j)² − log σ_j − ½ ln 2π ].
///
/// **Parameter layout.** θ is the concatenation, layer by layer from the observation side, of
/// each dense layer's weights and then its biases, followed by log σ:
///
/// θ = \[W_0, b_0, W_1, b_1, …, W_L, b_L, log σ\],
///
/// where W_l is stored input-major: the weight from unit i of the layer below to unit j of
/// layer l is W_l\[i·out_l + j\] (so a layer computes y = x·W_l + b_l). The default
/// architecture for a 4-dimensional observation and a 1-dimensional action has
/// 4·32+32 + 32·32+32 + 32·1+1 + 1 = 1250 parameters. Gradients use the same layout.
///
/// Observations are any `O: AsRef<[f64]>` (`[f64; 4]`, `Vec<f64>`), actions any
/// [`ContinuousAction`] (`[f64; 1]`, `Vec<f64>`). An observation or action of the wrong length
/// is a programming error and panics with a message giving both lengths.
///
/// ```
/// use ope_core::{DifferentiablePolicy, Policy};
/// use ope_policies::{GaussianMlp, MlpConfig};
/// use rand::SeedableRng;
///
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
/// let policy = GaussianMlp::new(MlpConfig::new(4, 1), &mut rng)?;
/// let mut workspace = Policy::<[f64; 4], [f64; 1]>::workspace(&policy);
///
/// let observation = [0.1, -0.2, 3.0, 0.5];
/// let (action, log_prob) = policy.sample(&observation, &mut rng, &mut workspace);
/// let action: [f64; 1] = action;
/// assert_eq!(policy.log_prob(&observation, &action, &mut workspace), log_prob);
///
/// // The score of log σ is z² − 1 with z = (a − μ)/σ; σ = 1 at initialisation.
/// let mut mean = [0.0];
/// policy.mean_batch(&[observation], &mut mean, &mut workspace);
/// let mut grad = vec![0.0; policy.n_parameters()];
/// policy.add_grad_log_prob(&observation, &action, 1.0, &mut grad, &mut workspace);
/// let z = action[0] - mean[0];
/// assert!((grad[policy.log_std_offset()] - (z * z - 1.0)).abs() < 1e-12);
/// # Ok::<(), ope_policies::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "GaussianMlpFile", into = "GaussianMlpFile")]
pub struct GaussianMlp {
    config: MlpConfig,
    parameters: Vec<f64>,
    layers: Vec<Layer>,
    log_std_offset: usize,
    /// σ_j, from log σ.
    std: Vec<f64>,
    /// 1/σ_j.
    inv_std: Vec<f64>,
    /// −Σ_j (log σ_j + ½ ln 2π): the log-density at the mean.
    log_density_at_mean: f64,
    /// Each layer's weights transposed (out × in), at the layer's weight offset: the portable
    /// backward pass reads them row by row.
    transposed: Vec<f64>,
}

/// The serde form of a [`GaussianMlp`]: its configuration and flat parameter vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaussianMlpFile {
    /// Always `"gaussian-mlp"`.
    pub kind: String,
    /// The architecture.
    pub config: MlpConfig,
    /// θ, in the layout documented on [`GaussianMlp`].
    pub parameters: Vec<f64>,
}

impl TryFrom<GaussianMlpFile> for GaussianMlp {
    type Error = Error;

    fn try_from(file: GaussianMlpFile) -> Result<Self> {
        if file.kind != GAUSSIAN_MLP_KIND {
            return Err(Error::WrongKind {
                expected: GAUSSIAN_MLP_KIND,
                found: file.kind,
            });
        }
        Self::from_parameters(file.config, file.parameters)
    }
}

impl From<GaussianMlp> for GaussianMlpFile {
    fn from(policy: GaussianMlp) -> Self {
        Self {
            kind: GAUSSIAN_MLP_KIND.to_owned(),
            config: policy.config,
            parameters: policy.parameters,
        }
    }
}

/// Scratch memory of a [`GaussianMlp`] for one thread: the activations of the last batch and
/// the buffers of the backward pass. It grows to the largest batch it has seen and is then
/// reused without allocating.
///
/// Batches are processed 32 rows at a time through all layers, so that a tile's
/// activations are still in the L1 cache when the next layer reads them.
#[derive(Debug, Clone, Default)]
pub struct MlpWorkspace {
    kernel: MatmulKernel,
    /// The observations of the batch, n × observation_dim (kept only by the full forward pass).
    input: Vec<f64>,
    /// The post-activation outputs of each hidden layer, n × width (kept only by the full
    /// forward pass).
    hidden: Vec<Vec<f64>>,
    /// The means, n × action_dim.
    mean: Vec<f64>,
    /// The gradient with respect to the means of the rows being back-propagated, n × action_dim.
    upstream: Vec<f64>,
    /// One tile's observations, ROW_TILE × observation_dim.
    tile_input: Vec<f64>,
    /// One tile's hidden outputs, ROW_TILE × width per layer.
    tile_hidden: Vec<Vec<f64>>,
    /// Upstream gradient of the layer being back-propagated, ROW_TILE × width.
    delta: Vec<f64>,
    /// Gradient with respect to the layer below, ROW_TILE × width.
    delta_below: Vec<f64>,
    /// One row of action-sized scratch per observation (noise, a copied mean).
    scratch: Vec<f64>,
    /// Tangents of the forward-mode pass of the Fisher-vector product.
    tangent: Vec<Vec<f64>>,
    /// The forward passes recorded for the gradient pass (see
    /// [`DifferentiablePolicy::start_recording`]).
    tape: Tape,
}

/// The forward passes of the `sample_batch` calls made while recording: what the weighted
/// backward pass over the same rows needs (inputs, hidden activations, means), and the policy
/// they were computed with, so that a gradient for other rows or other parameters recomputes
/// them instead.
#[derive(Debug, Clone, Default)]
struct Tape {
    recording: bool,
    /// False once a recorded call came from a policy other than the first one's.
    consistent: bool,
    rows: usize,
    parameters: Vec<f64>,
    hidden_sizes: Vec<usize>,
    activation: Activation,
    /// n × observation_dim.
    input: Vec<f64>,
    /// Per hidden layer, n × width.
    hidden: Vec<Vec<f64>>,
    /// n × action_dim.
    mean: Vec<f64>,
}

impl MlpWorkspace {
    /// Chooses how dense-layer products are computed (default [`MatmulKernel::Portable`]).
    pub fn with_kernel(mut self, kernel: MatmulKernel) -> Self {
        self.kernel = kernel;
        self
    }

    /// The kernel in use.
    pub fn kernel(&self) -> MatmulKernel {
        self.kernel
    }
}

/// Whether two slices hold the same numbers bit for bit.
fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Makes `buffer` at least `len` long, allocating only when it must grow.
fn reserve(buffer: &mut Vec<f64>, len: usize) {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
}

impl GaussianMlp {
    /// A policy with Glorot-uniform weights (each layer's drawn from U(−l, l),
    /// l = √(6 / (in + out))), zero biases and log σ = `config.initial_log_std`, drawn from
    /// `rng` layer by layer in the parameter layout's order.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] if a dimension or width is zero or the initial log σ is not
    /// finite.
    pub fn new<R: Rng + ?Sized>(config: MlpConfig, rng: &mut R) -> Result<Self> {
        config.validate()?;
        let mut parameters = vec![0.0; config.n_parameters()];
        let (layers, log_std_offset) = Self::layout(&config);
        for layer in &layers {
            let limit = (6.0 / (layer.d_in + layer.d_out) as f64).sqrt();
            for w in &mut parameters[layer.weights..layer.bias] {
                *w = rng.random_range(-limit..=limit);
            }
        }
        parameters[log_std_offset..].fill(config.initial_log_std);
        Self::from_parameters(config, parameters)
    }

    /// A policy with the given architecture and parameters (layout as documented on
    /// [`GaussianMlp`]).
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] for a bad configuration; [`Error::Core`] with a length mismatch
    /// or a non-finite parameter.
    pub fn from_parameters(config: MlpConfig, parameters: Vec<f64>) -> Result<Self> {
        config.validate()?;
        let (layers, log_std_offset) = Self::layout(&config);
        let action_dim = config.action_dim;
        let mut policy = Self {
            config,
            parameters: vec![0.0; log_std_offset + action_dim],
            layers,
            log_std_offset,
            std: vec![1.0; action_dim],
            inv_std: vec![1.0; action_dim],
            log_density_at_mean: 0.0,
            transposed: vec![0.0; log_std_offset],
        };
        policy.set_parameters_checked(&parameters)?;
        Ok(policy)
    }

    fn layout(config: &MlpConfig) -> (Vec<Layer>, usize) {
        let widths = config.widths();
        let mut offset = 0;
        let layers = widths
            .windows(2)
            .map(|w| {
                let layer = Layer {
                    d_in: w[0],
                    d_out: w[1],
                    weights: offset,
                    bias: offset + w[0] * w[1],
                };
                offset = layer.bias + w[1];
                layer
            })
            .collect();
        (layers, offset)
    }

    fn set_parameters_checked(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        if parameters.len() != self.parameters.len() {
            return Err(ope_core::Error::LengthMismatch {
                what: "gaussian-mlp parameters",
                expected: self.parameters.len(),
                found: parameters.len(),
            });
        }
        if let Some(i) = parameters.iter().position(|p| !p.is_finite()) {
            return Err(ope_core::Error::InvalidParameter {
                name: "gaussian-mlp parameters",
                reason: format!("parameter {i} is not finite ({})", parameters[i]),
            });
        }
        let log_std = &parameters[self.log_std_offset..];
        if let Some(j) = log_std.iter().position(|l| l.abs() > 700.0) {
            return Err(ope_core::Error::InvalidParameter {
                name: "gaussian-mlp parameters",
                reason: format!(
                    "log σ of action dimension {j} is {}, outside [−700, 700] where σ and \
                     1/σ stay finite",
                    log_std[j]
                ),
            });
        }
        self.parameters.copy_from_slice(parameters);
        for ((s, inv), &l) in self.std.iter_mut().zip(&mut self.inv_std).zip(log_std) {
            // The pure-Rust libm: the same bits on every CPU (glibc's exp does not promise it).
            *s = libm::exp(l);
            *inv = libm::exp(-l);
        }
        self.log_density_at_mean = -log_std.iter().map(|l| l + HALF_LN_2PI).sum::<f64>();
        for layer in &self.layers {
            let weights = layer.weights(&self.parameters);
            let transposed = &mut self.transposed[layer.weights..layer.bias];
            for (i, row) in weights.chunks_exact(layer.d_out).enumerate() {
                for (j, &w) in row.iter().enumerate() {
                    transposed[j * layer.d_in + i] = w;
                }
            }
        }
        Ok(())
    }

    /// θ, in the layout documented on [`GaussianMlp`] (the same as
    /// [`DifferentiablePolicy::parameters`], callable without naming the observation and action
    /// types).
    pub fn parameters(&self) -> &[f64] {
        &self.parameters
    }

    /// The length of θ.
    pub fn n_parameters(&self) -> usize {
        self.parameters.len()
    }

    /// Replaces θ; fails, leaving the policy unchanged, for a wrong length, a non-finite value
    /// or a log σ outside \[−700, 700\] (where σ and 1/σ stay finite).
    ///
    /// # Errors
    /// [`ope_core::Error::LengthMismatch`] or [`ope_core::Error::InvalidParameter`].
    pub fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        self.set_parameters_checked(parameters)
    }

    /// The architecture.
    pub fn config(&self) -> &MlpConfig {
        &self.config
    }

    /// The length of an observation.
    pub fn observation_dim(&self) -> usize {
        self.config.observation_dim
    }

    /// The length of an action.
    pub fn action_dim(&self) -> usize {
        self.config.action_dim
    }

    /// Checks that the policy maps observations of length `observation_dim` to actions of
    /// length `action_dim`, for example after loading it from a file.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] naming both shapes.
    pub fn check_dims(&self, observation_dim: usize, action_dim: usize) -> Result<()> {
        let found = (self.config.observation_dim, self.config.action_dim);
        if found != (observation_dim, action_dim) {
            return Err(Error::InvalidPolicy {
                policy: GAUSSIAN_MLP_KIND,
                reason: format!(
                    "expected observations of length {observation_dim} and actions of length \
                     {action_dim}, the policy has {} and {}",
                    found.0, found.1
                ),
            });
        }
        Ok(())
    }

    /// log σ, one entry per action dimension.
    pub fn log_std(&self) -> &[f64] {
        &self.parameters[self.log_std_offset..]
    }

    /// σ, one entry per action dimension.
    pub fn std(&self) -> &[f64] {
        &self.std
    }

    /// The offset of log σ in θ (it is the last `action_dim` entries).
    pub fn log_std_offset(&self) -> usize {
        self.log_std_offset
    }

    /// A fresh workspace (the same as [`Policy::workspace`], without naming the observation and
    /// action types).
    pub fn new_workspace(&self) -> MlpWorkspace {
        let mut workspace = MlpWorkspace::default();
        self.prepare(&mut workspace, 1);
        workspace
    }

    /// Sizes the buffers every pass uses for a batch of n rows.
    fn prepare(&self, workspace: &mut MlpWorkspace, n: usize) {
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
        kernel: MatmulKernel,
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
                kernel,
                layer_input,
                t,
                layer.weights(theta),
                layer.bias(theta),
                output,
            );
            if l < n_hidden {
                match self.config.activation {
                    Activation::Tanh => kernels::tanh_in_place(output),
                    Activation::Relu => output.iter_mut().for_each(|v| *v = v.max(0.0)),
                }
            }
        }
    }

    /// The forward pass keeping everything: the observations, the hidden activations and the
    /// means of the n rows are left in the workspace (for a backward pass over them).
    fn forward<O: AsRef<[f64]>>(&self, observations: &[O], workspace: &mut MlpWorkspace) {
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
        let MlpWorkspace {
            kernel,
            input,
            hidden,
            mean,
            ..
        } = workspace;
        for first in (0..n).step_by(ROW_TILE) {
            let t = ROW_TILE.min(n - first);
            self.forward_rows(
                *kernel,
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
    fn forward_means<O: AsRef<[f64]>>(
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
            kernel,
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
            self.forward_rows(*kernel, tile_input, t, tile_hidden, 0, tile_mean);
            if record {
                tape.input.extend_from_slice(tile_input);
                for (recorded, (hidden, &width)) in tape
                    .hidden
                    .iter_mut()
                    .zip(tile_hidden.iter().zip(&self.config.hidden_sizes))
                {
                    recorded.extend_from_slice(&hidden[..t * width]);
                }
                tape.mean.extend_from_slice(tile_mean);
            }
        }
        if record {
            tape.rows += n;
        }
    }

    /// Back-propagates the upstream gradient with respect to the means held in
    /// `workspace.upstream[..n·action_dim]` (after [`Self::forward`] on the same n
    /// observations), adding the gradient with respect to every weight and bias into `grad`
    /// (log σ untouched).
    fn backward(&self, n: usize, workspace: &mut MlpWorkspace, grad: &mut [f64]) {
        let MlpWorkspace {
            kernel,
            input,
            hidden,
            upstream,
            delta,
            delta_below,
            ..
        } = workspace;
        self.backward_from(
            n,
            *kernel,
            input,
            hidden,
            upstream,
            delta,
            delta_below,
            grad,
        );
    }

    /// [`Self::backward`] with the layer inputs given explicitly: the observations `input`
    /// (n × observation_dim) and each hidden layer's outputs `hidden[l]` (n × width), and the
    /// upstream gradient `upstream` (n × action_dim). Rows go [`ROW_TILE`] at a time through
    /// all layers; every gradient entry still accumulates the rows in order, so the result does
    /// not depend on the tiling.
    #[allow(clippy::too_many_arguments)]
    fn backward_from(
        &self,
        n: usize,
        kernel: MatmulKernel,
        input: &[f64],
        hidden: &[Vec<f64>],
        upstream: &[f64],
        delta: &mut Vec<f64>,
        delta_below: &mut Vec<f64>,
        grad: &mut [f64],
    ) {
        let theta = &self.parameters;
        let d_act = self.config.action_dim;
        for first in (0..n).step_by(ROW_TILE) {
            let t = ROW_TILE.min(n - first);
            delta[..t * d_act].copy_from_slice(&upstream[first * d_act..(first + t) * d_act]);
            for (l, layer) in self.layers.iter().enumerate().rev() {
                let rows = first * layer.d_in..(first + t) * layer.d_in;
                let layer_input = if l == 0 {
                    &input[rows]
                } else {
                    &hidden[l - 1][rows]
                };
                let (grad_weights, grad_bias) = layer.grads(grad);
                let below = (l > 0).then(|| &mut delta_below[..t * layer.d_in]);
                kernels::dense_backward(
                    kernel,
                    layer_input,
                    t,
                    layer.weights(theta),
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
                    match self.config.activation {
                        Activation::Tanh => kernels::times_tanh_derivative(below, layer_input),
                        Activation::Relu => {
                            for (d, &a) in below.iter_mut().zip(layer_input) {
                                if a <= 0.0 {
                                    *d = 0.0;
                                }
                            }
                        }
                    }
                    std::mem::swap(delta, delta_below);
                }
            }
        }
    }

    /// Prepares the workspace's tape for the next `sample_batch` call and says whether that
    /// call's forward pass is to be appended to it: only while recording, and only while every
    /// recorded call comes from this same policy.
    fn start_record(&self, workspace: &mut MlpWorkspace) -> bool {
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
    fn tape_covers<O: AsRef<[f64]>>(&self, observations: &[O], tape: &Tape) -> bool {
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

    /// log π(a | μ) for one row, from the mean row and the action.
    #[inline]
    fn log_density(&self, mean: &[f64], action: &[f64]) -> f64 {
        let mut quadratic = 0.0;
        for ((&a, &m), &inv) in action.iter().zip(mean).zip(&self.inv_std) {
            let z = (a - m) * inv;
            quadratic += z * z;
        }
        self.log_density_at_mean - 0.5 * quadratic
    }

    fn check_action(&self, action: &[f64]) {
        assert_eq!(
            action.len(),
            self.config.action_dim,
            "an action has length {} but the policy expects {}",
            action.len(),
            self.config.action_dim
        );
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
    fn kl_divergence_total<O: AsRef<[f64]>>(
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

    fn check_same_io(&self, other: &Self) -> usize {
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
        self.forward(observations, workspace);
        // Forward mode: the tangent of each layer's output, ẏ = ẋ·W + x·Ẇ + ḃ, then through the
        // non-linearity ȧ = f'(z) ẏ.
        let n_layers = self.layers.len();
        if workspace.tangent.len() < n_layers {
            workspace.tangent.resize_with(n_layers, Vec::new);
        }
        let kernel = workspace.kernel;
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
                kernel,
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
                    kernel,
                    in_tangent,
                    n,
                    layer.weights(&self.parameters),
                    layer.d_out,
                    out_tangent,
                );
            }
            if l + 1 < n_layers {
                let activations = &workspace.hidden[l][..n * layer.d_out];
                match self.config.activation {
                    Activation::Tanh => {
                        for (t, &a) in out_tangent.iter_mut().zip(activations) {
                            *t *= 1.0 - a * a;
                        }
                    }
                    Activation::Relu => {
                        for (t, &a) in out_tangent.iter_mut().zip(activations) {
                            if a <= 0.0 {
                                *t = 0.0;
                            }
                        }
                    }
                }
            }
        }
        // Backward: δ = (1/n) μ̇ / σ², and the log σ block, (1/n) Σ_i 2 v_logσ = 2 v_logσ.
        let d = self.config.action_dim;
        let scale = 1.0 / n as f64;
        let mean_tangent = &workspace.tangent[n_layers - 1];
        for r in 0..n {
            for j in 0..d {
                let inv_var = self.inv_std[j] * self.inv_std[j];
                workspace.upstream[r * d + j] = scale * mean_tangent[r * d + j] * inv_var;
            }
        }
        for j in 0..d {
            out[self.log_std_offset + j] = 2.0 * vector[self.log_std_offset + j];
        }
        self.backward(n, workspace, out);
    }
}

impl<O, A> Policy<O, A> for GaussianMlp
where
    O: AsRef<[f64]>,
    A: ContinuousAction,
{
    type Workspace = MlpWorkspace;

    fn workspace(&self) -> MlpWorkspace {
        self.new_workspace()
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
        workspace.tape.recording = true;
        workspace.tape.rows = 0;
        workspace.tape.consistent = false;
    }

    fn stop_recording(&self, workspace: &mut MlpWorkspace) {
        workspace.tape.recording = false;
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
        let n = observations.len();
        assert_eq!(n, actions.len(), "one action per observation");
        assert_eq!(n, weights.len(), "one weight per observation");
        assert_eq!(grad.len(), self.parameters.len(), "gradient buffer length");
        if n == 0 {
            return;
        }
        // The recorded forward pass of exactly these rows gives the same numbers as a new one.
        let taped = self.tape_covers(observations, &workspace.tape);
        if taped {
            self.prepare(workspace, n);
        } else {
            self.forward(observations, workspace);
        }
        let d = self.config.action_dim;
        let means = if taped {
            &workspace.tape.mean
        } else {
            &workspace.mean
        };
        let grad_log_std = &mut grad[self.log_std_offset..];
        for (((delta, mean), action), &weight) in workspace.upstream[..n * d]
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
        if taped {
            let MlpWorkspace {
                kernel,
                tape,
                upstream,
                delta,
                delta_below,
                ..
            } = workspace;
            self.backward_from(
                n,
                *kernel,
                &tape.input,
                &tape.hidden,
                upstream,
                delta,
                delta_below,
                grad,
            );
        } else {
            self.backward(n, workspace, grad);
        }
    }
}
