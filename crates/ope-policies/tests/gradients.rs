//! Gradient checks: every analytic gradient of both policy classes against central finite
//! differences, for seeded random parameters, observations and actions; the batched weighted
//! backward against the sum of single-sample gradients; single-sample against batched
//! log-densities.
//!
//! Error measure: ‖analytic − finite difference‖_∞ / ‖analytic‖_∞ < 1e-6. With step h = 1e-5
//! the central difference has truncation error O(h²) ≈ 1e-10 and rounding error
//! O(ε·|log π|/h) ≈ 1e-10, far below the bound, so a failure means a wrong gradient.

use ope_core::seeding::{SeedRng, rng_for};
use ope_core::{DifferentiablePolicy, Policy};
use ope_policies::{Activation, GaussianMlp, MlpConfig, MlpWorkspace, SoftmaxTable};
use rand::RngExt;
use rand_distr::StandardNormal;

const STEP: f64 = 1e-5;
const TOLERANCE: f64 = 1e-6;

/// ‖a − b‖_∞ / ‖a‖_∞, with the norm of `a` required to be non-negligible.
fn relative_error(analytic: &[f64], numeric: &[f64]) -> f64 {
    let scale = analytic.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    assert!(
        scale > 1e-8,
        "the gradient is too small to check ({scale:e})"
    );
    let diff = analytic
        .iter()
        .zip(numeric)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    diff / scale
}

/// The central-difference gradient of f at θ.
fn finite_difference(theta: &[f64], mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut point = theta.to_vec();
    (0..theta.len())
        .map(|k| {
            point[k] = theta[k] + STEP;
            let up = f(&point);
            point[k] = theta[k] - STEP;
            let down = f(&point);
            point[k] = theta[k];
            (up - down) / (2.0 * STEP)
        })
        .collect()
}

fn random_table(rng: &mut SeedRng, n_states: usize, n_actions: usize, tau: f64) -> SoftmaxTable {
    let theta = (0..n_states * n_actions)
        .map(|_| rng.random_range(-3.0..3.0))
        .collect();
    SoftmaxTable::new(n_states, n_actions, tau, theta).unwrap()
}

#[test]
fn softmax_table_gradient_matches_finite_differences() {
    for case in 0..40u64 {
        let mut rng = rng_for(11, &[case]);
        let n_states = rng.random_range(1..6);
        let n_actions = rng.random_range(2..6);
        let tau = [1.0, 0.5, 2.3][case as usize % 3];
        let table = random_table(&mut rng, n_states, n_actions, tau);
        let (s, a) = (
            rng.random_range(0..n_states),
            rng.random_range(0..n_actions),
        );
        let weight = rng.random_range(-2.0..2.0);
        let mut analytic = vec![0.0; table.n_parameters()];
        table.add_grad_log_prob(&s, &a, weight, &mut analytic, &mut ());
        let mut probe = table.clone();
        let numeric = finite_difference(table.parameters(), |theta| {
            probe.set_parameters(theta).unwrap();
            weight * probe.log_prob(&s, &a, &mut ())
        });
        let error = relative_error(&analytic, &numeric);
        assert!(error < TOLERANCE, "case {case}: relative error {error:e}");
    }
}

#[test]
fn softmax_table_batched_gradient_is_the_sum_of_single_gradients() {
    let mut rng = rng_for(12, &[]);
    let table = random_table(&mut rng, 7, 4, 1.0);
    let n = 300;
    let states: Vec<usize> = (0..n).map(|_| rng.random_range(0..7)).collect();
    let actions: Vec<usize> = (0..n).map(|_| rng.random_range(0..4)).collect();
    let weights: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut batched = vec![0.0; table.n_parameters()];
    table.add_weighted_grad_log_probs(&states, &actions, &weights, &mut batched, &mut ());
    let mut summed = vec![0.0; table.n_parameters()];
    for i in 0..n {
        let mut single = vec![0.0; table.n_parameters()];
        table.add_grad_log_prob(&states[i], &actions[i], weights[i], &mut single, &mut ());
        summed.iter_mut().zip(&single).for_each(|(s, g)| *s += g);
    }
    assert!(relative_error(&summed, &batched) < 1e-12);
}

