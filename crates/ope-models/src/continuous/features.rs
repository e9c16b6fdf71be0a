//! The configuration of the regression models and their features of (observation, steps left):
//! a standardised observation, random Fourier features of it, and piecewise-linear "hat"
//! functions of the number of steps left.

use std::f64::consts::PI;

use ope_core::seeding::rng_for;
use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The affine map z_d = (o_d − offset_d) / scale_d that puts each observation component on a
/// unit scale before the features are computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Standardisation {
    /// What is subtracted from each component (usually its mean).
    pub offset: Vec<f64>,
    /// What each centred component is divided by (usually its standard deviation), > 0.
    pub scale: Vec<f64>,
}

impl Standardisation {
    /// The mean and standard deviation (population form, divisor n) of every component over
    /// `observations`; a component that never varies (standard deviation 0) gets scale 1.
    /// `None` when there are no observations.
    ///
    /// ```
    /// use ope_models::Standardisation;
    /// let s = Standardisation::of_observations(&[[1.0, 5.0], [3.0, 5.0]], 2).unwrap();
    /// assert_eq!(s.offset, [2.0, 5.0]);
    /// assert_eq!(s.scale, [1.0, 1.0]); // the second component is constant
    /// ```
    ///
    /// # Panics
    /// If an observation does not have `dim` components.
    pub fn of_observations<O: AsRef<[f64]>>(observations: &[O], dim: usize) -> Option<Self> {
        Self::of_iter(observations.iter().map(AsRef::as_ref), dim)
    }

    /// As [`Standardisation::of_observations`] for any sequence of observations (iterated
    /// twice: mean, then deviations).
    pub(crate) fn of_iter<'a, I>(observations: I, dim: usize) -> Option<Self>
    where
        I: Iterator<Item = &'a [f64]> + Clone,
    {
        let mut offset = vec![0.0; dim];
        let mut n = 0usize;
        for o in observations.clone() {
            assert_eq!(o.len(), dim, "an observation has the wrong length");
            for (sum, x) in offset.iter_mut().zip(o) {
                *sum += x;
            }
            n += 1;
        }
        if n == 0 {
            return None;
        }
        offset.iter_mut().for_each(|sum| *sum /= n as f64);
        let mut scale = vec![0.0; dim];
        for o in observations {
            for ((sum, x), m) in scale.iter_mut().zip(o).zip(&offset) {
                *sum += (x - m) * (x - m);
            }
        }
        for s in &mut scale {
            *s = (*s / n as f64).sqrt();
            if !(s.is_finite() && *s > 0.0) {
                *s = 1.0;
            }
        }
        Some(Self { offset, scale })
    }

    /// Checks that there are `dim` finite offsets and `dim` finite positive scales.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] naming `scaling`.
    pub fn validate(&self, dim: usize) -> Result<()> {
        let invalid = |reason: String| {
            Err(Error::InvalidParameter {
                name: "scaling",
                reason,
            })
        };
        if self.offset.len() != dim || self.scale.len() != dim {
            return invalid(format!(
                "the standardisation has {} offsets and {} scales, one per observation \
                 component ({dim}) expected",
                self.offset.len(),
                self.scale.len()
            ));
        }
        if let Some(d) = self.offset.iter().position(|x| !x.is_finite()) {
            return invalid(format!("offset {d} is not finite ({})", self.offset[d]));
        }
        if let Some(d) = self.scale.iter().position(|x| !(x.is_finite() && *x > 0.0)) {
            return invalid(format!(
                "scale {d} must be finite and positive, got {}",
                self.scale[d]
            ));
        }
        Ok(())
    }
}

/// Where a model's [`Standardisation`] comes from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObservationScaling {
    /// The mean and standard deviation of each component over the observations of all steps of
    /// the first non-empty batch given to `add_batch`
    /// ([`Standardisation::of_observations`]), fixed from then on. A fit on several batches then
    /// equals a fit on all the data at once given that standardisation as
    /// [`ObservationScaling::Fixed`].
    #[default]
    FirstBatch,
    /// A standardisation fixed in advance, for example from a pilot data set.
    Fixed(Standardisation),
}

