//! # ope-policies
//!
//! Policy classes for behavior policy search, implementing [`ope_core::Policy`] and
//! [`ope_core::DifferentiablePolicy`]:
//!
//! - [`SoftmaxTable`]: π(a|s) = softmax(θ_s/τ) over a finite state and action space (the
//!   gridworlds), with cached log-probabilities so that BPG's inner loop is a table lookup, and
//!   the JSON file format of the specification.
//! - [`GaussianMlp`]: a diagonal Gaussian whose mean is a multilayer perceptron (default two
//!   hidden layers of 32 tanh units) and whose log standard deviation is a learnable vector;
//!   gradients by hand-written backpropagation, batched over many observations, plus what
//!   TRPO needs (means, the closed-form KL and its gradient, Fisher-vector products).
//! - [`CategoricalMlp`]: π(·|o) = softmax(MLP(o)) over a finite set of actions for continuous
//!   observations (gymnasium's CartPole-v1), on the Gaussian MLP's network: the same batched
//!   passes, plus the softmax head's score, exact Fisher-vector product and KL.
//! - [`checkpoint`]: compact binary files (a versioned header and a bincode payload) for every
//!   policy.
//! - [`training`]: REINFORCE for softmax tables and TRPO (with rllab's linear feature
//!   baseline) for Gaussian MLPs, on any [`ope_core::Environment`].
//!
//! ## Example: the weighted score of a batch
//!
//! BPG's gradient is Σ_i c_i ∇θ log πθ(a_i|s_i) for per-step coefficients c_i; one call
//! accumulates it.
//!
//! ```
//! use ope_core::DifferentiablePolicy;
//! use ope_policies::SoftmaxTable;
//!
//! let policy = SoftmaxTable::uniform(3, 2)?;
//! let (states, actions, coefficients) = ([0usize, 0, 2], [1usize, 0, 1], [2.0, 1.0, -1.0]);
//! let mut grad = vec![0.0; policy.n_parameters()];
//! policy.add_weighted_grad_log_probs(&states, &actions, &coefficients, &mut grad, &mut ());
//! // State 0: 2·(e_1 − ½) + 1·(e_0 − ½) = (−1 + ½, 1 − ½) = (−0.5, 0.5).
//! // State 2: −1·(e_1 − ½) = (0.5, −0.5). State 1 was never visited.
//! assert_eq!(grad, vec![-0.5, 0.5, 0.0, 0.0, 0.5, -0.5]);
//! # Ok::<(), ope_policies::Error>(())
//! ```

mod action;
mod categorical_mlp;
pub mod checkpoint;
mod error;
mod gaussian_mlp;
mod kernels;
mod softmax_table;
mod time_dependent_table;
pub mod training;

pub use action::ContinuousAction;
pub use categorical_mlp::{
    CATEGORICAL_MLP_KIND, CategoricalMlp, CategoricalMlpConfig, CategoricalMlpFile,
};
pub use error::{Error, Result};
pub use gaussian_mlp::{
    Activation, GAUSSIAN_MLP_KIND, GaussianMlp, GaussianMlpFile, MlpConfig, MlpWorkspace,
};
pub use softmax_table::{SOFTMAX_TABLE_KIND, SoftmaxTable, SoftmaxTableFile};
pub use time_dependent_table::{
    TIME_DEPENDENT_TABLE_KIND, TimeDependentTable, TimeDependentTableFile, ZERO_PROBABILITY_LOGIT,
};

/// The README's example, compiled and run as a doctest so it cannot drift.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