/// Architectures to check: the default, the acrobot's input size, several action dimensions,
/// no hidden layer, and ReLU.
fn configs() -> Vec<MlpConfig> {
    vec![
        MlpConfig::new(4, 1),
        MlpConfig::new(6, 1),
        MlpConfig::new(3, 3).with_hidden_sizes([8, 5, 4]),
        MlpConfig::new(2, 2).with_hidden_sizes([]),
        MlpConfig::new(5, 2)
            .with_hidden_sizes([16])
            .with_activation(Activation::Relu),
    ]
}

/// A policy with every parameter random: Glorot weights scaled up so the tanh units leave
/// their linear range, biases in ±0.5 and log σ in [−1, 0.5].
fn random_mlp(rng: &mut SeedRng, config: MlpConfig) -> GaussianMlp {
    let mut policy = GaussianMlp::new(config, rng).unwrap();
    let log_std_offset = policy.log_std_offset();
    let theta: Vec<f64> = policy
        .parameters()
        .iter()
        .enumerate()
        .map(|(k, &w)| {
            if k >= log_std_offset {
                rng.random_range(-1.0..0.5)
            } else if w == 0.0 {
                rng.random_range(-0.5..0.5) // a bias
            } else {
                2.0 * w
            }
        })
        .collect();
    policy.set_parameters(&theta).unwrap();
    policy
}

fn random_vector(rng: &mut SeedRng, len: usize, half_width: f64) -> Vec<f64> {
    (0..len)
        .map(|_| rng.random_range(-half_width..half_width))
        .collect()
}

/// With ReLU a finite difference is wrong if it straddles a kink; pre-activations are
/// continuous in θ, so a sample whose every hidden unit is at least 1e-3 from 0 is safe.
fn relu_safe(policy: &GaussianMlp, observation: &[f64]) -> bool {
    if policy.config().activation != Activation::Relu {
        return true;
    }
    let config = policy.config();
    let (d_in, width) = (config.observation_dim, config.hidden_sizes[0]);
    let theta = policy.parameters();
    (0..width).all(|j| {
        let z = theta[d_in * width + j]
            + (0..d_in)
                .map(|i| observation[i] * theta[i * width + j])
                .sum::<f64>();
        z.abs() > 1e-3
    })
}

#[test]
fn gaussian_mlp_gradient_matches_finite_differences() {
    for (c, config) in configs().into_iter().enumerate() {
        let mut checked = 0;
        for case in 0..12u64 {
            let mut rng = rng_for(21, &[c as u64, case]);
            let policy = random_mlp(&mut rng, config.clone());
            let observation = random_vector(&mut rng, config.observation_dim, 2.0);
            if !relu_safe(&policy, &observation) {
                continue;
            }
            let action = random_vector(&mut rng, config.action_dim, 3.0);
            let weight = rng.random_range(0.5..2.0);
            let mut workspace = MlpWorkspace::default();
            let mut analytic = vec![0.0; policy.n_parameters()];
            policy.add_grad_log_prob(&observation, &action, weight, &mut analytic, &mut workspace);
            let mut probe = policy.clone();
            let numeric = finite_difference(policy.parameters(), |theta| {
                probe.set_parameters(theta).unwrap();
                weight * probe.log_prob(&observation, &action, &mut workspace)
            });
            let error = relative_error(&analytic, &numeric);
            assert!(
                error < TOLERANCE,
                "config {c}, case {case}: relative error {error:e}"
            );
            checked += 1;
        }
        assert!(checked >= 6, "config {c}: only {checked} ReLU-safe cases");
    }
}

/// A batch of `n` random observations and actions near the policy's means.
fn random_batch(
    rng: &mut SeedRng,
    policy: &GaussianMlp,
    n: usize,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<f64>) {
    let config = policy.config();
    let observations: Vec<Vec<f64>> = (0..n)
        .map(|_| random_vector(rng, config.observation_dim, 2.0))
        .collect();
    let actions: Vec<Vec<f64>> = (0..n)
        .map(|_| {
            (0..config.action_dim)
                .map(|_| rng.sample::<f64, _>(StandardNormal))
                .collect()
        })
        .collect();
    let weights = random_vector(rng, n, 1.0);
    (observations, actions, weights)
}

