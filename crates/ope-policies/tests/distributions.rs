//! The policies are the distributions they claim to be: sampling frequencies, moments and
//! closed forms against values worked out by hand, with statistical bounds stated.
//!
//! Statistical tests use fixed seeds and 6-standard-deviation bounds: a correct sampler exceeds
//! one with probability below 2e-9 per check, so they never flake, while any error in a
//! probability larger than the bound (about 0.2 % absolute here) fails.

use ope_core::seeding::rng_for;
use ope_core::{DifferentiablePolicy, Policy};
use ope_policies::{GaussianMlp, MlpConfig, MlpWorkspace, SoftmaxTable};

#[test]
fn softmax_probabilities_are_worked_out_by_hand() {
    // Row 0: θ = (0, ln 2, ln 3, ln 4) → π = (1, 2, 3, 4)/10. Row 1 at τ = 2: θ = (0, 2 ln 3)
    // → θ/τ = (0, ln 3) → π = (1/4, 3/4).
    let theta = vec![
        0.0,
        2f64.ln(),
        3f64.ln(),
        4f64.ln(),
        0.0,
        2.0 * 3f64.ln(),
        0.0,
        0.0,
    ];
    let table = SoftmaxTable::new(2, 4, 1.0, theta.clone()).unwrap();
    for (p, expected) in table.probabilities(0).iter().zip([0.1, 0.2, 0.3, 0.4]) {
        assert!((p - expected).abs() < 1e-15);
    }
    let hot = SoftmaxTable::new(2, 4, 2.0, theta).unwrap();
    // Row 0 at τ = 2: π ∝ (1, √2, √3, 2), Σ = 3 + √2 + √3 = 6.146264...
    let sum = 3.0 + 2f64.sqrt() + 3f64.sqrt();
    assert!((hot.probabilities(0)[3] - 2.0 / sum).abs() < 1e-15);
    // Row 1 at τ = 2: θ/τ = (0, ln 3, 0, 0) → π = (1, 3, 1, 1)/6.
    assert!((hot.probabilities(1)[1] - 0.5).abs() < 1e-15);
    assert!((hot.log_prob(&1, &0, &mut ()) - (1.0f64 / 6.0).ln()).abs() < 1e-15);
    // Out of range: −inf, as documented.
    assert_eq!(table.log_prob(&0, &4, &mut ()), f64::NEG_INFINITY);
    assert_eq!(table.log_prob(&2, &0, &mut ()), f64::NEG_INFINITY);
    assert_eq!(table.probability_matrix().len(), 8);
}

#[test]
fn softmax_is_stable_for_huge_preferences() {
    // θ = (1000, 999, −1000): exp(1000) overflows, but log-sum-exp gives
    // π(0) = 1/(1 + e^−1 + e^−2000) = 0.7310585786..., π(1) = e^−1 π(0), π(2) = e^−2000 π(0) = 0.
    let table = SoftmaxTable::new(1, 3, 1.0, vec![1000.0, 999.0, -1000.0]).unwrap();
    let p = table.probabilities(0);
    assert!((p[0] - 1.0 / (1.0 + (-1f64).exp())).abs() < 1e-15);
    assert!((p[1] - (-1f64).exp() / (1.0 + (-1f64).exp())).abs() < 1e-15);
    assert_eq!(p[2], 0.0);
    let log_p2 = table.log_prob(&0, &2, &mut ());
    assert!((log_p2 - (-2000.0 - (1.0 + (-1f64).exp()).ln())).abs() < 1e-9);
    // The zero-probability action is never drawn.
    let mut rng = rng_for(1, &[]);
    assert!((0..10_000).all(|_| table.sample(&0, &mut rng, &mut ()).0 != 2));
}

#[test]
fn softmax_sampling_frequencies_match_probabilities() {
    // π(·|0) = (0.1, 0.2, 0.3, 0.4, ≈1e-22); π(·|1) uniform over 5 actions.
    let mut theta = vec![0.0, 2f64.ln(), 3f64.ln(), 4f64.ln(), -50.0];
    theta.extend([0.0; 5]);
    let table = SoftmaxTable::new(2, 5, 1.0, theta).unwrap();
    let draws = 200_000;
    for state in 0..2 {
        let mut rng = rng_for(2, &[state as u64]);
        let mut counts = [0usize; 5];
        for _ in 0..draws {
            let (action, log_prob) = table.sample(&state, &mut rng, &mut ());
            assert_eq!(log_prob, table.log_prob(&state, &action, &mut ()));
            counts[action] += 1;
        }
        for (action, &count) in counts.iter().enumerate() {
            let p = table.probabilities(state)[action];
            let sd = (draws as f64 * p * (1.0 - p)).sqrt();
            let expected = draws as f64 * p;
            // 6 sd, and at least one count of slack for p ≈ 0.
            assert!(
                (count as f64 - expected).abs() <= 6.0 * sd + 1.0,
                "state {state}, action {action}: {count} draws, expected {expected:.1} ± {sd:.1}"
            );
        }
    }
}

