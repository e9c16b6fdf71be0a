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
///
/// Normally `log2_scale` is 0 and the numbers are the coefficients themselves. When they would
/// overflow f64 (for IS, c = −IS² does at a log-weight of about 350) and the caller asked for
/// it ([`scaled_batch_gradient_coefficients`]), `coefficients`, `coefficient_sums` and
/// `mean_coefficient` are the true ones divided by 2^`log2_scale`: a power of two, so the
/// scaling is exact and a gradient built from them has the true gradient's direction.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BatchCoefficients {
    /// OPE(H_j) for each trajectory j (never scaled).
    pub values: Vec<f64>,
    /// (c_{j,i} − β_j) / 2^`log2_scale` for every step, trajectories concatenated in order.
    pub coefficients: Vec<f64>,
    /// The mean of the raw coefficients c_{j,i} over all steps of the batch, before the
    /// baseline, divided by 2^`log2_scale`: with a zero scale, the natural β for the next
    /// batch. For IS it is the step-weighted mean of −IS², which is −mean IS² when all
    /// trajectories have the same length.
    pub mean_coefficient: f64,
    /// Σ_i c_{j,i} / 2^`log2_scale` for each trajectory j, before the baseline.
    /// `mean_coefficient` is their sum, in trajectory order, over the number of steps; a batch
    /// computed in parts can be combined exactly from them.
    pub coefficient_sums: Vec<f64>,
    /// The power of two every coefficient is divided by: 0 unless the unscaled coefficients
    /// overflow, and then even (the values and derivatives are divided by 2^(`log2_scale`/2)
    /// before they are multiplied).
    pub log2_scale: i32,
}

impl BatchCoefficients {
    /// 2^`log2_scale`, the factor that turns the stored coefficients (or a gradient built from
    /// them) into the true ones; infinite when that overflows.
    pub fn scale_factor(&self) -> f64 {
        2f64.powi(self.log2_scale)
    }

    /// Multiplies `scaled` (the stored coefficients, or a gradient built from them) by
    /// [`BatchCoefficients::scale_factor`], so that it holds the true values.
    ///
    /// # Errors
    /// [`Error::NonFinite`] naming the first entry that overflows (its index as the step);
    /// `scaled` is left as it was.
    pub fn unscale(&self, scaled: &mut [f64]) -> Result<()> {
        if self.log2_scale == 0 {
            return Ok(());
        }
        if let Some(step) = scaled
            .iter()
            .position(|x| !unscaled(*x, self.log2_scale).is_finite())
        {
            return Err(Error::NonFinite {
                what: "unscaled MSE-gradient entry",
                value: unscaled(scaled[step], self.log2_scale),
                trajectory: 0,
                step,
            });
        }
        scaled
            .iter_mut()
            .for_each(|x| *x = unscaled(*x, self.log2_scale));
        Ok(())
    }

    /// The true mean coefficient, `mean_coefficient` · 2^`log2_scale`.
    ///
    /// # Errors
    /// [`Error::NonFinite`] if it overflows.
    pub fn unscaled_mean_coefficient(&self) -> Result<f64> {
        let value = unscaled(self.mean_coefficient, self.log2_scale);
        if value.is_finite() {
            Ok(value)
        } else {
            Err(Error::NonFinite {
                what: "unscaled mean MSE-gradient coefficient",
                value,
                trajectory: 0,
                step: 0,
            })
        }
    }
}

/// x · 2^`log2_scale`, in two halves so that neither factor overflows on its own.
fn unscaled(x: f64, log2_scale: i32) -> f64 {
    let half = 2f64.powi(log2_scale / 2);
    x * half * 2f64.powi(log2_scale - log2_scale / 2)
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
/// `out.log2_scale` is always 0: coefficients that overflow are an error (see
/// [`scaled_batch_gradient_coefficients`] for a caller that needs only the direction).
///
/// # Errors
/// [`Error::EmptyDataset`] for no trajectories; [`Error::InvalidParameter`] for a leave-one-out
/// baseline over fewer than two trajectories; [`Error::NonFinite`] if a coefficient, its
/// difference with the baseline or a sum of coefficients overflows (the first trajectory and
/// step in order is named).
pub fn batch_gradient_coefficients<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    data: &OffPolicyData,
    baseline: Baseline,
    out: &mut BatchCoefficients,
) -> Result<()> {
    check_inputs(data, baseline)?;
    match fill_coefficients(estimator, data, baseline, 0, out) {
        None => Ok(()),
        Some(overflow) => Err(overflow.into_error()),
    }
}

