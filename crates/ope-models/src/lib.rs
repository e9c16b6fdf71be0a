//! # ope-models
//!
//! Models of an MDP that give the doubly robust estimator (SPEC §1) its time-indexed v̂_k and
//! q̂_k (k = steps left), through [`ope_core::ValueModel`]:
//!
//! - [`MaximumLikelihoodModel`]: DR-BPG's model (SPEC §3). Transition counts and mean rewards
//!   from trajectories with `usize` states and actions, added incrementally
//!   ([`MaximumLikelihoodModel::add_batch`] costs time proportional to the batch), refitted into
//!   an [`ope_envs::TabularMdp`] whose values under the evaluation policy come from ope-envs'
//!   finite-horizon dynamic programming ([`ope_envs::TabularMdp::evaluate_table`]). Pairs
//!   without data are treated as [`UnvisitedPairs`] says (q̂ = 0 by default).
//! - [`ExactModel`]: the true MDP of a tabular domain behind the same interface, DR's best case
//!   and a test oracle.
//! - [`ZeroModel`]: v̂ = q̂ = 0 for any observation and action types, where DR is exactly PDIS;
//!   for domains without a model.
//! - [`RidgeStateValueModel`] and [`RidgeActionValueModel`]: regression models for continuous
//!   observations (cart-pole swing-up, acrobot), see below.
//!
//! All of them implement [`LearnedModel`] (record trajectories, refit, serve the values) and
//! serialise with serde, checked when read back.
//!
//! ## Continuous observations
//!
//! Both regression models fit the returns-to-go y_t = Σ_{t'≥t} γ^{t'−t} R_{t'} of every
//! recorded step by ridge regression on features of the observation and the steps left k
//! ([`ValueRegressionConfig`]: random Fourier features of the standardised observation crossed
//! with hat functions of k). `add_batch` only accumulates sufficient statistics (time linear
//! in the data), `refit` solves the normal equations with faer, and several batches give the
//! fit of all their data at once.
//!
//! - [`RidgeStateValueModel`]: v̂_k(o), with q̂ := v̂. DR is then the *state-only* doubly robust
//!   estimator Σ_t γ^t w_t R_t + Σ_t γ^t (w_{t−1} − w_t) v̂_k(S_t) (w_{−1} = 1), unbiased for
//!   any fitted model because E_πb[ρ_t | S_t] = 1. It lowers the variance importance weights add
//!   off-policy; on-policy (w ≡ 1) it is exactly Monte Carlo.
//! - [`RidgeActionValueModel`]: q̂_k(o, a) = v̂_k(o) plus terms in He₁(c), He₂(c) of the action
//!   standardised under a Gaussian πe, c = (a − μ(o))/σ, so that v̂_k(o) = E_{a∼πe} q̂_k(o, a)
//!   exactly and DR stays unbiased. It also removes variance due to the actions on-policy.
//!
//! No DR estimate removes the variance of the start state: E[DR | S_0] = v(S_0) for any fixed
//! model, so Var(DR) ≥ Var(v(S_0)) whatever the behavior policy (on cart-pole swing-up about
//! 0.6 of Var(g); the README has the measurements).
//!
//! ## Example: DR with a fitted model on the stochastic gridworld
//!
//! ```
//! use ope_core::{Estimator, OffPolicyData, Policy, rollout, seeding::rng_for};
//! use ope_envs::Gridworld;
//! use ope_models::{LearnedModel, MaximumLikelihoodConfig, MaximumLikelihoodModel};
//! use rand::{Rng, RngExt};
//!
//! /// The uniform random policy over the four moves.
//! struct Uniform;
//! impl Policy<usize, usize> for Uniform {
//!     type Workspace = ();
//!     fn workspace(&self) {}
//!     fn log_prob(&self, _s: &usize, _a: &usize, _ws: &mut ()) -> f64 { 0.25f64.ln() }
//!     fn sample<R: Rng + ?Sized>(&self, _s: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
//!         (rng.random_range(0..4), 0.25f64.ln())
//!     }
//! }
//!
//! let gridworld = Gridworld::stochastic();
//! let horizon = gridworld.mdp().horizon();
//! let batch = |iteration: u64| -> Result<Vec<_>, ope_core::Error> {
//!     (0..100).map(|i| rollout(&gridworld, &Uniform, &mut rng_for(1, &[iteration, i]), &mut ())).collect()
//! };
//! let mut model = MaximumLikelihoodModel::with_policy(
//!     MaximumLikelihoodConfig::for_mdp(gridworld.mdp()),
//!     &Uniform,
//! )?;
//! // Iteration 0 fits the model; iteration 1's DR estimate uses it, never its own data.
//! model.add_batch(&batch(0)?)?;
//! model.refit()?;
//! let mut data = OffPolicyData::new(1.0)?;
//! let mut workspace = ();
//! for trajectory in &batch(1)? {
//!     data.push_logged_with_model(trajectory, &Uniform, model.value_model(), horizon, &mut workspace)?;
//! }
//! let dr = Estimator::Dr.estimate(&data)?;
//! let exact = gridworld.evaluate_policy(&Uniform)?.value();
//! // Within 5 standard errors of the exact −126.04 (fixed seed).
//! assert!((dr.value - exact).abs() < 5.0 * dr.std_error.unwrap());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! ## Example: plugging in your own model
//!
//! Any `Send + Sync` type implementing [`ope_core::ValueModel`] can serve DR, for continuous
//! observations too; implementing [`LearnedModel`] as well lets a behavior-policy search refit
//! it between iterations. DR stays unbiased for any model that is fixed while it is used; its
//! variance is lowest when v̂(o, k) = Σ_a πe(a|o) q̂(o, a, k) and both are close to the truth.
//! Here a least-squares fit of the return-to-go, linear in the features (1, x) of a 1-D state
//! and per action, stands in for a regression model:
//!
//! ```
//! use ope_core::{Step, Trajectory, ValueModel};
//! use ope_models::{LearnedModel, Result};
//!
//! /// q̂(x, a, k) = (θ_a · (1, x)) · k / L: a linear fit of the per-step return-to-go, scaled
//! /// by the steps left. πe is uniform over two actions, so v̂ = (q̂(x, 0) + q̂(x, 1)) / 2.
//! #[derive(Default)]
//! struct LinearModel {
//!     horizon: usize,
//!     /// Per action: the normal equations' sums Σ φφᵀ (2x2, row-major) and Σ φ·y.
//!     gram: [[f64; 4]; 2],
//!     moment: [[f64; 2]; 2],
//!     theta: [[f64; 2]; 2],
//! }
//!
//! impl ValueModel<[f64; 1], usize> for LinearModel {
//!     fn state_value(&self, x: &[f64; 1], k: usize) -> f64 {
//!         (self.action_value(x, &0, k) + self.action_value(x, &1, k)) / 2.0
//!     }
//!     fn action_value(&self, x: &[f64; 1], a: &usize, k: usize) -> f64 {
//!         let [b, w] = self.theta[*a];
//!         (b + w * x[0]) * k as f64 / self.horizon as f64
//!     }
//! }
//!
//! impl LearnedModel<[f64; 1], usize> for LinearModel {
//!     fn add_batch(&mut self, trajectories: &[Trajectory<[f64; 1], usize>]) -> Result<()> {
//!         for h in trajectories {
//!             let mut to_go = 0.0;
//!             for (t, step) in h.steps.iter().enumerate().rev() {
//!                 to_go += step.reward;
//!                 let y = to_go * self.horizon as f64 / (self.horizon - t) as f64;
//!                 let (a, x) = (step.action, step.observation[0]);
//!                 let g = &mut self.gram[a];
//!                 g[0] += 1.0; g[1] += x; g[2] += x; g[3] += x * x;
//!                 self.moment[a][0] += y;
//!                 self.moment[a][1] += x * y;
//!             }
//!         }
//!         Ok(())
//!     }
//!     fn refit(&mut self) -> Result<()> {
//!         for a in 0..2 {
//!             let ([g00, g01, _, g11], [m0, m1]) = (self.gram[a], self.moment[a]);
//!             let det = g00 * g11 - g01 * g01;
//!             if det.abs() > 1e-12 {
//!                 self.theta[a] = [(g11 * m0 - g01 * m1) / det, (g00 * m1 - g01 * m0) / det];
//!             }
//!         }
//!         Ok(())
//!     }
//!     fn value_model(&self) -> &dyn ValueModel<[f64; 1], usize> {
//!         self
//!     }
//! }
//!
//! // One-step episodes: reward 2x for action 0 and 1 for action 1.
//! let mut model = LinearModel { horizon: 1, ..Default::default() };
//! let step = |x: f64, action: usize| Step {
//!     observation: [x],
//!     action,
//!     reward: if action == 0 { 2.0 * x } else { 1.0 },
//!     behavior_log_prob: 0.5f64.ln(),
//! };
//! let batch: Vec<_> = [(0.0, 0), (1.0, 0), (0.0, 1), (3.0, 1)]
//!     .into_iter()
//!     .map(|(x, a)| Trajectory { steps: vec![step(x, a)], final_observation: None, terminated: true })
//!     .collect();
//! model.add_batch(&batch)?;
//! model.refit()?;
//! let values = model.value_model();
//! assert!((values.action_value(&[0.5], &0, 1) - 1.0).abs() < 1e-12);
//! assert!((values.state_value(&[0.5], 1) - 1.0).abs() < 1e-12); // (1 + 1) / 2
//! # Ok::<(), ope_models::Error>(())
//! ```

mod continuous;
mod error;
mod exact;
mod maximum_likelihood;
mod model;
mod zero;

pub use continuous::{
    AdvantageBasis, FitSummary, LinearSolver, ObservationScaling, RidgeActionValueModel,
    RidgeStateValueModel, Standardisation, ValueRegressionConfig,
};
pub use error::{Error, Result};

/// The most f64 values a model may hold in one table (2²⁷, 1 GiB): the maximum-likelihood
/// model's q̂ for every steps-left count, state and action, or the ridge models' Gram matrices
/// for every steps-left count. A configuration that needs more is an error naming the horizon,
/// not an allocation that aborts the process.
pub const MAX_TABLE_VALUES: usize = 1 << 27;
pub use exact::ExactModel;
pub use maximum_likelihood::{
    MaximumLikelihoodConfig, MaximumLikelihoodModel, TransitionCount, UnvisitedPairs,
};
pub use model::LearnedModel;
pub use zero::ZeroModel;

/// The README's examples, compiled and run as doctests so they cannot drift.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
