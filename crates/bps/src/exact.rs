//! The exact MSE oracle for tabular domains: the true per-trajectory MSE of IS, PDIS and DR
//! under any softmax behavior policy, its exact gradient, and the best behavior policy in the
//! softmax class — the limit that BPG, working from samples, is trying to reach.
//!
//! ## The recursion
//! Every estimator here is unbiased, so MSE = E_{H~πb}[OPE(H)²] − ρ(πe)². The second moment is
//! computed exactly by propagating, per state and time step, three probability-weighted moments
//! of the trajectory prefixes that end there. With b = πb_t(a|s) (a behavior may depend on the
//! time step: [`ExactOracle::mse_time_dependent`]), e = πe(a|s), u = e²/b, a transition
//! (s, a, s') of probability P and per-step term x with mean x̄ and second moment x̄₂ (x̄₂ = x̄²
//! for a fixed reward; a random reward adds γ^{2t} Var(R)):
//!
//! - **IS** (x = γ^t R_t; moments of W², W²G, W²G² with W the weight and G the partial return):
//!   m0' += uP m0,  m1' += uP (m1 + x̄ m0),  m2' += uP (m2 + 2x̄ m1 + x̄₂ m0);
//! - **PDIS** (x = γ^t R_t) and **DR** (x = γ^t δ_t, δ_t = R_t − q̂(s,a) + γ v̂(s'); the prefix
//!   starts at v̂(S_0)): moments of W², WQ, Q² with Q the partial estimate:
//!   n0' += uP n0,  n1' += P (e n1 + x̄ u n0),  n2' += P (b n2 + 2x̄ e n1 + x̄₂ u n0).
//!
//! Terminal states keep their mass. E\[OPE²\] is the sum of the last moment after L steps. The
//! map from one time step to the next is linear in the moments, and the gradient with respect
//! to b comes from one reverse (adjoint) pass over the stored moments; the chain rule through
//! the softmax then gives the gradient with respect to its logits.

use ope_core::Estimator;
use ope_envs::{FiniteHorizonValues, TabularMdp};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The exact MSE of one estimator under one behavior policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExactMse {
    /// ρ(πe), by dynamic programming.
    pub value: f64,
    /// E_{H~πb}[OPE(H)²].
    pub second_moment: f64,
    /// E\[OPE²\] − ρ²: the MSE of the estimator from one trajectory (divide by n for n).
    pub mse_per_trajectory: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    ImportanceSampling,
    PerDecision,
}

/// The exact second moments of IS, PDIS or DR for a tabular MDP and an evaluation policy.
pub struct ExactOracle<'a> {
    mdp: &'a TabularMdp,
    evaluation: Vec<f64>,
    value: f64,
    kind: Kind,
    /// (x̄, x̄₂) for each (t, s, a, outcome): the mean and second moment of x_t, which is
    /// γ^t (R − q̂_t(s,a) + γ v̂_{t+1}(s')) for DR, γ^t R otherwise, flattened as
    /// [t][s·A + a][outcome index].
    terms: Vec<Vec<[f64; 2]>>,
    /// v̂(S_0) for each start state (DR only).
    initial_estimate: Vec<f64>,
}

impl<'a> ExactOracle<'a> {
    /// An oracle for `estimator` (IS, PDIS or DR) with evaluation policy `evaluation` (a
    /// row-major S×A probability table). DR needs `model`: v̂, q̂ of a fixed model, indexed by
    /// steps left (for example the DP of a model MDP under πe).
    ///
    /// # Errors
    /// Another estimator, DR without a model, a model of the wrong shape or horizon, or an
    /// evaluation table that is not a probability table.
    pub fn new(
        mdp: &'a TabularMdp,
        evaluation: &[f64],
        estimator: Estimator,
        model: Option<&FiniteHorizonValues>,
    ) -> Result<Self> {
        let value = mdp.evaluate_table(evaluation)?.value();
        let kind = match estimator {
            Estimator::Is => Kind::ImportanceSampling,
            Estimator::Pdis | Estimator::Dr => Kind::PerDecision,
            other => {
                return Err(Error::InvalidConfig {
                    name: "estimator",
                    reason: format!(
                        "the exact oracle handles is, pdis and dr, not {}",
                        other.name()
                    ),
                });
            }
        };
        let model = checked_model(mdp, estimator, model)?;
        let initial_estimate = (0..mdp.n_states())
            .map(|s| model.map_or(0.0, |m| m.state_values(mdp.horizon())[s]))
            .collect();
        Ok(Self {
            mdp,
            evaluation: evaluation.to_vec(),
            value,
            kind,
            terms: per_step_terms(mdp, model),
            initial_estimate,
        })
    }

