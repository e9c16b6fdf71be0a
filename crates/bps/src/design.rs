//! The variance-optimal behavior policy of a tabular problem in closed form, by one backward
//! pass of dynamic programming (SPEC §3.13), after Liu & Zhang (ICML 2024) and Liu, Chen & Zhang
//! (ICLR 2025).
//!
//! ## The recursion
//! For PDIS and DR with a fixed model (v̂_t, q̂_t; PDIS is DR with v̂ = q̂ = 0) and a behavior
//! μ_t that may depend on the time step, the estimate from step t on is
//!
//! D_t = v̂_t(S_t) + ρ_t (R_t + γ D_{t+1} − q̂_t(S_t, A_t)),  ρ_t = π(A_t|S_t)/μ_t(A_t|S_t),
//!
//! with D_L = 0, and D_t = 0 once the episode has entered a terminal state; DR(H) = D_0. Given
//! S_t = s, let m_t(s) = E[D_t | s] and V_t(s) = Var(D_t | s). With, for each action,
//!
//! c_t(s,a) = Σ_{s'} P(s'|s,a) (r̄ + γ m_{t+1}(s')) − q̂_t(s,a)  (the mean of the correction),
//! U_t(s,a) = Σ_{s'} P(s'|s,a) [(r̄ + γ m_{t+1}(s') − q̂_t(s,a))² + Var(R) + γ² V_{t+1}(s')]
//!            (its second moment; r̄ and Var(R) are the outcome's reward mean and variance),
//!
//! the estimate at s has m_t(s) = v̂_t(s) + Σ_a π c_t(s,a) and
//!
//! V_t(s) = Σ_a π(a|s)² U_t(s,a) / μ_t(a|s) − (Σ_a π(a|s) c_t(s,a))².
//!
//! Only the first term depends on μ_t(·|s), and only through this state and step, so the
//! variance is minimised step by step from the end: over distributions μ_t(·|s) the minimum of
//! Σ_a π² U/μ is (Σ_a π √U)², reached at **μ*_t(a|s) ∝ π(a|s) √U_t(s,a)**. This is the optimum
//! over *all* time-dependent Markov behaviors for the MDP given, not only over softmax tables.
//! E\[D_0²\] = Σ_s start(s) (V_0(s) + m_0(s)²), and the per-trajectory MSE is E\[D_0²\] − ρ².
//!
//! ## Hazards, and what is done about them
//! - **U = 0 up to rounding.** On deterministic dynamics with an exact model every correction is
//!   0 and U is rounding noise; √U would then set μ* from noise, with huge ratios multiplying
//!   near-zero corrections that any model error turns into huge errors. A U at most
//!   [`DesignConfig::zero_tolerance`] times the size of its terms is taken as 0.
//! - **States where U is 0 for every action** take μ := π there (any behavior is optimal; this
//!   one has ratio 1). Actions with π = 0 get μ = 0: they contribute nothing.
//! - **A floor.** The behavior returned is the mixture μ_t = (1 − ε) μ*_t + ε π with
//!   ε = [`DesignConfig::epsilon`], so every ratio π/μ is at most 1/ε. The backward pass uses
//!   the mixture at every later step when it computes U, so the MSE reported is the exact MSE of
//!   the behavior returned (the pure optimum is ε → 0).

use ope_core::Estimator;
use ope_envs::{FiniteHorizonValues, TabularMdp};
use ope_policies::TimeDependentTable;
use serde::{Deserialize, Serialize};

use crate::exact::{ExactMse, checked_model};
use crate::{Error, Result};

/// The settings of [`optimal_behavior`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DesignConfig {
    /// ε ∈ (0, 1]: the behavior is (1 − ε) μ* + ε π, so no ratio exceeds 1/ε. ε = 1 is π itself.
    pub epsilon: f64,
    /// A U_t(s,a) at most this fraction of the sum of the magnitudes of its terms,
    /// Σ_{s'} P [(|r̄| + γ|m_{t+1}(s')| + |q̂|)² + Var(R) + γ² V_{t+1}(s')], is taken as 0: such a
    /// U is rounding noise (in f64 a sum of these terms is exact to about 1e-16 of their size;
    /// squared errors from 100 steps of rounding stay far below 1e-12).
    pub zero_tolerance: f64,
}

