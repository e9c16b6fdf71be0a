//! Off-policy estimators of ρ(πe) = E[g(H) | H ~ πe] from trajectories of a behavior policy πb.
//!
//! An estimator sees each step only through an [`OffPolicyStep`]: its reward, its log-ratio
//! log πe(A_t|S_t) − log πb(A_t|S_t) and, for the doubly robust estimators, the model values
//! v̂(S_t) and q̂(S_t, A_t). Weights are kept in log space until the moment they are used, and a
//! dataset whose cumulative log-weight cannot be exponentiated is rejected when it is built
//! ([`Error::WeightOverflow`]), so no estimate silently becomes infinite.
//!
//! With w_t = Π_{j≤t} πe(A_j|S_j)/πb(A_j|S_j) and g(H) = Σ_t γ^t R_t:
//!
//! | estimator | per trajectory | unbiased |
//! |---|---|---|
//! | MC | g(H) (on-policy data only) | yes, if πb = πe |
//! | IS | g(H) · w_{T−1} | yes |
//! | PDIS | Σ_t γ^t w_t R_t | yes |
//! | DR | v̂(S_0) + Σ_t γ^t w_t (R_t − q̂(S_t,A_t) + γ v̂(S_{t+1})) | yes, for fixed v̂, q̂ |
//! | WIS | Σ_j w_j g_j / Σ_j w_j | no (consistent) |
//! | WPDIS | Σ_t γ^t Σ_j w_{j,t} R_{j,t} / Σ_j w_{j,t} | no (consistent) |
//! | WDR | mean v̂(S_0) + Σ_t γ^t Σ_j w_{j,t} δ_{j,t} / Σ_j w_{j,t} | no (consistent) |
//!
//! In the weighted estimators a trajectory that has ended keeps its last weight and earns
//! nothing (it sits in an absorbing state where πe and πb agree), so the normaliser at every
//! time counts all n trajectories.

use serde::{Deserialize, Serialize};

use crate::intervals::quantile_sorted;
use crate::stats::{Summary, Z_95};
use crate::weighted::{self, td_error};
use crate::{Dataset, Error, Policy, Result, Trajectory};

/// The largest log-weight whose exponential is a finite `f64`, with a margin for the products
/// that follow it.
pub const MAX_LOG_WEIGHT: f64 = 700.0;

/// What an estimator needs to know about one step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OffPolicyStep {
    /// R_t.
    pub reward: f64,
    /// log πe(A_t|S_t) − log πb(A_t|S_t). `-inf` when πe never takes A_t.
    pub log_ratio: f64,
    /// v̂(S_t) with L − t steps left (0 without a model).
    pub v_hat: f64,
    /// q̂(S_t, A_t) with L − t steps left (0 without a model).
    pub q_hat: f64,
}

/// Time-indexed value estimates of the evaluation policy, for DR and WDR.
///
/// `steps_left` is the number of actions left before the horizon: at time t of an episode with
/// horizon L it is L − t. Both values must be 0 when `steps_left` is 0 and at terminal states.
/// DR is unbiased for any fixed model as long as v̂(o, n) = Σ_a πe(a|o) q̂(o, a, n), which holds
/// when both come from one model by dynamic programming under πe.
///
/// The batched methods [`step_values`](ValueModel::step_values) and
/// [`state_values`](ValueModel::state_values) are what a collector calls, once per batch (or
/// chunk of one); their defaults loop over the per-step methods, and a model that is cheaper in
/// bulk (a regression computing its features for many rows at once) overrides them. Overrides
/// must give the values the per-step methods would, up to rounding.
pub trait ValueModel<O, A>: Send + Sync {
    /// v̂(o) with `steps_left` actions to go.
    fn state_value(&self, observation: &O, steps_left: usize) -> f64;
    /// q̂(o, a) with `steps_left` actions to go, the first being `action`.
    fn action_value(&self, observation: &O, action: &A, steps_left: usize) -> f64;

    /// v̂(S_t) and q̂(S_t, A_t) with `horizon` − t steps left for every step t of every
    /// trajectory, in order, into `values.v_hat` and `values.q_hat` (cleared first; one entry
    /// per step). A model may also leave in `values.scratch` what it computed on the way, for
    /// its own reuse when it later learns from the same trajectories.
    ///
    /// # Panics
    /// If a trajectory has more than `horizon` steps.
    fn step_values(
        &self,
        trajectories: &[Trajectory<O, A>],
        horizon: usize,
        values: &mut StepValues,
    ) {
        values.v_hat.clear();
        values.q_hat.clear();
        for trajectory in trajectories {
            for (t, step) in trajectory.steps.iter().enumerate() {
                let steps_left = horizon - t;
                values
                    .v_hat
                    .push(self.state_value(&step.observation, steps_left));
                values
                    .q_hat
                    .push(self.action_value(&step.observation, &step.action, steps_left));
            }
        }
    }

