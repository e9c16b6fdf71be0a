//! The categorical multilayer-perceptron policy: continuous observations, a finite set of
//! actions, π(·|o) = softmax(MLP(o)). The network is the Gaussian MLP's (its layers, batched
//! kernels, tape and forward-mode pass, through `gaussian_mlp::head`); only the softmax head
//! is here.

use ope_core::space::Space;
use ope_core::{DifferentiablePolicy, Policy};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::{Activation, Error, GaussianMlp, MlpConfig, MlpWorkspace, Result};

/// The `kind` tag of a categorical MLP in files.
pub const CATEGORICAL_MLP_KIND: &str = "categorical-mlp";

/// The architecture of a [`CategoricalMlp`].
///
/// ```
/// use ope_policies::CategoricalMlpConfig;
/// let config = CategoricalMlpConfig::new(4, 2); // CartPole-v1: 4 observations, 2 actions
/// assert_eq!(config.hidden_sizes, vec![32, 32]);
/// assert_eq!(config.n_parameters(), (4 * 32 + 32) + (32 * 32 + 32) + (32 * 2 + 2));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CategoricalMlpConfig {
    /// The length of an observation.
    pub observation_dim: usize,
    /// The number of actions, 0 to n_actions − 1.
    pub n_actions: usize,
    /// The widths of the hidden layers, input side first (default two of 32). May be empty: the
    /// logits are then linear in the observation (a linear softmax policy).
    pub hidden_sizes: Vec<usize>,
    /// The hidden layers' non-linearity (default tanh).
    pub activation: Activation,
}

