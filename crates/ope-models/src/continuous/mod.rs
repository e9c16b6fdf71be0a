//! Value models for continuous observations, fitted by ridge regression on returns-to-go:
//! [`RidgeStateValueModel`] (v̂ only, for the state-only doubly robust estimator) and
//! [`RidgeActionValueModel`] (q̂ quadratic in the action, with v̂ = E_{a∼πe} q̂ exactly for a
//! Gaussian evaluation policy). Both share [`ValueRegressionConfig`]'s features and fit.
//!
//! **Why DR stays unbiased.** Write w_t = Π_{j≤t} ρ_j (w_{−1} = 1) and k = L − t. With
//! q̂_k(s, a) = v̂_k(s) for every a, the DR estimate of one trajectory is
//!
//! DR = Σ_t γ^t w_t R_t + Σ_t γ^t (w_{t−1} − w_t) v̂_k(S_t),
//!
//! PDIS plus a correction whose every term has mean 0 under the behavior policy, because
//! E_πb[ρ_t | S_t, history] = 1: unbiased for *any* v̂ fixed before the data it is used on.
//! With an action-value model the correction is Σ_t γ^t (w_{t−1} v̂_k(S_t) − w_t q̂_k(S_t, A_t)),
//! whose terms have mean 0 exactly when v̂_k(s) = E_{a∼πe} q̂_k(s, a), which
//! [`RidgeActionValueModel`] guarantees by construction.
//!
//! **On-policy, state-only DR is Monte Carlo.** With w ≡ 1 the correction above vanishes term
//! by term, so the state-only model helps only off-policy (it cancels the variance the
//! weights add). On-policy, variance is removed only by action terms: DR with q̂ equals
//! g − Σ_t γ^t (q̂_k(S_t, A_t) − v̂_k(S_t)), the return minus its fitted dependence on the
//! actions. No DR estimate removes the variance of the start state: E[DR | S_0] = v(S_0) for any
//! fixed model, so Var(DR) ≥ Var(v(S_0)). Only a control variate on S_0 itself passes that
//! floor: bps' start-state control variate (`bps::collect::InitialStateDraws`, SPEC §3.12)
//! replaces v̂(S_0) by its mean over initial states drawn independently from a simulator's
//! reset.

mod action_value;
mod features;
mod kernels;
mod regression;
mod rows;
mod state_value;

use serde::{Deserialize, Serialize};

pub use action_value::RidgeActionValueModel;
pub use features::{AdvantageBasis, ObservationScaling, Standardisation, ValueRegressionConfig};
pub use state_value::RidgeStateValueModel;

/// How a refit solved its normal equations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolver {
    /// faer's Cholesky factorisation (LLᵀ) of ΦᵀΦ + λI: the normal case, always with λ > 0
    /// unless the features are badly scaled.
    Cholesky,
    /// The fallback when Cholesky fails or its solution leaves a residual
    /// ‖Aθ − b‖∞ > 10⁻⁸ (‖A‖∞‖θ‖∞ + ‖b‖∞) (the matrix is not numerically positive definite, as
    /// with λ = 0 and fewer independent rows than features): faer's symmetric
    /// eigendecomposition, giving the minimum-norm least-squares solution that ignores
    /// eigenvalues below p·ε·(largest eigenvalue).
    Eigen,
}

/// How well the last refit fits the data it was fitted on, from the sufficient statistics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitSummary {
    /// The number of rows (recorded steps) fitted.
    pub n_steps: u64,
    /// Σ (y − ŷ)² / n over the rows: the training error (0 with no data).
    pub mean_squared_residual: f64,
    /// The variance (divisor n) of the returns-to-go y over the rows.
    pub target_variance: f64,
    /// How the normal equations were solved.
    pub solver: LinearSolver,
}

impl FitSummary {
    /// 1 − mean squared residual / target variance: the share of the variance of the
    /// returns-to-go the fit explains on its own data (0 when the targets do not vary).
    pub fn r_squared(&self) -> f64 {
        if self.target_variance > 0.0 {
            1.0 - self.mean_squared_residual / self.target_variance
        } else {
            0.0
        }
    }
}