    /// v̂(o) with `steps_left` actions to go for every observation, into `values` (cleared
    /// first): for example the initial states of DR's start-state control variate.
    fn state_values(&self, observations: &[O], steps_left: usize, values: &mut Vec<f64>) {
        values.clear();
        values.extend(
            observations
                .iter()
                .map(|observation| self.state_value(observation, steps_left)),
        );
    }
}

/// The values of a run of steps, filled by [`ValueModel::step_values`]; the buffers are reused
/// from call to call.
#[derive(Default)]
pub struct StepValues {
    /// v̂(S_t) with L − t steps left, one per step, trajectory after trajectory.
    pub v_hat: Vec<f64>,
    /// q̂(S_t, A_t) with L − t steps left, in the same order.
    pub q_hat: Vec<f64>,
    /// What the model computed for these steps that it may reuse when it learns from the same
    /// trajectories (a regression model's feature rows), or `None`. Only the model type that
    /// wrote it reads it; a model checks that it belongs to the same steps before using it.
    pub scratch: Option<Box<dyn std::any::Any + Send>>,
}

impl std::fmt::Debug for StepValues {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StepValues")
            .field("v_hat", &self.v_hat)
            .field("q_hat", &self.q_hat)
            .field("scratch", &self.scratch.as_ref().map(|_| ".."))
            .finish()
    }
}

/// Trajectories reduced to what the estimators need, stored flat: one allocation for all steps,
/// reusable across batches with [`OffPolicyData::clear`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OffPolicyData {
    steps: Vec<OffPolicyStep>,
    /// `bounds[j]..bounds[j + 1]` are the steps of trajectory j.
    bounds: Vec<usize>,
    discount: f64,
}

/// Below this many steps, [`OffPolicyData::concatenate`] and [`OffPolicyData::log_weights`]
/// run on the calling thread: handing the work to other threads costs more than it saves.
const PARALLEL_MIN_STEPS: usize = 1 << 15;

