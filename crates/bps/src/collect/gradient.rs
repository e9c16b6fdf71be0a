//! The MSE-gradient coefficients of a batch and the behavior policy's weighted gradient, one
//! chunk at a time, combined in chunk order.

use ope_core::gradient::{Baseline, BatchCoefficients};
use ope_core::{DifferentiablePolicy, Environment};
use rayon::prelude::*;

use super::rollout::{Chunk, offset_trajectory};
use super::{Batch, BatchSpec, Collector, GradientRequest};
use crate::Result;

impl<E, P> Collector<E, P>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    /// [`Collector::collect`], and with it what `request` asks for: the coefficients of the
    /// batch into `coefficients` (the same numbers as
    /// [`ope_core::gradient::batch_gradient_coefficients`] with `Baseline::Constant`, or its
    /// scaled form when `request.on_overflow` allows it) and the behavior policy's weighted
    /// gradient into `grad` (the same numbers as [`Collector::accumulate_gradient`] afterwards,
    /// divided by 2^`coefficients.log2_scale`). Each chunk computes its share right after its
    /// roll-out, while its data (and a recorded forward pass) are still in the cache, in the
    /// same parallel pass; chunks whose coefficients were scaled by different powers of two are
    /// brought to the largest.
    ///
    /// # Errors
    /// As [`Collector::collect`], then a coefficient that overflows (the first in trajectory
    /// order).
    ///
    /// # Panics
    /// If `grad` is not of the behavior policy's parameter length.
    pub fn collect_with_gradient(
        &mut self,
        spec: BatchSpec<'_, E, P>,
        batch: &mut Batch<E::Observation, E::Action>,
        request: GradientRequest<'_>,
        coefficients: &mut BatchCoefficients,
        grad: &mut [f64],
    ) -> Result<()> {
        assert_eq!(
            grad.len(),
            spec.behavior.n_parameters(),
            "gradient buffer length"
        );
        self.collect_chunks(spec, batch, Some(request))?;
        if batch.data.is_empty() {
            return Err(ope_core::Error::EmptyDataset.into());
        }
        let n_chunks = self.n_chunks_of(spec.n_trajectories);
        for chunk in &mut self.chunks[..n_chunks] {
            if let Some(error) = chunk.coefficient_error.take() {
                return Err(error);
            }
        }
        self.combine_chunk_gradients(n_chunks, batch.data.n_steps(), coefficients, grad);
        Ok(())
    }

    /// The chunks' coefficients concatenated into `coefficients` and their gradients summed
    /// into `grad`, in chunk order, at the largest of their scales.
    fn combine_chunk_gradients(
        &self,
        n_chunks: usize,
        n_steps: usize,
        coefficients: &mut BatchCoefficients,
        grad: &mut [f64],
    ) {
        let chunks = &self.chunks[..n_chunks];
        let log2_scale = chunks
            .iter()
            .map(|chunk| chunk.coefficients.log2_scale)
            .max()
            .unwrap_or(0);
        coefficients.values.clear();
        coefficients.coefficients.clear();
        coefficients.coefficient_sums.clear();
        coefficients.log2_scale = log2_scale;
        grad.fill(0.0);
        for chunk in chunks {
            let part = &chunk.coefficients;
            coefficients.values.extend_from_slice(&part.values);
            let shift = log2_scale - part.log2_scale;
            if shift == 0 {
                coefficients
                    .coefficients
                    .extend_from_slice(&part.coefficients);
                coefficients
                    .coefficient_sums
                    .extend_from_slice(&part.coefficient_sums);
                for (g, c) in grad.iter_mut().zip(&chunk.gradient) {
                    *g += c;
                }
            } else {
                let down = |x: &f64| divided_by_power_of_two(*x, shift);
                coefficients
                    .coefficients
                    .extend(part.coefficients.iter().map(down));
                coefficients
                    .coefficient_sums
                    .extend(part.coefficient_sums.iter().map(down));
                for (g, c) in grad.iter_mut().zip(&chunk.gradient) {
                    *g += down(c);
                }
            }
        }
        // As batch_gradient_coefficients: the trajectories' sums, in order, over the steps.
        let total: f64 = coefficients.coefficient_sums.iter().sum();
        coefficients.mean_coefficient = if n_steps > 0 {
            total / n_steps as f64
        } else {
            0.0
        };
    }

    /// grad = Σ_{j,i} (coefficients\[·\] / divisor) ∇θ log πθ(A_{j,i}|S_{j,i}) over the steps of
    /// the last batch collected (with `policy` its behavior policy, unchanged since), with
    /// `coefficients` aligned with `batch.data.all_steps()`. Chunks run in parallel, each in
    /// the order its steps were sampled (so that a policy can reuse its recorded forward
    /// passes), and their sums are added in chunk order.
    ///
    /// # Panics
    /// If `coefficients` does not have one entry per step of the last batch or `grad` is not
    /// of the policy's parameter length.
    pub fn accumulate_gradient(
        &mut self,
        policy: &P,
        n_trajectories: usize,
        coefficients: &[f64],
        divisor: f64,
        grad: &mut [f64],
    ) {
        let n_chunks = self.n_chunks_of(n_trajectories);
        let mut start = 0;
        let mut ranges = Vec::with_capacity(n_chunks);
        for chunk in &self.chunks[..n_chunks] {
            let end = start + chunk.n_rows();
            ranges.push(start..end);
            start = end;
        }
        assert_eq!(
            start,
            coefficients.len(),
            "one coefficient per step of the last batch"
        );
        let n_parameters = grad.len();
        self.chunks[..n_chunks]
            .par_iter_mut()
            .zip(ranges)
            .for_each(|(chunk, range)| {
                chunk_gradient(policy, chunk, &coefficients[range], divisor, n_parameters);
            });
        grad.fill(0.0);
        for chunk in &self.chunks[..n_chunks] {
            for (g, c) in grad.iter_mut().zip(&chunk.gradient) {
                *g += c;
            }
        }
    }
}

