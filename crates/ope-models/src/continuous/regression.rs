//! What the two regression models share: the sufficient statistics of the ridge regression,
//! kept per number of steps left, their accumulation from trajectories and the solve with faer.
//!
//! For each k = 1..=L the statistics hold S_k = Σ x xᵀ, b_k = Σ x y, n_k, Σ y and Σ y² over the
//! rows x (one per recorded step with k steps left; x is the model's row of features without
//! the time basis) and their returns-to-go y. The normal equations of the model
//! ŷ = Σ_j h_j(k) θ_jᵀ x are then assembled in O(L·q²) at refit:
//!
//! (Σ_k h(k)h(k)ᵀ ⊗ S_k + λI) θ = Σ_k h(k) ⊗ b_k.
//!
//! Keeping them per k costs L·q² numbers instead of (m·q)² but only q² operations per step (a
//! step touches one S_k instead of four blocks of the assembled matrix), and nothing depends on
//! how the data was split into batches but the order of the floating-point sums.

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::Solve;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use ope_core::Trajectory;
use serde::{Deserialize, Serialize};

use super::features::{ObservationFeatures, TimeBasis, ValueRegressionConfig};
use super::{FitSummary, LinearSolver, Standardisation};
use crate::{Error, ObservationScaling, Result};

/// Rows are accumulated in blocks of this many, so a batch of any size needs at most this many
/// rows of scratch memory.
const ROW_BLOCK: usize = 1024;

/// Σ x xᵀ, Σ x y, n, Σ y, Σ y² per steps left.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SufficientStatistics {
    /// q, the length of a row.
    pub(crate) width: usize,
    /// S_k for k = 1..=L, each q × q row-major, concatenated.
    pub(crate) gram: Vec<f64>,
    /// b_k for k = 1..=L, each q, concatenated.
    pub(crate) moment: Vec<f64>,
    /// n_k.
    pub(crate) counts: Vec<u64>,
    /// Σ y per k.
    pub(crate) target_sums: Vec<f64>,
    /// Σ y² per k.
    pub(crate) target_squares: Vec<f64>,
}

impl SufficientStatistics {
    fn new(width: usize, horizon: usize) -> Self {
        Self {
            width,
            gram: vec![0.0; horizon * width * width],
            moment: vec![0.0; horizon * width],
            counts: vec![0; horizon],
            target_sums: vec![0.0; horizon],
            target_squares: vec![0.0; horizon],
        }
    }

    fn horizon(&self) -> usize {
        self.counts.len()
    }

    /// Adds `rows` (n × q row-major) with targets `y` (n) to the statistics of k steps left.
    fn add(&mut self, steps_left: usize, rows: &[f64], y: &[f64]) {
        let (q, n) = (self.width, y.len());
        let k = steps_left - 1;
        let x = MatRef::from_row_major_slice(rows, n, q);
        matmul(
            MatMut::from_row_major_slice_mut(&mut self.gram[k * q * q..(k + 1) * q * q], q, q),
            Accum::Add,
            x.transpose(),
            x,
            1.0,
            Par::Seq,
        );
        matmul(
            MatMut::from_column_major_slice_mut(&mut self.moment[k * q..(k + 1) * q], q, 1),
            Accum::Add,
            x.transpose(),
            MatRef::from_column_major_slice(y, n, 1),
            1.0,
            Par::Seq,
        );
        self.counts[k] += n as u64;
        for &target in y {
            self.target_sums[k] += target;
            self.target_squares[k] += target * target;
        }
    }

    /// Checks the lengths and that every number is finite.
    fn validate(&self, width: usize, horizon: usize) -> Result<()> {
        let expected = [
            ("gram", self.gram.len(), horizon * width * width),
            ("moment", self.moment.len(), horizon * width),
            ("counts", self.counts.len(), horizon),
            ("target_sums", self.target_sums.len(), horizon),
            ("target_squares", self.target_squares.len(), horizon),
        ];
        if self.width != width {
            return Err(Error::InvalidModel {
                reason: format!(
                    "the statistics have rows of {} features but the configuration gives {width}",
                    self.width
                ),
            });
        }
        for (name, len, expected) in expected {
            if len != expected {
                return Err(Error::InvalidModel {
                    reason: format!(
                        "statistics `{name}` has {len} numbers, {expected} expected (horizon \
                         {horizon}, {width} features per row)"
                    ),
                });
            }
        }
        for (name, values) in [
            ("gram", &self.gram),
            ("moment", &self.moment),
            ("target_sums", &self.target_sums),
            ("target_squares", &self.target_squares),
        ] {
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                return Err(Error::InvalidModel {
                    reason: format!(
                        "statistics `{name}` entry {i} is not finite ({})",
                        values[i]
                    ),
                });
            }
        }
        Ok(())
    }
}

