//! # ope-core
//!
//! The foundation of off-policy policy evaluation: the data a behavior policy logs, the traits a
//! policy and an environment implement, unbiased and self-normalised estimators of an evaluation
//! policy's value, and the gradient of an unbiased estimator's mean squared error with respect to
//! the behavior policy — the quantity that Behavior Policy Gradient (Hanna et al., ICML 2017)
//! descends.
//!
//! This crate knows no concrete environment, policy class or optimiser.
//!
//! - [`Step`], [`Trajectory`], [`Dataset`]: logged data, generic over observations and actions.
//! - [`Policy`], [`DifferentiablePolicy`], [`Environment`]: the traits other crates implement;
//!   [`rollout_into`] runs one episode; [`TimeIndexed`] shows policies the time step
//!   ([`Timed`] observations), for behavior policies that depend on it.
//! - [`estimators`]: MC, IS, PDIS, WIS, WPDIS, DR and WDR over [`OffPolicyData`], with standard
//!   errors and confidence intervals ([`Estimator::estimate`]).
//! - [`gradient`]: Lemma 1 for any [`UnbiasedEstimator`], as per-step coefficients.
//! - [`intervals`]: normal, t, bootstrap, empirical-Bernstein and betting intervals and
//!   one-sided lower bounds for the mean of per-trajectory values collected in batches.
//! - [`seeding`]: one generator per unit of work, so results do not depend on scheduling.
//! - [`stats`]: mean, variance, standard error, normal and Student-t quantiles and p-values.
//! - `testing` (feature `testing`): small policies for the tests, examples and benches of the
//!   crates above.
//!
//! ## Example: estimating a policy's value from logged data
//!
//! ```
//! use ope_core::{Estimator, OffPolicyData, OffPolicyStep};
//!
//! // Two one-step trajectories logged by a behavior policy; the evaluation policy is twice as
//! // likely to take the first action and half as likely to take the second.
//! let mut data = OffPolicyData::new(1.0)?;
//! data.push([OffPolicyStep { reward: 1.0, log_ratio: 2f64.ln(), ..Default::default() }])?;
//! data.push([OffPolicyStep { reward: 6.0, log_ratio: 0.5f64.ln(), ..Default::default() }])?;
//! let estimate = Estimator::Is.estimate(&data)?;
//! assert!((estimate.value - 2.5).abs() < 1e-12); // (1·2 + 6·0.5) / 2
//! let [lo, hi] = estimate.ci95.unwrap();
//! assert!(lo < estimate.value && estimate.value < hi);
//! # Ok::<(), ope_core::Error>(())
//! ```

mod data;
mod environment;
mod error;
pub mod estimators;
pub mod gradient;
pub mod intervals;
pub mod linalg;
mod policy;
pub mod seeding;
pub mod space;
pub mod stats;
#[cfg(feature = "testing")]
pub mod testing;
mod timed;
mod weighted;

pub use data::{Dataset, Step, Trajectory};
pub use environment::{Environment, Transition, rollout, rollout_into};
pub use error::{Error, Result};
pub use estimators::{
    DoublyRobust, Estimate, Estimator, ImportanceSampling, OffPolicyData, OffPolicyStep,
    PerDecisionImportanceSampling, StepValues, UnbiasedEstimator, ValueModel,
};
pub use policy::{DifferentiablePolicy, Policy};
pub use timed::{TimeIndexed, Timed, untimed};