/// x / 2^`exponent` (exponent ≥ 0), in two halves so that neither factor underflows on its own.
fn divided_by_power_of_two(x: f64, exponent: i32) -> f64 {
    let half = exponent / 2;
    x * 2f64.powi(-half) * 2f64.powi(half - exponent)
}

/// chunk.gradient = Σ (coefficients\[i\] / divisor) ∇θ log π(A_i|S_i) over the chunk's steps,
/// `coefficients` in trajectory order, the rows visited in the order they were sampled.
fn chunk_gradient<E, P>(
    policy: &P,
    chunk: &mut Chunk<E, P::Workspace>,
    coefficients: &[f64],
    divisor: f64,
    n_parameters: usize,
) where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    chunk.row_weights.resize(coefficients.len(), 0.0);
    if chunk.rows_in_order {
        for (w, c) in chunk.row_weights.iter_mut().zip(coefficients) {
            *w = c / divisor;
        }
    } else {
        for (&row, c) in chunk.rows.iter().zip(coefficients) {
            chunk.row_weights[row] = c / divisor;
        }
    }
    chunk.gradient.clear();
    chunk.gradient.resize(n_parameters, 0.0);
    policy.add_weighted_grad_log_probs(
        &chunk.row_observations,
        &chunk.row_actions,
        &chunk.row_weights,
        &mut chunk.gradient,
        &mut chunk.behavior_workspace,
    );
}

/// The coefficients of a chunk's trajectories (trajectory indices in errors counted from
/// `first_index`) and the gradient they weight.
pub(super) fn chunk_coefficients_and_gradient<E, P>(
    behavior: &P,
    request: GradientRequest<'_>,
    first_index: usize,
    chunk: &mut Chunk<E, P::Workspace>,
) -> Result<()>
where
    E: Environment,
    P: DifferentiablePolicy<E::Observation, E::Action>,
{
    let mut coefficients = std::mem::take(&mut chunk.coefficients);
    let computed = request.on_overflow.batch_gradient_coefficients(
        request.estimator,
        &chunk.data,
        Baseline::Constant(request.baseline),
        &mut coefficients,
    );
    if computed.is_ok() {
        chunk_gradient(
            behavior,
            chunk,
            &coefficients.coefficients,
            request.divisor,
            behavior.n_parameters(),
        );
    }
    chunk.coefficients = coefficients;
    computed.map_err(|error| offset_trajectory(error, first_index).into())
}