/// The weighted batched backward equals the sum of single-sample gradients bit for bit: every
/// gradient entry accumulates the rows in the same order.
#[test]
fn gaussian_mlp_batched_backward_is_the_sum_of_single_gradients() {
    for (c, config) in configs().into_iter().enumerate() {
        let mut rng = rng_for(22, &[c as u64]);
        let policy = random_mlp(&mut rng, config);
        let (observations, actions, weights) = random_batch(&mut rng, &policy, 37);
        let mut workspace = MlpWorkspace::default();
        let mut batched = vec![0.0; policy.n_parameters()];
        policy.add_weighted_grad_log_probs(
            &observations,
            &actions,
            &weights,
            &mut batched,
            &mut workspace,
        );
        let mut summed = vec![0.0; policy.n_parameters()];
        for i in 0..observations.len() {
            policy.add_grad_log_prob(
                &observations[i],
                &actions[i],
                weights[i],
                &mut summed,
                &mut workspace,
            );
        }
        assert_eq!(batched, summed, "config {c}");
    }
}

/// Single-sample and batched log-densities are bit-identical, whatever the grouping of rows
/// into batches.
#[test]
fn gaussian_mlp_batched_log_probs_match_single_ones() {
    let mut rng = rng_for(23, &[]);
    let policy = random_mlp(&mut rng, MlpConfig::new(4, 1));
    let (observations, actions, _) = random_batch(&mut rng, &policy, 101);
    let mut workspace = MlpWorkspace::default();
    let single: Vec<f64> = observations
        .iter()
        .zip(&actions)
        .map(|(o, a)| policy.log_prob(o, a, &mut workspace))
        .collect();
    for group in [101, 50, 13, 8, 7, 1] {
        let mut batched = vec![0.0; observations.len()];
        for ((o, a), out) in observations
            .chunks(group)
            .zip(actions.chunks(group))
            .zip(batched.chunks_mut(group))
        {
            policy.log_prob_batch(o, a, out, &mut workspace);
        }
        assert_eq!(batched, single, "groups of {group}");
    }
}

#[test]
fn mean_kl_gradient_matches_finite_differences() {
    for (c, config) in configs().into_iter().enumerate().take(4) {
        let mut rng = rng_for(24, &[c as u64]);
        let old = random_mlp(&mut rng, config.clone());
        let new = random_mlp(&mut rng, config);
        let (observations, _, _) = random_batch(&mut rng, &old, 9);
        let mut workspace = MlpWorkspace::default();
        let mut analytic = vec![0.0; new.n_parameters()];
        new.add_kl_gradient(&old, &observations, &mut analytic, &mut workspace);
        let mut probe = new.clone();
        let numeric = finite_difference(new.parameters(), |theta| {
            probe.set_parameters(theta).unwrap();
            old.mean_kl_divergence(&probe, &observations, &mut workspace)
        });
        let error = relative_error(&analytic, &numeric);
        assert!(error < TOLERANCE, "config {c}: relative error {error:e}");
    }
}