/// Which state features multiply the action terms of a
/// [`RidgeActionValueModel`](crate::RidgeActionValueModel) (the state-value model ignores it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdvantageBasis {
    /// ψ_A(o) = (1, z): the action's effect is a quadratic in the standardised action whose
    /// coefficients are affine in the standardised observation (1 + D features per action
    /// term). About a third of the cost of [`AdvantageBasis::Full`] per step with the default
    /// features, and less of the variance removed (see the crate README).
    Affine,
    /// ψ_A(o) = ψ(o), all 1 + D + M observation features: rows of (1 + 2d)(1 + D + M) entries
    /// for d action components.
    #[default]
    Full,
}

/// The constants of the ridge-regression value models
/// ([`RidgeStateValueModel`](crate::RidgeStateValueModel),
/// [`RidgeActionValueModel`](crate::RidgeActionValueModel)).
///
/// **Features.** With z the standardised observation (D components, see
/// [`ObservationScaling`]) the observation features are
///
/// ψ(o) = (1, z_1, …, z_D, √2 cos(ω_1ᵀz + b_1), …, √2 cos(ω_Mᵀz + b_M)),
///
/// M = `n_fourier_features` random Fourier features of the Gaussian kernel
/// exp(−‖z − z'‖² / (2ℓ²)) (Rahimi & Recht 2007) with ℓ = `bandwidth`: ω_i ~ N(0, I/ℓ²),
/// b_i ~ U[0, 2π). They are crossed with m = `n_time_knots` hat functions of the steps left k,
/// h_j(k) = max(0, 1 − |k/Δ − j|) for j = 1..m, Δ = L/m: knots at k = Δ, 2Δ, …, L, linear in
/// between and down to 0 at k = 0. The state-value model is then
///
/// v̂_k(o) = Σ_j h_j(k) θ_jᵀ ψ(o),
///
/// with m·(1 + D + M) coefficients; the hats crossed with the constant feature are the plain
/// time basis. Every v̂_0 is 0, as [`ope_core::ValueModel`] requires, and a value function
/// that is a linear function of the observation times a piecewise-linear function of k with
/// those knots is represented exactly. With m = L the hats are indicators of each k (one
/// independent fit per time step).
///
/// **Fit.** θ minimises Σ_rows (y − v̂_k(o))² + λ‖θ‖², λ = `ridge`, over one row per recorded
/// step: its observation, its steps left and its return-to-go y_t = Σ_{t'≥t} γ^{t'−t} R_{t'}.
///
/// **Randomness.** ω_i and b_i come from their own generator `rng_for(seed, &[i])`: D standard
/// normals by Box–Muller, g = √(−2 ln(1 − u₁)) cos(2π u₂) for each (two uniforms u =
/// `random::<f64>()` per normal, with `libm`'s ln and cos), then b_i = 2π u. So the features
/// are the same on every machine, and a model with more features has the same first ones.
///
/// **Defaults** ([`ValueRegressionConfig::new`]): M = 64, ℓ = 2, m = min(5, L), λ = 100,
/// seed 0, [`ObservationScaling::FirstBatch`], [`AdvantageBasis::Full`]. Chosen on the shipped
/// evaluation policies of cart-pole swing-up and acrobot (the crate README has the numbers).
/// On cart-pole, ℓ between 1 and 4 and M = 128 keep the training R² of the state-value model
/// within 0.83–0.855, and 10 hats instead of 5 made the action-value model worse (DR at 0.96
/// instead of 0.88 of Monte Carlo's variance, both at λ = 1). The ridge matters for the action
/// terms: fitted on 500 trajectories (20,000–25,000 rows) with λ = 1 they overfit and DR's
/// variance exceeds Monte Carlo's (1.04 and 1.35 of it on cart-pole and acrobot), with λ = 100
/// it is 0.93 and 0.97; on 2,000 trajectories λ = 100 gives 0.85 and 0.73 against 0.88 and 0.78
/// with λ = 1. The standardised features are O(1), so λ = 100 shrinks only directions seen in
/// few rows.
///
/// ```
/// use ope_models::ValueRegressionConfig;
/// // Cart-pole swing-up: 4 observation components, horizon 50, γ = 1.
/// let config = ValueRegressionConfig::new(4, 50, 1.0).with_fourier_features(128, 1.5);
/// config.validate()?;
/// assert_eq!(config.n_state_features(), 5 * (1 + 4 + 128));
/// # Ok::<(), ope_models::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValueRegressionConfig {
    /// D, the number of observation components.
    pub observation_dim: usize,
    /// L, the domain's horizon: values are fitted for k = 1..=L steps left.
    pub horizon: usize,
    /// γ, the domain's discount, in \[0, 1\].
    pub discount: f64,
    /// M, the number of random Fourier features (0: features affine in z only).
    pub n_fourier_features: usize,
    /// ℓ > 0, the kernel's length scale in standardised units.
    pub bandwidth: f64,
    /// m ≥ 1, the number of hat functions of the steps left (at most L).
    pub n_time_knots: usize,
    /// λ ≥ 0, the ridge penalty on the coefficients.
    pub ridge: f64,
    /// Seeds the random Fourier features.
    pub seed: u64,
    /// Where the standardisation comes from.
    pub scaling: ObservationScaling,
    /// The state features of the action terms of the action-value model.
    pub advantage_basis: AdvantageBasis,
}

