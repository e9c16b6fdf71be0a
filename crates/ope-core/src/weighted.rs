//! The self-normalised estimators WIS, WPDIS and WDR, with weights exponentiated after
//! subtracting the largest log-weight where they would otherwise underflow or overflow.
//!
//! A self-normalised estimate Σ_j w_j X_j / Σ_j w_j is unchanged when every weight is divided
//! by the same e^s. With s = max_j log w_j (log-sum-exp) the largest weight is 1, so neither sum
//! can underflow to 0 or overflow. The shift is applied only where it is needed — the largest
//! log-weight below [`UNSHIFTED_MIN_LOG_WEIGHT`], or an unshifted sum that is not finite — so
//! every other estimate keeps the bits of plain exponentiation.

use crate::data::discounted_sum;
use crate::estimators::{OffPolicyData, OffPolicyStep, log_weight};

/// Below this largest log-weight the weights are shifted before they are exponentiated. Above
/// it every weight within e^−58 of the largest is a normal f64 (e^−708 is the smallest), and
/// the smaller ones add less than n·e^−58 ≈ n·6e−26 of the total: plain exponentiation is then
/// exact to rounding.
pub(crate) const UNSHIFTED_MIN_LOG_WEIGHT: f64 = -650.0;

/// The shift s subtracted from log-weights whose largest is `max_log_weight`: 0 when that is
/// safe, or when every weight is 0 (then there is nothing to shift).
fn weight_shift(max_log_weight: f64) -> f64 {
    if max_log_weight >= UNSHIFTED_MIN_LOG_WEIGHT || max_log_weight == f64::NEG_INFINITY {
        0.0
    } else {
        max_log_weight
    }
}

/// WIS = Σ_j w_j g_j / Σ_j w_j over the trajectories `indices` (repeats allowed); `None` when
/// every weight is zero.
pub(crate) fn weighted_importance_sampling(data: &OffPolicyData, indices: &[usize]) -> Option<f64> {
    let max_log_weight = indices
        .iter()
        .map(|&j| log_weight(data.trajectory(j)))
        .fold(f64::NEG_INFINITY, f64::max);
    if max_log_weight == f64::NEG_INFINITY {
        return None;
    }
    let ratio = |shift: f64| {
        let (mut numerator, mut denominator) = (0.0, 0.0);
        for &j in indices {
            let steps = data.trajectory(j);
            let w = (log_weight(steps) - shift).exp();
            let g = discounted_sum(steps.iter().map(|s| s.reward), data.discount());
            numerator += w * g;
            denominator += w;
        }
        numerator / denominator
    };
    let shift = weight_shift(max_log_weight);
    let value = ratio(shift);
    if value.is_finite() || shift != 0.0 {
        Some(value)
    } else {
        Some(ratio(max_log_weight))
    }
}

/// Σ_t γ^t Σ_j w_{j,t} X_{j,t} / Σ_j w_{j,t} with X = R (WPDIS) or X = δ plus the mean v̂(S_0)
/// (WDR), over the trajectories `indices` (repeats allowed). Ended trajectories keep their last
/// weight in the normaliser. `None` when no trajectory has weight at the first step.
pub(crate) fn weighted_per_decision(
    data: &OffPolicyData,
    indices: &[usize],
    doubly_robust: bool,
) -> Option<f64> {
    let mut sums = PerDecisionSums::new(data, indices, doubly_robust);
    if sums.max_len > 0 && sums.max_log_weight[0] == f64::NEG_INFINITY {
        // No trajectory has weight on its first action: nothing to normalise by.
        return None;
    }
    sums.accumulate();
    // Rare: a step whose unshifted sums overflow is shifted too, and the sums recomputed.
    if sums.shift_overflowing_steps() {
        sums.accumulate();
    }
    Some(sums.total())
}

/// The per-time-step sums of a weighted per-decision estimate.
struct PerDecisionSums<'a> {
    data: &'a OffPolicyData,
    indices: &'a [usize],
    doubly_robust: bool,
    max_len: usize,
    /// Per time step t: the largest log-weight among the trajectories still running at t and
    /// those that ended by t (their last weight).
    max_log_weight: Vec<f64>,
    /// Per end time T: the largest last log-weight of the trajectories of length T.
    max_final_log_weight: Vec<f64>,
    /// Per time step: the s subtracted from the log-weights there (see [`weight_shift`]).
    shifts: Vec<f64>,
    /// Per time step: Σ_j w X and Σ_j w over the trajectories still running, each w shifted.
    numerator: Vec<f64>,
    running_weight: Vec<f64>,
    /// Per end time T: Σ_j w over the trajectories of length T, unshifted and divided by
    /// e^max_final_log_weight\[T\].
    ended_weight: Vec<f64>,
    ended_scaled_weight: Vec<f64>,
    sum_v0: f64,
}

