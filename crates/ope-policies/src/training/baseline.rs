//! rllab's linear feature baseline: a ridge regression of the discounted return-to-go on
//! hand-made features of the observation and the time step, refitted after every TRPO batch.

use crate::training::linalg::cholesky_solve;
use crate::{Error, Result};

/// The settings of a [`LinearFeatureBaseline`]; the defaults are rllab's (SPEC §6).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearBaselineConfig {
    /// The ridge added to the diagonal of the normal equations (default 1e-5).
    pub ridge: f64,
    /// Observations are clipped to ±this before the features are formed (default 10).
    pub observation_clip: f64,
    /// The time step t enters as t / time_scale (default 100).
    pub time_scale: f64,
    /// If the regularised normal equations cannot be solved, the ridge is multiplied by 10 and
    /// the solve retried, at most this many times (rllab's loop; default 5).
    pub max_ridge_increases: usize,
}

impl Default for LinearBaselineConfig {
    fn default() -> Self {
        Self {
            ridge: 1e-5,
            observation_clip: 10.0,
            time_scale: 100.0,
            max_ridge_increases: 5,
        }
    }
}

/// b(o, t) = wᵀ φ(o, t) with φ(o, t) = [ô, ô², τ, τ², τ³, 1], ô = clip(o, ±10) componentwise
/// and τ = t / 100: 2·d + 4 features for a d-dimensional observation.
///
/// [`fit`](Self::fit) solves the ridge-regularised normal equations
/// (ΦᵀΦ + ridge·I) w = Φᵀ y over every step of a batch of paths, y the discounted return-to-go,
/// by a Cholesky factorisation. Before the first fit the baseline predicts 0 (as rllab's does).
///
/// ```
/// use ope_policies::training::{LinearBaselineConfig, LinearFeatureBaseline};
///
/// // One-dimensional observations; returns that are exactly 3 − 2·(t/100).
/// let mut baseline = LinearFeatureBaseline::new(1, LinearBaselineConfig { ridge: 0.0, ..Default::default() });
/// let observations: Vec<[f64; 1]> = (0..20).map(|t| [(t as f64 * 0.7).sin()]).collect();
/// let returns: Vec<f64> = (0..20).map(|t| 3.0 - 2.0 * t as f64 / 100.0).collect();
/// baseline.fit([(&observations[..], &returns[..])])?;
/// let mut predicted = vec![0.0; 20];
/// baseline.predict(&observations, &mut predicted);
/// assert!(predicted.iter().zip(&returns).all(|(p, y)| (p - y).abs() < 1e-8));
/// # Ok::<(), ope_policies::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct LinearFeatureBaseline {
    config: LinearBaselineConfig,
    observation_dim: usize,
    coefficients: Option<Vec<f64>>,
    /// Scratch: the features of one step.
    features: Vec<f64>,
}

impl LinearFeatureBaseline {
    /// An unfitted baseline for observations of length `observation_dim`.
    pub fn new(observation_dim: usize, config: LinearBaselineConfig) -> Self {
        Self {
            config,
            observation_dim,
            coefficients: None,
            features: vec![0.0; 2 * observation_dim + 4],
        }
    }

    /// 2·d + 4, the number of features.
    pub fn n_features(&self) -> usize {
        2 * self.observation_dim + 4
    }

    /// The fitted coefficients w, in feature order; `None` before the first fit.
    pub fn coefficients(&self) -> Option<&[f64]> {
        self.coefficients.as_deref()
    }

    /// Writes φ(o, t) into `out` (length [`n_features`](Self::n_features)).
    ///
    /// # Panics
    /// If the observation or `out` has the wrong length.
    pub fn features(&self, observation: &[f64], t: usize, out: &mut [f64]) {
        let d = self.observation_dim;
        assert_eq!(observation.len(), d, "observation length");
        assert_eq!(out.len(), 2 * d + 4, "feature buffer length");
        let clip = self.config.observation_clip;
        for (i, &o) in observation.iter().enumerate() {
            let o = o.clamp(-clip, clip);
            out[i] = o;
            out[d + i] = o * o;
        }
        let tau = t as f64 / self.config.time_scale;
        out[2 * d] = tau;
        out[2 * d + 1] = tau * tau;
        out[2 * d + 2] = tau * tau * tau;
        out[2 * d + 3] = 1.0;
    }

    /// Writes b(o_t, t) for the observations o_0, o_1, … of one path into `out` (0 before the
    /// first fit).
    ///
    /// # Panics
    /// If `out.len() != observations.len()` or an observation has the wrong length.
    pub fn predict<O: AsRef<[f64]>>(&self, observations: &[O], out: &mut [f64]) {
        assert_eq!(observations.len(), out.len(), "one prediction per step");
        let Some(w) = &self.coefficients else {
            out.fill(0.0);
            return;
        };
        let mut features = vec![0.0; self.n_features()];
        for (t, (observation, prediction)) in observations.iter().zip(out).enumerate() {
            self.features(observation.as_ref(), t, &mut features);
            *prediction = crate::training::linalg::dot(w, &features);
        }
    }

    /// Refits w to the steps of `paths`, each given as its observations and its discounted
    /// returns-to-go (one per observation).
    ///
    /// # Errors
    /// [`Error::Training`] if a path's returns and observations differ in length, a return is
    /// not finite, there are no steps, or the equations stay unsolvable after the ridge
    /// increases; the previous coefficients are then kept.
    pub fn fit<'a, O, I>(&mut self, paths: I) -> Result<()>
    where
        O: AsRef<[f64]> + 'a,
        I: IntoIterator<Item = (&'a [O], &'a [f64])>,
    {
        let n = self.n_features();
        let fail = |reason: String| Error::Training {
            algorithm: "linear baseline",
            reason,
        };
        let mut gram = vec![0.0; n * n];
        let mut moment = vec![0.0; n];
        let mut features = std::mem::take(&mut self.features);
        let mut n_steps = 0usize;
        for (p, (observations, returns)) in paths.into_iter().enumerate() {
            if observations.len() != returns.len() {
                self.features = features;
                return Err(fail(format!(
                    "path {p} has {} observations but {} returns",
                    observations.len(),
                    returns.len()
                )));
            }
            for (t, (observation, &y)) in observations.iter().zip(returns).enumerate() {
                if !y.is_finite() {
                    self.features = features;
                    return Err(fail(format!(
                        "path {p}, step {t}: the return {y} is not finite"
                    )));
                }
                self.features(observation.as_ref(), t, &mut features);
                for i in 0..n {
                    let fi = features[i];
                    for j in 0..=i {
                        gram[i * n + j] += fi * features[j];
                    }
                    moment[i] += fi * y;
                }
                n_steps += 1;
            }
        }
        self.features = features;
        if n_steps == 0 {
            return Err(fail("no steps to fit".to_owned()));
        }
        let mut ridge = self.config.ridge;
        for _ in 0..=self.config.max_ridge_increases {
            if let Some(w) = cholesky_solve(&gram, n, &moment, ridge) {
                self.coefficients = Some(w);
                return Ok(());
            }
            ridge = if ridge > 0.0 { ridge * 10.0 } else { 1e-5 };
        }
        Err(fail(format!(
            "the normal equations over {n_steps} steps are singular even with ridge {:e}",
            ridge / 10.0
        )))
    }
}