    /// ρ(πe).
    pub fn value(&self) -> f64 {
        self.value
    }

    /// The exact MSE under the behavior policy given as a row-major S×A probability table.
    ///
    /// # Errors
    /// [`Error::InfiniteSecondMoment`] if πb gives probability 0 to an action πe takes; an
    /// error if the second moment overflows or the table is not a probability table.
    pub fn mse(&self, behavior: &[f64]) -> Result<ExactMse> {
        self.mdp.evaluate_table(behavior)?;
        self.mse_time_dependent(behavior)
    }

    /// The exact MSE under a time-dependent behavior policy: `layers` holds n ≥ 1 row-major S×A
    /// probability tables one after the other (πb_t(a|s) at (t·S + s)·A + a), and step t uses
    /// table min(t, n − 1), as [`ope_policies::TimeDependentTable`] does. One table is a
    /// stationary behavior ([`ExactOracle::mse`]).
    ///
    /// # Errors
    /// As [`ExactOracle::mse`], for any table used at some step; a length that is not a
    /// positive multiple of S·A.
    pub fn mse_time_dependent(&self, layers: &[f64]) -> Result<ExactMse> {
        let n_layers = self.check_layers(layers)?;
        let moments = self.forward(layers, n_layers)?;
        self.finish(&moments)
    }

    /// The number of S×A tables in `layers`, each checked to be a probability table.
    fn check_layers(&self, layers: &[f64]) -> Result<usize> {
        let size = self.mdp.n_states() * self.mdp.n_actions();
        if layers.is_empty() || layers.len() % size != 0 {
            return Err(Error::InvalidConfig {
                name: "behavior",
                reason: format!(
                    "a behavior of {} probabilities is not one or more tables of {} states × \
                     {} actions",
                    layers.len(),
                    self.mdp.n_states(),
                    self.mdp.n_actions()
                ),
            });
        }
        for table in layers.chunks_exact(size) {
            self.mdp.evaluate_table(table)?;
        }
        Ok(layers.len() / size)
    }

    /// The exact MSE and its gradient with respect to the logits θ of a softmax behavior policy
    /// πb(a|s) = softmax(θ_s/τ)_a, θ row-major S×A.
    pub fn mse_and_gradient(
        &self,
        logits: &[f64],
        temperature: f64,
    ) -> Result<(ExactMse, Vec<f64>)> {
        let behavior = softmax_table(logits, self.mdp.n_actions(), temperature)?;
        if behavior.len() != self.mdp.n_states() * self.mdp.n_actions() {
            return Err(Error::InvalidConfig {
                name: "logits",
                reason: format!(
                    "the gradient is for a stationary softmax table of {} × {} logits, got {}",
                    self.mdp.n_states(),
                    self.mdp.n_actions(),
                    logits.len()
                ),
            });
        }
        let moments = self.forward(&behavior, 1)?;
        let mse = self.finish(&moments)?;
        let d_behavior = self.backward(&behavior, &moments);
        // Chain rule through the softmax: ∂F/∂θ_sc = (b_c/τ)(g_c − Σ_a b_a g_a).
        let n_actions = self.mdp.n_actions();
        let mut gradient = vec![0.0; logits.len()];
        for s in 0..self.mdp.n_states() {
            let row = s * n_actions..(s + 1) * n_actions;
            let b = &behavior[row.clone()];
            let g = &d_behavior[row.clone()];
            let mean: f64 = b.iter().zip(g).map(|(b, g)| b * g).sum();
            for (c, out) in gradient[row].iter_mut().enumerate() {
                *out = b[c] / temperature * (g[c] - mean);
            }
        }
        Ok((mse, gradient))
    }