impl OffPolicyData {
    /// An empty collection for returns discounted by `discount` (γ in \[0, 1\]).
    pub fn new(discount: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&discount) {
            return Err(Error::InvalidParameter {
                name: "discount",
                reason: format!("must lie in [0, 1], got {discount}"),
            });
        }
        Ok(Self {
            steps: Vec::new(),
            bounds: vec![0],
            discount,
        })
    }

    /// Removes every trajectory but keeps the allocations.
    pub fn clear(&mut self) {
        self.steps.clear();
        self.bounds.truncate(1);
    }

    /// γ.
    pub fn discount(&self) -> f64 {
        self.discount
    }

    /// The number of trajectories.
    pub fn len(&self) -> usize {
        self.bounds.len() - 1
    }

    /// Whether there are no trajectories.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The total number of steps.
    pub fn n_steps(&self) -> usize {
        self.steps.len()
    }

    /// The steps of trajectory `index`.
    ///
    /// # Panics
    /// If `index >= self.len()`.
    pub fn trajectory(&self, index: usize) -> &[OffPolicyStep] {
        &self.steps[self.bounds[index]..self.bounds[index + 1]]
    }

    /// The trajectories in order.
    pub fn trajectories(&self) -> impl ExactSizeIterator<Item = &[OffPolicyStep]> + '_ {
        self.bounds.windows(2).map(|w| &self.steps[w[0]..w[1]])
    }

    /// All steps of all trajectories, concatenated in order.
    pub fn all_steps(&self) -> &[OffPolicyStep] {
        &self.steps
    }

    /// The step boundaries: trajectory j is `all_steps()[bounds[j]..bounds[j + 1]]`.
    pub(crate) fn bounds(&self) -> &[usize] {
        &self.bounds
    }

    /// Appends one trajectory, after checking that rewards and model values are finite, that no
    /// log-ratio is NaN or +inf, and that its cumulative log-weight stays below
    /// [`MAX_LOG_WEIGHT`]. On error nothing is appended.
    pub fn push(&mut self, steps: impl IntoIterator<Item = OffPolicyStep>) -> Result<()> {
        let start = self.steps.len();
        self.steps.extend(steps);
        // The common case in one branch-free pass; the slow pass only finds what failed.
        if !all_valid(&self.steps[start..]) {
            if let Err(error) = validate(&self.steps[start..], self.len()) {
                self.steps.truncate(start);
                return Err(error);
            }
        }
        self.bounds.push(self.steps.len());
        Ok(())
    }

    /// Appends every trajectory of `other`, in order, without checking them again (they were
    /// checked when `other` was built): for data collected in parts, for example in parallel.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] if the two discounts differ; nothing is appended.
    pub fn append(&mut self, other: &OffPolicyData) -> Result<()> {
        if other.discount != self.discount {
            return Err(Error::InvalidParameter {
                name: "discount",
                reason: format!(
                    "cannot append data discounted by {} to data discounted by {}",
                    other.discount, self.discount
                ),
            });
        }
        let offset = self.steps.len();
        self.steps.extend_from_slice(&other.steps);
        self.bounds
            .extend(other.bounds[1..].iter().map(|&bound| bound + offset));
        Ok(())
    }

    /// Replaces the contents with every trajectory of `parts`, in order, without checking them
    /// again (they were checked when each part was built): [`OffPolicyData::clear`] and
    /// [`OffPolicyData::append`] of each part, with the steps copied by all threads at once
    /// (a batch's chunks collected in parallel are merged without a serial copy). The result is
    /// the same whatever the number of threads.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] if a part's discount differs; the data is then empty.
    pub fn concatenate(&mut self, parts: &[&OffPolicyData]) -> Result<()> {
        use rayon::prelude::*;
        self.bounds.truncate(1);
        if let Some(part) = parts.iter().find(|part| part.discount != self.discount) {
            self.steps.clear();
            return Err(Error::InvalidParameter {
                name: "discount",
                reason: format!(
                    "cannot append data discounted by {} to data discounted by {}",
                    part.discount, self.discount
                ),
            });
        }
        let total: usize = parts.iter().map(|part| part.steps.len()).sum();
        // Every step is overwritten below, so the steps already there are kept as they are and
        // only those beyond them initialised: refilling data of the same size writes it once.
        self.steps.resize(total, OffPolicyStep::default());
        let mut destinations = Vec::with_capacity(parts.len());
        let mut rest = &mut self.steps[..];
        for part in parts {
            let (head, tail) = rest.split_at_mut(part.steps.len());
            destinations.push(head);
            rest = tail;
        }
        let copy = |(destination, part): (&mut [OffPolicyStep], &&OffPolicyData)| {
            destination.copy_from_slice(&part.steps)
        };
        if total >= PARALLEL_MIN_STEPS {
            destinations
                .into_par_iter()
                .zip(parts.par_iter())
                .for_each(copy);
        } else {
            destinations.into_iter().zip(parts).for_each(copy);
        }
        let mut offset = 0;
        for part in parts {
            self.bounds
                .extend(part.bounds[1..].iter().map(|&bound| bound + offset));
            offset += part.steps.len();
        }
        Ok(())
    }

    /// log w of every trajectory ([`log_weight`]), in order, computed by all threads at once.
    pub fn log_weights(&self) -> Vec<f64> {
        use rayon::prelude::*;
        if self.n_steps() < PARALLEL_MIN_STEPS {
            return self.trajectories().map(log_weight).collect();
        }
        (0..self.len())
            .into_par_iter()
            .with_min_len(256)
            .map(|j| log_weight(self.trajectory(j)))
            .collect()
    }

    /// How well the model values predict the returns-to-go of these steps: the pooled
    /// R² = 1 − Σ (G_t − q̂_t)² / Σ (G_t − Ḡ)² over every step of every trajectory, with
    /// G_t = Σ_{t'≥t} γ^{t'−t} R_{t'} and Ḡ their mean. q̂(S_t, A_t) is the model's prediction
    /// of G_t (for a state-only model q̂ = v̂). For a model fitted on earlier data this is a
    /// held-out measure: 1 for perfect predictions, 0 for predicting the mean, negative for
    /// worse. `None` without steps or when every G_t is the same.
    ///
    /// ```
    /// use ope_core::{OffPolicyData, OffPolicyStep};
    /// let step = |reward, q_hat| OffPolicyStep { reward, log_ratio: 0.0, v_hat: q_hat, q_hat };
    /// let mut data = OffPolicyData::new(1.0)?;
    /// // G = (3, 2) and (1): predictions (3, 1) and (1) miss one step by 1.
    /// data.push([step(1.0, 3.0), step(2.0, 1.0)])?;
    /// data.push([step(1.0, 1.0)])?;
    /// // Ḡ = 2, Σ (G − Ḡ)² = 2, Σ (G − q̂)² = 1.
    /// assert_eq!(data.model_r_squared(), Some(0.5));
    /// # Ok::<(), ope_core::Error>(())
    /// ```
    pub fn model_r_squared(&self) -> Option<f64> {
        let mut to_go = Vec::new();
        // Two passes: the mean of G, then the squares about it (no cancellation).
        let mut pass = |mut f: Box<dyn FnMut(f64, f64) + '_>| {
            for steps in self.trajectories() {
                let rewards = steps.iter().map(|step| step.reward);
                crate::data::returns_to_go_of(rewards, self.discount, &mut to_go);
                for (&g, step) in to_go.iter().zip(steps) {
                    f(g, step.q_hat);
                }
            }
        };
        let (mut n, mut sum) = (0usize, 0.0);
        pass(Box::new(|g, _| {
            n += 1;
            sum += g;
        }));
        if n == 0 {
            return None;
        }
        let mean = sum / n as f64;
        let (mut total, mut residual) = (0.0, 0.0);
        pass(Box::new(|g, q_hat| {
            total += (g - mean) * (g - mean);
            residual += (g - q_hat) * (g - q_hat);
        }));
        (total > 0.0).then(|| 1.0 - residual / total)
    }

    /// Appends a logged trajectory, with log-ratios from the evaluation policy and no model.
    pub fn push_logged<O, A, P>(
        &mut self,
        trajectory: &Trajectory<O, A>,
        evaluation_policy: &P,
        workspace: &mut P::Workspace,
    ) -> Result<()>
    where
        P: Policy<O, A>,
    {
        let steps = trajectory.steps.iter().map(|step| OffPolicyStep {
            reward: step.reward,
            log_ratio: evaluation_policy.log_prob(&step.observation, &step.action, workspace)
                - step.behavior_log_prob,
            v_hat: 0.0,
            q_hat: 0.0,
        });
        self.push(steps)
    }

    /// Appends a logged trajectory with log-ratios from the evaluation policy and v̂, q̂ from
    /// `model`, for an environment of horizon `horizon`.
    pub fn push_logged_with_model<O, A, P, M>(
        &mut self,
        trajectory: &Trajectory<O, A>,
        evaluation_policy: &P,
        model: &M,
        horizon: usize,
        workspace: &mut P::Workspace,
    ) -> Result<()>
    where
        P: Policy<O, A>,
        M: ValueModel<O, A> + ?Sized,
    {
        if trajectory.len() > horizon {
            return Err(Error::InvalidParameter {
                name: "horizon",
                reason: format!(
                    "trajectory {} has {} steps, more than the horizon {horizon}",
                    self.len(),
                    trajectory.len()
                ),
            });
        }
        let steps = trajectory
            .steps
            .iter()
            .enumerate()
            .map(|(t, step)| OffPolicyStep {
                reward: step.reward,
                log_ratio: evaluation_policy.log_prob(&step.observation, &step.action, workspace)
                    - step.behavior_log_prob,
                v_hat: model.state_value(&step.observation, horizon - t),
                q_hat: model.action_value(&step.observation, &step.action, horizon - t),
            });
        self.push(steps)
    }

    /// Reduces a whole dataset, without a model.
    pub fn from_dataset<O, A, P>(
        dataset: &Dataset<O, A>,
        evaluation_policy: &P,
        discount: f64,
    ) -> Result<Self>
    where
        P: Policy<O, A>,
    {
        let mut data = Self::new(discount)?;
        let mut workspace = evaluation_policy.workspace();
        for trajectory in &dataset.trajectories {
            data.push_logged(trajectory, evaluation_policy, &mut workspace)?;
        }
        Ok(data)
    }

    /// Reduces a whole dataset with v̂, q̂ from `model`.
    pub fn from_dataset_with_model<O, A, P, M>(
        dataset: &Dataset<O, A>,
        evaluation_policy: &P,
        model: &M,
        horizon: usize,
        discount: f64,
    ) -> Result<Self>
    where
        P: Policy<O, A>,
        M: ValueModel<O, A> + ?Sized,
    {
        let mut data = Self::new(discount)?;
        let mut workspace = evaluation_policy.workspace();
        for trajectory in &dataset.trajectories {
            data.push_logged_with_model(
                trajectory,
                evaluation_policy,
                model,
                horizon,
                &mut workspace,
            )?;
        }
        Ok(data)
    }
}