/// [`batch_gradient_coefficients`], except that coefficients that would overflow are stored
/// divided by a power of two ([`BatchCoefficients::log2_scale`]) instead of being an error: for
/// a caller that needs only the gradient's direction (a natural-gradient step normalises it).
/// A batch whose coefficients fit is computed exactly as by [`batch_gradient_coefficients`],
/// to the bit, with a zero scale.
///
/// The scale makes the largest |OPE(H_j)| and |∂OPE/∂ℓ_{j,i}| (and √|β|) of the batch at most
/// 1 before they are multiplied, so every scaled coefficient lies in [−3, 3] plus the scaled
/// baseline.
///
/// ```
/// use ope_core::gradient::{Baseline, BatchCoefficients, scaled_batch_gradient_coefficients};
/// use ope_core::{ImportanceSampling, OffPolicyData, OffPolicyStep};
/// // Log-weight 360: IS = e^360 and c = −IS² = −e^720, beyond f64.
/// let mut data = OffPolicyData::new(1.0)?;
/// data.push([OffPolicyStep { reward: 1.0, log_ratio: 360.0, ..Default::default() }])?;
/// let mut out = BatchCoefficients::default();
/// scaled_batch_gradient_coefficients(&ImportanceSampling, &data, Baseline::None, &mut out)?;
/// let log_c = (-out.coefficients[0]).ln() + out.log2_scale as f64 * std::f64::consts::LN_2;
/// assert!((log_c - 720.0).abs() < 1e-12);
/// assert!(out.unscaled_mean_coefficient().is_err()); // the true value overflows
/// # Ok::<(), ope_core::Error>(())
/// ```
///
/// # Errors
/// As [`batch_gradient_coefficients`], where even the scaled coefficients are not finite (an
/// estimate OPE(H_j) that is itself infinite).
pub fn scaled_batch_gradient_coefficients<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    data: &OffPolicyData,
    baseline: Baseline,
    out: &mut BatchCoefficients,
) -> Result<()> {
    check_inputs(data, baseline)?;
    let Some(overflow) = fill_coefficients(estimator, data, baseline, 0, out) else {
        return Ok(());
    };
    let Some(half_exponent) = half_scale_exponent(estimator, data, baseline) else {
        return Err(overflow.into_error());
    };
    match fill_coefficients(estimator, data, baseline, half_exponent, out) {
        None => Ok(()),
        Some(overflow) => Err(overflow.into_error()),
    }
}

/// What happens to a batch's coefficients when they overflow f64.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnOverflow {
    /// An error naming the first trajectory and step ([`batch_gradient_coefficients`]): for a
    /// caller that needs the gradient itself.
    #[default]
    Error,
    /// The coefficients are stored divided by a power of two
    /// ([`scaled_batch_gradient_coefficients`]): for a caller that needs only the gradient's
    /// direction.
    Rescale,
}

impl OnOverflow {
    /// [`batch_gradient_coefficients`] or [`scaled_batch_gradient_coefficients`].
    ///
    /// # Errors
    /// As the function it calls.
    pub fn batch_gradient_coefficients<E: UnbiasedEstimator + ?Sized>(
        self,
        estimator: &E,
        data: &OffPolicyData,
        baseline: Baseline,
        out: &mut BatchCoefficients,
    ) -> Result<()> {
        match self {
            OnOverflow::Error => batch_gradient_coefficients(estimator, data, baseline, out),
            OnOverflow::Rescale => {
                scaled_batch_gradient_coefficients(estimator, data, baseline, out)
            }
        }
    }
}

fn check_inputs(data: &OffPolicyData, baseline: Baseline) -> Result<()> {
    if data.is_empty() {
        return Err(Error::EmptyDataset);
    }
    if matches!(baseline, Baseline::LeaveOneOut) && data.len() < 2 {
        return Err(Error::InvalidParameter {
            name: "baseline",
            reason: "a leave-one-out baseline needs at least two trajectories".into(),
        });
    }
    Ok(())
}

