//! # bps — behavior policy search
//!
//! Behavior Policy Gradient (Hanna, Thomas, Stone and Niekum, ICML 2017): to estimate the value
//! ρ(πe) of an evaluation policy with as few trajectories as possible and without bias, collect
//! data with a behavior policy πθ that keeps moving down the gradient of the estimator's MSE,
//! and average the importance-sampling estimates of all trajectories collected so far.
//!
//! - [`Executor`] runs a [`BehaviorSearch`] method on a [`Problem`], with [`stopping`] rules
//!   and [`Observer`]s, and returns a [`RunReport`] with one [`IterationRecord`] per iteration.
//! - Methods: [`Bpg`] (IS, PDIS or DR), [`OnPolicy`] (Monte Carlo, on-policy DR) and
//!   [`OracleCem`].
//! - [`collect`]: reproducible parallel collection; trajectory j of iteration i draws from its
//!   own generator, so results do not depend on the number of threads.

pub mod bpg;
pub mod cem;
pub mod collect;
mod error;
pub mod exact;
pub mod executor;
pub mod method;
pub mod stopping;
pub mod unbiasedness;

pub use bpg::{BaselineRule, Bpg, BpgConfig, BpgEstimator, OnPolicy, OnPolicyEstimator};
pub use cem::{OracleCem, OracleCemConfig};
pub use error::{Error, Result};
pub use executor::{Executor, IterationRecord, Observer, Problem, RunReport, Termination};
pub use method::{BehaviorSearch, Context, IterationOutcome, Update};
pub use unbiasedness::{UnbiasednessCheck, check_estimates, check_unbiasedness};