/// Whether [`validate`] would accept `steps`, without saying why not: one pass with no branch
/// per step.
fn all_valid(steps: &[OffPolicyStep]) -> bool {
    let mut valid = true;
    let mut log_weight = 0.0;
    for s in steps {
        log_weight += s.log_ratio;
        // A NaN or +inf log-ratio is rejected on its own; the sum of the others cannot be NaN.
        valid &= s.reward.is_finite()
            & s.v_hat.is_finite()
            & s.q_hat.is_finite()
            & !s.log_ratio.is_nan()
            & (s.log_ratio != f64::INFINITY)
            & (log_weight <= MAX_LOG_WEIGHT);
    }
    valid
}

fn validate(steps: &[OffPolicyStep], trajectory: usize) -> Result<()> {
    let mut log_weight = 0.0;
    for (step, s) in steps.iter().enumerate() {
        let finite = |what, value: f64| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(Error::NonFinite {
                    what,
                    value,
                    trajectory,
                    step,
                })
            }
        };
        finite("reward", s.reward)?;
        finite("v_hat", s.v_hat)?;
        finite("q_hat", s.q_hat)?;
        if s.log_ratio.is_nan() || s.log_ratio == f64::INFINITY {
            return Err(Error::NonFinite {
                what: "log-ratio",
                value: s.log_ratio,
                trajectory,
                step,
            });
        }
        log_weight += s.log_ratio;
        if log_weight > MAX_LOG_WEIGHT {
            return Err(Error::WeightOverflow {
                trajectory,
                step,
                log_weight,
            });
        }
    }
    Ok(())
}

