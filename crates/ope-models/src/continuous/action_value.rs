//! The time-indexed action-value model q̂_k(o, a) for a Gaussian evaluation policy, quadratic in
//! the action, with v̂_k(o) = E_{a∼πe(·|o)} q̂_k(o, a) exactly.

use ope_core::{StepValues, Trajectory, ValueModel};
use ope_policies::{ContinuousAction, GaussianMlp};
use serde::{Deserialize, Serialize};

use super::regression::{Regression, RegressionParts, dot};
use super::rows::{self, FeatureRows, ROW_BLOCK, RowSource};
use super::{AdvantageBasis, FitSummary, Standardisation, ValueRegressionConfig};
use crate::{Error, LearnedModel, Result};

/// q̂_k(o, a) = v̂_k(o) + Σ_j h_j(k) Σ_d [He₁(c_d) α_{jd}ᵀ ψ_A(o) + He₂(c_d) β_{jd}ᵀ ψ_A(o)],
/// v̂_k(o) = Σ_j h_j(k) θ_jᵀ ψ(o),
///
/// for an evaluation policy πe(·|o) = N(μ(o), diag σ²) given as a [`GaussianMlp`], where
/// c_d = (a_d − μ_d(o)) / σ_d is the action standardised under πe and He₁(c) = c,
/// He₂(c) = c² − 1 are the first Hermite polynomials. Under a ∼ πe(·|o) every c_d is a standard
/// normal, so E\[He₁\] = E\[He₂\] = 0 and **v̂_k(o) = E_{a∼πe} q̂_k(o, a) exactly** (the identity
/// E\[a\] = μ, E\[a²\] = μ² + σ² in other coordinates): the doubly robust estimator with this model
/// is unbiased for any fitted coefficients. ψ is the observation features of
/// [`ValueRegressionConfig`], ψ_A its first 1 + D entries (1, z) or all of them
/// ([`AdvantageBasis`]), h_j the hats of the steps left. θ, α, β are fitted together by one
/// ridge regression of the returns-to-go on rows (ψ, He₁(c_1)ψ_A, He₂(c_1)ψ_A, …).
///
/// The action terms are what help on-policy: there DR equals the return minus
/// Σ_t γ^t (q̂ − v̂)(S_t, A_t), its fitted dependence on the actions, while the state-only model
/// gives DR = Monte Carlo. Data, refits, serialisation and determinism are as for
/// [`RidgeStateValueModel`](crate::RidgeStateValueModel); rows have
/// q = (1 + D + M) + 2·d·|ψ_A| entries for d action components (207 for cart-pole with the
/// defaults: statistics of 2.15 million numbers, 17 MB), and fitting computes μ(o) for every
/// recorded step in one batched forward pass of the policy.
///
/// ```
/// use ope_core::{Policy, Step, Trajectory, ValueModel, seeding::rng_for};
/// use ope_models::{RidgeActionValueModel, ValueRegressionConfig};
/// use ope_policies::{GaussianMlp, MlpConfig};
///
/// // A 1-D bandit (horizon 1): reward −(a − 0.5)² for a ∼ πe = N(μ(o), σ²).
/// let linear = MlpConfig::new(1, 1).with_hidden_sizes(vec![]);
/// let policy = GaussianMlp::new(linear, &mut rng_for(0, &[]))?;
/// let mut workspace = ope_policies::MlpWorkspace::default();
/// let mut rng = rng_for(1, &[]);
/// let batch: Vec<Trajectory<[f64; 1], [f64; 1]>> = (0..2000)
///     .map(|i| {
///         let o = [i as f64 / 1000.0 - 1.0];
///         let (a, log_prob): ([f64; 1], f64) = policy.sample(&o, &mut rng, &mut workspace);
///         let reward = -(a[0] - 0.5) * (a[0] - 0.5);
///         let step = Step { observation: o, action: a, reward, behavior_log_prob: log_prob };
///         Trajectory { steps: vec![step], final_observation: None, terminated: true }
///     })
///     .collect();
/// let config = ValueRegressionConfig::new(1, 1, 1.0).with_time_knots(1).with_ridge(1e-6);
/// let mut model = RidgeActionValueModel::new(config, policy.clone())?;
/// model.add_batch(&batch)?;
/// model.refit()?;
/// // The reward is exactly quadratic in the action: the fit is (almost) exact...
/// let o = [0.3];
/// let mut mean = [0.0];
/// policy.mean_batch(&[o], &mut mean, &mut workspace);
/// let a = [1.2];
/// let q = model.action_value(&o, &a, 1);
/// assert!((q - -(1.2f64 - 0.5).powi(2)).abs() < 1e-3);
/// // ...and v̂ is its mean under πe: E[−(a − 0.5)²] = −(μ − 0.5)² − σ².
/// let sigma = policy.std()[0];
/// let v = ValueModel::<[f64; 1], [f64; 1]>::state_value(&model, &o, 1);
/// assert!((v - (-(mean[0] - 0.5).powi(2) - sigma * sigma)).abs() < 1e-3);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ActionValueParts", into = "ActionValueParts")]
pub struct RidgeActionValueModel {
    regression: Regression,
    policy: GaussianMlp,
    /// |ψ_A|.
    advantage_width: usize,
    /// A hash of πe's parameters: feature rows (which include the actions standardised under
    /// πe) are reused only by a model with the same features and πe.
    policy_fingerprint: u64,
}

