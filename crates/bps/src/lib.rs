//! # bps
//!
//! Behavior Policy Gradient (Hanna, Thomas, Stone and Niekum, ICML 2017): searches for a behavior
//! policy whose importance-sampling estimates of an evaluation policy's value have lower mean
//! squared error than Monte Carlo with the evaluation policy itself. (Filled by the bps issue.)