/// log w_{T−1} = Σ_t log πe(A_t|S_t)/πb(A_t|S_t): the log of the trajectory's importance weight,
/// finite even where the weight itself is not representable.
pub fn log_weight(steps: &[OffPolicyStep]) -> f64 {
    steps.iter().map(|s| s.log_ratio).sum()
}

/// An estimator that is unbiased for ρ(πe) under any behavior policy that covers πe, with the
/// derivative of its value with respect to the behavior policy's log-probabilities.
///
/// Writing ℓ_i = log πθ(A_i|S_i), the estimators here depend on θ only through the ℓ_i, so
/// ∇θ OPE = Σ_i (∂OPE/∂ℓ_i) ∇θ ℓ_i. That derivative is all [`crate::gradient`] needs to build
/// the gradient of the MSE (Lemma 1) for any of them.
pub trait UnbiasedEstimator: Send + Sync {
    /// The short name used on command lines (`"is"`, `"pdis"`, `"dr"`).
    fn name(&self) -> &'static str;

    /// OPE(H) for one trajectory.
    fn value(&self, steps: &[OffPolicyStep], discount: f64) -> f64;

    /// OPE(H), and ∂OPE(H)/∂ℓ_i for every step i written into `derivative`.
    ///
    /// # Panics
    /// If `derivative.len() != steps.len()`.
    fn value_and_derivative(
        &self,
        steps: &[OffPolicyStep],
        discount: f64,
        derivative: &mut [f64],
    ) -> f64;
}

/// Ordinary importance sampling, IS(H) = g(H) · w_{T−1}; ∂IS/∂ℓ_i = −IS for every i.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ImportanceSampling;

/// Per-decision importance sampling, PDIS(H) = Σ_t γ^t w_t R_t;
/// ∂PDIS/∂ℓ_i = −Σ_{t≥i} γ^t w_t R_t.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PerDecisionImportanceSampling;

/// The doubly robust estimator in the form of Jiang & Li (2016),
/// DR(H) = v̂(S_0) + Σ_t γ^t w_t δ_t with δ_t = R_t − q̂(S_t,A_t) + γ v̂(S_{t+1}) and v̂ = 0
/// after the last step; ∂DR/∂ℓ_i = −Σ_{t≥i} γ^t w_t δ_t.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DoublyRobust;

impl UnbiasedEstimator for ImportanceSampling {
    fn name(&self) -> &'static str {
        "is"
    }

    fn value(&self, steps: &[OffPolicyStep], discount: f64) -> f64 {
        let g = crate::data::discounted_sum(steps.iter().map(|s| s.reward), discount);
        g * log_weight(steps).exp()
    }

    fn value_and_derivative(
        &self,
        steps: &[OffPolicyStep],
        discount: f64,
        derivative: &mut [f64],
    ) -> f64 {
        assert_eq!(derivative.len(), steps.len(), "one derivative per step");
        let value = self.value(steps, discount);
        derivative.fill(-value);
        value
    }
}

/// Σ_t γ^t w_t X_t, and its suffix sums −Σ_{t≥i} γ^t w_t X_t into `derivative` when given.
fn per_decision_sum(
    steps: &[OffPolicyStep],
    discount: f64,
    term: impl Fn(usize) -> f64,
    derivative: Option<&mut [f64]>,
) -> f64 {
    let mut log_w = 0.0;
    let mut factor = 1.0;
    let mut total = 0.0;
    match derivative {
        None => {
            for (t, step) in steps.iter().enumerate() {
                log_w += step.log_ratio;
                total += factor * log_w.exp() * term(t);
                factor *= discount;
            }
        }
        Some(derivative) => {
            assert_eq!(derivative.len(), steps.len(), "one derivative per step");
            // First pass: store each term; second pass (backwards): suffix sums.
            for (t, step) in steps.iter().enumerate() {
                log_w += step.log_ratio;
                derivative[t] = factor * log_w.exp() * term(t);
                factor *= discount;
            }
            let mut suffix = 0.0;
            for d in derivative.iter_mut().rev() {
                suffix += *d;
                *d = -suffix;
            }
            total = suffix;
        }
    }
    total
}