impl CategoricalMlpConfig {
    /// Two hidden layers of 32 tanh units, as the Gaussian MLP's default.
    pub fn new(observation_dim: usize, n_actions: usize) -> Self {
        Self {
            observation_dim,
            n_actions,
            hidden_sizes: vec![32, 32],
            activation: Activation::Tanh,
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

    /// The length of θ: Σ_layers (in·out + out), the last layer's out being n_actions.
    pub fn n_parameters(&self) -> usize {
        let mut widths = vec![self.observation_dim];
        widths.extend_from_slice(&self.hidden_sizes);
        widths.push(self.n_actions);
        widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    /// Rejects zero dimensions or widths.
    fn validate(&self) -> Result<()> {
        let invalid = |reason: String| Error::InvalidPolicy {
            policy: CATEGORICAL_MLP_KIND,
            reason,
        };
        if self.observation_dim == 0 || self.n_actions == 0 {
            return Err(invalid(format!(
                "observation_dim and n_actions must be positive, got {} and {}",
                self.observation_dim, self.n_actions
            )));
        }
        if let Some(l) = self.hidden_sizes.iter().position(|&h| h == 0) {
            return Err(invalid(format!("hidden layer {l} has width 0")));
        }
        Ok(())
    }

    /// The logit network as a Gaussian MLP's configuration (its log σ is not used).
    fn network(&self) -> MlpConfig {
        MlpConfig::new(self.observation_dim, self.n_actions)
            .with_hidden_sizes(self.hidden_sizes.clone())
            .with_activation(self.activation)
    }
}

/// A softmax policy over `n_actions` actions whose logits are a multilayer perceptron of a
/// continuous observation:
///
/// π(a|o) = exp(ℓ_a(o)) / Σ_b exp(ℓ_b(o)), ℓ = MLP(o) with tanh (or ReLU) hidden layers and a
/// linear output of n_actions logits.
///
/// ∇θ log π(a|o) = Jᵀ (e_a − π(·|o)) with J the Jacobian of the logits, by hand-written
/// backpropagation; the Fisher information of one observation is Jᵀ (diag π − π πᵀ) J, and the
/// KL divergence is Σ_a π(a|o) (log π(a|o) − log π'(a|o)), both exact.
///
/// **Parameter layout.** θ = \[W_0, b_0, W_1, b_1, …, W_L, b_L\], each W_l input-major (the
/// weight from unit i of the layer below to unit j is W_l\[i·out_l + j\]), as the Gaussian
/// MLP's without log σ. The default architecture for CartPole-v1 (4 observations, 2 actions)
/// has 4·32+32 + 32·32+32 + 32·2+2 = 1282 parameters.
///
/// Observations are any `O: AsRef<[f64]>`, actions `usize`. Through the [`Policy`] traits an
/// observation of the wrong length is a programming error and panics naming both lengths; an
/// action outside 0..n_actions has log-probability −∞, and differentiating at one panics
/// naming it. The checked methods ([`CategoricalMlp::probabilities`],
/// [`CategoricalMlp::try_log_prob`]) return these as errors instead.
///
/// ```
/// use ope_core::{DifferentiablePolicy, Policy};
/// use ope_policies::{CategoricalMlp, CategoricalMlpConfig, MlpWorkspace};
///
/// // A linear softmax policy: logits ℓ = o·W + b with W = [[1, −1]], b = [0, 0].
/// let config = CategoricalMlpConfig::new(1, 2).with_hidden_sizes([]);
/// let policy = CategoricalMlp::from_parameters(config, vec![1.0, -1.0, 0.0, 0.0])?;
/// let mut workspace = MlpWorkspace::default();
/// let probabilities = policy.probabilities(&[0.5], &mut workspace)?;
/// // π(0|0.5) = e^0.5 / (e^0.5 + e^−0.5) = 1 / (1 + e^−1).
/// assert!((probabilities[0] - 1.0 / (1.0 + (-1.0f64).exp())).abs() < 1e-15);
///
/// // ∂ log π(0|o)/∂W = o (1 − π(0|o), −π(1|o)).
/// let mut grad = vec![0.0; policy.n_parameters()];
/// policy.add_grad_log_prob(&[0.5], &0, 1.0, &mut grad, &mut workspace);
/// assert!((grad[0] - 0.5 * probabilities[1]).abs() < 1e-15);
/// # Ok::<(), ope_policies::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CategoricalMlpFile", into = "CategoricalMlpFile")]
pub struct CategoricalMlp {
    config: CategoricalMlpConfig,
    /// The logit network: a Gaussian MLP with action_dim = n_actions whose log σ block is
    /// always 0 and is not part of θ.
    network: GaussianMlp,
}

/// The serde form of a [`CategoricalMlp`]: its configuration and flat parameter vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CategoricalMlpFile {
    /// Always `"categorical-mlp"`.
    pub kind: String,
    /// The architecture.
    pub config: CategoricalMlpConfig,
    /// θ, in the layout documented on [`CategoricalMlp`].
    pub parameters: Vec<f64>,
}

impl TryFrom<CategoricalMlpFile> for CategoricalMlp {
    type Error = Error;

    fn try_from(file: CategoricalMlpFile) -> Result<Self> {
        if file.kind != CATEGORICAL_MLP_KIND {
            return Err(Error::WrongKind {
                expected: CATEGORICAL_MLP_KIND,
                found: file.kind,
            });
        }
        Self::from_parameters(file.config, file.parameters)
    }
}

impl From<CategoricalMlp> for CategoricalMlpFile {
    fn from(policy: CategoricalMlp) -> Self {
        let parameters = policy.parameters().to_vec();
        Self {
            kind: CATEGORICAL_MLP_KIND.to_owned(),
            config: policy.config,
            parameters,
        }
    }
}

/// log Σ_b exp(ℓ_b), shifted by the largest logit so that no exp overflows; summed in order
/// with the pure-Rust libm (the same bits on every CPU).
fn log_sum_exp(logits: &[f64]) -> f64 {
    let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let sum: f64 = logits.iter().map(|&l| libm::exp(l - max)).sum();
    max + libm::log(sum)
}

impl CategoricalMlp {
    /// A policy with Glorot-uniform weights (each layer's drawn from U(−l, l),
    /// l = √(6 / (in + out))) and zero biases, drawn from `rng` layer by layer in the parameter
    /// layout's order (the Gaussian MLP's initialisation).
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] if a dimension or width is zero.
    pub fn new<R: Rng + ?Sized>(config: CategoricalMlpConfig, rng: &mut R) -> Result<Self> {
        config.validate()?;
        let network = GaussianMlp::new(config.network(), rng)?;
        Ok(Self { config, network })
    }

    /// A policy with the given architecture and θ (layout as documented on [`CategoricalMlp`]).
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] for a bad configuration; [`Error::Core`] with a length
    /// mismatch or a non-finite parameter, naming it.
    pub fn from_parameters(config: CategoricalMlpConfig, parameters: Vec<f64>) -> Result<Self> {
        config.validate()?;
        let network_config = config.network();
        let zeros = vec![0.0; network_config.n_parameters()];
        let mut policy = Self {
            network: GaussianMlp::from_parameters(network_config, zeros)?,
            config,
        };
        policy.set_parameters(&parameters)?;
        Ok(policy)
    }

    /// The architecture.
    pub fn config(&self) -> &CategoricalMlpConfig {
        &self.config
    }

    /// The length of an observation.
    pub fn observation_dim(&self) -> usize {
        self.config.observation_dim
    }

    /// The number of actions.
    pub fn n_actions(&self) -> usize {
        self.config.n_actions
    }

