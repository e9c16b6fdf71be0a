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
//! Keeping them per k costs L·q² numbers instead of (m·q)² but only q²/2 operations per step (a
//! step touches one S_k instead of four blocks of the assembled matrix), and nothing depends on
//! how the data was split into batches but the order of the floating-point sums.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::solvers::Solve;
use faer::{Accum, MatMut, MatRef, Par, Side};
use ope_core::Trajectory;
use serde::{Deserialize, Serialize};

use super::features::{ObservationFeatures, TimeBasis, ValueRegressionConfig};
use super::rows::ROW_BLOCK;
use super::{FitSummary, LinearSolver, Standardisation};
use crate::{Error, ObservationScaling, Result};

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
    /// S_k is symmetric: faer adds to its lower triangle only (half the products), and
    /// [`SufficientStatistics::mirror`] must then copy it to the upper one.
    fn add(&mut self, steps_left: usize, rows: &[f64], y: &[f64]) {
        let (q, n) = (self.width, y.len());
        let k = steps_left - 1;
        let x = MatRef::from_row_major_slice(rows, n, q);
        let gram = &mut self.gram[k * q * q..(k + 1) * q * q];
        triangular::matmul(
            MatMut::from_column_major_slice_mut(gram, q, q),
            BlockStructure::TriangularLower,
            Accum::Add,
            x.transpose(),
            BlockStructure::Rectangular,
            x,
            BlockStructure::Rectangular,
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

    /// Makes S_k exactly symmetric after [`SufficientStatistics::add`]: its lower triangle
    /// (column-major: column c below the diagonal) copied to the upper one.
    fn mirror(&mut self, steps_left: usize) {
        let q = self.width;
        let k = steps_left - 1;
        let gram = &mut self.gram[k * q * q..(k + 1) * q * q];
        for c in 0..q {
            for r in c + 1..q {
                gram[r * q + c] = gram[c * q + r];
            }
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

/// The coefficients of a fit and the hats active at some k, as (index, weight) (see
/// [`Regression::active`]).
pub(crate) type Active<'a> = (&'a [f64], [(usize, f64); 2]);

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
        // A Gram matrix of width² for every steps-left count.
        let values = width
            .checked_mul(width)
            .and_then(|gram| gram.checked_mul(config.horizon));
        if values.is_none_or(|values| values > crate::MAX_TABLE_VALUES) {
            return Err(Error::InvalidParameter {
                name: "horizon",
                reason: format!(
                    "a horizon of {} with {width} features per step needs a {width}×{width} \
                     Gram matrix for every steps-left count, more than the {} values a model \
                     may hold: use a shorter horizon or fewer features",
                    config.horizon,
                    crate::MAX_TABLE_VALUES
                ),
            });
        }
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

    /// Adds a checked batch, after [`Regression::standardise_from`], split into runs of
    /// consecutive trajectories (`runs[r]` trajectories each, covering the batch). For each
    /// number of steps left k (t = L − k) and each run r, `rows(features, r, t, sink)` hands
    /// `sink` the rows (each q long, row-major) of step t of the run's trajectories that have
    /// one, in trajectory order, in one or more contiguous blocks; each block is added to S_k
    /// as one product.
    pub(crate) fn accumulate<O: AsRef<[f64]>, A>(
        &mut self,
        trajectories: &[Trajectory<O, A>],
        runs: &[usize],
        mut rows: impl FnMut(&ObservationFeatures, usize, usize, &mut dyn FnMut(&[f64])),
    ) {
        debug_assert_eq!(runs.iter().sum::<usize>(), trajectories.len());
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
        let (features, statistics) = (&self.features, &mut self.statistics);
        let mut targets = Vec::new();
        for steps_left in 1..=horizon {
            let t = horizon - steps_left;
            let mut first = 0;
            for (run, &count) in runs.iter().enumerate() {
                targets.clear();
                for j in first..first + count {
                    if t < trajectories[j].len() {
                        targets.push(to_go[starts[j] + t]);
                    }
                }
                first += count;
                if targets.is_empty() {
                    continue;
                }
                let mut used = 0;
                rows(features, run, t, &mut |block: &[f64]| {
                    let n = block.len() / q;
                    statistics.add(steps_left, block, &targets[used..used + n]);
                    used += n;
                });
                assert_eq!(used, targets.len(), "one row per step with k steps left");
            }
            statistics.mirror(steps_left);
        }
        self.n_trajectories += trajectories.len() as u64;
        self.needs_refit = true;
    }

    /// Solves the ridge regression on all statistics and makes it the model's values.
    ///
    /// # Errors
    /// [`Error::IllConditioned`] when λ > 0 and the normal equations cannot be solved
    /// accurately (see [`solve_symmetric`]), [`Error::InvalidModel`] for a non-finite
    /// coefficient; either way the coefficients of the last successful refit are kept.
    pub(crate) fn refit(&mut self) -> Result<()> {
        let (q, m) = (self.statistics.width, self.basis.len());
        let p = m * q;
        // Column-major p × p (symmetric, so the layout only matters for speed): block (j1, j2)
        // gains Σ_k h_j1(k) h_j2(k) S_k, column by column.
        let mut gram = vec![0.0; p * p];
        let mut rhs = vec![0.0; p];
        for steps_left in 1..=self.statistics.horizon() {
            let k = steps_left - 1;
            let s = &self.statistics.gram[k * q * q..(k + 1) * q * q];
            let b = &self.statistics.moment[k * q..(k + 1) * q];
            let active = self.basis.active(steps_left);
            for &(j1, w1) in active.iter().filter(|(_, w)| *w != 0.0) {
                for (r, bi) in rhs[j1 * q..(j1 + 1) * q].iter_mut().zip(b) {
                    *r += w1 * bi;
                }
                for &(j2, w2) in active.iter().filter(|(_, w)| *w != 0.0) {
                    let w = w1 * w2;
                    super::kernels::with_simd(
                        #[inline(always)]
                        || {
                            for c in 0..q {
                                let column = (j2 * q + c) * p + j1 * q;
                                for (g, src) in gram[column..column + q]
                                    .iter_mut()
                                    .zip(&s[c * q..(c + 1) * q])
                                {
                                    *g += w * src;
                                }
                            }
                        },
                    );
                }
            }
        }
        for i in 0..p {
            gram[i * p + i] += self.config.ridge;
        }
        // Hats j and j + 1 only overlap: the matrix is block tridiagonal, m blocks of q.
        let (theta, solver) = solve_symmetric(&gram, &rhs, self.config.ridge, q)?;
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

    /// The coefficients of the last refit and the (at most two) hats active at k, as
    /// (index, weight) with weight 0 for an unused entry; `None` (every value 0) before the
    /// first refit, at k = 0 and beyond the horizon.
    #[inline(always)]
    pub(crate) fn active(&self, steps_left: usize) -> Option<Active<'_>> {
        let theta = self.coefficients.as_deref()?;
        if steps_left == 0
            || steps_left > self.config.horizon
            || self.features.standardisation().is_none()
        {
            return None;
        }
        Some((theta, self.basis.active(steps_left)))
    }

    /// v̂_k of every observation (k = `steps_left`), their features computed in blocks, into
    /// `values` (cleared first).
    pub(crate) fn state_values<O: AsRef<[f64]>>(
        &self,
        observations: &[O],
        steps_left: usize,
        values: &mut Vec<f64>,
    ) {
        values.clear();
        if self.active(steps_left).is_none() {
            values.resize(observations.len(), 0.0);
            return;
        }
        let w = self.features.width();
        let mut psi = vec![0.0; ROW_BLOCK.min(observations.len()) * w];
        for block in observations.chunks(ROW_BLOCK) {
            let psi = &mut psi[..block.len() * w];
            self.features
                .write_rows(block.iter().map(AsRef::as_ref), w, psi);
            super::kernels::with_simd(
                #[inline(always)]
                || {
                    values.extend(
                        psi.chunks_exact(w)
                            .map(|row| self.state_value(row, steps_left)),
                    )
                },
            );
        }
    }

    /// Σ_j h_j(k) θ_j[..w]ᵀ ψ for a row ψ of the w observation features: v̂_k of both models
    /// (the action-value model's θ_j starts with its state block).
    #[inline(always)]
    pub(crate) fn state_value(&self, psi: &[f64], steps_left: usize) -> f64 {
        let Some((theta, [(j1, w1), (j2, w2)])) = self.active(steps_left) else {
            return 0.0;
        };
        let (q, w) = (self.statistics.width, psi.len());
        w1 * dot(&theta[j1 * q..j1 * q + w], psi) + w2 * dot(&theta[j2 * q..j2 * q + w], psi)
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

/// xᵀy over eight lanes, each summed in index order and the lanes added in a fixed tree: the
/// same bits on every instruction set (the loop vectorises across lanes, and Rust never fuses
/// `a * b + c`), for a row alone or in a batch.
#[inline(always)]
pub(crate) fn dot(x: &[f64], y: &[f64]) -> f64 {
    debug_assert_eq!(x.len(), y.len());
    let mut lanes = [0.0; 8];
    let (xs, ys) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f64 = xs
        .remainder()
        .iter()
        .zip(ys.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xs.zip(ys) {
        for l in 0..8 {
            lanes[l] += a[l] * b[l];
        }
    }
    (((lanes[0] + lanes[4]) + (lanes[1] + lanes[5]))
        + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7])))
        + tail
}

/// θ = A⁻¹ b for symmetric positive semi-definite A = ΦᵀΦ + λI: by Cholesky, accepted when
/// its solution solves the system ([`solves`]). A is block tridiagonal with blocks of `block`
/// (the hats of the time basis overlap their neighbours only): the block Cholesky of
/// [`solve_block_tridiagonal`] does m(q³/3 + 2q³) operations where faer's dense LLᵀ does
/// (mq)³/3, 3.6 times fewer at m = 5; the dense one is the fallback.
///
/// When it does not (A is not numerically positive definite, or so ill-conditioned that
/// rounding swamps the solution):
/// - with λ > 0, where A is positive definite in exact arithmetic, the data made it
///   ill-conditioned and the fit cannot be trusted: [`Error::IllConditioned`];
/// - with λ = 0, where a singular A is expected (fewer independent rows than features), the
///   eigendecomposition A = U diag(s) Uᵀ gives θ = Σ_{s_i > τ} u_i (u_iᵀ b) / s_i,
///   τ = p·ε·max|s|, the minimum-norm least-squares solution ([`LinearSolver::Eigen`]).
fn solve_symmetric(
    gram: &[f64],
    b: &[f64],
    ridge: f64,
    block: usize,
) -> Result<(Vec<f64>, LinearSolver)> {
    let p = b.len();
    let a = MatRef::from_column_major_slice(gram, p, p);
    if let Some(theta) = solve_block_tridiagonal(a, b, block)
        && solves(gram, &theta, b)
    {
        return Ok((theta, LinearSolver::Cholesky));
    }
    let rhs = MatRef::from_column_major_slice(b, p, 1);
    if let Ok(llt) = a.llt(Side::Lower) {
        let solution = llt.solve(rhs);
        let theta: Vec<f64> = (0..p).map(|i| solution[(i, 0)]).collect();
        if solves(gram, &theta, b) {
            return Ok((theta, LinearSolver::Cholesky));
        }
    }
    if ridge > 0.0 {
        return Err(Error::IllConditioned {
            reason: format!(
                "the {p} ridge normal equations (λ = {ridge}) are not numerically positive \
                 definite: Cholesky failed or its solution leaves a residual above 10⁻⁸ of the \
                 system's scale; the data are too badly scaled to fit"
            ),
        });
    }
    let mut theta = vec![0.0; p];
    let Ok(eigen) = a.self_adjoint_eigen(Side::Lower) else {
        // Not reached for a finite symmetric matrix; no information is the safe answer.
        return Ok((theta, LinearSolver::Eigen));
    };
    let (u, s) = (eigen.U(), eigen.S().column_vector());
    let largest = (0..p).map(|i| s[i].abs()).fold(0.0, f64::max);
    let threshold = p as f64 * f64::EPSILON * largest;
    for i in 0..p {
        if s[i] > threshold {
            let projection: f64 = (0..p).map(|r| u[(r, i)] * b[r]).sum::<f64>() / s[i];
            for (r, t) in theta.iter_mut().enumerate() {
                *t += u[(r, i)] * projection;
            }
        }
    }
    Ok((theta, LinearSolver::Eigen))
}

/// θ = A⁻¹ b by the block Cholesky factorisation of a symmetric A whose only nonzero blocks
/// (q × q, q = `block`) are the diagonal ones D_j and their neighbours B_j = A_{j+1,j} (the
/// lower triangle of each block is read): L_0 = chol(D_0), Cᵀ_j = L_j⁻¹ B_jᵀ,
/// L_{j+1} = chol(D_{j+1} − C_j C_jᵀ), then the two block triangular solves. Sequential, in a
/// fixed order: the same bits for the same A on one machine. `None` when a block is not
/// numerically positive definite (or `block` does not divide A).
fn solve_block_tridiagonal(a: MatRef<'_, f64>, b: &[f64], block: usize) -> Option<Vec<f64>> {
    use faer::Mat;
    use faer::linalg::triangular_solve::{
        solve_lower_triangular_in_place, solve_upper_triangular_in_place,
    };
    let (p, q) = (b.len(), block);
    if q == 0 || p % q != 0 {
        return None;
    }
    let m = p / q;
    // L_j, and Cᵀ_j = L_j⁻¹ B_jᵀ (q × q each).
    let mut factors: Vec<Mat<f64>> = Vec::with_capacity(m);
    let mut couplings: Vec<Mat<f64>> = Vec::with_capacity(m.saturating_sub(1));
    let mut diagonal = a.submatrix(0, 0, q, q).to_owned();
    for j in 0..m {
        let l = diagonal.as_ref().llt(Side::Lower).ok()?.L().to_owned();
        if j + 1 < m {
            let mut coupling = a.submatrix((j + 1) * q, j * q, q, q).transpose().to_owned();
            solve_lower_triangular_in_place(l.as_ref(), coupling.as_mut(), Par::Seq);
            // D_{j+1} − C_j C_jᵀ, lower triangle only (what the next factorisation reads).
            diagonal = a.submatrix((j + 1) * q, (j + 1) * q, q, q).to_owned();
            triangular::matmul(
                diagonal.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Add,
                coupling.transpose(),
                BlockStructure::Rectangular,
                coupling.as_ref(),
                BlockStructure::Rectangular,
                -1.0,
                Par::Seq,
            );
            couplings.push(coupling);
        }
        factors.push(l);
    }
    // L y = b, block by block: y_j = L_j⁻¹ (b_j − C_{j−1} y_{j−1}).
    let mut y: Vec<Mat<f64>> = (0..m)
        .map(|j| Mat::from_fn(q, 1, |i, _| b[j * q + i]))
        .collect();
    for j in 0..m {
        if j > 0 {
            let (before, after) = y.split_at_mut(j);
            matmul(
                after[0].as_mut(),
                Accum::Add,
                couplings[j - 1].transpose(),
                before[j - 1].as_ref(),
                -1.0,
                Par::Seq,
            );
        }
        solve_lower_triangular_in_place(factors[j].as_ref(), y[j].as_mut(), Par::Seq);
    }
    // Lᵀ θ = y, backwards: θ_j = L_j⁻ᵀ (y_j − Cᵀ_j θ_{j+1}).
    for j in (0..m).rev() {
        if j + 1 < m {
            let (before, after) = y.split_at_mut(j + 1);
            matmul(
                before[j].as_mut(),
                Accum::Add,
                couplings[j].as_ref(),
                after[0].as_ref(),
                -1.0,
                Par::Seq,
            );
        }
        solve_upper_triangular_in_place(factors[j].transpose(), y[j].as_mut(), Par::Seq);
    }
    let theta: Vec<f64> = y
        .iter()
        .flat_map(|block| block.col(0).iter().copied().collect::<Vec<_>>())
        .collect();
    theta.iter().all(|x| x.is_finite()).then_some(theta)
}

/// Whether θ is finite and ‖Aθ − b‖∞ ≤ 10⁻⁸ (‖A‖∞‖θ‖∞ + ‖b‖∞) for the column-major
/// symmetric A: a Cholesky factorisation of a nearly singular matrix can succeed with tiny
/// positive pivots and give a θ that does not.
fn solves(a: &[f64], theta: &[f64], b: &[f64]) -> bool {
    let p = b.len();
    let theta_norm = theta.iter().map(|t| t.abs()).fold(0.0, f64::max);
    if !theta_norm.is_finite() {
        return false;
    }
    // A is symmetric, so row r of A is its column r: contiguous in the column-major layout.
    let (mut residual, mut a_norm) = (0.0f64, 0.0f64);
    for (r, column) in a.chunks_exact(p).enumerate() {
        let (mut row, mut row_norm) = (-b[r], 0.0);
        for (x, t) in column.iter().zip(theta) {
            row += x * t;
            row_norm += x.abs();
        }
        residual = residual.max(row.abs());
        a_norm = a_norm.max(row_norm);
    }
    let b_norm = b.iter().map(|x| x.abs()).fold(0.0, f64::max);
    residual <= 1e-8 * (a_norm * theta_norm + b_norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A symmetric positive definite block tridiagonal matrix (m blocks of q), column-major:
    /// Σ_r x_r x_rᵀ over rows x_r that are nonzero on two neighbouring blocks only, plus λI.
    fn block_tridiagonal(m: usize, q: usize, ridge: f64) -> Vec<f64> {
        let p = m * q;
        let mut a = vec![0.0; p * p];
        for r in 0..4 * p {
            let j = r % (m - 1).max(1);
            let x: Vec<f64> = (0..p)
                .map(|i| {
                    if i / q == j || i / q == j + 1 {
                        ((r * 31 + i * 17) % 23) as f64 / 11.0 - 1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            for c in 0..p {
                for i in 0..p {
                    a[c * p + i] += x[i] * x[c];
                }
            }
        }
        for i in 0..p {
            a[i * p + i] += ridge;
        }
        a
    }

    /// The block Cholesky solves the system: ‖Aθ − b‖∞ within 10⁻¹⁰ of the system's scale,
    /// and θ within 10⁻⁹ of faer's dense LLᵀ solution (the same factorisation in exact
    /// arithmetic, rounded in another order).
    #[test]
    fn the_block_cholesky_matches_the_dense_one() {
        for (m, q) in [(1, 4), (2, 3), (5, 7)] {
            let p = m * q;
            let a = block_tridiagonal(m, q, 0.5);
            let b: Vec<f64> = (0..p).map(|i| (i as f64 * 0.37).sin()).collect();
            let matrix = MatRef::from_column_major_slice(&a, p, p);
            let theta = solve_block_tridiagonal(matrix, &b, q).expect("positive definite");
            let dense = matrix
                .llt(Side::Lower)
                .unwrap()
                .solve(MatRef::from_column_major_slice(&b, p, 1));
            let scale = theta.iter().map(|t| t.abs()).fold(1.0, f64::max);
            for (i, t) in theta.iter().enumerate() {
                assert!(
                    (t - dense[(i, 0)]).abs() <= 1e-9 * scale,
                    "m {m} q {q} entry {i}"
                );
            }
            assert!(solves(&a, &theta, &b));
        }
    }

    /// A block that is not positive definite (a zero matrix without ridge) gives `None`, and
    /// the dense path then decides (here: the minimum-norm solution 0 by eigendecomposition).
    #[test]
    fn a_singular_block_falls_back_to_the_dense_path() {
        let (m, q) = (3, 2);
        let p = m * q;
        let a = vec![0.0; p * p];
        let b = vec![0.0; p];
        let matrix = MatRef::from_column_major_slice(&a, p, p);
        assert!(solve_block_tridiagonal(matrix, &b, q).is_none());
        let (theta, solver) = solve_symmetric(&a, &b, 0.0, q).unwrap();
        assert_eq!(solver, LinearSolver::Eigen);
        assert!(theta.iter().all(|&t| t == 0.0));
        assert!(
            solve_block_tridiagonal(matrix, &b, 4).is_none(),
            "4 does not divide 6"
        );
    }
}
