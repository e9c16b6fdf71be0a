//! Test fixtures shared by the ope-core integration tests: a small random tabular MDP, a
//! softmax policy written here (ope-core has no policy classes), and exhaustive enumeration of
//! every trajectory with its probability.

#![allow(dead_code, unreachable_pub)]

use ope_core::OffPolicyStep;
use ope_core::seeding::rng_for;
use rand::RngExt;

/// A tabular MDP small enough to enumerate: rewards depend on (s, a, s').
pub struct TinyMdp {
    pub n_states: usize,
    pub n_actions: usize,
    pub horizon: usize,
    pub start: usize,
    pub terminal: Vec<bool>,
    /// p[s][a][s']
    pub p: Vec<Vec<Vec<f64>>>,
    /// r[s][a][s']
    pub r: Vec<Vec<Vec<f64>>>,
}

impl TinyMdp {
    /// A random MDP with `n_states` states (the last terminal), from a fixed seed.
    pub fn random(n_states: usize, n_actions: usize, horizon: usize, seed: u64) -> Self {
        let mut rng = rng_for(seed, &[]);
        let mut p = vec![vec![vec![0.0; n_states]; n_actions]; n_states];
        let mut r = p.clone();
        for s in 0..n_states {
            for a in 0..n_actions {
                let raw: Vec<f64> = (0..n_states).map(|_| rng.random::<f64>() + 0.05).collect();
                let total: f64 = raw.iter().sum();
                for s2 in 0..n_states {
                    p[s][a][s2] = raw[s2] / total;
                    r[s][a][s2] = rng.random_range(-2.0..3.0);
                }
            }
        }
        let mut terminal = vec![false; n_states];
        terminal[n_states - 1] = true;
        Self {
            n_states,
            n_actions,
            horizon,
            start: 0,
            terminal,
            p,
            r,
        }
    }
}

/// A softmax policy π(a|s) ∝ exp θ[s][a], written independently of ope-policies.
#[derive(Clone)]
pub struct Softmax {
    pub theta: Vec<Vec<f64>>,
}

impl Softmax {
    pub fn random(n_states: usize, n_actions: usize, scale: f64, seed: u64) -> Self {
        let mut rng = rng_for(seed, &[]);
        let theta = (0..n_states)
            .map(|_| {
                (0..n_actions)
                    .map(|_| scale * (rng.random::<f64>() - 0.5))
                    .collect()
            })
            .collect();
        Self { theta }
    }

    pub fn prob(&self, s: usize, a: usize) -> f64 {
        let row = &self.theta[s];
        let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = row.iter().map(|t| (t - max).exp()).sum();
        (row[a] - max).exp() / z
    }

    /// ∂ log π(a|s) / ∂θ[s'][a'], flattened as s'·A + a'.
    pub fn score(&self, s: usize, a: usize) -> Vec<f64> {
        let n_actions = self.theta[0].len();
        let mut g = vec![0.0; self.theta.len() * n_actions];
        for b in 0..n_actions {
            g[s * n_actions + b] = if a == b { 1.0 } else { 0.0 } - self.prob(s, b);
        }
        g
    }
}

/// One enumerated trajectory: its (s, a, s', r) steps and its probability under a policy.
pub struct Enumerated {
    pub steps: Vec<(usize, usize, usize, f64)>,
    pub probability: f64,
}

/// Every trajectory of `mdp` under `policy`, each with its probability.
pub fn enumerate(mdp: &TinyMdp, policy: &Softmax) -> Vec<Enumerated> {
    let mut out = Vec::new();
    let mut prefix = Vec::new();
    walk(mdp, policy, mdp.start, 1.0, &mut prefix, &mut out);
    out
}

fn walk(
    mdp: &TinyMdp,
    policy: &Softmax,
    s: usize,
    probability: f64,
    prefix: &mut Vec<(usize, usize, usize, f64)>,
    out: &mut Vec<Enumerated>,
) {
    if prefix.len() == mdp.horizon || (!prefix.is_empty() && mdp.terminal[s]) {
        out.push(Enumerated {
            steps: prefix.clone(),
            probability,
        });
        return;
    }
    for a in 0..mdp.n_actions {
        for s2 in 0..mdp.n_states {
            let p = probability * policy.prob(s, a) * mdp.p[s][a][s2];
            prefix.push((s, a, s2, mdp.r[s][a][s2]));
            walk(mdp, policy, s2, p, prefix, out);
            prefix.pop();
        }
    }
}

/// A time-indexed model for DR: arbitrary q̂ and the v̂ consistent with it under πe,
/// v̂(s, n) = Σ_a πe(a|s) q̂(s, a, n), zero with no steps left and at terminal states.
pub struct ArbitraryModel {
    /// q[n][s][a] for n steps left.
    pub q: Vec<Vec<Vec<f64>>>,
    pub v: Vec<Vec<f64>>,
}

impl ArbitraryModel {
    pub fn random(mdp: &TinyMdp, evaluation: &Softmax, seed: u64) -> Self {
        let mut rng = rng_for(seed, &[]);
        let mut q = vec![vec![vec![0.0; mdp.n_actions]; mdp.n_states]; mdp.horizon + 1];
        let mut v = vec![vec![0.0; mdp.n_states]; mdp.horizon + 1];
        for n in 1..=mdp.horizon {
            for s in 0..mdp.n_states {
                if mdp.terminal[s] {
                    continue;
                }
                for a in 0..mdp.n_actions {
                    q[n][s][a] = rng.random_range(-4.0..4.0);
                    v[n][s] += evaluation.prob(s, a) * q[n][s][a];
                }
            }
        }
        Self { q, v }
    }
}

/// The estimator input of an enumerated trajectory.
pub fn off_policy_steps(
    h: &Enumerated,
    evaluation: &Softmax,
    behavior: &Softmax,
    model: Option<&ArbitraryModel>,
    horizon: usize,
) -> Vec<OffPolicyStep> {
    h.steps
        .iter()
        .enumerate()
        .map(|(t, &(s, a, _, r))| OffPolicyStep {
            reward: r,
            log_ratio: evaluation.prob(s, a).ln() - behavior.prob(s, a).ln(),
            v_hat: model.map_or(0.0, |m| m.v[horizon - t][s]),
            q_hat: model.map_or(0.0, |m| m.q[horizon - t][s][a]),
        })
        .collect()
}

/// ρ(π) = Σ_h p_π(h) g(h), by enumeration.
pub fn exact_value(mdp: &TinyMdp, policy: &Softmax, discount: f64) -> f64 {
    enumerate(mdp, policy)
        .iter()
        .map(|h| {
            let g: f64 = h
                .steps
                .iter()
                .enumerate()
                .map(|(t, st)| discount.powi(t as i32) * st.3)
                .sum();
            h.probability * g
        })
        .sum()
}
