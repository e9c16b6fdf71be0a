//! # ope-models
//!
//! Approximate models of an MDP that supply the doubly robust estimator's v̂ and q̂ through
//! [`ope_core::ValueModel`]. (Filled by the ope-models issue.)