/// **Decision** (SPEC §3.13): ε = 10⁻³ for the exact design, whose ratios are then at most 1000
/// per step and whose MSE is within a fraction of a percent of the unconstrained optimum on the
/// gridworlds; the adaptive methods use their own ε.
pub const DEFAULT_DESIGN_EPSILON: f64 = 1e-3;

impl Default for DesignConfig {
    /// ε = [`DEFAULT_DESIGN_EPSILON`], zero tolerance 10⁻¹².
    fn default() -> Self {
        Self {
            epsilon: DEFAULT_DESIGN_EPSILON,
            zero_tolerance: 1e-12,
        }
    }
}

impl DesignConfig {
    /// Checks the settings.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for an ε outside (0, 1] or a tolerance that is negative or not
    /// finite.
    pub fn validate(&self) -> Result<()> {
        if !(self.epsilon > 0.0 && self.epsilon <= 1.0) {
            return Err(Error::InvalidConfig {
                name: "epsilon",
                reason: format!(
                    "the share of the evaluation policy in the behavior must lie in (0, 1], got {}",
                    self.epsilon
                ),
            });
        }
        if !(self.zero_tolerance.is_finite() && self.zero_tolerance >= 0.0) {
            return Err(Error::InvalidConfig {
                name: "zero_tolerance",
                reason: format!(
                    "must be finite and non-negative, got {}",
                    self.zero_tolerance
                ),
            });
        }
        Ok(())
    }
}

/// The variance-optimal time-dependent behavior policy and its exact MSE.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimalBehavior {
    /// μ_t(a|s) for t = 0..L−1: L row-major S×A tables, step-major ((t·S + s)·A + a).
    pub behavior: Vec<f64>,
    /// L, the number of step tables.
    pub n_steps: usize,
    /// S.
    pub n_states: usize,
    /// A.
    pub n_actions: usize,
    /// The estimator it is optimal for (PDIS or DR).
    pub estimator: Estimator,
    /// The settings it was computed with.
    pub config: DesignConfig,
    /// Its exact MSE, from the backward pass.
    pub mse: ExactMse,
    /// The exact MSE of the estimator on-policy (μ = π), from the same pass, for comparison.
    pub on_policy: ExactMse,
}

impl OptimalBehavior {
    /// μ_t(·|s) as a row of A probabilities.
    ///
    /// # Panics
    /// If `step >= n_steps` or `state >= n_states`.
    pub fn probabilities(&self, step: usize, state: usize) -> &[f64] {
        assert!(step < self.n_steps && state < self.n_states);
        let start = (step * self.n_states + state) * self.n_actions;
        &self.behavior[start..start + self.n_actions]
    }

    /// The behavior as a policy to run ([`TimeDependentTable`], in a
    /// [`ope_core::TimeIndexed`] environment).
    ///
    /// # Errors
    /// Never for a behavior computed by [`optimal_behavior`]; the table's validation otherwise.
    pub fn to_table(&self) -> Result<TimeDependentTable> {
        TimeDependentTable::from_probabilities(
            self.n_steps,
            self.n_states,
            self.n_actions,
            &self.behavior,
        )
        .map_err(|e| Error::InvalidConfig {
            name: "behavior",
            reason: e.to_string(),
        })
    }
}

