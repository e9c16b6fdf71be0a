//! # ope-envs
//!
//! The domains of the behavior-policy-search experiments, implementing [`ope_core::Environment`]:
//! the deterministic 4x4 gridworld, the stochastic 10x10 gridworld, cart-pole swing-up and
//! acrobot, with an explicit tabular MDP type, finite-horizon dynamic programming and Monte
//! Carlo ground truth. (Filled by the ope-envs issue.)
