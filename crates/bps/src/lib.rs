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
//! - [`AskTell`] ([`ask_tell`]): the same methods driven from outside, for batches run in the
//!   user's own system: `behavior()` to run, `tell(batch)`, `estimate()`, `save`/`load`.
//! - [`collect`]: reproducible parallel collection; trajectory j of iteration i draws from its
//!   own generator, so results do not depend on the number of threads.
//! - [`exact`]: on tabular domains, the exact MSE of any behavior policy (stationary or
//!   time-dependent), its gradient, and the best softmax behavior policy.
//! - [`design`]: the variance-optimal time-dependent behavior policy of PDIS or DR in closed
//!   form, by one backward pass — the optimum over all Markov behaviors.
//! - [`unbiasedness`]: the check that the mean estimate over many trials equals ρ(πe).
//!
//! ## Example: BPG against Monte Carlo on the 4x4 gridworld
//!
//! ```
//! use bps::{Bpg, BpgConfig, Executor, OnPolicy, Problem};
//! use ope_envs::Gridworld;
//! use ope_policies::SoftmaxTable;
//!
//! let gridworld = Gridworld::deterministic();
//! let evaluation = SoftmaxTable::uniform(16, 4)?; // πe: uniform random
//! let problem = || Problem { environment: &gridworld, evaluation_policy: &evaluation, batch_size: 100, seed: 1 };
//!
//! // The default update rule: a natural-gradient step whose KL adapts to the batch.
//! let bpg = Executor::new(problem(), Bpg::new(&evaluation, BpgConfig::default())?, 20).run()?;
//! let mc = Executor::new(problem(), OnPolicy::monte_carlo(&evaluation), 20).run()?;
//!
//! let (b, m) = (bpg.last(), mc.last());
//! println!("BPG {:.2} ± {:.2}, MC {:.2} ± {:.2}", b.estimate, b.std_error, m.estimate, m.std_error);
//! assert_eq!(b.n_trajectories, 2000);
//! // The behavior policy has moved away from πe, lowering E[IS²] (the uncentered variance),
//! // and nothing suggests it collapsed.
//! assert!(b.kl_divergence.unwrap() > 0.0);
//! assert!(bpg.diagnostics.reliable);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod ask_tell;
pub mod bpg;
pub mod cem;
pub mod collect;
pub mod design;
mod design_method;
pub mod diagnostics;
mod error;
pub mod exact;
pub mod executor;
pub mod method;
pub mod stopping;
pub mod unbiasedness;
pub mod update;

pub use ask_tell::{AskTell, LoggedSystem, SearchEstimate, SearchMethod};
pub use bpg::{BaselineRule, Bpg, BpgConfig, BpgEstimator, OnPolicy};
pub use cem::{OracleCem, OracleCemConfig};
pub use design_method::{
    AdaptiveDesign, AdaptiveDesignConfig, DEFAULT_ADAPTIVE_EPSILON, DEFAULT_PRIOR_WEIGHT,
    DesignSource,
};
pub use diagnostics::{CollapseCriteria, Diagnostics, MeanWeightWindow, Warning, WarningKind};
pub use error::{Error, Result};
pub use executor::{Executor, IterationRecord, Observer, Problem, RunReport, Termination};
pub use method::{BehaviorSearch, Context, IterationOutcome, ModelFit, RefitFailure, Update};
pub use unbiasedness::{UnbiasednessCheck, check_estimates, check_unbiasedness};
pub use update::{
    NaturalConfig, Refusal, SgdConfig, StepReport, TrustRadius, UpdateConfig, UpdateRule,
};