    fn finish(&self, moments: &[[f64; 3]]) -> Result<ExactMse> {
        let n_states = self.mdp.n_states();
        let last = &moments[self.mdp.horizon() * n_states..];
        let second_moment: f64 = last.iter().map(|m| m[2]).sum();
        if !second_moment.is_finite() {
            return Err(Error::NumericalOverflow(format!(
                "the second moment of the estimator under this behavior policy exceeds the \
                 range of f64 ({second_moment}): the policy gives some actions of πe vanishing \
                 probability"
            )));
        }
        // E[OPE²] ≥ ρ² for an unbiased estimator; rounding can put the difference a few ulp
        // below 0 when the variance is 0.
        Ok(ExactMse {
            value: self.value,
            second_moment,
            mse_per_trajectory: (second_moment - self.value * self.value).max(0.0),
        })
    }

    /// The moments at every time step, flattened as [t][s] for t = 0..=L, under the behavior
    /// whose step-t table is `layers[min(t, n_layers − 1)]`.
    fn forward(&self, layers: &[f64], n_layers: usize) -> Result<Vec<[f64; 3]>> {
        let (n_states, n_actions, horizon) = (
            self.mdp.n_states(),
            self.mdp.n_actions(),
            self.mdp.horizon(),
        );
        let size = n_states * n_actions;
        for table in layers.chunks_exact(size).take(horizon.max(1)) {
            for s in 0..n_states {
                for a in 0..n_actions {
                    let (e, b) = (self.evaluation[s * n_actions + a], table[s * n_actions + a]);
                    if e > 0.0 && b <= 0.0 && !self.mdp.is_terminal(s) {
                        return Err(Error::InfiniteSecondMoment {
                            state: s,
                            action: a,
                            evaluation_probability: e,
                        });
                    }
                }
            }
        }
        let mut moments = vec![[0.0; 3]; (horizon + 1) * n_states];
        for (s, &p) in self.mdp.start_distribution().iter().enumerate() {
            let q0 = self.initial_estimate[s];
            moments[s] = match self.kind {
                Kind::ImportanceSampling => [p, 0.0, 0.0],
                Kind::PerDecision => [p, p * q0, p * q0 * q0],
            };
        }
        for t in 0..horizon {
            let (current, next) = moments.split_at_mut((t + 1) * n_states);
            let current = &current[t * n_states..];
            let next = &mut next[..n_states];
            let terms = &self.terms[t];
            let layer = t.min(n_layers - 1);
            let behavior = &layers[layer * size..(layer + 1) * size];
            let mut k = 0;
            for s in 0..n_states {
                let m = current[s];
                if self.mdp.is_terminal(s) {
                    for i in 0..3 {
                        next[s][i] += m[i];
                    }
                    continue;
                }
                for a in 0..n_actions {
                    let (e, b) = (
                        self.evaluation[s * n_actions + a],
                        behavior[s * n_actions + a],
                    );
                    let u = if e > 0.0 { e * e / b } else { 0.0 };
                    for outcome in self.mdp.outcomes(s, a) {
                        let (p, [x, x2]) = (outcome.probability, terms[k]);
                        k += 1;
                        let n = &mut next[outcome.next_state];
                        match self.kind {
                            Kind::ImportanceSampling => {
                                let f = u * p;
                                n[0] += f * m[0];
                                n[1] += f * (m[1] + x * m[0]);
                                n[2] += f * (m[2] + 2.0 * x * m[1] + x2 * m[0]);
                            }
                            Kind::PerDecision => {
                                n[0] += p * u * m[0];
                                n[1] += p * (e * m[1] + x * u * m[0]);
                                n[2] += p * (b * m[2] + 2.0 * x * e * m[1] + x2 * u * m[0]);
                            }
                        }
                    }
                }
            }
        }
        Ok(moments)
    }