impl<'a> PerDecisionSums<'a> {
    /// The log-weight maxima of every time step and the shifts they call for.
    fn new(data: &'a OffPolicyData, indices: &'a [usize], doubly_robust: bool) -> Self {
        let max_len = indices
            .iter()
            .map(|&j| data.trajectory(j).len())
            .max()
            .unwrap_or(0);
        let mut running_max = vec![f64::NEG_INFINITY; max_len];
        let mut max_final_log_weight = vec![f64::NEG_INFINITY; max_len + 1];
        for &j in indices {
            let steps = data.trajectory(j);
            let mut log_w = 0.0;
            for (t, step) in steps.iter().enumerate() {
                log_w += step.log_ratio;
                running_max[t] = running_max[t].max(log_w);
            }
            max_final_log_weight[steps.len()] = max_final_log_weight[steps.len()].max(log_w);
        }
        let mut ended_max = max_final_log_weight[0];
        let mut max_log_weight = Vec::with_capacity(max_len);
        for t in 0..max_len {
            max_log_weight.push(running_max[t].max(ended_max));
            ended_max = ended_max.max(max_final_log_weight[t + 1]);
        }
        let shifts = max_log_weight.iter().map(|&m| weight_shift(m)).collect();
        Self {
            data,
            indices,
            doubly_robust,
            max_len,
            max_log_weight,
            max_final_log_weight,
            shifts,
            numerator: Vec::new(),
            running_weight: Vec::new(),
            ended_weight: Vec::new(),
            ended_scaled_weight: Vec::new(),
            sum_v0: 0.0,
        }
    }

    /// Σ_j w_{j,t} X_{j,t} and Σ_j w_{j,t} for every t, and the weight of the trajectories that
    /// ended at each time.
    fn accumulate(&mut self) {
        let (data, discount) = (self.data, self.data.discount());
        self.numerator.clear();
        self.numerator.resize(self.max_len, 0.0);
        self.running_weight.clear();
        self.running_weight.resize(self.max_len, 0.0);
        self.ended_weight.clear();
        self.ended_weight.resize(self.max_len + 1, 0.0);
        self.ended_scaled_weight.clear();
        self.ended_scaled_weight.resize(self.max_len + 1, 0.0);
        self.sum_v0 = 0.0;
        for &j in self.indices {
            let steps = data.trajectory(j);
            let mut log_w = 0.0;
            for (t, step) in steps.iter().enumerate() {
                log_w += step.log_ratio;
                let w = (log_w - self.shifts[t]).exp();
                let x = if self.doubly_robust {
                    td_error(steps, discount, t)
                } else {
                    step.reward
                };
                self.numerator[t] += w * x;
                self.running_weight[t] += w;
            }
            let end = steps.len();
            self.ended_weight[end] += log_w.exp();
            let max_final = self.max_final_log_weight[end];
            if max_final > f64::NEG_INFINITY {
                self.ended_scaled_weight[end] += (log_w - max_final).exp();
            }
            if self.doubly_robust {
                self.sum_v0 += steps.first().map_or(0.0, |s| s.v_hat);
            }
        }
    }

    /// Shifts every unshifted step whose sums are not finite; whether there was one.
    fn shift_overflowing_steps(&mut self) -> bool {
        let mut ended = self.ended_weight[0];
        let mut shifted = false;
        for t in 0..self.max_len {
            let sums_finite =
                self.numerator[t].is_finite() && (self.running_weight[t] + ended).is_finite();
            if self.shifts[t] == 0.0 && !sums_finite && self.max_log_weight[t].is_finite() {
                self.shifts[t] = self.max_log_weight[t];
                shifted = true;
            }
            ended += self.ended_weight[t + 1];
        }
        shifted
    }

    /// The estimate from the sums.
    fn total(&self) -> f64 {
        let discount = self.data.discount();
        let mut total = if self.doubly_robust {
            self.sum_v0 / self.indices.len() as f64
        } else {
            0.0
        };
        // The weight of the trajectories ended by t: unshifted as a plain sum, and as a log
        // for the shifted steps.
        let mut ended = self.ended_weight[0];
        let mut log_ended = self.log_ended_weight(0);
        let mut factor = 1.0;
        for t in 0..self.max_len {
            let ended_here = if self.shifts[t] == 0.0 {
                ended
            } else {
                (log_ended - self.shifts[t]).exp()
            };
            let normaliser = self.running_weight[t] + ended_here;
            // A nonzero numerator has a positive weight that is also in the normaliser; a step
            // where every weight has fallen to zero contributes nothing.
            if self.numerator[t] != 0.0 {
                total += factor * self.numerator[t] / normaliser;
            }
            ended += self.ended_weight[t + 1];
            log_ended = log_add_exp(log_ended, self.log_ended_weight(t + 1));
            factor *= discount;
        }
        total
    }

    /// log Σ_j w over the trajectories of length `end`.
    fn log_ended_weight(&self, end: usize) -> f64 {
        self.ended_scaled_weight[end].ln() + self.max_final_log_weight[end]
    }
}

/// log(e^a + e^b), exact where one of them is −∞.
fn log_add_exp(a: f64, b: f64) -> f64 {
    let (high, low) = if a >= b { (a, b) } else { (b, a) };
    if low == f64::NEG_INFINITY {
        return high;
    }
    high + (low - high).exp().ln_1p()
}

/// δ_t = R_t − q̂_t + γ v̂_{t+1}, with v̂ = 0 after the last step.
pub(crate) fn td_error(steps: &[OffPolicyStep], discount: f64, t: usize) -> f64 {
    let next_v = steps.get(t + 1).map_or(0.0, |s| s.v_hat);
    steps[t].reward - steps[t].q_hat + discount * next_v
}
