//! The [`GaussianMlp`] itself: its parameters and their layout in θ, construction and
//! validation, accessors, and the Gaussian head's log-density.

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use super::{GAUSSIAN_MLP_KIND, GaussianMlpFile, MlpConfig};
#[cfg(doc)]
use crate::ContinuousAction;
use crate::{Error, Result};
#[cfg(doc)]
use ope_core::DifferentiablePolicy;

/// ½ ln(2π).
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// Where one dense layer's parameters sit in θ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Layer {
    /// Inputs: the width of the layer below.
    pub(super) d_in: usize,
    /// Outputs.
    pub(super) d_out: usize,
    /// Offset of the weights (d_in × d_out, input-major) in θ.
    pub(super) weights: usize,
    /// Offset of the biases (d_out) in θ.
    pub(super) bias: usize,
}

impl Layer {
    /// The layer's weights in θ (or in a vector of θ's layout).
    pub(super) fn weights<'a>(&self, theta: &'a [f64]) -> &'a [f64] {
        &theta[self.weights..self.weights + self.d_in * self.d_out]
    }

    /// The layer's biases in θ (or in a vector of θ's layout).
    pub(super) fn bias<'a>(&self, theta: &'a [f64]) -> &'a [f64] {
        &theta[self.bias..self.bias + self.d_out]
    }

    /// The layer's weight and bias blocks of a gradient, both mutable.
    pub(super) fn grads<'a>(&self, grad: &'a mut [f64]) -> (&'a mut [f64], &'a mut [f64]) {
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
/// use ope_policies::{GaussianMlp, MlpConfig, MlpWorkspace};
/// use rand::SeedableRng;
///
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
/// let policy = GaussianMlp::new(MlpConfig::new(4, 1), &mut rng)?;
/// let mut workspace = MlpWorkspace::default();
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
    pub(super) config: MlpConfig,
    /// θ.
    pub(super) parameters: Vec<f64>,
    pub(super) layers: Vec<Layer>,
    pub(super) log_std_offset: usize,
    /// σ_j, from log σ.
    pub(super) std: Vec<f64>,
    /// 1/σ_j.
    pub(super) inv_std: Vec<f64>,
    /// −Σ_j (log σ_j + ½ ln 2π): the log-density at the mean.
    pub(super) log_density_at_mean: f64,
    /// Each layer's weights transposed (out × in), at the layer's weight offset: the portable
    /// backward pass reads them row by row.
    pub(super) transposed: Vec<f64>,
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

    /// Where each layer's weights and biases sit in θ, and the offset of log σ after them.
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

    /// Checks and installs θ, then refreshes what is derived from it (σ, 1/σ, the
    /// log-density at the mean, the transposed weights).
    pub(super) fn set_parameters_checked(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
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

    /// log π(a | μ) for one row, from the mean row and the action.
    #[inline]
    pub(super) fn log_density(&self, mean: &[f64], action: &[f64]) -> f64 {
        let mut quadratic = 0.0;
        for ((&a, &m), &inv) in action.iter().zip(mean).zip(&self.inv_std) {
            let z = (a - m) * inv;
            quadratic += z * z;
        }
        self.log_density_at_mean - 0.5 * quadratic
    }

    /// Panics, naming both lengths, for an action of the wrong length.
    pub(super) fn check_action(&self, action: &[f64]) {
        assert_eq!(
            action.len(),
            self.config.action_dim,
            "an action has length {} but the policy expects {}",
            action.len(),
            self.config.action_dim
        );
    }
}