    /// ∂E\[OPE²\]/∂πb(a|s) for every (s, a), by the adjoint of the forward recursion.
    fn backward(&self, behavior: &[f64], moments: &[[f64; 3]]) -> Vec<f64> {
        let (n_states, n_actions, horizon) = (
            self.mdp.n_states(),
            self.mdp.n_actions(),
            self.mdp.horizon(),
        );
        let mut d_behavior = vec![0.0; n_states * n_actions];
        // λ_L = ∂F/∂m_L = (0, 0, 1) at every state.
        let mut adjoint_next = vec![[0.0, 0.0, 1.0]; n_states];
        let mut adjoint = vec![[0.0; 3]; n_states];
        for t in (0..horizon).rev() {
            let current = &moments[t * n_states..(t + 1) * n_states];
            let terms = &self.terms[t];
            let mut k = 0;
            for s in 0..n_states {
                if self.mdp.is_terminal(s) {
                    adjoint[s] = adjoint_next[s];
                    continue;
                }
                let m = current[s];
                let mut lambda = [0.0; 3];
                for a in 0..n_actions {
                    let index = s * n_actions + a;
                    let (e, b) = (self.evaluation[index], behavior[index]);
                    let u = if e > 0.0 { e * e / b } else { 0.0 };
                    let mut d_b = 0.0;
                    for outcome in self.mdp.outcomes(s, a) {
                        let (p, [x, x2]) = (outcome.probability, terms[k]);
                        k += 1;
                        let l = adjoint_next[outcome.next_state];
                        match self.kind {
                            Kind::ImportanceSampling => {
                                let f = u * p;
                                lambda[0] += f * (l[0] + x * l[1] + x2 * l[2]);
                                lambda[1] += f * (l[1] + 2.0 * x * l[2]);
                                lambda[2] += f * l[2];
                                // Every term is proportional to u = e²/b: ∂/∂b = −term/b.
                                if e > 0.0 {
                                    let contribution = f
                                        * (l[0] * m[0]
                                            + l[1] * (m[1] + x * m[0])
                                            + l[2] * (m[2] + 2.0 * x * m[1] + x2 * m[0]));
                                    d_b -= contribution / b;
                                }
                            }
                            Kind::PerDecision => {
                                lambda[0] += p * u * (l[0] + x * l[1] + x2 * l[2]);
                                lambda[1] += p * e * (l[1] + 2.0 * x * l[2]);
                                lambda[2] += p * b * l[2];
                                d_b += p * l[2] * m[2];
                                if e > 0.0 {
                                    let with_u =
                                        p * u * (l[0] * m[0] + l[1] * x * m[0] + l[2] * x2 * m[0]);
                                    d_b -= with_u / b;
                                }
                            }
                        }
                    }
                    d_behavior[index] += d_b;
                }
                adjoint[s] = lambda;
            }
            std::mem::swap(&mut adjoint, &mut adjoint_next);
        }
        d_behavior
    }
}

/// The model DR reads (`None` for IS and PDIS), checked against the MDP.
pub(crate) fn checked_model<'m>(
    mdp: &TabularMdp,
    estimator: Estimator,
    model: Option<&'m FiniteHorizonValues>,
) -> Result<Option<&'m FiniteHorizonValues>> {
    match (estimator, model) {
        (Estimator::Dr, None) => Err(Error::InvalidConfig {
            name: "model",
            reason: "DR needs a model (v̂, q̂)".into(),
        }),
        (Estimator::Dr, Some(model)) => {
            if model.n_states() != mdp.n_states()
                || model.n_actions() != mdp.n_actions()
                || model.horizon() < mdp.horizon()
            {
                return Err(Error::InvalidConfig {
                    name: "model",
                    reason: format!(
                        "a model of {} states, {} actions and horizon {} does not fit an MDP \
                         of {} states, {} actions and horizon {}",
                        model.n_states(),
                        model.n_actions(),
                        model.horizon(),
                        mdp.n_states(),
                        mdp.n_actions(),
                        mdp.horizon()
                    ),
                });
            }
            Ok(Some(model))
        }
        _ => Ok(None),
    }
}