impl ValueRegressionConfig {
    /// The defaults (see the type's documentation) for D observation components, horizon L and
    /// discount γ; m = min(5, L).
    pub fn new(observation_dim: usize, horizon: usize, discount: f64) -> Self {
        Self {
            observation_dim,
            horizon,
            discount,
            n_fourier_features: 64,
            bandwidth: 2.0,
            n_time_knots: horizon.clamp(1, 5),
            ridge: 100.0,
            seed: 0,
            scaling: ObservationScaling::FirstBatch,
            advantage_basis: AdvantageBasis::Full,
        }
    }

    /// The same constants with M random Fourier features of length scale ℓ.
    pub fn with_fourier_features(self, n_fourier_features: usize, bandwidth: f64) -> Self {
        Self {
            n_fourier_features,
            bandwidth,
            ..self
        }
    }

    /// The same constants with m hat functions of the steps left.
    pub fn with_time_knots(self, n_time_knots: usize) -> Self {
        Self {
            n_time_knots,
            ..self
        }
    }

    /// The same constants with ridge penalty λ.
    pub fn with_ridge(self, ridge: f64) -> Self {
        Self { ridge, ..self }
    }

    /// The same constants with another seed for the random Fourier features.
    pub fn with_seed(self, seed: u64) -> Self {
        Self { seed, ..self }
    }

    /// The same constants with another source of the standardisation.
    pub fn with_scaling(self, scaling: ObservationScaling) -> Self {
        Self { scaling, ..self }
    }

    /// The same constants with other state features for the action terms.
    pub fn with_advantage_basis(self, advantage_basis: AdvantageBasis) -> Self {
        Self {
            advantage_basis,
            ..self
        }
    }

    /// 1 + D + M, the length of ψ(o).
    pub fn n_observation_features(&self) -> usize {
        1 + self.observation_dim + self.n_fourier_features
    }

    /// m·(1 + D + M), the number of coefficients of the state-value model.
    pub fn n_state_features(&self) -> usize {
        self.n_time_knots * self.n_observation_features()
    }