/// Where a coefficient (or a sum of them) first stopped being finite.
#[derive(Debug, Clone, Copy)]
struct Overflow {
    what: &'static str,
    value: f64,
    trajectory: usize,
    step: usize,
}

impl Overflow {
    fn into_error(self) -> Error {
        Error::NonFinite {
            what: self.what,
            value: self.value,
            trajectory: self.trajectory,
            step: self.step,
        }
    }
}

/// The constant β of a baseline (0 for a leave-one-out baseline, whose β_j comes later).
fn constant_beta(baseline: Baseline) -> f64 {
    match baseline {
        Baseline::Constant(beta) => beta,
        Baseline::None | Baseline::LeaveOneOut => 0.0,
    }
}

/// Fills `out` with the coefficients scaled by 2^(−2·`half_exponent`) (`out.log2_scale` =
/// 2·`half_exponent`); the first overflow in trajectory order, if any (then `out` is partly
/// filled).
fn fill_coefficients<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    data: &OffPolicyData,
    baseline: Baseline,
    half_exponent: i32,
    out: &mut BatchCoefficients,
) -> Option<Overflow> {
    let (n_trajectories, n_steps) = (data.len(), data.n_steps());
    let factor = 2f64.powi(-half_exponent);
    out.log2_scale = 2 * half_exponent;
    out.values.clear();
    out.values.resize(n_trajectories, 0.0);
    out.coefficients.clear();
    out.coefficients.resize(n_steps, 0.0);
    // β is known up front for a constant baseline, and subtracted in the same pass.
    let beta = constant_beta(baseline) * factor * factor;
    let mut sums = std::mem::take(&mut out.coefficient_sums);
    sums.clear();
    sums.resize(n_trajectories, 0.0);
    let first_overflow = split_by_trajectories(&mut out.coefficients, data.bounds())
        .into_par_iter()
        .zip(out.values.par_chunks_mut(TRAJECTORIES_PER_TASK))
        .zip(sums.par_chunks_mut(TRAJECTORIES_PER_TASK))
        .enumerate()
        .map(|(task, ((coefficients, values), sums))| {
            let first = task * TRAJECTORIES_PER_TASK;
            let mut offset = 0;
            for (j, (value, sum)) in values.iter_mut().zip(sums.iter_mut()).enumerate() {
                let steps = data.trajectory(first + j);
                let block = &mut coefficients[offset..offset + steps.len()];
                offset += steps.len();
                let scaled = ScaledEstimate::new(estimator, steps, data.discount(), factor, block);
                (*value, *sum) =
                    scaled
                        .coefficients(beta, block)
                        .map_err(|(what, value, step)| Overflow {
                            what,
                            value,
                            trajectory: first + j,
                            step,
                        })?;
            }
            Ok(())
        })
        .find_first(Result::is_err)
        .and_then(Result::err);
    out.coefficient_sums = sums;
    if first_overflow.is_some() {
        return first_overflow;
    }
    let total = match batch_total(&out.coefficient_sums) {
        Ok(total) => total,
        Err(overflow) => return Some(overflow),
    };
    out.mean_coefficient = if n_steps > 0 {
        total / n_steps as f64
    } else {
        0.0
    };
    if let Baseline::LeaveOneOut = baseline {
        return subtract_leave_one_out(data, total, out);
    }
    None
}

/// Σ_j sums\[j\] in order; the trajectory at which it overflows, if it does.
fn batch_total(sums: &[f64]) -> std::result::Result<f64, Overflow> {
    let mut total = 0.0;
    for (trajectory, sum) in sums.iter().enumerate() {
        total += sum;
        if !total.is_finite() {
            return Err(Overflow {
                what: "sum of the batch's MSE-gradient coefficients",
                value: total,
                trajectory,
                step: 0,
            });
        }
    }
    Ok(total)
}

/// One trajectory's OPE and ∂OPE/∂ℓ_i (in `block`), both multiplied by `factor`.
struct ScaledEstimate {
    value: f64,
    scaled_value: f64,
    factor: f64,
}

impl ScaledEstimate {
    fn new<E: UnbiasedEstimator + ?Sized>(
        estimator: &E,
        steps: &[OffPolicyStep],
        discount: f64,
        factor: f64,
        block: &mut [f64],
    ) -> Self {
        let value = estimator.value_and_derivative(steps, discount, block);
        Self {
            value,
            scaled_value: value * factor,
            factor,
        }
    }