/// (x̄, x̄₂), the mean and second moment of x_t for each (t, s, a, outcome), where x_t is
/// γ^t (R − q̂_t(s,a) + γ v̂_{t+1}(s')) with `model` and γ^t R without, flattened as
/// [t][s·A + a][outcome index]. A random reward adds γ^{2t} Var(R) to the second moment.
fn per_step_terms(mdp: &TabularMdp, model: Option<&FiniteHorizonValues>) -> Vec<Vec<[f64; 2]>> {
    let (horizon, n_actions) = (mdp.horizon(), mdp.n_actions());
    let gamma = mdp.discount();
    let mut terms = Vec::with_capacity(horizon);
    let mut discount = 1.0;
    for t in 0..horizon {
        let mut row = Vec::new();
        for s in 0..mdp.n_states() {
            for a in 0..n_actions {
                let q_hat = model.map_or(0.0, |m| m.action_values(horizon - t)[s * n_actions + a]);
                for outcome in mdp.outcomes(s, a) {
                    let next = outcome.next_state;
                    // v̂ after the last step of an episode is 0, whatever the model says.
                    let v_next = match model {
                        Some(m) if t + 1 < horizon && !mdp.is_terminal(next) => {
                            m.state_values(horizon - t - 1)[next]
                        }
                        _ => 0.0,
                    };
                    let mean = discount * td_error(outcome.reward, q_hat, gamma * v_next);
                    let second = mean * mean + discount * discount * outcome.reward_variance;
                    row.push([mean, second]);
                }
            }
        }
        terms.push(row);
        discount *= gamma;
    }
    terms
}

/// δ = R − q̂ + γv̂', snapped to exactly 0 when it is within rounding of 0. With an exact model
/// of deterministic dynamics δ is 0 in exact arithmetic, but its floating-point value is a few
/// ulp; the recursion multiplies it by E[W²], which can exceed 1e39 for a distant behavior
/// policy, and would report a large MSE for an estimator whose MSE is 0.
fn td_error(reward: f64, q_hat: f64, next_value: f64) -> f64 {
    let delta = reward - q_hat + next_value;
    let scale = reward.abs() + q_hat.abs() + next_value.abs();
    if delta.abs() <= 8.0 * f64::EPSILON * scale {
        0.0
    } else {
        delta
    }
}

/// π(a|s) = softmax(θ_s/τ)_a as a row-major table, computed stably (the largest logit of each
/// row subtracted), with the pure-Rust `libm` exp so that the bits are the same on every CPU.
pub fn softmax_table(logits: &[f64], n_actions: usize, temperature: f64) -> Result<Vec<f64>> {
    if !(temperature.is_finite() && temperature > 0.0) {
        return Err(Error::InvalidConfig {
            name: "temperature",
            reason: format!("must be finite and positive, got {temperature}"),
        });
    }
    if n_actions == 0 || logits.len() % n_actions != 0 || logits.iter().any(|t| !t.is_finite()) {
        return Err(Error::InvalidConfig {
            name: "logits",
            reason: format!(
                "need finite logits, {n_actions} per state; got {} values",
                logits.len()
            ),
        });
    }
    let mut table = Vec::with_capacity(logits.len());
    for row in logits.chunks_exact(n_actions) {
        let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let start = table.len();
        table.extend(row.iter().map(|t| libm::exp((t - max) / temperature)));
        let total: f64 = table[start..].iter().sum();
        table[start..].iter_mut().for_each(|p| *p /= total);
    }
    Ok(table)
}

/// Settings of [`ExactOracle::best_behavior`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DescentConfig {
    /// The most L-BFGS iterations.
    pub max_iterations: usize,
    /// Stop when the MSE fell by less than this fraction over the last 10 accepted steps.
    pub relative_tolerance: f64,
    /// The number of curvature pairs L-BFGS remembers.
    pub memory: usize,
    /// The end point counts as stationary (converged) when ‖∇θ E\[OPE²\]‖₂ is at most this
    /// fraction of E\[OPE²\]: a unit step in the logits could then lower E\[OPE²\] by at most
    /// that fraction, to first order.
    pub gradient_tolerance: f64,
}

impl Default for DescentConfig {
    fn default() -> Self {
        Self {
            max_iterations: 500,
            relative_tolerance: 1e-7,
            memory: 10,
            gradient_tolerance: 1e-3,
        }
    }
}