#[test]
fn softmax_kl_is_worked_out_by_hand() {
    // π = (3/4, 1/4) against uniform: KL = ¾ ln(3/2) + ¼ ln(1/2) = 0.1308120... and the
    // reverse KL = ½ ln(2/3) + ½ ln 2 = ½ ln(4/3) = 0.1438410...
    let skewed = SoftmaxTable::new(1, 2, 1.0, vec![3f64.ln(), 0.0]).unwrap();
    let uniform = SoftmaxTable::uniform(1, 2).unwrap();
    let kl = skewed.kl_divergence(&uniform, &0, &mut ()).unwrap();
    assert!((kl - (0.75 * 1.5f64.ln() + 0.25 * 0.5f64.ln())).abs() < 1e-15);
    let reverse = uniform.kl_divergence(&skewed, &0, &mut ()).unwrap();
    assert!((reverse - 0.5 * (4.0f64 / 3.0).ln()).abs() < 1e-15);
    assert_eq!(skewed.kl_divergence(&skewed, &0, &mut ()), Some(0.0));
}

#[test]
fn softmax_set_parameters_refreshes_the_cache_and_rejects_bad_input() {
    let mut table = SoftmaxTable::uniform(2, 2).unwrap();
    table.set_parameters(&[0.0, 3f64.ln(), 0.0, 0.0]).unwrap();
    assert!((table.probabilities(0)[1] - 0.75).abs() < 1e-15);
    assert!(table.set_parameters(&[0.0; 3]).is_err());
    assert!(table.set_parameters(&[0.0, f64::NAN, 0.0, 0.0]).is_err());
    // A failed call leaves the policy unchanged.
    assert!((table.probabilities(0)[1] - 0.75).abs() < 1e-15);
    assert!(SoftmaxTable::new(2, 2, 0.0, vec![0.0; 4]).is_err());
    assert!(SoftmaxTable::new(2, 2, f64::INFINITY, vec![0.0; 4]).is_err());
    assert!(SoftmaxTable::new(0, 2, 1.0, vec![]).is_err());
}

/// The sample mean and standard deviation of each action dimension match μ(o) and σ.
/// With N samples the sample mean has standard error σ/√N and the sample standard deviation
/// σ/√(2N) (normal data); bounds are 6 of those.
#[test]
fn gaussian_samples_have_the_policy_mean_and_deviation() {
    let config = MlpConfig::new(3, 2).with_hidden_sizes([8]);
    let mut policy = GaussianMlp::new(config, &mut rng_for(3, &[])).unwrap();
    let mut theta = policy.parameters().to_vec();
    let offset = policy.log_std_offset();
    theta[offset] = 0.3;
    theta[offset + 1] = -0.7;
    theta[offset - 1] = 0.25; // a non-zero output bias
    policy.set_parameters(&theta).unwrap();
    let observation = [0.5, -1.0, 2.0];
    let mut workspace = MlpWorkspace::default();
    let mut mean = [0.0; 2];
    policy.mean_batch(&[observation], &mut mean, &mut workspace);
    let n = 100_000;
    // Half the samples one at a time, half in batches with one generator per row.
    let mut samples: Vec<[f64; 2]> = Vec::with_capacity(n);
    let mut rng = rng_for(4, &[]);
    for _ in 0..n / 2 {
        let (action, log_prob): ([f64; 2], f64) =
            policy.sample(&observation, &mut rng, &mut workspace);
        assert_eq!(
            log_prob,
            policy.log_prob(&observation, &action, &mut workspace)
        );
        samples.push(action);
    }
    let observations = vec![observation; 500];
    let mut rngs: Vec<_> = (0..500).map(|i| rng_for(5, &[i])).collect();
    let mut actions = vec![[0.0; 2]; 500];
    let mut log_probs = vec![0.0; 500];
    for _ in 0..n / 2 / 500 {
        policy.sample_batch(
            &observations,
            &mut rngs,
            &mut actions,
            &mut log_probs,
            &mut workspace,
        );
        samples.extend_from_slice(&actions);
    }
    for j in 0..2 {
        let sigma = policy.std()[j];
        let sample_mean = samples.iter().map(|a| a[j]).sum::<f64>() / n as f64;
        let sample_var = samples
            .iter()
            .map(|a| (a[j] - sample_mean).powi(2))
            .sum::<f64>()
            / (n - 1) as f64;
        let mean_bound = 6.0 * sigma / (n as f64).sqrt();
        assert!(
            (sample_mean - mean[j]).abs() < mean_bound,
            "dimension {j}: sample mean {sample_mean}, μ = {}",
            mean[j]
        );
        let sd_bound = 6.0 * sigma / (2.0 * n as f64).sqrt();
        assert!(
            (sample_var.sqrt() - sigma).abs() < sd_bound,
            "dimension {j}: sample deviation {}, σ = {sigma}",
            sample_var.sqrt()
        );
    }
}