/// The state of a regression model: its configuration, features, statistics and the
/// coefficients of its last refit.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Regression {
    pub(crate) config: ValueRegressionConfig,
    pub(crate) features: ObservationFeatures,
    pub(crate) basis: TimeBasis,
    pub(crate) statistics: SufficientStatistics,
    /// θ, m blocks of q; `None` before the first refit (v̂ = q̂ = 0).
    pub(crate) coefficients: Option<Vec<f64>>,
    pub(crate) summary: Option<FitSummary>,
    pub(crate) n_trajectories: u64,
    pub(crate) needs_refit: bool,
}

/// The serialised form of a [`Regression`]: everything but the features, which the
/// configuration and the standardisation determine.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RegressionParts {
    pub(crate) config: ValueRegressionConfig,
    pub(crate) standardisation: Option<Standardisation>,
    pub(crate) statistics: SufficientStatistics,
    pub(crate) coefficients: Option<Vec<f64>>,
    pub(crate) summary: Option<FitSummary>,
    pub(crate) n_trajectories: u64,
    pub(crate) needs_refit: bool,
}

impl Regression {
    /// An empty model whose rows are `width` long (at least the observation features).
    pub(crate) fn new(config: ValueRegressionConfig, width: usize) -> Result<Self> {
        config.validate()?;
        let features = ObservationFeatures::new(&config);
        let basis = TimeBasis::new(&config);
        let statistics = SufficientStatistics::new(width, config.horizon);
        Ok(Self {
            config,
            features,
            basis,
            statistics,
            coefficients: None,
            summary: None,
            n_trajectories: 0,
            needs_refit: false,
        })
    }

    /// m·q, the number of coefficients.
    pub(crate) fn n_coefficients(&self) -> usize {
        self.basis.len() * self.statistics.width
    }

    /// Checks a batch: every trajectory has at most L steps and either reaches L or
    /// terminates (its returns-to-go are then complete), and every reward and observation
    /// component is finite, with D components. `check_step(trajectory, step, action)` adds a
    /// model's own checks of the action.
    pub(crate) fn check_batch<O: AsRef<[f64]>, A>(
        &self,
        trajectories: &[Trajectory<O, A>],
        check_step: impl Fn(&A) -> std::result::Result<(), String>,
    ) -> Result<()> {
        let (horizon, dim) = (self.config.horizon, self.config.observation_dim);
        for (index, h) in trajectories.iter().enumerate() {
            let invalid = |step, reason| Error::InvalidTrajectory {
                trajectory: index,
                step,
                reason,
            };
            if h.len() > horizon {
                return Err(invalid(
                    None,
                    format!("{} steps, more than the horizon {horizon}", h.len()),
                ));
            }
            if h.len() < horizon && !h.terminated {
                return Err(invalid(
                    None,
                    format!(
                        "{} steps without terminating, fewer than the horizon {horizon}: its \
                         returns-to-go would be incomplete",
                        h.len()
                    ),
                ));
            }
            for (t, step) in h.steps.iter().enumerate() {
                let o = step.observation.as_ref();
                if o.len() != dim {
                    return Err(invalid(
                        Some(t),
                        format!(
                            "the observation has {} components, the model expects {dim}",
                            o.len()
                        ),
                    ));
                }
                if let Some(d) = o.iter().position(|x| !x.is_finite()) {
                    return Err(invalid(
                        Some(t),
                        format!("observation component {d} is not finite ({})", o[d]),
                    ));
                }
                if !step.reward.is_finite() {
                    return Err(invalid(
                        Some(t),
                        format!("the reward is not finite ({})", step.reward),
                    ));
                }
                check_step(&step.action).map_err(|reason| invalid(Some(t), reason))?;
            }
        }
        Ok(())
    }