/// Why [`ExactOracle::best_behavior`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DescentStop {
    /// The MSE fell by less than the relative tolerance over the last 10 accepted steps.
    Tolerance,
    /// The line search found no step whose decrease of E\[OPE²\] stands above rounding.
    NoDecrease,
    /// The gradient is exactly zero.
    ZeroGradient,
    /// The iteration limit.
    IterationLimit,
}

/// The result of [`ExactOracle::best_behavior`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestBehavior {
    /// The logits θ of the best softmax behavior policy found (row-major S×A).
    pub logits: Vec<f64>,
    /// Its exact MSE.
    pub mse: ExactMse,
    /// The exact MSE at the starting logits.
    pub initial: ExactMse,
    /// The MSE after each accepted step, starting with the initial one; never increasing.
    pub history: Vec<f64>,
    /// Whether the end point is stationary: ‖∇θ E\[OPE²\]‖₂ ≤
    /// [`DescentConfig::gradient_tolerance`] · E\[OPE²\] there. A descent that stalls far from
    /// a stationary point (rounding swallows its steps) says `false`, whatever stopped it.
    pub converged: bool,
    /// ‖∇θ E\[OPE²\]‖₂ at the end point.
    pub gradient_norm: f64,
    /// Why the descent stopped.
    pub stop: DescentStop,
}

/// How large a decrease of E\[OPE²\] must be to count, in units of f64::EPSILON · E\[OPE²\]: a
/// few ulps, so that a step too small to change E\[OPE²\] (or θ at all) is never accepted.
/// (64 would also refuse some genuine last steps of the descents from θe on the gridworlds.)
const ROUNDING_ULPS: f64 = 4.0;

/// The Armijo constant: a step must achieve this fraction of the decrease its slope predicts.
const ARMIJO: f64 = 1e-4;

/// L-BFGS's memory of (s, y) pairs.
type CurvaturePairs = std::collections::VecDeque<(Vec<f64>, Vec<f64>)>;

impl ExactOracle<'_> {
    /// Minimises the exact MSE over softmax behavior policies from `start_logits` (usually θe)
    /// by L-BFGS with a backtracking (Armijo) line search, so every accepted step lowers the
    /// MSE by more than rounding. Stops when the MSE fell by less than `relative_tolerance`
    /// over the last 10 accepted steps, when the line search finds no such decrease, or after
    /// `max_iterations`; [`BestBehavior::converged`] then says whether the end point is
    /// stationary.
    ///
    /// # Errors
    /// As [`ExactOracle::mse_and_gradient`] at the start.
    pub fn best_behavior(
        &self,
        start_logits: &[f64],
        temperature: f64,
        config: DescentConfig,
    ) -> Result<BestBehavior> {
        let evaluate = |theta: &[f64]| self.mse_and_gradient(theta, temperature);
        let (initial, mut gradient) = evaluate(start_logits)?;
        let mut theta = start_logits.to_vec();
        let mut current = initial;
        let mut history = vec![initial.mse_per_trajectory];
        let mut pairs = CurvaturePairs::new();
        let mut stop = DescentStop::IterationLimit;
        for _ in 0..config.max_iterations {
            let (direction, slope) = descent_direction(&gradient, &mut pairs);
            if slope == 0.0 {
                stop = DescentStop::ZeroGradient;
                break;
            }
            let mut found = line_search(&evaluate, &theta, current, &direction, slope, &pairs);
            if found.is_none() && !pairs.is_empty() {
                // The curvature pairs may mislead far from the optimum: try steepest descent.
                pairs.clear();
                let (direction, slope) = descent_direction(&gradient, &mut pairs);
                found = line_search(&evaluate, &theta, current, &direction, slope, &pairs);
            }
            let Some((candidate, mse, g)) = found else {
                stop = DescentStop::NoDecrease;
                break;
            };
            remember_curvature(&mut pairs, &candidate, &theta, &g, &gradient, config.memory);
            theta = candidate;
            gradient = g;
            current = mse;
            history.push(mse.mse_per_trajectory);
            if stalled(&history, config.relative_tolerance) {
                stop = DescentStop::Tolerance;
                break;
            }
        }
        let gradient_norm = gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
        Ok(BestBehavior {
            logits: theta,
            mse: current,
            initial,
            history,
            converged: gradient_norm <= config.gradient_tolerance * current.second_moment.abs(),
            gradient_norm,
            stop,
        })
    }

    /// The smallest per-trajectory MSE of IS under *any* behavior distribution over
    /// trajectories, Markov or not: (E_{πe}|g(H)|)² − ρ², reached by p*(h) ∝ p_e(h)|g(h)|.
    /// Zero when every return has one sign. Computed exactly from the return distribution when
    /// every reward is an integer and γ = 1; `None` otherwise.
    pub fn importance_sampling_floor(&self) -> Option<f64> {
        let distribution = return_distribution(self.mdp, &self.evaluation)?;
        let mean_abs: f64 = distribution.iter().map(|(g, p)| g.abs() * p).sum();
        Some((mean_abs * mean_abs - self.value * self.value).max(0.0))
    }
}

