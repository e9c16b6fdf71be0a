//! The time-indexed state-value model v̂_k(o), fitted by ridge regression on returns-to-go,
//! for the state-only doubly robust estimator.

use ope_core::{StepValues, Trajectory, ValueModel};
use serde::{Deserialize, Serialize};

use super::regression::{Regression, RegressionParts};
use super::rows::{self, FeatureRows, ROW_BLOCK, RowSource};
use super::{FitSummary, Standardisation, ValueRegressionConfig};
use crate::{Error, LearnedModel, Result};

/// v̂_k(o) = Σ_j h_j(k) θ_jᵀ ψ(o) (k = steps left), fitted by ridge regression of the
/// returns-to-go of all recorded steps on the features of [`ValueRegressionConfig`], and
/// q̂_k(o, a) := v̂_k(o) for every action, which makes DR the *state-only* doubly robust
/// estimator Σ_t γ^t w_t R_t + Σ_t γ^t (w_{t−1} − w_t) v̂_k(S_t): unbiased for any fitted θ
/// (see the [module documentation](crate#continuous-observations)). Observations are any
/// `O: AsRef<[f64]>` with D components; actions may be of any type, they are not used.
///
/// - [`add_batch`](Self::add_batch) records trajectories into sufficient statistics, time
///   linear in the data: q²/2 operations per step, q = 1 + D + M. It does not change v̂.
///   [`add_evaluated_batch`](Self::add_evaluated_batch) does the same from the feature rows
///   [`ValueModel::step_values`] kept.
/// - [`refit`](Self::refit) assembles and solves the m·q normal equations with faer
///   ([`LinearSolver`](crate::LinearSolver)), cost independent of the amount of data.
///   Several batches then give the fit of all their data at once, to rounding.
/// - Before the first refit v̂ = 0 (DR is then PDIS), and always v̂_0 = 0.
///
/// The statistics take L·(q² + q + 3) numbers (about 242,000 for cart-pole with the defaults,
/// 1.9 MB).
/// Targets are the returns-to-go of the data as recorded: off-policy they estimate the
/// behavior policy's values, not πe's, which costs variance but never bias. Results are the
/// same for any number of threads (faer runs sequentially here); across CPUs faer's matrix
/// kernels may differ in the last bits.
///
/// Serialised with its configuration, standardisation, statistics and the coefficients of its
/// last refit (which may be older than the statistics); reading it back checks every length
/// and number and recomputes the features from the seed.
///
/// ```
/// use ope_core::{Estimator, OffPolicyData, rollout, seeding::rng_for};
/// use ope_envs::CartPoleSwingUp;
/// use ope_models::{RidgeStateValueModel, ValueRegressionConfig};
/// use ope_policies::{GaussianMlp, MlpConfig};
///
/// let cartpole = CartPoleSwingUp::default();
/// let evaluation = GaussianMlp::new(MlpConfig::new(4, 1), &mut rng_for(1, &[]))?;
/// // The behavior policy: the same mean, σ = e^0.2 instead of 1.
/// let mut parameters = evaluation.parameters().to_vec();
/// *parameters.last_mut().unwrap() = 0.2;
/// let behavior = GaussianMlp::from_parameters(evaluation.config().clone(), parameters)?;
/// let batch = |iteration: u64| -> Result<Vec<_>, ope_core::Error> {
///     let mut workspace = ope_policies::MlpWorkspace::default();
///     (0..200)
///         .map(|i| rollout(&cartpole, &behavior, &mut rng_for(2, &[iteration, i]), &mut workspace))
///         .collect()
/// };
///
/// let mut model = RidgeStateValueModel::new(ValueRegressionConfig::new(4, 50, 1.0))?;
/// model.add_batch(&batch(0)?)?;
/// let start = [0.0, 0.0, std::f64::consts::PI, 0.0];
/// assert_eq!(model.value(&start, 50), 0.0); // not refitted yet
/// model.refit()?;
/// assert!(model.summary().unwrap().r_squared() > 0.5);
///
/// // Iteration 1's estimate uses the model fitted on iteration 0 only.
/// let mut data = OffPolicyData::new(1.0)?;
/// let mut workspace = ope_policies::MlpWorkspace::default();
/// for h in &batch(1)? {
///     data.push_logged_with_model(h, &evaluation, &model, 50, &mut workspace)?;
/// }
/// let dr = Estimator::Dr.estimate(&data)?;
/// let pdis = Estimator::Pdis.estimate(&data)?;
/// assert!(dr.std_error.unwrap() < pdis.std_error.unwrap());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RegressionParts", into = "RegressionParts")]
pub struct RidgeStateValueModel {
    regression: Regression,
}

impl RidgeStateValueModel {
    /// An empty model (v̂ = 0 until the first refit).
    ///
    /// # Errors
    /// As [`ValueRegressionConfig::validate`].
    pub fn new(config: ValueRegressionConfig) -> Result<Self> {
        let width = config.n_observation_features();
        Ok(Self {
            regression: Regression::new(config, width)?,
        })
    }

    /// The constants.
    pub fn config(&self) -> &ValueRegressionConfig {
        &self.regression.config
    }

    /// The standardisation of the observations, once known (from the configuration, or from
    /// the first non-empty batch).
    pub fn standardisation(&self) -> Option<&Standardisation> {
        self.regression.features.standardisation()
    }

    /// θ of the last refit, m blocks of 1 + D + M (hat j's block: the coefficients of 1, z and
    /// the Fourier features); `None` before the first refit.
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