    /// Fixes the standardisation from the batch if it is still open (a checked batch).
    pub(crate) fn standardise_from<O: AsRef<[f64]>, A>(
        &mut self,
        trajectories: &[Trajectory<O, A>],
    ) {
        if self.features.standardisation().is_none() {
            let observations = trajectories
                .iter()
                .flat_map(|h| h.steps.iter().map(|s| s.observation.as_ref()));
            if let Some(s) = Standardisation::of_iter(observations, self.config.observation_dim) {
                self.features.set_standardisation(s);
            }
        }
    }

    /// Adds a checked batch, after [`Regression::standardise_from`]. The row of step t of
    /// trajectory j is written by `write_row(features, flat_index, step_observation, row)`,
    /// where `flat_index` counts the batch's steps trajectory by trajectory.
    pub(crate) fn accumulate<O: AsRef<[f64]>, A>(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        write_row: impl Fn(&ObservationFeatures, usize, &[f64], &mut [f64]),
    ) {
        let (horizon, discount, q) = (
            self.config.horizon,
            self.config.discount,
            self.statistics.width,
        );
        // Returns-to-go, flat, and where each trajectory starts.
        let mut starts = Vec::with_capacity(trajectories.len());
        let mut to_go = Vec::with_capacity(trajectories.iter().map(Trajectory::len).sum());
        for h in trajectories {
            starts.push(to_go.len());
            to_go.extend(h.steps.iter().map(|s| s.reward));
            let mut after = 0.0;
            let start = to_go.len() - h.len();
            for y in to_go[start..].iter_mut().rev() {
                after = *y + discount * after;
                *y = after;
            }
        }
        let block = ROW_BLOCK.min(trajectories.len()).max(1);
        let mut rows = vec![0.0; block * q];
        let mut targets = Vec::with_capacity(block);
        for steps_left in 1..=horizon {
            let t = horizon - steps_left;
            targets.clear();
            for (h, &start) in trajectories.iter().zip(&starts) {
                if t < h.len() {
                    let n = targets.len();
                    write_row(
                        &self.features,
                        start + t,
                        h.steps[t].observation.as_ref(),
                        &mut rows[n * q..(n + 1) * q],
                    );
                    targets.push(to_go[start + t]);
                    if targets.len() == block {
                        self.statistics.add(steps_left, &rows, &targets);
                        targets.clear();
                    }
                }
            }
            if !targets.is_empty() {
                self.statistics
                    .add(steps_left, &rows[..targets.len() * q], &targets);
            }
        }
        self.n_trajectories += trajectories.len() as u64;
        self.needs_refit = true;
    }

    /// Solves the ridge regression on all statistics and makes it the model's values.
    pub(crate) fn refit(&mut self) -> Result<()> {
        let (q, m) = (self.statistics.width, self.basis.len());
        let p = m * q;
        let mut gram = Mat::<f64>::zeros(p, p);
        let mut rhs = Mat::<f64>::zeros(p, 1);
        for steps_left in 1..=self.statistics.horizon() {
            let k = steps_left - 1;
            let s = &self.statistics.gram[k * q * q..(k + 1) * q * q];
            let b = &self.statistics.moment[k * q..(k + 1) * q];
            let active = self.basis.active(steps_left);
            for &(j1, w1) in active.iter().filter(|(_, w)| *w != 0.0) {
                for (i, bi) in b.iter().enumerate() {
                    rhs[(j1 * q + i, 0)] += w1 * bi;
                }
                for &(j2, w2) in active.iter().filter(|(_, w)| *w != 0.0) {
                    let w = w1 * w2;
                    for r in 0..q {
                        for (c, src) in s[r * q..(r + 1) * q].iter().enumerate() {
                            gram[(j1 * q + r, j2 * q + c)] += w * src;
                        }
                    }
                }
            }
        }
        for i in 0..p {
            gram[(i, i)] += self.config.ridge;
        }
        let (theta, solver) = solve_symmetric(gram.as_ref(), rhs.as_ref());
        if let Some(i) = theta.iter().position(|x| !x.is_finite()) {
            return Err(Error::InvalidModel {
                reason: format!("the ridge solve gave a non-finite coefficient {i}"),
            });
        }
        self.summary = Some(self.summarise(&theta, solver));
        self.coefficients = Some(theta);
        self.needs_refit = false;
        Ok(())
    }