/// The L-BFGS direction and its slope dᵀg, or the steepest descent direction (forgetting the
/// curvature pairs) when the L-BFGS direction does not descend.
fn descent_direction(gradient: &[f64], pairs: &mut CurvaturePairs) -> (Vec<f64>, f64) {
    let direction = lbfgs_direction(gradient, pairs);
    let slope: f64 = direction.iter().zip(gradient).map(|(d, g)| d * g).sum();
    if slope < 0.0 {
        return (direction, slope);
    }
    pairs.clear();
    let steepest = gradient.iter().map(|g| -g).collect();
    (steepest, -gradient.iter().map(|g| g * g).sum::<f64>())
}

/// Backtracks from a unit step (at most 1 in any logit on the first iteration, which has no
/// curvature yet) until E\[OPE²\] falls by the Armijo fraction of the predicted decrease and by
/// more than its rounding; `None` when the predicted decrease itself falls below rounding first.
fn line_search(
    evaluate: &impl Fn(&[f64]) -> Result<(ExactMse, Vec<f64>)>,
    theta: &[f64],
    current: ExactMse,
    direction: &[f64],
    slope: f64,
    pairs: &CurvaturePairs,
) -> Option<(Vec<f64>, ExactMse, Vec<f64>)> {
    let rounding = ROUNDING_ULPS * f64::EPSILON * current.second_moment.abs();
    let mut step = if pairs.is_empty() {
        1.0 / direction.iter().fold(0.0f64, |m, d| m.max(d.abs()))
    } else {
        1.0
    };
    for _ in 0..60 {
        let predicted = -step * slope;
        if predicted <= rounding {
            return None;
        }
        let candidate: Vec<f64> = theta
            .iter()
            .zip(direction)
            .map(|(t, d)| t + step * d)
            .collect();
        if let Ok((mse, g)) = evaluate(&candidate) {
            let armijo = mse.second_moment <= current.second_moment + ARMIJO * step * slope;
            if armijo && current.second_moment - mse.second_moment > rounding {
                return Some((candidate, mse, g));
            }
        }
        step *= 0.5;
    }
    None
}

/// Stores the step s = θ' − θ and the gradient change y when sᵀy > 0 (so the L-BFGS matrix
/// stays positive definite), keeping the last `memory`.
fn remember_curvature(
    pairs: &mut CurvaturePairs,
    candidate: &[f64],
    theta: &[f64],
    new_gradient: &[f64],
    gradient: &[f64],
    memory: usize,
) {
    let s: Vec<f64> = candidate.iter().zip(theta).map(|(a, b)| a - b).collect();
    let y: Vec<f64> = new_gradient
        .iter()
        .zip(gradient)
        .map(|(a, b)| a - b)
        .collect();
    if s.iter().zip(&y).map(|(a, b)| a * b).sum::<f64>() > 1e-300 {
        pairs.push_back((s, y));
        if pairs.len() > memory {
            pairs.pop_front();
        }
    }
}