/// The behavior policy that minimises the per-trajectory MSE of `estimator` (PDIS, or DR with
/// the fixed `model`) for evaluation policy `evaluation` (a row-major S×A probability table) in
/// `mdp`, by the backward pass of the module documentation, with the floor and tolerance of
/// `config`. The MSE returned is computed by the same pass; [`crate::exact::ExactOracle`]'s
/// forward recursion gives the same number.
///
/// ```
/// use bps::design::{DesignConfig, optimal_behavior};
/// use bps::exact::ExactOracle;
/// use ope_core::Estimator;
/// use ope_envs::Gridworld;
///
/// let grid = Gridworld::deterministic();
/// let uniform = vec![0.25; 16 * 4];
/// let design = optimal_behavior(grid.mdp(), &uniform, Estimator::Pdis, None, DesignConfig::default())?;
/// // Far below on-policy PDIS, which is Monte Carlo.
/// assert!(design.mse.mse_per_trajectory < 0.5 * design.on_policy.mse_per_trajectory);
/// // The forward recursion of the exact oracle agrees.
/// let oracle = ExactOracle::new(grid.mdp(), &uniform, Estimator::Pdis, None)?;
/// let forward = oracle.mse_time_dependent(&design.behavior)?;
/// let scale = design.mse.second_moment;
/// assert!((forward.second_moment - scale).abs() < 1e-9 * scale);
/// # Ok::<(), bps::Error>(())
/// ```
///
/// # Errors
/// [`Error::InvalidConfig`] for an estimator other than PDIS and DR, DR without a model or with
/// a model of another shape, bad settings; the MDP's error for an evaluation table that is not
/// a probability table of its shape; [`Error::NumericalOverflow`] if a moment leaves f64.
pub fn optimal_behavior(
    mdp: &TabularMdp,
    evaluation: &[f64],
    estimator: Estimator,
    model: Option<&FiniteHorizonValues>,
    config: DesignConfig,
) -> Result<OptimalBehavior> {
    design(mdp, evaluation, estimator, model, config, None, true)
}

/// What a design from a learned model assumes about the state–action pairs it has little or no
/// data for (SPEC §3.13): their U is unknown, and the assumption decides how often they are
/// tried. Ū_t below is the largest U of any visited pair at step t.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum UnseenActions {
    /// As the fitted model says (the maximum-likelihood model sends unvisited pairs to a zero
    /// sink, so only the floor ε π tries them).
    Model,
    /// √U of an unvisited action is `scale` times the largest √U of the visited actions of its
    /// state and step, or √Ū_t when no action of the state was visited.
    StateMax {
        /// The multiplier, > 0.
        scale: f64,
    },
    /// The posterior-mean U of a Dirichlet prior on each pair's next state: the MDP given is the
    /// posterior mean (the maximum-likelihood model with `UnvisitedPairs::UniformPrior` of the
    /// same weight α), and E_post[U_t(s,a)] = U_t(s,a) + γ² Σ_{s'} p̄(s'|s,a) Y_{t+1}(s'), with
    /// Y the posterior variance of the values, Y_t(s) = Σ_a π(a|s)² Z_t(s,a),
    /// Z_t(s,a) = [Σ p̄ f² − (Σ p̄ f)²]/(N+1) + γ² Σ (p̄² + p̄(1−p̄)/(N+1)) Y_{t+1},
    /// f = r̄ + γ m_{t+1}, N = n(s,a) + α. μ ∝ π √E_post\[U\] minimises the posterior expected
    /// variance, which is linear in U.
    Posterior {
        /// α > 0, the prior's total pseudo-count per pair.
        pseudo_count: f64,
    },
}

/// Visit counts of a learned model's pairs and the assumption made about rarely visited ones,
/// for [`optimal_behavior_with`].
#[derive(Debug, Clone, Copy)]
pub struct Unseen<'a> {
    /// n(s, a) at s·A + a for the first `visits.len() / A` states (states of the MDP beyond
    /// them, such as a model's sink, are left as the model says).
    pub visits: &'a [u64],
    /// What is assumed about rarely visited pairs.
    pub prior: UnseenActions,
}