/// The i-th sampled action depends only on rngs\[i\] and o_i: a batch draws exactly what
/// one-at-a-time sampling with the same generators draws, bit for bit.
#[test]
fn batched_sampling_equals_single_sampling_with_the_same_generators() {
    let policy = GaussianMlp::new(MlpConfig::new(4, 1), &mut rng_for(6, &[])).unwrap();
    let observations: Vec<[f64; 4]> = (0..40)
        .map(|i| [0.1 * i as f64, -0.05 * i as f64, 3.0, 0.5])
        .collect();
    let mut workspace = MlpWorkspace::default();
    let mut rngs: Vec<_> = (0..40).map(|i| rng_for(7, &[i])).collect();
    let mut actions = vec![[0.0]; 40];
    let mut log_probs = vec![0.0; 40];
    policy.sample_batch(
        &observations,
        &mut rngs,
        &mut actions,
        &mut log_probs,
        &mut workspace,
    );
    for (i, observation) in observations.iter().enumerate() {
        let (action, log_prob): ([f64; 1], f64) =
            policy.sample(observation, &mut rng_for(7, &[i as u64]), &mut workspace);
        assert_eq!((action, log_prob), (actions[i], log_probs[i]));
    }
}

/// A linear policy (no hidden layer) with hand-chosen parameters: μ = 2·o0 − o1 + 0.5,
/// log σ = ln 2.
fn linear_policy(weights: [f64; 2], bias: f64, log_std: f64) -> GaussianMlp {
    let config = MlpConfig::new(2, 1).with_hidden_sizes([]);
    GaussianMlp::from_parameters(config, vec![weights[0], weights[1], bias, log_std]).unwrap()
}

#[test]
fn gaussian_log_density_and_kl_are_worked_out_by_hand() {
    let p = linear_policy([2.0, -1.0], 0.5, 2f64.ln());
    let mut workspace = MlpWorkspace::default();
    // o = (1, 3): μ = 2 − 3 + 0.5 = −0.5; a = 1.5: z = (1.5 + 0.5)/2 = 1;
    // log π = −½ − ln 2 − ½ ln 2π = −0.5 − 0.6931472 − 0.9189385 = −2.1120857.
    let log_prob = p.log_prob(&[1.0, 3.0], &[1.5], &mut workspace);
    assert!(
        (log_prob - (-0.5 - 2f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln())).abs() < 1e-14
    );
    // q: μ' = o0 + 0 = 1 at o = (1, 3), σ' = 1. KL(p ‖ q) = ln(σ'/σ) + (σ² + (μ − μ')²)/(2σ'²) − ½
    // = −ln 2 + (4 + 2.25)/2 − 0.5 = 2.625 − 0.6931472 = 1.9318528.
    let q = linear_policy([1.0, 0.0], 0.0, 0.0);
    let kl =
        Policy::<[f64; 2], [f64; 1]>::kl_divergence(&p, &q, &[1.0, 3.0], &mut workspace).unwrap();
    assert!((kl - (2.625 - 2f64.ln())).abs() < 1e-14);
    // The batch mean of the KL at o = (1, 3) and o = (0, 0) (μ = 0.5, μ' = 0: ... + 0.25/2):
    // (1.9318528 + (−ln 2 + (4 + 0.25)/2 − 0.5)) / 2.
    let mean_kl = p.mean_kl_divergence(&q, &[[1.0, 3.0], [0.0, 0.0]], &mut workspace);
    let second = -2f64.ln() + 4.25 / 2.0 - 0.5;
    assert!((mean_kl - (kl + second) / 2.0).abs() < 1e-14);
    assert_eq!(
        Policy::<[f64; 2], [f64; 1]>::kl_divergence(&p, &p, &[1.0, 3.0], &mut workspace),
        Some(0.0)
    );
}