    /// θ, in the layout documented on [`CategoricalMlp`].
    pub fn parameters(&self) -> &[f64] {
        &self.network.parameters()[..self.network.log_std_offset()]
    }

    /// The length of θ.
    pub fn n_parameters(&self) -> usize {
        self.network.log_std_offset()
    }

    /// Replaces θ; fails, leaving the policy unchanged, for a wrong length or a non-finite
    /// value.
    ///
    /// # Errors
    /// [`ope_core::Error::LengthMismatch`] or [`ope_core::Error::InvalidParameter`], naming the
    /// parameter.
    pub fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        if parameters.len() != self.n_parameters() {
            return Err(ope_core::Error::LengthMismatch {
                what: "categorical-mlp parameters",
                expected: self.n_parameters(),
                found: parameters.len(),
            });
        }
        if let Some(i) = parameters.iter().position(|p| !p.is_finite()) {
            return Err(ope_core::Error::InvalidParameter {
                name: "categorical-mlp parameters",
                reason: format!("parameter {i} is not finite ({})", parameters[i]),
            });
        }
        let mut with_log_std = Vec::with_capacity(parameters.len() + self.config.n_actions);
        with_log_std.extend_from_slice(parameters);
        with_log_std.resize(parameters.len() + self.config.n_actions, 0.0);
        self.network.set_parameters(&with_log_std)
    }

    /// Checks that the policy maps observations of length `observation_dim` to `n_actions`
    /// actions, for example after loading it from a file.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] naming both shapes.
    pub fn check_dims(&self, observation_dim: usize, n_actions: usize) -> Result<()> {
        let found = (self.config.observation_dim, self.config.n_actions);
        if found != (observation_dim, n_actions) {
            return Err(Error::InvalidPolicy {
                policy: CATEGORICAL_MLP_KIND,
                reason: format!(
                    "expected observations of length {observation_dim} and {n_actions} \
                     actions, the policy has {} and {}",
                    found.0, found.1
                ),
            });
        }
        Ok(())
    }

    /// An error naming both lengths unless the observation has `observation_dim` entries, all
    /// finite.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`].
    pub fn check_observation(&self, observation: &[f64]) -> Result<()> {
        let invalid = |reason: String| Error::InvalidPolicy {
            policy: CATEGORICAL_MLP_KIND,
            reason,
        };
        if observation.len() != self.config.observation_dim {
            return Err(invalid(format!(
                "an observation has length {} but the policy expects {}",
                observation.len(),
                self.config.observation_dim
            )));
        }
        if let Some(i) = observation.iter().position(|o| !o.is_finite()) {
            return Err(invalid(format!(
                "observation entry {i} is not finite ({})",
                observation[i]
            )));
        }
        Ok(())
    }

    /// An error naming the action unless it is in 0..n_actions.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`].
    pub fn check_action(&self, action: usize) -> Result<()> {
        if action >= self.config.n_actions {
            return Err(Error::InvalidPolicy {
                policy: CATEGORICAL_MLP_KIND,
                reason: format!(
                    "action {action} is outside the policy's actions 0..{}",
                    self.config.n_actions
                ),
            });
        }
        Ok(())
    }

    /// π(·|o), n_actions probabilities summing to 1 (to rounding).
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] for an observation of the wrong length or with a non-finite
    /// entry.
    pub fn probabilities(
        &self,
        observation: &[f64],
        workspace: &mut MlpWorkspace,
    ) -> Result<Vec<f64>> {
        self.check_observation(observation)?;
        let logits =
            self.network
                .head_outputs(std::slice::from_ref(&observation), workspace, false);
        let normaliser = log_sum_exp(logits);
        Ok(logits.iter().map(|&l| libm::exp(l - normaliser)).collect())
    }

    /// log π(a|o), with the observation and the action checked.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] for an observation of the wrong length or with a non-finite
    /// entry, or an action outside 0..n_actions.
    pub fn try_log_prob(
        &self,
        observation: &[f64],
        action: usize,
        workspace: &mut MlpWorkspace,
    ) -> Result<f64> {
        self.check_observation(observation)?;
        self.check_action(action)?;
        Ok(Policy::<&[f64], usize>::log_prob(
            self,
            &observation,
            &action,
            workspace,
        ))
    }

    /// The logits ℓ(o_i) of the n observations into `logits` (n × n_actions, row-major).
    ///
    /// # Panics
    /// If `logits.len() != n · n_actions` or an observation has the wrong length.
    pub fn logits_batch<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        logits: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let len = observations.len() * self.config.n_actions;
        assert_eq!(logits.len(), len, "one logit row per observation");
        logits.copy_from_slice(self.network.head_outputs(observations, workspace, false));
    }

    /// The mean over the observations of KL(self(·|o) ‖ other(·|o)); 0 for no observations.
    ///
    /// # Panics
    /// If the policies have different observation dimensions or numbers of actions.
    pub fn mean_kl_divergence<O: AsRef<[f64]>>(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
    ) -> f64 {
        if observations.is_empty() {
            return 0.0;
        }
        self.kl_divergence_total(other, observations, workspace) / observations.len() as f64
    }

    /// Σ_i KL(self(·|o_i) ‖ other(·|o_i)) in order, each row
    /// Σ_a π(a|o) ((ℓ_a − lse ℓ) − (ℓ'_a − lse ℓ')).
    fn kl_divergence_total<O: AsRef<[f64]>>(
        &self,
        other: &Self,
        observations: &[O],
        workspace: &mut MlpWorkspace,
    ) -> f64 {
        assert!(
            self.config.observation_dim == other.config.observation_dim
                && self.config.n_actions == other.config.n_actions,
            "KL between categorical MLPs of different shapes ({}→{} and {}→{})",
            self.config.observation_dim,
            self.config.n_actions,
            other.config.observation_dim,
            other.config.n_actions
        );
        let mut total = 0.0;
        self.network
            .head_output_pairs(&other.network, observations, workspace, |own, others| {
                let (normaliser, other_normaliser) = (log_sum_exp(own), log_sum_exp(others));
                let mut kl = 0.0;
                for (&l, &m) in own.iter().zip(others) {
                    let log_p = l - normaliser;
                    kl += libm::exp(log_p) * (log_p - (m - other_normaliser));
                }
                // Rounding can leave a tiny negative sum for equal distributions.
                total += kl.max(0.0);
            });
        total
    }

    /// Panics, naming it, for an action outside 0..n_actions.
    fn assert_action(&self, action: usize) {
        assert!(
            action < self.config.n_actions,
            "action {action} is outside the policy's actions 0..{}",
            self.config.n_actions
        );
    }

    /// The action drawn by inverting the cumulative distribution at one uniform u ∈ [0, 1),
    /// and its log-probability.
    fn draw(logits: &[f64], u: f64) -> (usize, f64) {
        let normaliser = log_sum_exp(logits);
        let mut cumulative = 0.0;
        let mut last_possible = 0;
        for (a, &l) in logits.iter().enumerate() {
            let log_p = l - normaliser;
            let p = libm::exp(log_p);
            if p > 0.0 {
                last_possible = a;
            }
            cumulative += p;
            if u < cumulative {
                return (a, log_p);
            }
        }
        // Rounding left the sum just below u: the last action with positive probability.
        (last_possible, logits[last_possible] - normaliser)
    }
}