/// (|ψ_A|, row width) for a configuration and an action dimension.
fn widths(config: &ValueRegressionConfig, action_dim: usize) -> (usize, usize) {
    let state = config.n_observation_features();
    let advantage = match config.advantage_basis {
        AdvantageBasis::Affine => 1 + config.observation_dim,
        AdvantageBasis::Full => state,
    };
    (advantage, state + 2 * action_dim * advantage)
}

impl RidgeActionValueModel {
    /// An empty model (v̂ = q̂ = 0 until the first refit) for the evaluation policy `policy`.
    ///
    /// # Errors
    /// As [`ValueRegressionConfig::validate`], and [`Error::InvalidParameter`] (`policy`) if
    /// the policy's observation length is not the configuration's D.
    pub fn new(config: ValueRegressionConfig, policy: GaussianMlp) -> Result<Self> {
        config.validate()?;
        if policy.observation_dim() != config.observation_dim {
            return Err(Error::InvalidParameter {
                name: "policy",
                reason: format!(
                    "the evaluation policy reads observations of {} components but the \
                     configuration has observation_dim {}",
                    policy.observation_dim(),
                    config.observation_dim
                ),
            });
        }
        let (advantage_width, width) = widths(&config, policy.action_dim());
        let words: Vec<u64> = policy.parameters().iter().map(|x| x.to_bits()).collect();
        Ok(Self {
            regression: Regression::new(config, width)?,
            policy_fingerprint: ope_core::seeding::derive_seed(policy.action_dim() as u64, &words),
            policy,
            advantage_width,
        })
    }

    /// The constants.
    pub fn config(&self) -> &ValueRegressionConfig {
        &self.regression.config
    }

    /// πe, whose mean and standard deviation standardise the actions.
    pub fn policy(&self) -> &GaussianMlp {
        &self.policy
    }

    /// The standardisation of the observations, once known.
    pub fn standardisation(&self) -> Option<&Standardisation> {
        self.regression.features.standardisation()
    }

    /// The coefficients of the last refit, m blocks (one per hat) of
    /// (θ_j: 1 + D + M, then per action component d: α_{jd}, β_{jd}: |ψ_A| each); `None`
    /// before the first refit.
    pub fn coefficients(&self) -> Option<&[f64]> {
        self.regression.coefficients.as_deref()
    }

    /// How well the last refit fits its data; `None` before the first refit.
    pub fn summary(&self) -> Option<&FitSummary> {
        self.regression.summary.as_ref()
    }

    /// The number of trajectories recorded.
    pub fn n_trajectories(&self) -> u64 {
        self.regression.n_trajectories
    }

    /// Whether data was recorded since the last refit.
    pub fn needs_refit(&self) -> bool {
        self.regression.needs_refit
    }