/// [`optimal_behavior`] for an MDP learned from data, where some state–action pairs have no
/// data and `unseen` says what U to assume for them. The MSE returned is the exact MSE of the
/// behavior in `mdp` under that assumption.
///
/// # Errors
/// As [`optimal_behavior`]; an `unseen` mask of the wrong length or a non-positive scale.
pub fn optimal_behavior_with(
    mdp: &TabularMdp,
    evaluation: &[f64],
    estimator: Estimator,
    model: Option<&FiniteHorizonValues>,
    config: DesignConfig,
    unseen: Unseen<'_>,
) -> Result<OptimalBehavior> {
    if unseen.visits.len() > mdp.n_states() * mdp.n_actions()
        || unseen.visits.len() % mdp.n_actions() != 0
    {
        return Err(Error::InvalidConfig {
            name: "unseen",
            reason: format!(
                "{} visit counts do not cover pairs of {} states × {} actions",
                unseen.visits.len(),
                mdp.n_states(),
                mdp.n_actions()
            ),
        });
    }
    let (name, value) = match unseen.prior {
        UnseenActions::Model => ("", 1.0),
        UnseenActions::StateMax { scale } => ("scale", scale),
        UnseenActions::Posterior { pseudo_count } => ("pseudo_count", pseudo_count),
    };
    if !(value.is_finite() && value > 0.0) {
        return Err(Error::InvalidConfig {
            name: "unseen",
            reason: format!("the prior's {name} must be finite and positive, got {value}"),
        });
    }
    design(
        mdp,
        evaluation,
        estimator,
        model,
        config,
        Some(unseen),
        true,
    )
}

/// [`optimal_behavior_with`] without the on-policy pass (its `on_policy` is NaN): what the
/// adaptive methods need after every batch.
pub(crate) fn behavior_only(
    mdp: &TabularMdp,
    evaluation: &[f64],
    estimator: Estimator,
    model: Option<&FiniteHorizonValues>,
    config: DesignConfig,
    unseen: Unseen<'_>,
) -> Result<OptimalBehavior> {
    design(
        mdp,
        evaluation,
        estimator,
        model,
        config,
        Some(unseen),
        false,
    )
}

/// v̂, q̂ of the evaluation policy in the posterior-mean MDP of [`UnseenActions::Posterior`]
/// with weight `pseudo_count`: each pair of `mdp` (a maximum-likelihood fit) visited n times
/// keeps its outcomes with weight n/(n + α) and moves to a uniformly random state among the
/// first `visits.len() / A` with reward 0 otherwise. These are the values the design of that
/// prior assumes, so DR with them satisfies v̂ = Σ_a π q̂.
///
/// # Errors
/// As [`optimal_behavior_with`].
pub fn posterior_values(
    mdp: &TabularMdp,
    evaluation: &[f64],
    visits: &[u64],
    pseudo_count: f64,
) -> Result<FiniteHorizonValues> {
    let unseen = Unseen {
        visits,
        prior: UnseenActions::Posterior { pseudo_count },
    };
    mdp.evaluate_table(evaluation)?;
    let (n_states, n_actions, horizon) = (mdp.n_states(), mdp.n_actions(), mdp.horizon());
    let pass = BackwardPass {
        mdp,
        evaluation,
        model: None,
        config: DesignConfig::default(),
        unseen: Some(unseen),
        record: Some(std::cell::RefCell::new(vec![
            0.0;
            horizon * n_states * n_actions
        ])),
    };
    pass.run(false)?;
    let q_by_step = pass.record.map(|r| r.into_inner()).unwrap_or_default();
    let width = n_states * n_actions;
    let mut action_values = vec![0.0; (horizon + 1) * width];
    let mut state_values = vec![0.0; (horizon + 1) * n_states];
    for k in 1..=horizon {
        let t = horizon - k;
        let q = &q_by_step[t * width..(t + 1) * width];
        action_values[k * width..(k + 1) * width].copy_from_slice(q);
        for s in 0..n_states {
            if !mdp.is_terminal(s) {
                state_values[k * n_states + s] = (0..n_actions)
                    .map(|a| evaluation[s * n_actions + a] * q[s * n_actions + a])
                    .sum();
            }
        }
    }
    let start: f64 = mdp
        .start_distribution()
        .iter()
        .enumerate()
        .map(|(s, p)| p * state_values[horizon * n_states + s])
        .sum();
    Ok(FiniteHorizonValues::from_tables(
        n_states,
        n_actions,
        horizon,
        state_values,
        action_values,
        start,
    )?)
}