impl<O: AsRef<[f64]>> Policy<O, usize> for CategoricalMlp {
    type Workspace = MlpWorkspace;

    fn workspace(&self) -> MlpWorkspace {
        MlpWorkspace::default()
    }

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Continuous(self.config.observation_dim))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.config.n_actions))
    }

    /// A batch of observations shares each layer's matrix product.
    fn prefers_batches(&self) -> bool {
        true
    }

    /// ℓ_a(o) − log Σ_b exp(ℓ_b(o)); −∞ for an action outside 0..n_actions.
    fn log_prob(&self, observation: &O, action: &usize, workspace: &mut MlpWorkspace) -> f64 {
        let mut out = [0.0];
        self.log_prob_batch(
            std::slice::from_ref(observation),
            std::slice::from_ref(action),
            &mut out,
            workspace,
        );
        out[0]
    }

    /// One uniform draw, inverting the cumulative probabilities in action order.
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &O,
        rng: &mut R,
        workspace: &mut MlpWorkspace,
    ) -> (usize, f64) {
        let logits = self
            .network
            .head_outputs(std::slice::from_ref(observation), workspace, false);
        Self::draw(logits, rng.random())
    }

    /// One forward pass for the whole batch, then the log-softmax row by row.
    fn log_prob_batch(
        &self,
        observations: &[O],
        actions: &[usize],
        log_probs: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let n = observations.len();
        assert_eq!(n, actions.len(), "one action per observation");
        assert_eq!(n, log_probs.len(), "one output per observation");
        let k = self.config.n_actions;
        let logits = self.network.head_outputs(observations, workspace, false);
        for ((row, &action), out) in logits.chunks_exact(k).zip(actions).zip(log_probs) {
            *out = if action < k {
                row[action] - log_sum_exp(row)
            } else {
                f64::NEG_INFINITY
            };
        }
    }

    /// One forward pass for the whole batch (recorded on the tape while recording), then one
    /// uniform from each row's generator, so the i-th action depends only on `rngs[i]` and o_i.
    fn sample_batch<R: Rng>(
        &self,
        observations: &[O],
        rngs: &mut [R],
        actions: &mut [usize],
        log_probs: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let n = observations.len();
        assert_eq!(n, rngs.len(), "one generator per observation");
        assert_eq!(n, actions.len(), "one action per observation");
        assert_eq!(n, log_probs.len(), "one output per observation");
        let k = self.config.n_actions;
        let logits = self.network.head_outputs(observations, workspace, true);
        for (((row, rng), action), out) in logits
            .chunks_exact(k)
            .zip(rngs.iter_mut())
            .zip(actions.iter_mut())
            .zip(log_probs.iter_mut())
        {
            (*action, *out) = Self::draw(row, rng.random());
        }
    }

    /// Σ_a π(a|o) (log π(a|o) − log π'(a|o)); see [`CategoricalMlp::mean_kl_divergence`].
    fn kl_divergence(
        &self,
        other: &Self,
        observation: &O,
        workspace: &mut MlpWorkspace,
    ) -> Option<f64> {
        Some(self.kl_divergence_total(other, std::slice::from_ref(observation), workspace))
    }

    /// Two batched forward passes, then the closed form row by row, summed in order.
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
        self.config == other.config && self.parameters() == other.parameters()
    }
}