    /// Checks every constant.
    ///
    /// # Errors
    /// [`Error::InvalidParameter`] naming the field: no observation components, a zero
    /// horizon, a discount outside \[0, 1\], a bandwidth that is not finite and positive, no
    /// time knots or more than L, a ridge that is negative or not finite, or a fixed
    /// standardisation of the wrong length or with a non-finite offset or a non-positive scale.
    pub fn validate(&self) -> Result<()> {
        let invalid = |name, reason: String| Err(Error::InvalidParameter { name, reason });
        if self.observation_dim == 0 {
            return invalid(
                "observation_dim",
                "need at least one observation component, got 0".into(),
            );
        }
        if self.horizon == 0 {
            return invalid("horizon", "must allow at least one action, got 0".into());
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return invalid(
                "discount",
                format!("must lie in [0, 1], got {}", self.discount),
            );
        }
        if !(self.bandwidth.is_finite() && self.bandwidth > 0.0) {
            return invalid(
                "bandwidth",
                format!("must be finite and positive, got {}", self.bandwidth),
            );
        }
        if self.n_time_knots == 0 || self.n_time_knots > self.horizon {
            return invalid(
                "n_time_knots",
                format!(
                    "must lie in 1..={} (the horizon), got {}",
                    self.horizon, self.n_time_knots
                ),
            );
        }
        if !(self.ridge.is_finite() && self.ridge >= 0.0) {
            return invalid(
                "ridge",
                format!("must be finite and non-negative, got {}", self.ridge),
            );
        }
        if let ObservationScaling::Fixed(standardisation) = &self.scaling {
            standardisation.validate(self.observation_dim)?;
        }
        Ok(())
    }
}

/// ψ(o): the standardisation and the random frequencies and phases.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ObservationFeatures {
    dim: usize,
    /// ω transposed, D × M row-major: component d's contributions to all M arguments are one
    /// contiguous run.
    frequencies: Vec<f64>,
    /// b, M.
    phases: Vec<f64>,
    /// `None` until the first non-empty batch under [`ObservationScaling::FirstBatch`].
    standardisation: Option<Standardisation>,
    /// 1 / scale.
    inverse_scale: Vec<f64>,
    /// A hash of everything ψ depends on (seed, D, M, ℓ and the standardisation), 0 until the
    /// standardisation is known: feature rows computed for one model are reused by another
    /// only when the two agree.
    fingerprint: u64,
}

impl ObservationFeatures {
    /// The features of a validated configuration.
    pub(crate) fn new(config: &ValueRegressionConfig) -> Self {
        let (dim, m) = (config.observation_dim, config.n_fourier_features);
        let mut frequencies = vec![0.0; m * dim];
        let mut phases = Vec::with_capacity(m);
        for i in 0..m {
            let mut rng = rng_for(config.seed, &[i as u64]);
            for d in 0..dim {
                let (u1, u2): (f64, f64) = (rng.random(), rng.random());
                let normal = (-2.0 * libm::log(1.0 - u1)).sqrt() * libm::cos(2.0 * PI * u2);
                frequencies[d * m + i] = normal / config.bandwidth;
            }
            phases.push(2.0 * PI * rng.random::<f64>());
        }
        let mut features = Self {
            dim,
            frequencies,
            phases,
            standardisation: None,
            inverse_scale: Vec::new(),
            fingerprint: 0,
        };
        if let ObservationScaling::Fixed(standardisation) = &config.scaling {
            features.set_standardisation(standardisation.clone());
        }
        features
    }

    pub(crate) fn standardisation(&self) -> Option<&Standardisation> {
        self.standardisation.as_ref()
    }

    /// 1 + D + M, the length of ψ(o).
    pub(crate) fn width(&self) -> usize {
        1 + self.dim + self.phases.len()
    }

    /// See the field; 0 before the standardisation is known.
    pub(crate) fn fingerprint(&self) -> u64 {
        self.fingerprint
    }

