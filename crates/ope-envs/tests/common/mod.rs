//! Test-local policies (ope-envs cannot depend on ope-policies): the uniform random policy and a
//! softmax table for the gridworlds, and a state-independent Gaussian for the continuous domains.

#![allow(dead_code)]

use ope_core::Policy;
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

/// π(a | s) = 1 / n_actions.
pub(crate) struct Uniform {
    pub(crate) n_actions: usize,
}

impl Policy<usize, usize> for Uniform {
    type Workspace = ();
    fn workspace(&self) {}
    fn log_prob(&self, _state: &usize, action: &usize, _ws: &mut ()) -> f64 {
        if *action < self.n_actions {
            -(self.n_actions as f64).ln()
        } else {
            f64::NEG_INFINITY
        }
    }
    fn sample<R: Rng + ?Sized>(&self, _state: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        let action = rng.random_range(0..self.n_actions);
        (action, -(self.n_actions as f64).ln())
    }
}

/// π(a | s) = exp(θ[s, a]) / Σ_b exp(θ[s, b]), stored as row-major log-probabilities.
pub(crate) struct SoftmaxTable {
    pub(crate) n_actions: usize,
    pub(crate) log_probs: Vec<f64>,
}

impl SoftmaxTable {
    /// A table with every θ[s, a] drawn from N(0, scale²) with `rng`.
    pub(crate) fn random<R: Rng + ?Sized>(
        n_states: usize,
        n_actions: usize,
        scale: f64,
        rng: &mut R,
    ) -> Self {
        let mut log_probs = Vec::with_capacity(n_states * n_actions);
        for _ in 0..n_states {
            let row: Vec<f64> = (0..n_actions)
                .map(|_| scale * rng.sample::<f64, _>(StandardNormal))
                .collect();
            let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let log_normaliser = max + row.iter().map(|t| (t - max).exp()).sum::<f64>().ln();
            log_probs.extend(row.iter().map(|t| t - log_normaliser));
        }
        Self {
            n_actions,
            log_probs,
        }
    }

    pub(crate) fn probabilities(&self) -> Vec<f64> {
        self.log_probs.iter().map(|l| l.exp()).collect()
    }
}

impl Policy<usize, usize> for SoftmaxTable {
    type Workspace = ();
    fn workspace(&self) {}
    fn log_prob(&self, state: &usize, action: &usize, _ws: &mut ()) -> f64 {
        self.log_probs[state * self.n_actions + action]
    }
    fn sample<R: Rng + ?Sized>(&self, state: &usize, rng: &mut R, _ws: &mut ()) -> (usize, f64) {
        let row = &self.log_probs[state * self.n_actions..(state + 1) * self.n_actions];
        let u: f64 = rng.random();
        let mut cumulative = 0.0;
        for (action, log_prob) in row.iter().enumerate() {
            cumulative += log_prob.exp();
            if u < cumulative {
                return (action, *log_prob);
            }
        }
        (self.n_actions - 1, row[self.n_actions - 1])
    }
}

/// a ~ N(mean, std²), whatever the observation.
pub(crate) struct Gaussian {
    pub(crate) mean: f64,
    pub(crate) std: f64,
}

impl<O> Policy<O, [f64; 1]> for Gaussian {
    type Workspace = ();
    fn workspace(&self) {}
    fn log_prob(&self, _observation: &O, action: &[f64; 1], _ws: &mut ()) -> f64 {
        let z = (action[0] - self.mean) / self.std;
        -0.5 * z * z - self.std.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &O,
        rng: &mut R,
        ws: &mut (),
    ) -> ([f64; 1], f64) {
        let action = [self.mean + self.std * rng.sample::<f64, _>(StandardNormal)];
        (action, self.log_prob(observation, &action, ws))
    }
}

/// x rounded to 1e-9, so snapshots do not depend on the last bits of libm.
pub(crate) fn round9(x: f64) -> f64 {
    (x * 1e9).round() / 1e9
}