    /// The residual sum of squares Σ (y − ŷ)² = Σ_k [Σy² − 2 θ_kᵀ b_k + θ_kᵀ S_k θ_k], with
    /// θ_k = Σ_j h_j(k) θ_j, and the variance of the targets, from the statistics alone.
    fn summarise(&self, theta: &[f64], solver: LinearSolver) -> FitSummary {
        let q = self.statistics.width;
        let mut effective = vec![0.0; q];
        let mut residual = 0.0;
        let (mut n, mut sum, mut squares) = (0u64, 0.0, 0.0);
        for steps_left in 1..=self.statistics.horizon() {
            let k = steps_left - 1;
            effective.fill(0.0);
            for (j, w) in self.basis.active(steps_left) {
                for (e, t) in effective.iter_mut().zip(&theta[j * q..(j + 1) * q]) {
                    *e += w * t;
                }
            }
            let s = &self.statistics.gram[k * q * q..(k + 1) * q * q];
            let b = &self.statistics.moment[k * q..(k + 1) * q];
            let mut quadratic = 0.0;
            for r in 0..q {
                let row: f64 = s[r * q..(r + 1) * q]
                    .iter()
                    .zip(&effective)
                    .map(|(a, e)| a * e)
                    .sum();
                quadratic += effective[r] * row;
            }
            let linear: f64 = effective.iter().zip(b).map(|(e, b)| e * b).sum();
            residual += self.statistics.target_squares[k] - 2.0 * linear + quadratic;
            n += self.statistics.counts[k];
            sum += self.statistics.target_sums[k];
            squares += self.statistics.target_squares[k];
        }
        let n_f = n.max(1) as f64;
        let mean = sum / n_f;
        FitSummary {
            n_steps: n,
            mean_squared_residual: residual.max(0.0) / n_f,
            target_variance: (squares / n_f - mean * mean).max(0.0),
            solver,
        }
    }

    /// Σ_j h_j(k) θ_jᵀ x for a row x given through `visit(f)` (which calls `f(i, x_i)` for the
    /// entries that are not zero): 0 before the first refit, at k = 0 and beyond the horizon.
    pub(crate) fn predict(
        &self,
        steps_left: usize,
        visit: impl FnOnce(&mut dyn FnMut(usize, f64)),
    ) -> f64 {
        let Some(theta) = &self.coefficients else {
            return 0.0;
        };
        if steps_left == 0
            || steps_left > self.config.horizon
            || self.features.standardisation().is_none()
        {
            return 0.0;
        }
        let q = self.statistics.width;
        let [(j1, w1), (j2, w2)] = self.basis.active(steps_left);
        let (theta1, theta2) = (&theta[j1 * q..(j1 + 1) * q], &theta[j2 * q..(j2 + 1) * q]);
        let (mut dot1, mut dot2) = (0.0, 0.0);
        visit(&mut |i, x| {
            dot1 += theta1[i] * x;
            dot2 += theta2[i] * x;
        });
        w1 * dot1 + w2 * dot2
    }

    pub(crate) fn to_parts(&self) -> RegressionParts {
        RegressionParts {
            config: self.config.clone(),
            standardisation: self.features.standardisation().cloned(),
            statistics: self.statistics.clone(),
            coefficients: self.coefficients.clone(),
            summary: self.summary,
            n_trajectories: self.n_trajectories,
            needs_refit: self.needs_refit,
        }
    }