/// F v is the derivative of ∇θ' KL(πθ ‖ πθ') at θ' = θ in the direction v: compare with the
/// central difference of the analytic KL gradient (itself checked above).
#[test]
fn fisher_vector_product_matches_finite_differences_of_the_kl_gradient() {
    for (c, config) in configs().into_iter().enumerate().take(4) {
        let mut rng = rng_for(25, &[c as u64]);
        let policy = random_mlp(&mut rng, config.clone());
        let (observations, _, _) = random_batch(&mut rng, &policy, 23);
        let direction = random_vector(&mut rng, policy.n_parameters(), 1.0);
        let mut workspace = MlpWorkspace::default();
        let mut analytic = vec![0.0; policy.n_parameters()];
        policy.fisher_vector_product(&observations, &direction, &mut analytic, &mut workspace);
        let kl_gradient_at = |sign: f64, workspace: &mut _| {
            let theta: Vec<f64> = policy
                .parameters()
                .iter()
                .zip(&direction)
                .map(|(t, v)| t + sign * STEP * v)
                .collect();
            let mut moved = policy.clone();
            moved.set_parameters(&theta).unwrap();
            let mut grad = vec![0.0; policy.n_parameters()];
            moved.add_kl_gradient(&policy, &observations, &mut grad, workspace);
            grad
        };
        let (up, down) = (
            kl_gradient_at(1.0, &mut workspace),
            kl_gradient_at(-1.0, &mut workspace),
        );
        let numeric: Vec<f64> = up
            .iter()
            .zip(&down)
            .map(|(u, d)| (u - d) / (2.0 * STEP))
            .collect();
        let error = relative_error(&analytic, &numeric);
        assert!(error < TOLERANCE, "config {c}: relative error {error:e}");
        // F is symmetric positive semi-definite: vᵀ F v ≥ 0.
        let quadratic: f64 = analytic.iter().zip(&direction).map(|(f, v)| f * v).sum();
        assert!(quadratic >= 0.0);
    }
}

/// A workspace reused across Fisher-vector products (as conjugate gradient does) gives the bits
/// of a fresh one: when it holds the same rows and θ (its forward pass is then reused), after
/// θ changes, after other rows of the same count, and after another pass overwrote its means.
#[test]
fn fisher_vector_products_on_a_reused_workspace_equal_fresh_ones() {
    let mut rng = rng_for(26, &[]);
    let policy = random_mlp(&mut rng, configs()[0].clone());
    let (observations, actions, _) = random_batch(&mut rng, &policy, 19);
    let (other_rows, _, _) = random_batch(&mut rng, &policy, 19);
    let mut moved = policy.clone();
    let theta: Vec<f64> = policy.parameters().iter().map(|t| t + 0.01).collect();
    moved.set_parameters(&theta).unwrap();
    let n = policy.n_parameters();
    let fresh = |policy: &GaussianMlp, rows: &[Vec<f64>], v: &[f64]| {
        let mut out = vec![0.0; n];
        policy.fisher_vector_product(rows, v, &mut out, &mut MlpWorkspace::default());
        out
    };
    let mut workspace = MlpWorkspace::default();
    let reused =
        |workspace: &mut MlpWorkspace, policy: &GaussianMlp, rows: &[Vec<f64>], v: &[f64]| {
            let mut out = vec![0.0; n];
            policy.fisher_vector_product(rows, v, &mut out, workspace);
            out
        };
    let bits = |x: Vec<f64>| x.into_iter().map(f64::to_bits).collect::<Vec<_>>();
    let (v, w) = (
        random_vector(&mut rng, n, 1.0),
        random_vector(&mut rng, n, 1.0),
    );
    assert_eq!(
        bits(reused(&mut workspace, &policy, &observations, &v)),
        bits(fresh(&policy, &observations, &v))
    );
    assert_eq!(
        bits(reused(&mut workspace, &policy, &observations, &w)),
        bits(fresh(&policy, &observations, &w))
    );
    assert_eq!(
        bits(reused(&mut workspace, &moved, &observations, &w)),
        bits(fresh(&moved, &observations, &w))
    );
    assert_eq!(
        bits(reused(&mut workspace, &moved, &other_rows, &v)),
        bits(fresh(&moved, &other_rows, &v))
    );
    let mut log_probs = vec![0.0; 19];
    policy.log_prob_batch(&other_rows, &actions, &mut log_probs, &mut workspace);
    assert_eq!(
        bits(reused(&mut workspace, &moved, &other_rows, &w)),
        bits(fresh(&moved, &other_rows, &w))
    );
    // The products differ between θ and the moved θ, so the comparisons above can fail.
    assert_ne!(
        bits(fresh(&policy, &observations, &w)),
        bits(fresh(&moved, &observations, &w))
    );
}