    /// Records a batch, without refitting (see
    /// [`RidgeStateValueModel::add_batch`](crate::RidgeStateValueModel::add_batch)).
    ///
    /// # Errors
    /// As the state-value model's, and [`Error::InvalidTrajectory`] for an action without the
    /// policy's number of components or with a non-finite one.
    pub fn add_batch<O, A>(&mut self, trajectories: &[Trajectory<O, A>]) -> Result<()>
    where
        O: AsRef<[f64]>,
        A: ContinuousAction,
    {
        self.add_evaluated_batch(trajectories, &[])
    }

    /// [`add_batch`](Self::add_batch), reusing the feature rows and standardised actions that
    /// [`ValueModel::step_values`] of this model kept in `evaluated` when it evaluated these
    /// trajectories (see
    /// [`RidgeStateValueModel::add_evaluated_batch`](crate::RidgeStateValueModel::add_evaluated_batch));
    /// the rows are bit for bit those of `add_batch`, the statistics the same up to rounding.
    ///
    /// # Errors
    /// As [`add_batch`](Self::add_batch).
    pub fn add_evaluated_batch<O, A>(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        evaluated: &[&StepValues],
    ) -> Result<()>
    where
        O: AsRef<[f64]>,
        A: ContinuousAction,
    {
        let action_dim = self.policy.action_dim();
        self.regression.check_batch(trajectories, |action: &A| {
            let a = action.as_slice();
            if a.len() != action_dim {
                return Err(format!(
                    "the action has {} components, the evaluation policy {action_dim}",
                    a.len()
                ));
            }
            match a.iter().position(|x| !x.is_finite()) {
                Some(d) => Err(format!("action component {d} is not finite ({})", a[d])),
                None => Ok(()),
            }
        })?;
        self.regression.standardise_from(trajectories);
        let (q, w, a) = (
            self.regression.statistics.width,
            self.regression.config.n_observation_features(),
            self.advantage_width,
        );
        let mut buffer = Vec::new();
        let reused = rows::reuse(
            evaluated,
            trajectories,
            self.rows_fingerprint(),
            Some(&action::<A>),
        );
        if let Some(kept) = reused {
            self.regression
                .accumulate(trajectories, &kept.run_lengths(), |_, run, t, sink| {
                    let (psi, c) = kept.time_step(run, t);
                    let n = psi.len() / w;
                    buffer.resize(n * q, 0.0);
                    for ((row, psi), c) in buffer
                        .chunks_exact_mut(q)
                        .zip(psi.chunks_exact(w))
                        .zip(c.chunks_exact(action_dim))
                    {
                        row[..w].copy_from_slice(psi);
                        write_action_terms(row, c, w, a);
                    }
                    sink(&buffer);
                });
            return Ok(());
        }
        let policy = &self.policy;
        let (mut c, mut workspace) = (Vec::new(), ope_policies::MlpWorkspace::default());
        self.regression.accumulate(
            trajectories,
            &[trajectories.len()],
            |features, _, t, sink| {
                let at_t = rows::with_step(trajectories, t);
                for block in at_t.chunks(ROW_BLOCK) {
                    let observations: Vec<&[f64]> = block
                        .iter()
                        .map(|&j| trajectories[j].steps[t].observation.as_ref())
                        .collect();
                    buffer.resize(block.len() * q, 0.0);
                    features.write_rows(observations.iter().copied(), q, &mut buffer);
                    c.resize(block.len() * action_dim, 0.0);
                    policy.mean_batch(&observations, &mut c, &mut workspace);
                    for ((row, c), &j) in buffer
                        .chunks_exact_mut(q)
                        .zip(c.chunks_exact_mut(action_dim))
                        .zip(block)
                    {
                        standardise_action(
                            c,
                            trajectories[j].steps[t].action.as_slice(),
                            policy.std(),
                        );
                        write_action_terms(row, c, w, a);
                    }
                    sink(&buffer);
                }
            },
        );
        Ok(())
    }

