//! # ope-data
//!
//! Logged trajectories for off-policy evaluation, in one file format shared by the `bps`
//! command line (`bps estimate`) and the library: a strict reader and a writer of JSON Lines,
//! and conversions to and from [`ope_core::Dataset`] (what the library records) and
//! [`ope_core::OffPolicyData`] (what its estimators read).
//!
//! - [`LoggedData`]: checked trajectories; [`LoggedData::read`] / [`LoggedData::load`] and
//!   [`LoggedData::write`] / [`LoggedData::save`];
//!   [`LoggedData::from_dataset`] / [`LoggedData::to_dataset`];
//!   [`LoggedData::estimate`] for any [`ope_core::Estimator`].
//! - [`Columns`]: the same data as columns of equal length, one row per step (NumPy arrays,
//!   data frames), read by [`LoggedData::from_columns`] through the same checks, every message
//!   naming the row and the column.
//! - [`LoggedTrajectory`], [`LoggedStep`], [`LoggedValue`]: one line, one step, one state or
//!   action; [`Loggable`] links them to `ope-core`'s observation and action types.
//! - [`Error`]: every message names the line (1-based) and, inside a line, the step
//!   (`steps[i]`, 0-based as in the JSON array) and the field.
//!
//! ## The format
//!
//! One trajectory per line, as a JSON object:
//!
//! ```json
//! {"steps": [{"state": 0, "action": 1, "reward": -1.0, "behavior_prob": 0.25, "target_prob": 0.7}], "terminated": true}
//! ```
//!
//! | field | of | required | meaning |
//! |---|---|---|---|
//! | `steps` | line | yes | the decisions, in order; `[]` is an episode that began in a terminal state (return 0, weight 1) |
//! | `final_state` (or `final_observation`) | line | no | S_T, the state after the last action; `null` is no state |
//! | `terminated` | line | no (`false`) | whether S_T is terminal |
//! | `state` (or `observation`), `action` | step | no | a non-negative integer (discrete) or a non-empty array of finite numbers (continuous) |
//! | `reward` | step | yes | R_t, a finite number |
//! | `behavior_prob` or `behavior_log_prob` | step | for IS, PDIS, WIS, WPDIS, DR, WDR | πb(A_t\|S_t) in (0, 1], or its logarithm (a log-density for continuous actions) |
//! | `target_prob` or `target_log_prob` | step | as above | πe(A_t\|S_t) in \[0, 1\] (0: πe never takes A_t, weight 0), or its logarithm |
//! | `v_hat`, `q_hat` | step | for DR, WDR | v̂(S_t) and q̂(S_t, A_t) with the steps left at time t; v̂ after the last step is 0 |
//!
//! The reader refuses, naming the line, the step and the field:
//!
//! - invalid JSON, a duplicate key, a field not in the table, a line that is not an object;
//! - a missing `reward` or `steps`; a number where JSON cannot spell one (`1e999`, `"NaN"`);
//! - a state or action that is a float, negative, an empty array, or an array of non-numbers;
//!   states (the final states included) of different kinds or dimensions anywhere in the data;
//!   the same for actions; a state or action given on some steps and not on others;
//! - a probability outside its range, a probability given both ways, a log-probability of a
//!   discrete action above 0;
//! - a line longer than [`MAX_LINE_BYTES`] (so `/dev/zero` is refused after 16 MiB), a line
//!   that is not UTF-8, a byte-order mark on any line but the first (the first may have one);
//! - a file with no trajectory (blank lines are skipped).
//!
//! Which fields are needed depends on the estimator: MC reads only rewards, and never fails on
//! probabilities; the others fail on the first step that lacks what they read. A trajectory
//! whose cumulative log importance weight passes [`ope_core::estimators::MAX_LOG_WEIGHT`] is
//! refused ([`Error::WeightOverflow`], naming its line and step); so is an estimate or standard
//! error that overflows `f64` ([`Error::NotFinite`]), instead of an infinite value.
//!
//! The other names are those of [`ope_core::Trajectory`]'s serde form, so a file with one
//! `serde_json::to_string(&trajectory)` per line is logged data too (for MC as it is; the
//! other estimators also need the target policy's probabilities, which
//! [`LoggedData::from_dataset`] adds).
//!
//! [`LoggedData::write`] writes log-probabilities (`behavior_log_prob`, `target_log_prob`,
//! shortest round-trip decimal, so the bits survive) and `target_prob: 0.0` for a target
//! log-probability of −∞.
//!
//! ## Example: from the library's trajectories to an estimate
//!
//! ```
//! use ope_core::{Dataset, Estimator, Policy, Step, Trajectory};
//! use ope_data::LoggedData;
//!
//! /// The target policy: action 1 with probability 0.8 in every state.
//! struct Target;
//! impl Policy<usize, usize> for Target {
//!     type Workspace = ();
//!     fn workspace(&self) {}
//!     fn log_prob(&self, _: &usize, action: &usize, _: &mut ()) -> f64 {
//!         if *action == 1 { 0.8f64.ln() } else { 0.2f64.ln() }
//!     }
//!     fn sample<R: rand::Rng + ?Sized>(&self, _: &usize, _: &mut R, _: &mut ()) -> (usize, f64) {
//!         (1, 0.8f64.ln())
//!     }
//! }
//!
//! // Two one-step episodes logged by a uniform behavior policy over two actions.
//! let episode = |action, reward| Trajectory {
//!     steps: vec![Step { observation: 0usize, action, reward, behavior_log_prob: 0.5f64.ln() }],
//!     final_observation: None,
//!     terminated: true,
//! };
//! let dataset: Dataset<usize, usize> = [episode(1, 10.0), episode(0, 5.0)].into_iter().collect();
//! let logged = LoggedData::from_dataset(&dataset, &Target)?;
//!
//! // What `bps estimate --data logs.jsonl --estimator is` reads ...
//! let mut jsonl = Vec::new();
//! logged.write(&mut jsonl)?;
//! // ... and computes: IS = (10 · 0.8/0.5 + 5 · 0.2/0.5) / 2 = 9.
//! let estimate = LoggedData::read(&jsonl[..])?.estimate(Estimator::Is, 1.0)?;
//! assert!((estimate.value - 9.0).abs() < 1e-12);
//! # Ok::<(), ope_data::Error>(())
//! ```

mod columns;
mod data;
mod error;
mod read;
mod value;
mod write;

pub use columns::{Columns, ValueColumn};
pub use data::{LoggedData, LoggedStep, LoggedTrajectory};
pub use error::{EpisodeRows, Error, Location, Result};
pub use read::MAX_LINE_BYTES;
pub use value::{Loggable, LoggedValue, Shape};

/// The README's example, compiled and run as a doctest so it cannot drift.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