fn design(
    mdp: &TabularMdp,
    evaluation: &[f64],
    estimator: Estimator,
    model: Option<&FiniteHorizonValues>,
    config: DesignConfig,
    unseen: Option<Unseen<'_>>,
    with_on_policy: bool,
) -> Result<OptimalBehavior> {
    config.validate()?;
    if !matches!(estimator, Estimator::Pdis | Estimator::Dr) {
        return Err(Error::InvalidConfig {
            name: "estimator",
            reason: format!(
                "the closed-form design is for pdis and dr, not {} (IS weights whole returns, \
                 which does not decompose step by step)",
                estimator.name()
            ),
        });
    }
    let model = checked_model(mdp, estimator, model)?;
    let truth = mdp.evaluate_table(evaluation)?;
    let pass = BackwardPass {
        mdp,
        evaluation,
        model,
        config,
        unseen,
        record: None,
    };
    let (behavior, mse) = pass.run(true)?;
    let on_policy = if with_on_policy {
        pass.run(false)?.1
    } else {
        f64::NAN
    };
    let finish = |second_moment: f64| ExactMse {
        value: truth.value(),
        second_moment,
        mse_per_trajectory: (second_moment - truth.value() * truth.value()).max(0.0),
    };
    Ok(OptimalBehavior {
        behavior,
        n_steps: mdp.horizon(),
        n_states: mdp.n_states(),
        n_actions: mdp.n_actions(),
        estimator,
        config,
        mse: finish(mse),
        on_policy: finish(on_policy),
    })
}

/// Means over the prior's states of the next step's quantities.
struct UniformMeans {
    value: f64,
    square: f64,
    magnitude: f64,
    variance: f64,
    uncertainty: f64,
}

/// The quantities of one backward pass.
struct BackwardPass<'a> {
    mdp: &'a TabularMdp,
    evaluation: &'a [f64],
    model: Option<&'a FiniteHorizonValues>,
    config: DesignConfig,
    unseen: Option<Unseen<'a>>,
    /// When set, the pass writes c_t(s, a) at (t·S + s)·A + a (for [`posterior_values`]).
    record: Option<std::cell::RefCell<Vec<f64>>>,
}