    /// Records a batch into the statistics, without refitting; under
    /// [`ObservationScaling::FirstBatch`](crate::ObservationScaling::FirstBatch) the first
    /// non-empty batch also fixes the standardisation.
    ///
    /// # Errors
    /// [`Error::InvalidTrajectory`], and nothing is recorded, for a trajectory longer than the
    /// horizon, one shorter that did not terminate (its returns-to-go are unknown), an
    /// observation without D components, or a non-finite observation or reward.
    pub fn add_batch<O: AsRef<[f64]>, A>(
        &mut self,
        trajectories: &[Trajectory<O, A>],
    ) -> Result<()> {
        self.add_evaluated_batch(trajectories, &[])
    }

    /// [`add_batch`](Self::add_batch), reusing the feature rows that
    /// [`ValueModel::step_values`] of this model (or of one with the same features) kept in
    /// `evaluated` when it evaluated these trajectories: `evaluated` holds the values of
    /// consecutive runs of `trajectories`, in order, covering all of them (one per chunk of a
    /// collector, say). The rows are bit for bit those `add_batch` computes, and the statistics
    /// those of `add_batch` up to rounding (each run's rows are summed as one block); rows that
    /// do not match the trajectories exactly (other observations, other features) are not used.
    ///
    /// # Errors
    /// As [`add_batch`](Self::add_batch).
    pub fn add_evaluated_batch<O: AsRef<[f64]>, A>(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        evaluated: &[&StepValues],
    ) -> Result<()> {
        self.regression.check_batch(trajectories, |_| Ok(()))?;
        self.regression.standardise_from(trajectories);
        let fingerprint = self.regression.features.fingerprint();
        if let Some(kept) = rows::reuse(evaluated, trajectories, fingerprint, None) {
            // A kept block of ψ rows is the block of regression rows.
            self.regression
                .accumulate(trajectories, &kept.run_lengths(), |_, run, t, sink| {
                    sink(kept.time_step(run, t).0)
                });
            return Ok(());
        }
        let mut buffer = Vec::new();
        self.regression.accumulate(
            trajectories,
            &[trajectories.len()],
            |features, _, t, sink| {
                let at_t = rows::with_step(trajectories, t);
                for block in at_t.chunks(ROW_BLOCK) {
                    let w = features.width();
                    buffer.resize(block.len() * w, 0.0);
                    features.write_rows(
                        block
                            .iter()
                            .map(|&j| trajectories[j].steps[t].observation.as_ref()),
                        w,
                        &mut buffer,
                    );
                    sink(&buffer);
                }
            },
        );
        Ok(())
    }

    /// Solves the ridge regression on everything recorded; v̂ is then the new fit.
    ///
    /// # Errors
    /// [`Error::IllConditioned`] when the ridge is positive and the normal equations cannot be
    /// solved accurately (data too badly scaled), [`Error::InvalidModel`] if the solve gives a
    /// non-finite coefficient (not seen with finite data); either way the model keeps the
    /// values of its last successful refit.
    pub fn refit(&mut self) -> Result<()> {
        self.regression.refit()
    }

    /// v̂_k(o) for k = `steps_left`: 0 before the first refit and for k = 0 (or k > L).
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
}

impl<O: AsRef<[f64]>, A> ValueModel<O, A> for RidgeStateValueModel {
    /// v̂_k(o), see [`RidgeStateValueModel::value`].
    fn state_value(&self, observation: &O, steps_left: usize) -> f64 {
        self.value(observation.as_ref(), steps_left)
    }

    /// v̂_k(o) for every action: the state-only doubly robust estimator.
    fn action_value(&self, observation: &O, _action: &A, steps_left: usize) -> f64 {
        self.value(observation.as_ref(), steps_left)
    }

    /// v̂ = q̂ of every step from the features of all steps computed in one pass; the rows are
    /// kept in `values.scratch` for [`RidgeStateValueModel::add_evaluated_batch`].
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
            fingerprint: regression.features.fingerprint(),
            policy: None,
            action: &|_: &A| &[],
        };
        rows.fill_and_visit(
            &source,
            trajectories,
            #[inline(always)]
            |index, t, psi, _| {
                let v = regression.state_value(psi, horizon - t);
                v_hat[index] = v;
                q_hat[index] = v;
            },
        );
    }

    /// v̂ of every observation from their features, computed in blocks.
    fn state_values(&self, observations: &[O], steps_left: usize, values: &mut Vec<f64>) {
        self.regression
            .state_values(observations, steps_left, values);
    }
}

impl<O: AsRef<[f64]>, A> LearnedModel<O, A> for RidgeStateValueModel {
    fn add_batch(&mut self, trajectories: &[Trajectory<O, A>]) -> Result<()> {
        RidgeStateValueModel::add_batch(self, trajectories)
    }

    fn add_evaluated_batch(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        evaluated: &[&StepValues],
    ) -> Result<()> {
        RidgeStateValueModel::add_evaluated_batch(self, trajectories, evaluated)
    }

    fn refit(&mut self) -> Result<()> {
        RidgeStateValueModel::refit(self)
    }

    fn value_model(&self) -> &dyn ValueModel<O, A> {
        self
    }
}

impl From<RidgeStateValueModel> for RegressionParts {
    fn from(model: RidgeStateValueModel) -> Self {
        model.regression.to_parts()
    }
}

impl TryFrom<RegressionParts> for RidgeStateValueModel {
    type Error = Error;

    fn try_from(parts: RegressionParts) -> Result<Self> {
        let width = parts.config.n_observation_features();
        Ok(Self {
            regression: Regression::from_parts(parts, width)?,
        })
    }
}