impl UnbiasedEstimator for PerDecisionImportanceSampling {
    fn name(&self) -> &'static str {
        "pdis"
    }

    fn value(&self, steps: &[OffPolicyStep], discount: f64) -> f64 {
        per_decision_sum(steps, discount, |t| steps[t].reward, None)
    }

    fn value_and_derivative(
        &self,
        steps: &[OffPolicyStep],
        discount: f64,
        derivative: &mut [f64],
    ) -> f64 {
        per_decision_sum(steps, discount, |t| steps[t].reward, Some(derivative))
    }
}

impl UnbiasedEstimator for DoublyRobust {
    fn name(&self) -> &'static str {
        "dr"
    }

    fn value(&self, steps: &[OffPolicyStep], discount: f64) -> f64 {
        let v0 = steps.first().map_or(0.0, |s| s.v_hat);
        v0 + per_decision_sum(steps, discount, |t| td_error(steps, discount, t), None)
    }

    fn value_and_derivative(
        &self,
        steps: &[OffPolicyStep],
        discount: f64,
        derivative: &mut [f64],
    ) -> f64 {
        let v0 = steps.first().map_or(0.0, |s| s.v_hat);
        v0 + per_decision_sum(
            steps,
            discount,
            |t| td_error(steps, discount, t),
            Some(derivative),
        )
    }
}

/// The estimators offered over a dataset, by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// On-policy Monte Carlo: the mean return, ignoring the ratios. Unbiased only when the data
    /// was collected by the evaluation policy itself.
    Mc,
    /// Importance sampling ([`ImportanceSampling`]).
    Is,
    /// Per-decision importance sampling ([`PerDecisionImportanceSampling`]).
    Pdis,
    /// Weighted (self-normalised) importance sampling. **Biased**, consistent; for logged data.
    Wis,
    /// Weighted per-decision importance sampling. **Biased**, consistent; for logged data.
    Wpdis,
    /// Doubly robust ([`DoublyRobust`]); needs v̂, q̂.
    Dr,
    /// Weighted doubly robust (Thomas & Brunskill 2016); needs v̂, q̂. **Biased**, consistent.
    Wdr,
}

impl Estimator {
    /// Every estimator, in the order of the table in the module docs.
    pub const ALL: [Estimator; 7] = [
        Estimator::Mc,
        Estimator::Is,
        Estimator::Pdis,
        Estimator::Dr,
        Estimator::Wis,
        Estimator::Wpdis,
        Estimator::Wdr,
    ];