impl BackwardPass<'_> {
    /// Replaces the U of rarely visited pairs by the prior's, given every U of the step
    /// (`u[s·A + a]`, 0 at terminal states).
    fn apply_prior(&self, u: &mut [f64]) {
        let Some(unseen) = self.unseen else { return };
        let n_actions = self.mdp.n_actions();
        let visits = unseen.visits;
        let step_max = visits
            .iter()
            .zip(u.iter())
            .filter(|(n, _)| **n > 0)
            .map(|(_, u)| *u)
            .fold(0.0, f64::max);
        for (s, row) in u.chunks_exact_mut(n_actions).enumerate() {
            let Some(counts) = visits.get(s * n_actions..(s + 1) * n_actions) else {
                break;
            };
            if self.mdp.is_terminal(s) {
                continue;
            }
            match unseen.prior {
                UnseenActions::Model | UnseenActions::Posterior { .. } => {}
                UnseenActions::StateMax { scale } => {
                    let state_max = (0..n_actions)
                        .filter(|&a| counts[a] > 0)
                        .map(|a| row[a])
                        .reduce(f64::max)
                        .unwrap_or(step_max);
                    for a in (0..n_actions).filter(|&a| counts[a] == 0) {
                        row[a] = scale * scale * state_max;
                    }
                }
            }
        }
    }

    /// v̂_t(s) (0 without a model).
    fn v_hat(&self, t: usize, s: usize) -> f64 {
        self.model
            .map_or(0.0, |m| m.state_values(self.mdp.horizon() - t)[s])
    }

    /// q̂_t(s, a) (0 without a model).
    fn q_hat(&self, t: usize, s: usize, a: usize) -> f64 {
        self.model.map_or(0.0, |m| {
            m.action_values(self.mdp.horizon() - t)[s * self.mdp.n_actions() + a]
        })
    }

    /// Runs the pass: with `optimise`, μ_t is the floored optimum at every step and is returned;
    /// otherwise μ = π (the on-policy estimator) and no behavior is returned. Also returns
    /// E[D_0²].
    fn run(&self, optimise: bool) -> Result<(Vec<f64>, f64)> {
        let mdp = self.mdp;
        let (n_states, n_actions, horizon) = (mdp.n_states(), mdp.n_actions(), mdp.horizon());
        let gamma = mdp.discount();
        let epsilon = self.config.epsilon;
        let mut behavior = if optimise {
            vec![0.0; horizon * n_states * n_actions]
        } else {
            Vec::new()
        };
        // m_{t+1}, V_{t+1}: 0 after the last step and at terminal states.
        let mut mean_next = vec![0.0; n_states];
        let mut variance_next = vec![0.0; n_states];
        let mut mean = vec![0.0; n_states];
        let mut variance = vec![0.0; n_states];
        let mut u = vec![0.0; n_states * n_actions];
        let mut c = vec![0.0; n_states * n_actions];
        // The Dirichlet posterior: (visits, α, the states its pseudo-outcomes spread over).
        let posterior = match self.unseen {
            Some(Unseen {
                visits,
                prior: UnseenActions::Posterior { pseudo_count },
            }) => Some((visits, pseudo_count, visits.len() / n_actions)),
            _ => None,
        };
        // Y_t(s), the posterior variance of the values (Y_L = 0), and the means over the
        // prior's states of m', m'², |m'|, V', Y' at the next step.
        let mut uncertainty_next = vec![0.0; n_states];
        let mut uncertainty = vec![0.0; n_states];
        for t in (0..horizon).rev() {
            let uniform = posterior.map(|(_, _, n_real)| {
                let mean =
                    |f: &dyn Fn(usize) -> f64| (0..n_real).map(f).sum::<f64>() / n_real as f64;
                UniformMeans {
                    value: mean(&|s| mean_next[s]),
                    square: mean(&|s| mean_next[s] * mean_next[s]),
                    magnitude: mean(&|s| mean_next[s].abs()),
                    variance: mean(&|s| variance_next[s]),
                    uncertainty: mean(&|s| uncertainty_next[s]),
                }
            });
            for s in 0..n_states {
                if mdp.is_terminal(s) {
                    continue;
                }
                uncertainty[s] = 0.0;
                for a in 0..n_actions {
                    let pair = s * n_actions + a;
                    let q_hat = self.q_hat(t, s, a);
                    // The weight of the observed outcomes: n/(n + α) under the posterior.
                    let (weight, concentration) = match posterior {
                        Some((visits, alpha, _)) if pair < visits.len() => {
                            let n = visits[pair] as f64;
                            (n / (n + alpha), n + alpha)
                        }
                        _ => (1.0, f64::INFINITY),
                    };
                    let (mut first, mut second, mut size) = (0.0, 0.0, 0.0);
                    // For the posterior: Σ p̄ f² and Σ p̄ Y', f = r + γ m'.
                    let (mut square, mut spread) = (0.0, 0.0);
                    if weight > 0.0 {
                        for outcome in mdp.outcomes(s, a) {
                            let next = outcome.next_state;
                            let (m_next, v_next) = (mean_next[next], variance_next[next]);
                            let correction = outcome.reward + gamma * m_next - q_hat;
                            let p = weight * outcome.probability;
                            let f = outcome.reward + gamma * m_next;
                            first += p * f;
                            second += p
                                * (correction * correction
                                    + outcome.reward_variance
                                    + gamma * gamma * v_next);
                            let magnitude =
                                outcome.reward.abs() + gamma * m_next.abs() + q_hat.abs();
                            size += p
                                * (magnitude * magnitude
                                    + outcome.reward_variance
                                    + gamma * gamma * v_next);
                            square += p * f * f;
                            spread += p * uncertainty_next[next];
                        }
                    }
                    if let Some(means) = &uniform {
                        // The pseudo-outcomes: a uniformly random state, reward 0.
                        let w = 1.0 - weight;
                        first += w * gamma * means.value;
                        let squared = gamma * gamma * means.square;
                        second += w
                            * (squared - 2.0 * gamma * q_hat * means.value
                                + q_hat * q_hat
                                + gamma * gamma * means.variance);
                        size += w
                            * (squared
                                + 2.0 * gamma * q_hat.abs() * means.magnitude
                                + q_hat * q_hat
                                + gamma * gamma * means.variance);
                        square += w * squared;
                        spread += w * means.uncertainty;
                    }
                    c[pair] = first - q_hat;
                    u[pair] = if second <= self.config.zero_tolerance * size {
                        0.0
                    } else {
                        second
                    };
                    if posterior.is_some() {
                        // E_post[U] = U(p̄, m̄) + γ² Σ p̄ Y'; Var_post(q) adds to the state's Y
                        // (its downstream part bounded by Σ p̄ Y').
                        u[pair] += gamma * gamma * spread;
                        let own = if concentration.is_finite() {
                            (square - first * first).max(0.0) / (concentration + 1.0)
                        } else {
                            0.0
                        };
                        let pi_a = self.evaluation[pair];
                        uncertainty[s] += pi_a * pi_a * (own + gamma * gamma * spread);
                    }
                    if let Some(values) = self.record.as_ref() {
                        values.borrow_mut()[t * n_states * n_actions + pair] = c[pair];
                    }
                }
            }
            self.apply_prior(&mut u);
            for s in 0..n_states {
                let pi = &self.evaluation[s * n_actions..(s + 1) * n_actions];
                let row = (t * n_states + s) * n_actions;
                if mdp.is_terminal(s) {
                    (mean[s], variance[s]) = (0.0, 0.0);
                    if optimise {
                        behavior[row..row + n_actions].copy_from_slice(pi);
                    }
                    continue;
                }
                let (u, c) = (
                    &u[s * n_actions..(s + 1) * n_actions],
                    &c[s * n_actions..(s + 1) * n_actions],
                );
                let mu: &[f64] = if optimise {
                    let weights: f64 = pi.iter().zip(u).map(|(p, u)| p * u.sqrt()).sum();
                    let out = &mut behavior[row..row + n_actions];
                    if weights > 0.0 {
                        for a in 0..n_actions {
                            let optimum = pi[a] * u[a].sqrt() / weights;
                            out[a] = (1.0 - epsilon) * optimum + epsilon * pi[a];
                        }
                    } else {
                        out.copy_from_slice(pi);
                    }
                    out
                } else {
                    pi
                };
                let (mut weighted, mut mean_correction) = (0.0, 0.0);
                for a in 0..n_actions {
                    mean_correction += pi[a] * c[a];
                    if pi[a] > 0.0 && u[a] > 0.0 {
                        weighted += pi[a] * pi[a] * u[a] / mu[a];
                    }
                }
                mean[s] = self.v_hat(t, s) + mean_correction;
                variance[s] = (weighted - mean_correction * mean_correction).max(0.0);
            }
            std::mem::swap(&mut mean, &mut mean_next);
            std::mem::swap(&mut variance, &mut variance_next);
            std::mem::swap(&mut uncertainty, &mut uncertainty_next);
        }
        // After the swap, mean_next and variance_next hold m_0 and V_0. A start state that is
        // terminal has the estimate v̂(S_0) (no step is taken), as in the exact oracle.
        let mut second_moment = 0.0;
        for (s, &p) in mdp.start_distribution().iter().enumerate() {
            if p > 0.0 {
                let (m, v) = if mdp.is_terminal(s) {
                    (self.v_hat(0, s), 0.0)
                } else {
                    (mean_next[s], variance_next[s])
                };
                second_moment += p * (v + m * m);
            }
        }
        if !second_moment.is_finite() {
            return Err(Error::NumericalOverflow(format!(
                "the second moment of the estimator under the designed behavior exceeds the \
                 range of f64 ({second_moment})"
            )));
        }
        Ok((behavior, second_moment))
    }
}
