//! The architecture of a Gaussian MLP: [`MlpConfig`] and the hidden layers' [`Activation`],
//! with the activation's value and derivative, each written once for every pass.

use serde::{Deserialize, Serialize};

use super::GAUSSIAN_MLP_KIND;
use crate::kernels;
use crate::{Error, Result};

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

impl Activation {
    /// Replaces each pre-activation z by f(z).
    pub(super) fn apply_in_place(self, values: &mut [f64]) {
        match self {
            Activation::Tanh => kernels::tanh_in_place(values),
            Activation::Relu => values.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
    }

    /// delta\[i\] *= f′(z_i), read from the outputs a_i = f(z_i): 1 − a_i² for tanh, and for
    /// ReLU 1 where a_i > 0, else 0. What both the backward pass and the forward-mode tangents
    /// of the Fisher-vector product multiply by.
    pub(super) fn times_derivative(self, delta: &mut [f64], activations: &[f64]) {
        match self {
            Activation::Tanh => kernels::times_tanh_derivative(delta, activations),
            Activation::Relu => {
                for (d, &a) in delta.iter_mut().zip(activations) {
                    if a <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
        }
    }
}

/// The architecture of a [`GaussianMlp`](super::GaussianMlp).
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
    pub(super) fn widths(&self) -> Vec<usize> {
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

    /// Rejects zero dimensions or widths and a non-finite initial log σ.
    pub(super) fn validate(&self) -> Result<()> {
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
