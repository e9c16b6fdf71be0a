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
//!
//! One job per file: `config` (the architecture and the activation), `network` (the policy,
//! its parameters and the Gaussian head), `workspace` and `tape` (scratch memory and the
//! recorded forward passes), `forward`, `backward` (the weighted score), `fisher`, `kl`,
//! `serialization` (the serde form) and `trait_impls` (`Policy`, `DifferentiablePolicy`).

mod backward;
mod config;
mod fisher;
mod forward;
mod head;
mod kl;
mod network;
mod serialization;
mod tape;
mod trait_impls;
mod workspace;

pub use config::{Activation, MlpConfig};
pub use network::GaussianMlp;
pub use serialization::{GAUSSIAN_MLP_KIND, GaussianMlpFile};
pub use workspace::MlpWorkspace;

/// Rows per tile of the batched passes: a tile's activations (64 rows of 32 units, 16 KiB per
/// layer) stay in the L1 cache from one layer to the next.
const ROW_TILE: usize = 64;