    /// What feature rows of this model depend on: its features and πe (0 before the
    /// standardisation is known).
    fn rows_fingerprint(&self) -> u64 {
        match self.regression.features.fingerprint() {
            0 => 0,
            features => ope_core::seeding::derive_seed(features, &[self.policy_fingerprint]) | 1,
        }
    }

    /// Solves the ridge regression on everything recorded.
    ///
    /// # Errors
    /// As [`RidgeStateValueModel::refit`](crate::RidgeStateValueModel::refit).
    pub fn refit(&mut self) -> Result<()> {
        self.regression.refit()
    }

    /// v̂_k(o) = E_{a∼πe(·|o)} q̂_k(o, a): 0 before the first refit and for k = 0 (or k > L).
    ///
    /// # Panics
    /// If the model has data and `observation` does not have D components.
    pub fn value(&self, observation: &[f64], steps_left: usize) -> f64 {
        if self.regression.active(steps_left).is_none() {
            return 0.0;
        }
        let mut psi = vec![0.0; self.regression.features.width()];
        self.regression
            .features
            .write_rows([observation], psi.len(), &mut psi);
        self.regression.state_value(&psi, steps_left)
    }

    /// q̂_k(o, a): 0 before the first refit and for k = 0 (or k > L).
    ///
    /// # Panics
    /// If the model has data and `observation` does not have D components or `action` not the
    /// policy's number.
    pub fn action_value<O: AsRef<[f64]>>(
        &self,
        observation: &O,
        action: &[f64],
        steps_left: usize,
    ) -> f64 {
        if self.regression.active(steps_left).is_none() {
            return 0.0;
        }
        let action_dim = self.policy.action_dim();
        assert_eq!(
            action.len(),
            action_dim,
            "an action has {} components but the evaluation policy has {action_dim}",
            action.len()
        );
        let mut c = vec![0.0; action_dim];
        let mut workspace = ope_policies::MlpWorkspace::default();
        self.policy
            .mean_batch(std::slice::from_ref(observation), &mut c, &mut workspace);
        standardise_action(&mut c, action, self.policy.std());
        let mut psi = vec![0.0; self.regression.features.width()];
        self.regression
            .features
            .write_rows([observation.as_ref()], psi.len(), &mut psi);
        self.values(&psi, &c, steps_left).1
    }

    /// (v̂_k, q̂_k) of a row: ψ and the standardised action c.
    #[inline(always)]
    fn values(&self, psi: &[f64], c: &[f64], steps_left: usize) -> (f64, f64) {
        let Some((theta, active)) = self.regression.active(steps_left) else {
            return (0.0, 0.0);
        };
        let (q, w, a) = (
            self.regression.statistics.width,
            psi.len(),
            self.advantage_width,
        );
        let (mut v, mut q_hat) = (0.0, 0.0);
        for (j, h) in active {
            let block = &theta[j * q..(j + 1) * q];
            let state = dot(&block[..w], psi);
            let mut terms = 0.0;
            for (&c, pair) in c.iter().zip(block[w..].chunks_exact(2 * a)) {
                let (he1, he2) = hermite(c);
                terms += he1 * dot(&pair[..a], &psi[..a]) + he2 * dot(&pair[a..], &psi[..a]);
            }
            v += h * state;
            q_hat += h * (state + terms);
        }
        (v, q_hat)
    }
}

/// An action's components.
fn action<A: ContinuousAction>(a: &A) -> &[f64] {
    a.as_slice()
}

/// Writes the action terms He₁(c_d)ψ_A, He₂(c_d)ψ_A of a regression row whose first w entries
/// are ψ (|ψ_A| = a).
#[inline(always)]
fn write_action_terms(row: &mut [f64], c: &[f64], w: usize, a: usize) {
    let (psi, terms) = row.split_at_mut(w);
    for (&c, pair) in c.iter().zip(terms.chunks_exact_mut(2 * a)) {
        let (linear, quadratic) = pair.split_at_mut(a);
        let (he1, he2) = hermite(c);
        for ((l, q), x) in linear.iter_mut().zip(quadratic).zip(&psi[..a]) {
            *l = he1 * x;
            *q = he2 * x;
        }
    }
}