    /// The raw coefficient c_i = OPE² + 2 OPE ∂OPE/∂ℓ_i (as in [`mse_gradient_coefficients`]),
    /// scaled, from the scaled derivative `derivative`.
    fn raw(&self, derivative: f64) -> f64 {
        let v = self.scaled_value;
        v * v + 2.0 * v * (derivative * self.factor)
    }

    /// Replaces the derivatives in `block` by the coefficients minus `beta`, and returns OPE and
    /// the sum of the raw coefficients; or what overflowed first, its value and its step.
    fn coefficients(
        &self,
        beta: f64,
        block: &mut [f64],
    ) -> std::result::Result<(f64, f64), (&'static str, f64, usize)> {
        let mut sum = -0.0;
        let mut finite = true;
        for c in block.iter_mut() {
            let raw = self.raw(*c);
            sum += raw;
            *c = raw - beta;
            finite &= c.is_finite();
        }
        if finite && sum.is_finite() {
            return Ok((self.value, sum));
        }
        Err(self.first_overflow(beta, block))
    }

    /// Rare: the coefficients of `block` (already replaced) recomputed from their stored form to
    /// find the first that overflowed, or the step at which their sum did.
    fn first_overflow(&self, beta: f64, block: &[f64]) -> (&'static str, f64, usize) {
        let mut sum = -0.0;
        for (step, c) in block.iter().enumerate() {
            let raw = c + beta;
            if !raw.is_finite() || !c.is_finite() {
                return ("MSE-gradient coefficient", raw, step);
            }
            sum += raw;
            if !sum.is_finite() {
                return ("sum of a trajectory's MSE-gradient coefficients", sum, step);
            }
        }
        (
            "MSE-gradient coefficient",
            f64::NAN,
            block.len().saturating_sub(1),
        )
    }
}

/// Subtracts from each trajectory's coefficients the mean coefficient of the other
/// trajectories' steps, (total − Σ_i c_{j,i}) / (steps not in j); the first coefficient that
/// overflows, if any.
fn subtract_leave_one_out(
    data: &OffPolicyData,
    total: f64,
    out: &mut BatchCoefficients,
) -> Option<Overflow> {
    let n_steps = data.n_steps();
    let sums = &out.coefficient_sums;
    split_by_trajectories(&mut out.coefficients, data.bounds())
        .into_par_iter()
        .zip(sums.par_chunks(TRAJECTORIES_PER_TASK))
        .enumerate()
        .map(|(task, (coefficients, sums))| {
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
                let block = &mut coefficients[offset..offset + len];
                block.iter_mut().for_each(|c| *c -= beta);
                if let Some(step) = block.iter().position(|c| !c.is_finite()) {
                    return Err(Overflow {
                        what: "MSE-gradient coefficient minus its leave-one-out baseline",
                        value: block[step],
                        trajectory: first + j,
                        step,
                    });
                }
                offset += len;
            }
            Ok(())
        })
        .find_first(Result::is_err)
        .and_then(Result::err)
}

/// h such that dividing every |OPE(H_j)|, |∂OPE/∂ℓ_{j,i}| and √|β| of the batch by 2^h leaves
/// them at most 1 (and at least 1/2 for the largest); `None` if one of them is not finite, when
/// no scale helps.
fn half_scale_exponent<E: UnbiasedEstimator + ?Sized>(
    estimator: &E,
    data: &OffPolicyData,
    baseline: Baseline,
) -> Option<i32> {
    let mut largest = constant_beta(baseline).abs().sqrt();
    let mut derivative = Vec::new();
    for steps in data.trajectories() {
        derivative.resize(steps.len(), 0.0);
        let value = estimator.value_and_derivative(steps, data.discount(), &mut derivative);
        largest = derivative
            .iter()
            .fold(largest.max(value.abs()), |m, d| m.max(d.abs()));
        if !largest.is_finite() || value.is_nan() || derivative.iter().any(|d| d.is_nan()) {
            return None;
        }
    }
    // largest = m · 2^e with m in [1/2, 1): h = e, read from the bits (largest ≥ 1 here, the
    // coefficients having overflowed, so it is a normal number).
    let biased_exponent = ((largest.to_bits() >> 52) & 0x7ff) as i32;
    Some((biased_exponent - 1022).max(0))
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