    /// A model read back: the configuration, the standardisation and every length and number
    /// checked, the features recomputed.
    pub(crate) fn from_parts(parts: RegressionParts, width: usize) -> Result<Self> {
        let invalid = |reason: String| Err(Error::InvalidModel { reason });
        let mut model = Self::new(parts.config, width)?;
        match (parts.standardisation, &model.config.scaling) {
            (Some(s), ObservationScaling::Fixed(fixed)) if s != *fixed => {
                return invalid(
                    "`standardisation` differs from the configuration's fixed scaling".into(),
                );
            }
            (Some(s), _) => {
                s.validate(model.config.observation_dim)?;
                model.features.set_standardisation(s);
            }
            (None, ObservationScaling::Fixed(_)) => {
                return invalid("`standardisation` is missing under a fixed scaling".into());
            }
            (None, ObservationScaling::FirstBatch) => {
                if parts.n_trajectories > 0 && parts.statistics.counts.iter().any(|&n| n > 0) {
                    return invalid("the model has data but no `standardisation`".into());
                }
            }
        }
        parts.statistics.validate(width, model.config.horizon)?;
        if let Some(theta) = &parts.coefficients {
            if theta.len() != model.n_coefficients() {
                return invalid(format!(
                    "`coefficients` has {} entries, {} expected",
                    theta.len(),
                    model.n_coefficients()
                ));
            }
            if let Some(i) = theta.iter().position(|x| !x.is_finite()) {
                return invalid(format!("coefficient {i} is not finite ({})", theta[i]));
            }
        }
        model.statistics = parts.statistics;
        model.coefficients = parts.coefficients;
        model.summary = parts.summary;
        model.n_trajectories = parts.n_trajectories;
        model.needs_refit = parts.needs_refit;
        Ok(model)
    }
}

/// θ = A⁻¹ b for symmetric positive semi-definite A: by Cholesky (faer's LLᵀ), or, when that
/// fails or its solution does not solve the system (A not numerically positive definite, as
/// with λ = 0 and too little data; see [`LinearSolver::Eigen`]), by the eigendecomposition
/// A = U diag(s) Uᵀ with θ = Σ_{s_i > τ} u_i (u_iᵀ b) / s_i, τ = p·ε·max|s|: the
/// minimum-norm least-squares solution.
fn solve_symmetric(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> (Vec<f64>, LinearSolver) {
    let p = a.nrows();
    if let Ok(llt) = a.llt(Side::Lower) {
        let theta = llt.solve(b);
        if solves(a, theta.as_ref(), b) {
            return (
                (0..p).map(|i| theta[(i, 0)]).collect(),
                LinearSolver::Cholesky,
            );
        }
    }
    let mut theta = vec![0.0; p];
    let Ok(eigen) = a.self_adjoint_eigen(Side::Lower) else {
        // Not reached for a finite symmetric matrix; no information is the safe answer.
        return (theta, LinearSolver::Eigen);
    };
    let (u, s) = (eigen.U(), eigen.S().column_vector());
    let largest = (0..p).map(|i| s[i].abs()).fold(0.0, f64::max);
    let threshold = p as f64 * f64::EPSILON * largest;
    for i in 0..p {
        if s[i] > threshold {
            let projection: f64 = (0..p).map(|r| u[(r, i)] * b[(r, 0)]).sum::<f64>() / s[i];
            for (r, t) in theta.iter_mut().enumerate() {
                *t += u[(r, i)] * projection;
            }
        }
    }
    (theta, LinearSolver::Eigen)
}

/// Whether θ is finite and ‖Aθ − b‖∞ ≤ 10⁻⁸ (‖A‖∞‖θ‖∞ + ‖b‖∞): a Cholesky factorisation of a
/// nearly singular matrix can succeed with tiny positive pivots and give a θ that does not.
fn solves(a: MatRef<'_, f64>, theta: MatRef<'_, f64>, b: MatRef<'_, f64>) -> bool {
    let p = a.nrows();
    let theta_norm = (0..p).map(|i| theta[(i, 0)].abs()).fold(0.0, f64::max);
    if !theta_norm.is_finite() {
        return false;
    }
    let (mut residual, mut a_norm, mut b_norm) = (0.0f64, 0.0f64, 0.0f64);
    for r in 0..p {
        let (mut row, mut row_norm) = (-b[(r, 0)], 0.0);
        for c in 0..p {
            row += a[(r, c)] * theta[(c, 0)];
            row_norm += a[(r, c)].abs();
        }
        residual = residual.max(row.abs());
        a_norm = a_norm.max(row_norm);
        b_norm = b_norm.max(b[(r, 0)].abs());
    }
    residual <= 1e-8 * (a_norm * theta_norm + b_norm)
}