    /// Fixes the standardisation (checked by the caller).
    pub(crate) fn set_standardisation(&mut self, standardisation: Standardisation) {
        self.inverse_scale = standardisation.scale.iter().map(|s| 1.0 / s).collect();
        let mut words = vec![self.dim as u64, self.phases.len() as u64];
        words.extend(
            self.frequencies
                .iter()
                .chain(&self.phases)
                .map(|x| x.to_bits()),
        );
        words.extend(
            standardisation
                .offset
                .iter()
                .chain(&standardisation.scale)
                .map(|x| x.to_bits()),
        );
        self.fingerprint = ope_core::seeding::derive_seed(0x5eed_f00d, &words) | 1;
        self.standardisation = Some(standardisation);
    }

    /// Writes ψ(o_i) into `rows[i·stride..i·stride + width]` for every observation, in one pass
    /// compiled for the widest SIMD instruction set the CPU has: the one function through which
    /// fitting and evaluation see the features, so they agree bit for bit, and the bits of a row
    /// depend only on its observation (not on the batch it is in, nor on the CPU). Arguments are
    /// accumulated as b_i + Σ_d ω_{id} z_d in the order of d.
    ///
    /// # Panics
    /// If there is no standardisation yet, an observation has the wrong length, or `rows` is
    /// shorter than `stride` times the number of observations.
    pub(crate) fn write_rows<'a>(
        &self,
        observations: impl IntoIterator<Item = &'a [f64]>,
        stride: usize,
        rows: &mut [f64],
    ) {
        let standardisation = self
            .standardisation
            .as_ref()
            .expect("the features are used only once the standardisation is known");
        let (dim, m) = (self.dim, self.phases.len());
        debug_assert!(stride >= self.width());
        let offset = &standardisation.offset;
        let mut rows = rows.chunks_exact_mut(stride);
        super::kernels::with_simd(
            #[inline(always)]
            || {
                for o in observations {
                    assert_eq!(
                        o.len(),
                        dim,
                        "an observation has {} components but the value model expects {dim}",
                        o.len()
                    );
                    let row = rows.next().expect("a row for every observation");
                    let (head, arguments) = row[..1 + dim + m].split_at_mut(1 + dim);
                    head[0] = 1.0;
                    for d in 0..dim {
                        head[1 + d] = (o[d] - offset[d]) * self.inverse_scale[d];
                    }
                    // b_i + ω_{i0} z_0 first (D ≥ 1), then the other components in order.
                    let z = head[1];
                    for ((argument, b), w) in arguments
                        .iter_mut()
                        .zip(&self.phases)
                        .zip(&self.frequencies[..m])
                    {
                        *argument = b + w * z;
                    }
                    for d in 1..dim {
                        let z = head[1 + d];
                        let omega = &self.frequencies[d * m..(d + 1) * m];
                        for (argument, w) in arguments.iter_mut().zip(omega) {
                            *argument += w * z;
                        }
                    }
                    super::kernels::sqrt2_cos_in_place(arguments);
                }
            },
        )
    }
}

/// The m hat functions of the steps left k: h_j(k) = max(0, 1 − |k·m/L − j|), j = 1..m,
/// stored as indices 0..m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TimeBasis {
    n_knots: usize,
    horizon: usize,
}

impl TimeBasis {
    pub(crate) fn new(config: &ValueRegressionConfig) -> Self {
        Self {
            n_knots: config.n_time_knots,
            horizon: config.horizon,
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.n_knots
    }

    /// The (at most two) hats not zero at k, as (index, weight); a weight of 0 marks an unused
    /// entry. In exact integer arithmetic: k·m/L = j + r/L with 0 ≤ r < L.
    pub(crate) fn active(&self, steps_left: usize) -> [(usize, f64); 2] {
        let scaled = steps_left * self.n_knots;
        let (j, r) = (scaled / self.horizon, scaled % self.horizon);
        let fraction = r as f64 / self.horizon as f64;
        match j {
            // Below the first knot: only hat 1, rising from 0 at k = 0.
            0 => [(0, fraction), (0, 0.0)],
            // At or beyond the last knot (k = L): hat m alone.
            j if j >= self.n_knots => [(self.n_knots - 1, 1.0), (0, 0.0)],
            j => [(j - 1, 1.0 - fraction), (j, fraction)],
        }
    }
}
