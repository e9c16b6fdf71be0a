//! # ope-envs
//!
//! The four domains of the behavior-policy-search experiments (SPEC §4), each an
//! [`ope_core::Environment`], with exact evaluation for the tabular ones and Monte Carlo ground
//! truth for any of them:
//!
//! - [`Gridworld`]: the deterministic 4x4 gridworld ([`Gridworld::deterministic`]) and the
//!   stochastic 10x10 one ([`Gridworld::stochastic`]), configured by [`GridworldConfig`].
//! - [`TabularMdp`]: an explicit finite MDP (outcomes with deterministic rewards, terminal states,
//!   a start distribution), which the gridworlds sample from and which other crates can build
//!   with [`TabularMdp::builder`]. [`TabularMdp::evaluate_policy`] computes the time-indexed
//!   values v_k, q_k (k = steps left) and ρ(π) of any tabular policy by dynamic programming, as a
//!   [`FiniteHorizonValues`] that DR can use directly as its [`ope_core::ValueModel`].
//!   A user's own MDP is read from a JSON file ([`TabularMdp::load_json`], SPEC §8.7) or built
//!   from dense arrays ([`DenseMdp`]).
//! - [`CartPoleSwingUp`] and [`Acrobot`]: the continuous domains, with their constants in
//!   [`CartPoleSwingUpConfig`] and [`AcrobotConfig`].
//! - [`monte_carlo_value`]: N roll-outs in parallel, seeded per roll-out, bit-identical for any
//!   number of threads ([`DEFAULT_N_ROLLOUTS`] = 1,000,000).
//!
//! Every configuration is checked on construction and reports a bad constant as an [`Error`];
//! an action a domain cannot execute is [`ope_core::Error::InvalidAction`].
//!
//! ## Example: the exact value of a policy on the 4x4 gridworld
//!
//! ```
//! use ope_core::{Environment, Policy, rollout, seeding::rng_for};
//! use ope_envs::Gridworld;
//! use rand::{Rng, RngExt};
//!
//! /// North with probability 1/2, east with probability 1/2.
//! struct NorthOrEast;
//! impl Policy<usize, usize> for NorthOrEast {
//!     type Workspace = ();
//!     fn workspace(&self) {}
//!     fn log_prob(&self, _s: &usize, a: &usize, _ws: &mut ()) -> f64 {
//!         if *a == Gridworld::NORTH || *a == Gridworld::EAST { 0.5f64.ln() } else { f64::NEG_INFINITY }
//!     }
//!     fn sample<R: Rng + ?Sized>(&self, _s: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
//!         let a = if rng.random::<bool>() { Gridworld::NORTH } else { Gridworld::EAST };
//!         (a, 0.5f64.ln())
//!     }
//! }
//!
//! let gridworld = Gridworld::deterministic();
//! let values = gridworld.evaluate_policy(&NorthOrEast)?;
//! // Moving only north and east, every episode reaches the terminal cell (3,3) within 100 steps.
//! let trajectory = rollout(&gridworld, &NorthOrEast, &mut rng_for(3, &[0]), &mut ())?;
//! assert!(trajectory.terminated);
//! assert!(values.value() > -100.0 && values.value() < 10.0);
//! # Ok::<(), ope_envs::Error>(())
//! ```

mod acrobot;
mod cartpole;
mod dynamic_programming;
mod error;
mod gridworld;
mod ground_truth;
mod initial_state;
mod mdp_file;
mod tabular;

pub use acrobot::{Acrobot, AcrobotConfig};
pub use cartpole::{CartPoleSwingUp, CartPoleSwingUpConfig};
pub use dynamic_programming::{FiniteHorizonValues, POLICY_TOLERANCE, tabulate_policy};
pub use error::{Error, Result};
pub use gridworld::{Gridworld, GridworldConfig};
pub use ground_truth::{
    CHUNK_SIZE, DEFAULT_N_ROLLOUTS, MonteCarloValue, monte_carlo_value,
    monte_carlo_value_with_progress,
};
pub use initial_state::{InitialStateShare, initial_state_share};
pub use mdp_file::{
    DENSE_MDP_FIELDS, DENSE_TOLERANCE, DenseMdp, MAX_MDP_FILE_BYTES, RewardTable, TABULAR_MDP_KIND,
};
pub use tabular::{Outcome, PROBABILITY_TOLERANCE, TabularMdp, TabularMdpBuilder};
