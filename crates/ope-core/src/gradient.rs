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

use rayon::prelude::*;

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
    /// Σ_i c_{j,i} for each trajectory j, before the baseline. `mean_coefficient` is their sum,
    /// in trajectory order, over the number of steps; a batch computed in parts can be combined
    /// exactly from them.
    pub coefficient_sums: Vec<f64>,
}

impl BatchCoefficients {
    /// The uncentered variance (1/k) Σ_j OPE(H_j)², an estimate of E\[OPE²\] under the batch's
    /// behavior policy (SPEC §3, early stopping).
    pub fn uncentered_variance(&self) -> f64 {
        self.values.iter().map(|v| v * v).sum::<f64>() / self.values.len() as f64
    }
}

/// Trajectories per parallel task of [`batch_gradient_coefficients`]: a fixed number, so that
/// the work is split the same way whatever the number of threads.
const TRAJECTORIES_PER_TASK: usize = 32;

/// Computes the coefficients of every trajectory in `data` into `out` (its buffers are reused),
/// with `baseline` subtracted. The MSE gradient estimate is then
/// ĝ = (1/k) Σ_{j,i} out.coefficients\[·\] ∇θ log πθ(A_{j,i}|S_{j,i}).
///
/// Trajectories are processed in parallel (rayon), in blocks of a fixed size; every sum runs in
/// trajectory order, so the result is bit-identical whatever the number of threads.
///
/// # Errors
/// [`Error::EmptyDataset`] for no trajectories; [`Error::InvalidParameter`] for a leave-one-out
/// baseline over fewer than two trajectories; [`Error::NonFinite`] if a coefficient overflows
/// (the first such trajectory in order is named).
pub fn batch_gradient_coefficients<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    data: &OffPolicyData,
    baseline: Baseline,
    out: &mut BatchCoefficients,
) -> Result<()> {
    if data.is_empty() {
        return Err(Error::EmptyDataset);
    }
    if matches!(baseline, Baseline::LeaveOneOut) && data.len() < 2 {
        return Err(Error::InvalidParameter {
            name: "baseline",
            reason: "a leave-one-out baseline needs at least two trajectories".into(),
        });
    }
    let discount = data.discount();
    let n_trajectories = data.len();
    let n_steps = data.n_steps();
    out.values.clear();
    out.values.resize(n_trajectories, 0.0);
    out.coefficients.clear();
    out.coefficients.resize(n_steps, 0.0);
    // β is known up front for a constant baseline, and subtracted in the same pass.
    let beta = match baseline {
        Baseline::Constant(beta) => beta,
        Baseline::None | Baseline::LeaveOneOut => 0.0,
    };
    let bounds = data.bounds();
    let mut sums = std::mem::take(&mut out.coefficient_sums);
    sums.clear();
    sums.resize(n_trajectories, 0.0);
    let blocks = split_by_trajectories(&mut out.coefficients, bounds);
    let first_error = blocks
        .into_par_iter()
        .zip(out.values.par_chunks_mut(TRAJECTORIES_PER_TASK))
        .zip(sums.par_chunks_mut(TRAJECTORIES_PER_TASK))
        .enumerate()
        .map(|(task, ((coefficients, values), sums))| {
            let first = task * TRAJECTORIES_PER_TASK;
            let mut offset = 0;
            for (j, (value_out, sum_out)) in values.iter_mut().zip(sums.iter_mut()).enumerate() {
                let steps = data.trajectory(first + j);
                let block = &mut coefficients[offset..offset + steps.len()];
                offset += steps.len();
                let value = estimator.value_and_derivative(steps, discount, block);
                // c_i = OPE² + 2 OPE ∂OPE/∂ℓ_i (as in mse_gradient_coefficients), summed before
                // the baseline; a non-finite coefficient makes the sum non-finite.
                let square = value * value;
                let mut sum = -0.0;
                for c in block.iter_mut() {
                    let raw = square + 2.0 * value * *c;
                    sum += raw;
                    *c = raw - beta;
                }
                if !sum.is_finite() {
                    // Rare: recompute the raw coefficients to find the one that overflowed, if
                    // any (the sum alone may have).
                    estimator.value_and_derivative(steps, discount, block);
                    for c in block.iter_mut() {
                        *c = square + 2.0 * value * *c;
                    }
                    if let Some(step) = block.iter().position(|c| !c.is_finite()) {
                        return Some(Error::NonFinite {
                            what: "MSE-gradient coefficient",
                            value: block[step],
                            trajectory: first + j,
                            step,
                        });
                    }
                    block.iter_mut().for_each(|c| *c -= beta);
                }
                *value_out = value;
                *sum_out = sum;
            }
            None
        })
        .find_first(Option::is_some)
        .flatten();
    out.coefficient_sums = sums;
    let sums = &out.coefficient_sums;
    if let Some(error) = first_error {
        return Err(error);
    }
    let total: f64 = sums.iter().sum();
    out.mean_coefficient = if n_steps > 0 {
        total / n_steps as f64
    } else {
        0.0
    };
    if let Baseline::LeaveOneOut = baseline {
        let blocks = split_by_trajectories(&mut out.coefficients, bounds);
        blocks
            .into_par_iter()
            .zip(sums.par_chunks(TRAJECTORIES_PER_TASK))
            .enumerate()
            .for_each(|(task, (coefficients, sums))| {
                let first = task * TRAJECTORIES_PER_TASK;
                let mut offset = 0;
                for (j, &sum) in sums.iter().enumerate() {
                    let len = data.trajectory(first + j).len();
                    let other_steps = n_steps - len;
                    let beta = if other_steps > 0 {
                        (total - sum) / other_steps as f64
                    } else {
                        0.0
                    };
                    coefficients[offset..offset + len]
                        .iter_mut()
                        .for_each(|c| *c -= beta);
                    offset += len;
                }
            });
    }
    Ok(())
}

/// `coefficients` (one per step) split into one slice per block of [`TRAJECTORIES_PER_TASK`]
/// trajectories, `bounds` being the trajectories' step boundaries (0 first).
fn split_by_trajectories<'a>(coefficients: &'a mut [f64], bounds: &[usize]) -> Vec<&'a mut [f64]> {
    let n_trajectories = bounds.len() - 1;
    let mut blocks = Vec::with_capacity(n_trajectories.div_ceil(TRAJECTORIES_PER_TASK));
    let mut rest = coefficients;
    for first in (0..n_trajectories).step_by(TRAJECTORIES_PER_TASK) {
        let last = (first + TRAJECTORIES_PER_TASK).min(n_trajectories);
        let (block, tail) = rest.split_at_mut(bounds[last] - bounds[first]);
        blocks.push(block);
        rest = tail;
    }
    blocks
}
