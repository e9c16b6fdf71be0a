//! The gradient of an unbiased estimator's MSE with respect to the behavior policy (Lemma 1 of
//! Hanna et al. 2017), written once for every [`UnbiasedEstimator`].
//!
//! For an estimator unbiased at every θ, MSE(θ) = E_{H~πθ}[OPE(H,θ)²] − ρ(πe)², and
//!
//! ∇θ MSE = E[ OPE² Σ_i ∇θ ℓ_i + ∇θ OPE² ],  ℓ_i = log πθ(A_i|S_i).
//!
//! Since OPE depends on θ only through the ℓ_i, ∇θ OPE² = 2 OPE Σ_i (∂OPE/∂ℓ_i) ∇θ ℓ_i, and the
//! gradient is a weighted sum of per-step scores:
//!
//! ∇θ MSE = E[ Σ_i c_i ∇θ ℓ_i ],  c_i = OPE² + 2 OPE ∂OPE/∂ℓ_i.
//!
//! For IS this is c_i = −IS² (Theorem 1); for PDIS and DR it is OPE² − 2 OPE Σ_{t≥i} γ^t w_t X_t
//! with X_t = R_t or δ_t (Corollary 1). The coefficients depend only on rewards, log-ratios and
//! model values, never on the policy class; a policy applies them with
//! [`crate::DifferentiablePolicy::add_weighted_grad_log_probs`].
//!
//! Subtracting any constant β from every c_i leaves the expectation unchanged (the score has
//! mean zero), and a good β lowers the variance of the sampled gradient: see [`Baseline`].

use crate::estimators::{OffPolicyData, OffPolicyStep, UnbiasedEstimator};
use crate::{Error, Result};

/// Writes the Lemma 1 coefficients c_i = OPE² + 2 OPE ∂OPE/∂ℓ_i of one trajectory into
/// `coefficients` and returns OPE(H).
///
/// ```
/// use ope_core::gradient::mse_gradient_coefficients;
/// use ope_core::{ImportanceSampling, OffPolicyStep};
/// let steps = [OffPolicyStep { reward: 2.0, log_ratio: 0.5f64.ln(), ..Default::default() }; 2];
/// let mut c = [0.0; 2];
/// let is = mse_gradient_coefficients(&ImportanceSampling, &steps, 1.0, &mut c);
/// assert!((is - 4.0 * 0.25).abs() < 1e-12);
/// assert!(c.iter().all(|&ci| (ci + is * is).abs() < 1e-12)); // Theorem 1: c_i = −IS²
/// ```
///
/// # Panics
/// If `coefficients.len() != steps.len()`.
pub fn mse_gradient_coefficients<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    steps: &[OffPolicyStep],
    discount: f64,
    coefficients: &mut [f64],
) -> f64 {
    let value = estimator.value_and_derivative(steps, discount, coefficients);
    let square = value * value;
    for c in coefficients.iter_mut() {
        *c = square + 2.0 * value * *c;
    }
    value
}

/// The constant subtracted from every coefficient of a batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Baseline {
    /// β = 0.
    None,
    /// A fixed β, for example the mean coefficient of the previous batch
    /// ([`BatchCoefficients::mean_coefficient`]): SPEC §3's choice after the first iteration.
    Constant(f64),
    /// For each trajectory, the mean coefficient over the steps of the *other* trajectories of
    /// the batch. It is independent of the trajectory it is applied to, so the gradient stays
    /// unbiased; SPEC §3 uses it at the first iteration, when there is no previous batch.
    LeaveOneOut,
}

/// The per-step coefficients of one batch, aligned with [`OffPolicyData::all_steps`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BatchCoefficients {
    /// OPE(H_j) for each trajectory j.
    pub values: Vec<f64>,
    /// c_{j,i} − β_j for every step, trajectories concatenated in order.
    pub coefficients: Vec<f64>,
    /// The mean of the raw coefficients c_{j,i} over all steps of the batch, before the
    /// baseline: the natural β for the next batch. For IS it is the step-weighted mean of −IS²,
    /// which is −mean IS² when all trajectories have the same length.
    pub mean_coefficient: f64,
}

impl BatchCoefficients {
    /// The uncentered variance (1/k) Σ_j OPE(H_j)², an estimate of E\[OPE²\] under the batch's
    /// behavior policy (SPEC §3, early stopping).
    pub fn uncentered_variance(&self) -> f64 {
        self.values.iter().map(|v| v * v).sum::<f64>() / self.values.len() as f64
    }
}

/// Computes the coefficients of every trajectory in `data` into `out` (its buffers are reused),
/// with `baseline` subtracted. The MSE gradient estimate is then
/// ĝ = (1/k) Σ_{j,i} out.coefficients\[·\] ∇θ log πθ(A_{j,i}|S_{j,i}).
///
/// # Errors
/// [`Error::EmptyDataset`] for no trajectories; [`Error::InvalidParameter`] for a leave-one-out
/// baseline over fewer than two trajectories; [`Error::NonFinite`] if a coefficient overflows.
pub fn batch_gradient_coefficients<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    data: &OffPolicyData,
    baseline: Baseline,
    out: &mut BatchCoefficients,
) -> Result<()> {
    if data.is_empty() {
        return Err(Error::EmptyDataset);
    }
    let discount = data.discount();
    out.values.clear();
    out.coefficients.clear();
    out.coefficients.resize(data.n_steps(), 0.0);
    // Raw coefficients, trajectory by trajectory, with each trajectory's sum for leave-one-out.
    let mut sums = Vec::with_capacity(data.len());
    let mut start = 0;
    for (j, steps) in data.trajectories().enumerate() {
        let end = start + steps.len();
        let block = &mut out.coefficients[start..end];
        let value = mse_gradient_coefficients(estimator, steps, discount, block);
        if let Some(step) = block.iter().position(|c| !c.is_finite()) {
            return Err(Error::NonFinite {
                what: "MSE-gradient coefficient",
                value: block[step],
                trajectory: j,
                step,
            });
        }
        sums.push(block.iter().sum::<f64>());
        out.values.push(value);
        start = end;
    }
    let total: f64 = sums.iter().sum();
    let n_steps = data.n_steps();
    out.mean_coefficient = if n_steps > 0 {
        total / n_steps as f64
    } else {
        0.0
    };
    match baseline {
        Baseline::None => {}
        Baseline::Constant(beta) => out.coefficients.iter_mut().for_each(|c| *c -= beta),
        Baseline::LeaveOneOut => {
            if data.len() < 2 {
                return Err(Error::InvalidParameter {
                    name: "baseline",
                    reason: "a leave-one-out baseline needs at least two trajectories".into(),
                });
            }
            let mut start = 0;
            for (j, steps) in data.trajectories().enumerate() {
                let end = start + steps.len();
                let other_steps = n_steps - steps.len();
                let beta = if other_steps > 0 {
                    (total - sums[j]) / other_steps as f64
                } else {
                    0.0
                };
                out.coefficients[start..end]
                    .iter_mut()
                    .for_each(|c| *c -= beta);
                start = end;
            }
        }
    }
    Ok(())
}
