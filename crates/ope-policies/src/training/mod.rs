//! Training of the evaluation policies, generic over any [`ope_core::Environment`]:
//! [`reinforce`] for softmax tables (the gridworlds' π1 and π2) and [`trpo`] for Gaussian MLPs
//! (the continuous domains' πe), with rllab's [`LinearFeatureBaseline`] and the small linear
//! algebra they need.
//!
//! Training lives here rather than in ope-envs or a crate above because it needs the policy
//! classes' internals (the Fisher-vector product, the weighted backward pass) and nothing of a
//! concrete domain: the caller passes the environment, and for REINFORCE a callback giving the
//! exact value of an iterate (ope-envs' dynamic programming), so this crate keeps depending on
//! ope-core only.
//!
//! **Reproducibility.** Every roll-out has its own generator from
//! [`ope_core::seeding::rng_for`], batches are reduced in a fixed order, the Gaussian MLP runs
//! on the portable kernels (whose bits do not depend on the instruction set pulp dispatches
//! to), and exp/ln come from the pure-Rust `libm`: a run is bit-identical for any number of
//! threads and on any CPU, given the same environment bits.

mod baseline;
mod linalg;
mod reinforce;
mod trpo;

pub use baseline::{LinearBaselineConfig, LinearFeatureBaseline};
pub use reinforce::{
    ReinforceConfig, ReinforceRecord, ReinforceRun, first_past_midpoint, reinforce,
};
pub use trpo::{
    INITIALISATION_STREAM, ROLLOUT_STREAM, TrpoBatch, TrpoConfig, TrpoIteration, TrpoStep,
    initial_policy, trpo, trpo_update,
};