/// Whether the MSE fell by less than `relative_tolerance` over the last 10 accepted steps.
fn stalled(history: &[f64], relative_tolerance: f64) -> bool {
    let [.., before, _, _, _, _, _, _, _, _, _, now] = history else {
        return false;
    };
    (before - now) <= relative_tolerance * before.abs()
}

/// L-BFGS two-loop recursion: −H g from the stored (s, y) pairs.
fn lbfgs_direction(gradient: &[f64], pairs: &CurvaturePairs) -> Vec<f64> {
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let mut q = gradient.to_vec();
    let mut alphas = Vec::with_capacity(pairs.len());
    for (s, y) in pairs.iter().rev() {
        let rho = 1.0 / dot(y, s);
        let alpha = rho * dot(s, &q);
        q.iter_mut().zip(y).for_each(|(q, y)| *q -= alpha * y);
        alphas.push((rho, alpha));
    }
    if let Some((s, y)) = pairs.back() {
        let scale = dot(s, y) / dot(y, y);
        q.iter_mut().for_each(|q| *q *= scale);
    }
    for ((s, y), (rho, alpha)) in pairs.iter().zip(alphas.into_iter().rev()) {
        let beta = rho * dot(y, &q);
        q.iter_mut()
            .zip(s)
            .for_each(|(q, s)| *q += (alpha - beta) * s);
    }
    q.iter_mut().for_each(|q| *q = -*q);
    q
}

/// The exact distribution of the return g(H) under the policy `table`, as (return,
/// probability) pairs in increasing order of return, when every reward is a fixed integer and
/// γ = 1 (so returns live on a grid of width 2·L·max|R| + 1); `None` otherwise.
pub fn return_distribution(mdp: &TabularMdp, table: &[f64]) -> Option<Vec<(f64, f64)>> {
    let (n_states, n_actions, horizon) = (mdp.n_states(), mdp.n_actions(), mdp.horizon());
    if mdp.discount() != 1.0 {
        return None;
    }
    let mut max_reward = 0i64;
    for s in 0..n_states {
        for a in 0..n_actions {
            for outcome in mdp.outcomes(s, a) {
                let r = outcome.reward;
                if r.fract() != 0.0 || r.abs() > 1e6 || outcome.reward_variance != 0.0 {
                    return None;
                }
                max_reward = max_reward.max(r.abs() as i64);
            }
        }
    }
    let reach = max_reward * horizon as i64;
    let width = (2 * reach + 1) as usize;
    let offset = reach;
    let mut current = vec![0.0; n_states * width];
    let mut next = vec![0.0; n_states * width];
    for (s, &p) in mdp.start_distribution().iter().enumerate() {
        current[s * width + offset as usize] = p;
    }
    for t in 0..horizon {
        next.iter_mut().for_each(|x| *x = 0.0);
        // Partial returns after t steps lie in [−t·R, t·R].
        let lo = (offset - t as i64 * max_reward) as usize;
        let hi = (offset + t as i64 * max_reward) as usize;
        for s in 0..n_states {
            let row = &current[s * width..(s + 1) * width];
            if mdp.is_terminal(s) {
                for g in lo..=hi {
                    next[s * width + g] += row[g];
                }
                continue;
            }
            for a in 0..n_actions {
                let pa = table[s * n_actions + a];
                if pa == 0.0 {
                    continue;
                }
                for outcome in mdp.outcomes(s, a) {
                    let f = pa * outcome.probability;
                    let shift = outcome.reward as i64;
                    let base = outcome.next_state * width;
                    for g in lo..=hi {
                        let mass = row[g];
                        if mass != 0.0 {
                            next[base + (g as i64 + shift) as usize] += f * mass;
                        }
                    }
                }
            }
        }
        std::mem::swap(&mut current, &mut next);
    }
    let mut distribution = vec![0.0; width];
    for s in 0..n_states {
        for g in 0..width {
            distribution[g] += current[s * width + g];
        }
    }
    Some(
        distribution
            .into_iter()
            .enumerate()
            .filter(|&(_, p)| p > 0.0)
            .map(|(g, p)| ((g as i64 - offset) as f64, p))
            .collect(),
    )
}