#[test]
fn gaussian_fisher_of_a_linear_policy_is_worked_out_by_hand() {
    // μ = w·o + b, so J = (o0, o1, 1) for the mean block and the Fisher is
    // (1/n) Σ_i (o_i, 1)(o_i, 1)ᵀ / σ² (mean block) and 2 (log σ block).
    // With σ = 2, o ∈ {(1, 3), (0, 2)}, v = (1, 0, 1, 0.5):
    // Jv = (1 + 1, 0 + 1) = (2, 1); Jᵀ(Jv)/σ²/n = [(1,3,1)·2 + (0,2,1)·1] / 4 / 2
    // = (2, 8, 3) / 8 = (0.25, 1, 0.375); log σ entry 2 · 0.5 = 1.
    let p = linear_policy([2.0, -1.0], 0.5, 2f64.ln());
    let mut workspace = MlpWorkspace::default();
    let mut out = vec![0.0; 4];
    p.fisher_vector_product(
        &[[1.0, 3.0], [0.0, 2.0]],
        &[1.0, 0.0, 1.0, 0.5],
        &mut out,
        &mut workspace,
    );
    let expected = [0.25, 1.0, 0.375, 1.0];
    for (o, e) in out.iter().zip(expected) {
        assert!((o - e).abs() < 1e-15, "{out:?}");
    }
}

#[test]
fn gaussian_rejects_bad_parameters_and_configs() {
    let mut p = linear_policy([2.0, -1.0], 0.5, 0.0);
    assert!(p.set_parameters(&[0.0; 3]).is_err());
    assert!(p.set_parameters(&[0.0, 0.0, f64::NAN, 0.0]).is_err());
    assert!(p.set_parameters(&[0.0, 0.0, 0.0, 800.0]).is_err());
    assert_eq!(p.parameters(), &[2.0, -1.0, 0.5, 0.0]);
    let mut rng = rng_for(8, &[]);
    assert!(GaussianMlp::new(MlpConfig::new(0, 1), &mut rng).is_err());
    assert!(GaussianMlp::new(MlpConfig::new(4, 1).with_hidden_sizes([32, 0]), &mut rng).is_err());
    assert!(p.check_dims(2, 1).is_ok());
    let message = p.check_dims(4, 1).unwrap_err().to_string();
    assert!(
        message.contains("length 4") && message.contains("the policy has 2 and 1"),
        "{message}"
    );
}

/// Glorot-uniform initialisation: weights within ±√(6/(in+out)), biases 0, log σ 0; and the
/// same seed gives the same policy.
#[test]
fn gaussian_initialisation_follows_glorot() {
    let config = MlpConfig::new(4, 1);
    let a = GaussianMlp::new(config.clone(), &mut rng_for(9, &[])).unwrap();
    let b = GaussianMlp::new(config, &mut rng_for(9, &[])).unwrap();
    assert_eq!(a, b);
    let theta = a.parameters();
    // Layer 0: 4×32 weights at 0..128, biases 128..160; layer 1: 32×32 at 160..1184, biases
    // ..1216; output: 32 weights at 1216..1248, bias 1248; log σ 1249.
    assert_eq!(theta.len(), 1250);
    let limit0 = (6.0f64 / 36.0).sqrt();
    assert!(theta[..128].iter().all(|w| w.abs() <= limit0));
    assert!(theta[..128].iter().any(|w| w.abs() > 0.9 * limit0));
    assert!(theta[128..160].iter().all(|&b| b == 0.0));
    let limit1 = (6.0f64 / 64.0).sqrt();
    assert!(theta[160..1184].iter().all(|w| w.abs() <= limit1));
    assert!(theta[1184..1216].iter().all(|&b| b == 0.0));
    let limit2 = (6.0f64 / 33.0).sqrt();
    assert!(theta[1216..1248].iter().all(|w| w.abs() <= limit2));
    assert_eq!(&theta[1248..], &[0.0, 0.0]);
    assert_eq!(a.log_std_offset(), 1249);
}

#[test]
fn softmax_max_log_ratio_covers_the_whole_table() {
    // πe uniform over 2 actions in 3 states. πb: state 0 (1/2, 1/2), state 1 (1/5, 4/5) from
    // θ = (0, ln 4), state 2 (1/9, 8/9) from θ = (0, ln 8). The largest log πe − log πb is at
    // state 2, action 0: ln(1/2) − ln(1/9) = ln 4.5.
    let evaluation = SoftmaxTable::uniform(3, 2).unwrap();
    let behavior =
        SoftmaxTable::new(3, 2, 1.0, vec![0.0, 0.0, 0.0, 4f64.ln(), 0.0, 8f64.ln()]).unwrap();
    let max = evaluation.max_log_ratio(&behavior).unwrap();
    assert!((max - 4.5f64.ln()).abs() < 1e-14, "{max}");
    // Identical tables: every log-ratio is 0.
    assert_eq!(evaluation.max_log_ratio(&evaluation), Some(0.0));
    // Tables of different shapes cannot be compared.
    assert_eq!(
        evaluation.max_log_ratio(&SoftmaxTable::uniform(4, 2).unwrap()),
        None
    );
}