    /// The short name (`"mc"`, `"is"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Estimator::Mc => "mc",
            Estimator::Is => "is",
            Estimator::Pdis => "pdis",
            Estimator::Wis => "wis",
            Estimator::Wpdis => "wpdis",
            Estimator::Dr => "dr",
            Estimator::Wdr => "wdr",
        }
    }

    /// The estimator with this short name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.name() == name)
    }

    /// Whether the estimator is unbiased (MC: only on-policy).
    pub fn is_unbiased(self) -> bool {
        !matches!(self, Estimator::Wis | Estimator::Wpdis | Estimator::Wdr)
    }

    /// Whether the estimator reads v̂ and q̂.
    pub fn uses_model(self) -> bool {
        matches!(self, Estimator::Dr | Estimator::Wdr)
    }

    /// The per-trajectory form of an unbiased importance-sampling estimator, for gradients.
    pub fn as_unbiased(self) -> Option<&'static dyn UnbiasedEstimator> {
        match self {
            Estimator::Is => Some(&ImportanceSampling),
            Estimator::Pdis => Some(&PerDecisionImportanceSampling),
            Estimator::Dr => Some(&DoublyRobust),
            _ => None,
        }
    }

    /// The value of the estimator on each trajectory, for the unbiased estimators (MC, IS, PDIS,
    /// DR). The weighted estimators have no per-trajectory form and give an error.
    pub fn per_trajectory_values(self, data: &OffPolicyData) -> Result<Vec<f64>> {
        let discount = data.discount();
        if self == Estimator::Mc {
            return Ok(data
                .trajectories()
                .map(|steps| crate::data::discounted_sum(steps.iter().map(|s| s.reward), discount))
                .collect());
        }
        let estimator = self.as_unbiased().ok_or_else(|| Error::InvalidParameter {
            name: "estimator",
            reason: format!(
                "{} is self-normalised and has no per-trajectory values",
                self.name()
            ),
        })?;
        Ok(data
            .trajectories()
            .map(|steps| estimator.value(steps, discount))
            .collect())
    }

    /// The estimate of ρ(πe) from `data`. Unbiased estimators also give the standard error of
    /// the mean of their per-trajectory values and a normal-approximation 95% interval (when
    /// there are at least two trajectories); the weighted ones give neither.
    ///
    /// ```
    /// use ope_core::{Estimator, OffPolicyData, OffPolicyStep};
    /// let step = |reward: f64, ratio: f64| OffPolicyStep { reward, log_ratio: ratio.ln(), ..Default::default() };
    /// let mut data = OffPolicyData::new(1.0).unwrap();
    /// data.push([step(1.0, 2.0)]).unwrap();
    /// data.push([step(3.0, 0.5)]).unwrap();
    /// let is = Estimator::Is.estimate(&data).unwrap();
    /// assert!((is.value - (2.0 + 1.5) / 2.0).abs() < 1e-12);
    /// let wis = Estimator::Wis.estimate(&data).unwrap();
    /// assert!((wis.value - (2.0 + 1.5) / 2.5).abs() < 1e-12);
    /// assert!(wis.std_error.is_none());
    /// ```
    pub fn estimate(self, data: &OffPolicyData) -> Result<Estimate> {
        if data.is_empty() {
            return Err(Error::EmptyDataset);
        }
        let (value, std_error) = if self.is_unbiased() {
            let values = self.per_trajectory_values(data)?;
            let summary = Summary::of(&values).ok_or(Error::EmptyDataset)?;
            (summary.mean, summary.std_error())
        } else {
            let all: Vec<usize> = (0..data.len()).collect();
            let value = self
                .weighted_value(data, &all)?
                .ok_or_else(all_weights_zero)?;
            (value, None)
        };
        if !value.is_finite() {
            return Err(Error::NonFinite {
                what: "estimate",
                value,
                trajectory: 0,
                step: 0,
            });
        }
        Ok(Estimate {
            estimator: self,
            value,
            std_error,
            ci95: std_error.map(|se| [value - Z_95 * se, value + Z_95 * se]),
            n_trajectories: data.len(),
        })
    }

    /// A percentile bootstrap interval at `level` (for example 0.95) from `n_resamples`
    /// resamples of the trajectories with replacement, seeded by `seed`. Works for every
    /// estimator, the weighted ones included.
    ///
    /// For WIS, WPDIS and WDR a resample in which every importance weight is zero has no
    /// estimate; such resamples are left out, so the interval is conditional on the estimate
    /// being defined.
    ///
    /// # Errors
    /// [`Error::EmptyDataset`]; [`Error::InvalidParameter`] for a `level` outside (0, 1), fewer
    /// than 2 resamples, or a weighted estimator whose estimate is undefined in more than half
    /// of the resamples (too few trajectories carry weight).
    pub fn bootstrap_ci(
        self,
        data: &OffPolicyData,
        level: f64,
        n_resamples: usize,
        seed: u64,
    ) -> Result<[f64; 2]> {
        if data.is_empty() {
            return Err(Error::EmptyDataset);
        }
        if !(level > 0.0 && level < 1.0) {
            return Err(Error::InvalidParameter {
                name: "level",
                reason: format!("must lie strictly between 0 and 1, got {level}"),
            });
        }
        if n_resamples < 2 {
            return Err(Error::InvalidParameter {
                name: "n_resamples",
                reason: format!("need at least 2, got {n_resamples}"),
            });
        }
        let n = data.len();
        let per_trajectory = if self.is_unbiased() {
            Some(self.per_trajectory_values(data)?)
        } else {
            None
        };
        let mut rng = crate::seeding::rng_for(seed, &[]);
        let mut indices = vec![0usize; n];
        let mut estimates = Vec::with_capacity(n_resamples);
        for _ in 0..n_resamples {
            for index in indices.iter_mut() {
                *index = crate::seeding::index_below(&mut rng, n);
            }
            let estimate = match &per_trajectory {
                Some(values) => Some(indices.iter().map(|&i| values[i]).sum::<f64>() / n as f64),
                None => self.weighted_value(data, &indices)?,
            };
            // A resample whose weights are all zero has no self-normalised estimate: it is left
            // out, so the interval is conditional on the estimate being defined.
            estimates.extend(estimate);
        }
        if estimates.len() * 2 < n_resamples {
            return Err(Error::InvalidParameter {
                name: "data",
                reason: format!(
                    "only {} of {n_resamples} bootstrap resamples have a nonzero importance \
                     weight: too few trajectories carry weight for a self-normalised interval",
                    estimates.len()
                ),
            });
        }
        estimates.sort_by(f64::total_cmp);
        let alpha = (1.0 - level) / 2.0;
        Ok([
            quantile_sorted(&estimates, alpha),
            quantile_sorted(&estimates, 1.0 - alpha),
        ])
    }

    /// WIS, WPDIS or WDR over the trajectories listed in `indices` (repeats allowed); `None`
    /// when every weight is zero and the self-normalised estimate is undefined.
    fn weighted_value(self, data: &OffPolicyData, indices: &[usize]) -> Result<Option<f64>> {
        Ok(match self {
            Estimator::Wis => weighted::weighted_importance_sampling(data, indices),
            Estimator::Wpdis => weighted::weighted_per_decision(data, indices, false),
            Estimator::Wdr => weighted::weighted_per_decision(data, indices, true),
            _ => unreachable!("only the weighted estimators are self-normalised"),
        })
    }
}