/// Overwrites μ with c = (a − μ) / σ.
fn standardise_action(mean: &mut [f64], action: &[f64], std: &[f64]) {
    for ((c, a), s) in mean.iter_mut().zip(action).zip(std) {
        *c = (a - *c) / s;
    }
}

/// (He₁(c), He₂(c)) = (c, c² − 1).
fn hermite(c: f64) -> (f64, f64) {
    (c, c * c - 1.0)
}

impl<O: AsRef<[f64]>, A: ContinuousAction> ValueModel<O, A> for RidgeActionValueModel {
    /// v̂_k(o) = E_{a∼πe} q̂_k(o, a), see [`RidgeActionValueModel::value`].
    fn state_value(&self, observation: &O, steps_left: usize) -> f64 {
        self.value(observation.as_ref(), steps_left)
    }

    /// q̂_k(o, a), see [`RidgeActionValueModel::action_value`].
    fn action_value(&self, observation: &O, action: &A, steps_left: usize) -> f64 {
        RidgeActionValueModel::action_value(self, observation, action.as_slice(), steps_left)
    }

    /// v̂ and q̂ of every step from the features of all steps and πe's means, each computed in
    /// one batched pass; the rows are kept in `values.scratch` for
    /// [`RidgeActionValueModel::add_evaluated_batch`].
    fn step_values(
        &self,
        trajectories: &[Trajectory<O, A>],
        horizon: usize,
        values: &mut StepValues,
    ) {
        let StepValues {
            v_hat,
            q_hat,
            scratch,
        } = values;
        let n = trajectories.iter().map(Trajectory::len).sum();
        v_hat.clear();
        q_hat.clear();
        v_hat.resize(n, 0.0);
        q_hat.resize(n, 0.0);
        let rows = FeatureRows::in_scratch(scratch);
        let regression = &self.regression;
        if regression.coefficients.is_none() || regression.features.standardisation().is_none() {
            rows.invalidate();
            return;
        }
        let source = RowSource {
            features: &regression.features,
            fingerprint: self.rows_fingerprint(),
            policy: Some(&self.policy),
            action: &action::<A>,
        };
        rows.fill_and_visit(
            &source,
            trajectories,
            #[inline(always)]
            |index, t, psi, c| {
                let (v, q) = self.values(psi, c, horizon - t);
                v_hat[index] = v;
                q_hat[index] = q;
            },
        );
    }

    /// v̂ of every observation from their features, computed in blocks.
    fn state_values(&self, observations: &[O], steps_left: usize, values: &mut Vec<f64>) {
        self.regression
            .state_values(observations, steps_left, values);
    }
}

impl<O: AsRef<[f64]>, A: ContinuousAction> LearnedModel<O, A> for RidgeActionValueModel {
    fn add_batch(&mut self, trajectories: &[Trajectory<O, A>]) -> Result<()> {
        RidgeActionValueModel::add_batch(self, trajectories)
    }

    fn add_evaluated_batch(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        evaluated: &[&StepValues],
    ) -> Result<()> {
        RidgeActionValueModel::add_evaluated_batch(self, trajectories, evaluated)
    }

    fn refit(&mut self) -> Result<()> {
        RidgeActionValueModel::refit(self)
    }

    fn value_model(&self) -> &dyn ValueModel<O, A> {
        self
    }
}

/// The serialised form of a [`RidgeActionValueModel`].
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionValueParts {
    regression: RegressionParts,
    evaluation_policy: GaussianMlp,
}

impl From<RidgeActionValueModel> for ActionValueParts {
    fn from(model: RidgeActionValueModel) -> Self {
        Self {
            regression: model.regression.to_parts(),
            evaluation_policy: model.policy,
        }
    }
}

impl TryFrom<ActionValueParts> for RidgeActionValueModel {
    type Error = Error;

    fn try_from(parts: ActionValueParts) -> Result<Self> {
        let mut model = Self::new(parts.regression.config.clone(), parts.evaluation_policy)?;
        let width = model.regression.statistics.width;
        model.regression = Regression::from_parts(parts.regression, width)?;
        Ok(model)
    }
}