impl<O: AsRef<[f64]>> DifferentiablePolicy<O, usize> for CategoricalMlp {
    fn parameters(&self) -> &[f64] {
        CategoricalMlp::parameters(self)
    }

    fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        CategoricalMlp::set_parameters(self, parameters)
    }

    fn n_parameters(&self) -> usize {
        CategoricalMlp::n_parameters(self)
    }

    /// Keeps the forward passes of the following `sample_batch` calls on this workspace, so
    /// that the weighted gradient over the same rows skips its forward pass.
    fn start_recording(&self, workspace: &mut MlpWorkspace) {
        workspace.start_recording();
    }

    fn stop_recording(&self, workspace: &mut MlpWorkspace) {
        workspace.stop_recording();
    }

    /// F·v with F = (1/n) Σ_i J_iᵀ (diag π_i − π_i π_iᵀ) J_i, J_i the Jacobian of the logits
    /// at o_i: exact, by one forward, one forward-mode and one backward pass.
    fn fisher_vector_product(
        &self,
        observations: &[O],
        vector: &[f64],
        out: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) -> Option<()> {
        self.network.head_fisher_vector_product(
            observations,
            vector,
            out,
            workspace,
            |logits, tangent, product| {
                let normaliser = log_sum_exp(logits);
                let mut mean_tangent = 0.0;
                for ((p, &l), &u) in product.iter_mut().zip(logits).zip(tangent) {
                    *p = libm::exp(l - normaliser);
                    mean_tangent += *p * u;
                }
                for (p, &u) in product.iter_mut().zip(tangent) {
                    *p *= u - mean_tangent;
                }
            },
        );
        Some(())
    }

    fn add_grad_log_prob(
        &self,
        observation: &O,
        action: &usize,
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

    /// One forward and one backward pass for the whole batch: ∂ log π(a|o)/∂ℓ = e_a − π(·|o),
    /// each row scaled by its weight, back-propagated through the layers.
    ///
    /// # Panics
    /// If the lengths disagree, an observation has the wrong length or an action is outside
    /// 0..n_actions.
    fn add_weighted_grad_log_probs(
        &self,
        observations: &[O],
        actions: &[usize],
        weights: &[f64],
        grad: &mut [f64],
        workspace: &mut MlpWorkspace,
    ) {
        let n = observations.len();
        assert_eq!(n, actions.len(), "one action per observation");
        assert_eq!(n, weights.len(), "one weight per observation");
        let k = self.config.n_actions;
        self.network
            .add_weighted_head_scores(observations, grad, workspace, |logits, upstream| {
                for (((row, delta), &action), &weight) in logits
                    .chunks_exact(k)
                    .zip(upstream.chunks_exact_mut(k))
                    .zip(actions)
                    .zip(weights)
                {
                    self.assert_action(action);
                    let normaliser = log_sum_exp(row);
                    for (b, (d, &l)) in delta.iter_mut().zip(row).enumerate() {
                        let indicator = if b == action { 1.0 } else { 0.0 };
                        *d = weight * (indicator - libm::exp(l - normaliser));
                    }
                }
            });
    }
}