fn all_weights_zero() -> Error {
    Error::InvalidParameter {
        name: "data",
        reason: "every importance weight is zero: the evaluation policy never takes the logged \
                 actions, so a self-normalised estimate is undefined"
            .into(),
    }
}

/// An estimate of ρ(πe) with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The estimator that produced it.
    pub estimator: Estimator,
    /// The estimate.
    pub value: f64,
    /// The standard error (unbiased estimators with at least two trajectories).
    pub std_error: Option<f64>,
    /// value ± 1.96 · std_error.
    pub ci95: Option<[f64; 2]>,
    /// The number of trajectories used.
    pub n_trajectories: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data_of(trajectories: &[&[(f64, f64)]]) -> OffPolicyData {
        let mut data = OffPolicyData::new(0.9).unwrap();
        for steps in trajectories {
            data.push(steps.iter().map(|&(reward, log_ratio)| OffPolicyStep {
                reward,
                log_ratio,
                ..OffPolicyStep::default()
            }))
            .unwrap();
        }
        data
    }

    #[test]
    fn concatenating_parts_is_appending_them_in_order_whatever_was_there() {
        let a = data_of(&[&[(1.0, 0.5), (2.0, -0.25)], &[(3.0, 0.0)]]);
        let b = data_of(&[&[]]);
        let c = data_of(&[&[(4.0, 1.0), (5.0, 2.0), (6.0, -3.0)]]);
        let mut expected = OffPolicyData::new(0.9).unwrap();
        for part in [&a, &b, &c] {
            expected.append(part).unwrap();
        }
        // Into empty data, into data with more steps than the result, and with fewer.
        let longer = data_of(&[&[(9.0, 0.0); 10]]);
        for mut data in [OffPolicyData::new(0.9).unwrap(), longer, a.clone()] {
            data.concatenate(&[&a, &b, &c]).unwrap();
            assert_eq!(data, expected);
        }
        assert_eq!(expected.len(), 4);
        assert_eq!(expected.trajectory(3).len(), 3);
        // log w of each trajectory: the sums of its log-ratios, 0 for the empty one.
        assert_eq!(expected.log_weights(), vec![0.25, 0.0, 0.0, 0.0]);
        // Above 2¹⁵ steps the copy and the log-weights run on all threads: the same data.
        let long: Vec<(f64, f64)> = (0..3_000)
            .map(|i| (i as f64, 1e-3 * (i % 7) as f64))
            .collect();
        let parts: Vec<OffPolicyData> = (0..12)
            .map(|p| data_of(&[&long[p..], &long[..p + 1], &[]]))
            .collect();
        let mut appended = OffPolicyData::new(0.9).unwrap();
        for part in &parts {
            appended.append(part).unwrap();
        }
        assert!(appended.n_steps() >= PARALLEL_MIN_STEPS);
        let mut concatenated = a.clone();
        concatenated
            .concatenate(&parts.iter().collect::<Vec<_>>())
            .unwrap();
        assert_eq!(concatenated, appended);
        let serial: Vec<f64> = appended.trajectories().map(log_weight).collect();
        let parallel = concatenated.log_weights();
        assert_eq!(
            parallel.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            serial.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        let other = OffPolicyData::new(1.0).unwrap();
        let mut data = a.clone();
        let error = data.concatenate(&[&a, &other]).unwrap_err().to_string();
        assert!(error.contains("discounted by 1"), "{error}");
        assert!(data.is_empty());
    }
}
